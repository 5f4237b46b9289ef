"""The training command's error type."""

from __future__ import annotations


class TrainingError(RuntimeError):
    """A problem with the command's inputs (arguments, dataset, output folder, checkpoint)."""
