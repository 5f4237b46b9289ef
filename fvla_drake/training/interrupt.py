"""Ctrl-C (SIGINT) and SIGTERM deferred to a safe point of the training loop.

Inside `DeferredInterrupt`, the first SIGINT or SIGTERM only sets `requested`; the loop checks it
after each complete optimiser step, writes a checkpoint of that step and stops (so the run
resumes with ``--resume`` exactly where it stopped, not ``--save-every`` steps earlier). A second
signal raises KeyboardInterrupt at once (the checkpoints written so far stay valid: they are
atomic). The previous handlers come back on exit. Only the main thread can install handlers;
elsewhere the context does nothing.
"""

from __future__ import annotations

import signal
import threading
from types import FrameType

SIGNALS = (signal.SIGINT, signal.SIGTERM)


class DeferredInterrupt:
    """A context manager recording the first SIGINT / SIGTERM instead of raising it."""

    def __init__(self) -> None:
        self.requested: int | None = None
        """The number of the first signal received, or None."""
        self._previous: dict[int, object] = {}

    def _handler(self, signum: int, frame: FrameType | None) -> None:
        if self.requested is None:
            self.requested = signum
            return
        raise KeyboardInterrupt

    def __enter__(self) -> "DeferredInterrupt":
        if threading.current_thread() is threading.main_thread():
            for s in SIGNALS:
                self._previous[s] = signal.signal(s, self._handler)
        return self

    def __exit__(self, *exc) -> None:
        for s, h in self._previous.items():
            signal.signal(s, h)
        self._previous.clear()

    @property
    def name(self) -> str:
        return signal.Signals(self.requested).name if self.requested is not None else ""
