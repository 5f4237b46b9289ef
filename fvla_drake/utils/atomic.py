"""Atomic file writes: a reader sees the old file or the new one, never half of either.

Each writer stages its bytes in a hidden temporary file beside the target (same directory, so the
same file system), flushes it to disk, then moves it into place with `os.replace`, which POSIX
makes atomic. A crash leaves at most a hidden `.NAME.*.tmp` file, which `is_temporary` recognises
so that resumable commands can sweep it.
"""

from __future__ import annotations

import json
import os
import uuid
from pathlib import Path
from typing import Any

TMP_SUFFIX = ".tmp"


def temporary_path(path: str | Path) -> Path:
    """A unique hidden staging path beside `path` (`.NAME.PID.HEX.tmp`)."""
    path = Path(path)
    return path.with_name(f".{path.name}.{os.getpid()}.{uuid.uuid4().hex[:8]}{TMP_SUFFIX}")


def is_temporary(path: str | Path) -> bool:
    """Whether `path` is a staging file left by `atomic_write_bytes` (or one of its callers)."""
    name = Path(path).name
    return name.startswith(".") and name.endswith(TMP_SUFFIX)


def write_file_synced(path: str | Path, data: bytes) -> None:
    """Write `data` to `path` and flush it to disk (not atomic by itself: used for staging)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())


def atomic_write_bytes(path: str | Path, data: bytes, mode: int | None = None) -> None:
    """Replace `path` by a file holding `data`, atomically.

    Args:
        path: the target; its parent directory is created if missing.
        data: the complete new contents.
        mode: permission bits for the new file; None keeps the bits of an existing target, or
            gives a new file the process's default (0o666 less the umask), as `open` would.
    """
    path = Path(path)
    tmp = temporary_path(path)
    try:
        write_file_synced(tmp, data)
        if mode is None:
            try:
                mode = path.stat().st_mode & 0o7777
            except FileNotFoundError:
                umask = os.umask(0)
                os.umask(umask)
                mode = 0o666 & ~umask
        os.chmod(tmp, mode)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def atomic_write_text(path: str | Path, text: str, mode: int | None = None) -> None:
    """`atomic_write_bytes` for UTF-8 text."""
    atomic_write_bytes(path, text.encode("utf-8"), mode=mode)


def atomic_write_json(path: str | Path, obj: Any, indent: int | None = 2, mode: int | None = None) -> None:
    """`atomic_write_bytes` for a JSON document (followed by a newline)."""
    atomic_write_bytes(path, (json.dumps(obj, indent=indent, ensure_ascii=False) + "\n").encode("utf-8"), mode=mode)
