"""One writer per output folder: an advisory `flock` on `DIR/.fvla.lock`.

`generate`, `train` and `eval` each take the lock of their output folder for as long as they write
into it, so two runs on one folder cannot race. The lock belongs to the open file description: the
kernel releases it when the holder exits, however it exits (SIGKILL included), so a crashed run never
leaves a stale lock behind. The lock file records who holds it (pid, host, command, start time), and a
refused run names them.
"""

from __future__ import annotations

import errno
import fcntl
import json
import os
import socket
import sys
import time
from pathlib import Path

LOCK_NAME = ".fvla.lock"


class FolderLockedError(RuntimeError):
    """Another live process holds the folder's lock."""


class FolderLock:
    """An exclusive, non-blocking lock on an output folder (a context manager).

    Args:
        folder: the output folder; created if missing.
        what: the command taking the lock, for the message a second run gets (e.g. "fvla_drake.eval").

    Raises:
        FolderLockedError: on `acquire` when another process holds it; the message names the holder
            and says what to do.
    """

    def __init__(self, folder: str | Path, what: str = "fvla_drake"):
        self.folder = Path(folder)
        self.path = self.folder / LOCK_NAME
        self.what = what
        self._fd: int | None = None

    def acquire(self) -> "FolderLock":
        if self._fd is not None:
            return self
        self.folder.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as e:
            holder = _read_holder(fd)
            os.close(fd)
            if e.errno not in (errno.EAGAIN, errno.EACCES, errno.EWOULDBLOCK):
                raise
            who = (f"pid {holder.get('pid')} on {holder.get('host')} ({holder.get('command')}), "
                   f"since {holder.get('started')}") if holder else "another process"
            raise FolderLockedError(
                f"{self.folder} is in use by {who}: wait for it to finish or stop it, or choose another "
                f"output folder (the lock is released when that process exits)") from None
        os.ftruncate(fd, 0)
        os.write(fd, (json.dumps({
            "pid": os.getpid(), "host": socket.gethostname(), "command": self.what,
            "argv": sys.argv, "started": time.strftime("%Y-%m-%dT%H:%M:%S%z")}) + "\n").encode())
        os.fsync(fd)
        self._fd = fd
        return self

    def release(self) -> None:
        if self._fd is None:
            return
        try:
            os.ftruncate(self._fd, 0)
        except OSError:
            pass
        fcntl.flock(self._fd, fcntl.LOCK_UN)
        os.close(self._fd)
        self._fd = None

    @property
    def held(self) -> bool:
        return self._fd is not None

    def __enter__(self) -> "FolderLock":
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()


def _read_holder(fd: int) -> dict:
    try:
        os.lseek(fd, 0, os.SEEK_SET)
        return json.loads(os.read(fd, 4096).decode() or "{}")
    except (OSError, ValueError):
        return {}
