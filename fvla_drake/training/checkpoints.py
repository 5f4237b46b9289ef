"""The checkpoint folders of a training run::

    OUT/checkpoints/step_XXXXXX/                    a policy directory (save_pretrained, EMA weights)
    OUT/checkpoints/step_XXXXXX/training_state.pt   raw weights, optimiser, scheduler, EMA, RNG
                                                    states, data position, loss-log window
    OUT/checkpoints/last -> step_XXXXXX             relative symlink to the newest checkpoint

A checkpoint is built in a hidden temporary sibling, fsynced and published with ``os.replace``;
``last`` is swapped atomically by a new link. A crash therefore never leaves a half-written
checkpoint behind ``last``; what it may leave (hidden ``.*.tmp-*`` / ``.*.old-*`` entries) is
swept by `remove_stale_temporaries` on the next start.
"""

from __future__ import annotations

import os
import shutil
import uuid
from pathlib import Path
from typing import Any

import torch

from fvla_drake.training.errors import TrainingError

CHECKPOINTS_DIR = "checkpoints"
LAST_LINK = "last"
TRAINING_STATE_FILE = "training_state.pt"
TRAINING_STATE_VERSION = 1
"""Version of training_state.pt; bump when its layout changes."""


def fsync_dir(path: Path) -> None:
    """Flush a directory's entries to disk (best effort: some file systems refuse)."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def publish_dir(tmp: Path, final: Path) -> None:
    """Move a finished directory into place (an existing one is moved aside, then deleted)."""
    from fvla_drake.policy.checkpoint import publish_directory

    publish_directory(tmp, final)
    fsync_dir(final.parent)


def step_dir_name(step: int) -> str:
    return f"step_{step:06d}"


def list_checkpoints(out: Path) -> list[Path]:
    """The published step checkpoints of a run, oldest first."""
    ckdir = out / CHECKPOINTS_DIR
    if not ckdir.is_dir():
        return []
    return sorted(p for p in ckdir.iterdir() if p.name.startswith("step_") and p.is_dir() and not p.is_symlink())


def remove_stale_temporaries(out: Path) -> None:
    """Delete what an interrupted checkpoint write left behind (hidden temporary entries)."""
    ckdir = out / CHECKPOINTS_DIR
    if ckdir.is_dir():
        for p in ckdir.iterdir():
            if p.name.startswith(".") and (".tmp-" in p.name or ".old-" in p.name):
                if p.is_dir() and not p.is_symlink():
                    shutil.rmtree(p, ignore_errors=True)
                else:
                    p.unlink(missing_ok=True)


def last_checkpoint(out: Path) -> Path | None:
    """The directory OUT/checkpoints/last points to, or None when there is none."""
    link = out / CHECKPOINTS_DIR / LAST_LINK
    if not link.is_symlink() and not link.exists():
        return None
    target = link.resolve()
    if not target.is_dir():
        raise TrainingError(f"{link} points to {target}, which is not a checkpoint directory")
    return target


def save_checkpoint(out: Path, step: int, export: Any, state: dict[str, Any], keep_last: int) -> Path:
    """Write OUT/checkpoints/step_XXXXXX atomically and point ``last`` at it.

    Args:
        out: the run's output folder.
        step: the global step the checkpoint holds.
        export: the policy to save (its `save_pretrained`): the EMA weights.
        state: the training state (`training_state.pt`, torch.save'd).
        keep_last: keep only the newest N step checkpoints (0: all).

    The directory is built as a hidden temporary sibling (the policy via save_pretrained, then
    training_state.pt, fsynced) and moved into place with os.replace; then ``last`` (a relative
    symlink) is replaced atomically by a new link.
    """
    ckdir = out / CHECKPOINTS_DIR
    ckdir.mkdir(parents=True, exist_ok=True)
    name = step_dir_name(step)
    tmp = ckdir / f".{name}.tmp-{uuid.uuid4().hex[:8]}"
    try:
        export.save_pretrained(tmp)
        state_path = tmp / TRAINING_STATE_FILE
        with open(state_path, "wb") as f:
            torch.save(state, f)
            f.flush()
            os.fsync(f.fileno())
        fsync_dir(tmp)
        final = ckdir / name
        publish_dir(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    link_tmp = ckdir / f".{LAST_LINK}.tmp-{uuid.uuid4().hex[:8]}"
    os.symlink(name, link_tmp)
    os.replace(link_tmp, ckdir / LAST_LINK)
    fsync_dir(ckdir)
    if keep_last:
        for old in list_checkpoints(out)[:-keep_last]:
            if old.name != name:
                shutil.rmtree(old, ignore_errors=True)
    return final


def load_training_state(step_dir: Path) -> dict[str, Any]:
    """Read a checkpoint's training_state.pt.

    Raises:
        TrainingError: the file is missing, unreadable or of another format version.
    """
    path = step_dir / TRAINING_STATE_FILE
    if not path.is_file():
        raise TrainingError(f"{step_dir}: missing {TRAINING_STATE_FILE} (not a training checkpoint)")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises several types for truncated / foreign files
        raise TrainingError(f"{path}: cannot read the training state ({type(exc).__name__}: {exc})") from None
    if not isinstance(state, dict) or state.get("format_version") != TRAINING_STATE_VERSION:
        raise TrainingError(f"{path}: format_version {getattr(state, 'get', lambda _: None)('format_version')!r}, "
                            f"this code reads {TRAINING_STATE_VERSION}")
    return state
