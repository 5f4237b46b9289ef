"""Worker processes that die with their parent and leave Ctrl-C to it.

Used by the process pools of `fvla_drake.data.generate` and `fvla_drake.eval`: a worker ignores
SIGINT (the parent stops the pool itself), and the kernel kills it when its parent dies, however the
parent dies (`PR_SET_PDEATHSIG` on Linux, with a parent-pid watchdog as a fallback), so a killed run
leaves nothing running that could still write or hold memory.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import signal
import sys
import threading
import time
from concurrent.futures import ProcessPoolExecutor

PR_SET_PDEATHSIG = 1
"""prctl(2) option: the signal a process gets when its parent dies (Linux)."""


def worker_init(parent_pid: int) -> None:
    """A worker's first act: leave Ctrl-C to the parent, and die with it.

    SIGINT is ignored (the parent stops the workers itself). On Linux `prctl(PR_SET_PDEATHSIG,
    SIGKILL)` makes the kernel kill the worker when its parent dies, however it dies; a daemon
    thread also polls the parent pid (other systems, and the window before prctl)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if sys.platform.startswith("linux"):
        try:
            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0)
        except (OSError, AttributeError):
            pass
    if os.getppid() != parent_pid:
        os._exit(1)
    threading.Thread(target=watch_parent, args=(parent_pid,), name="fvla-parent-watchdog", daemon=True).start()


@contextlib.contextmanager
def children_ignore_sigint():
    """SIGINT ignored while the pool spawns its workers (`submit` starts them): an ignored signal
    is inherited across exec, so a worker ignores Ctrl-C from its first instruction, not only
    once `worker_init` runs. (The parent misses a Ctrl-C only during these few milliseconds.)"""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


def watch_parent(parent_pid: int, period_s: float = 0.5) -> None:
    while os.getppid() == parent_pid:
        time.sleep(period_s)
    os._exit(1)


def stop_workers(executor: ProcessPoolExecutor) -> None:
    """Kill a pool's workers and let it go (on Ctrl-C or an error in this process). A second Ctrl-C
    during this is ignored: it is short, and an interrupted stop is what used to hang at exit."""
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN) if threading.current_thread() is threading.main_thread() else None
    try:
        procs = list((getattr(executor, "_processes", None) or {}).values())
        for proc in procs:
            with contextlib.suppress(Exception):
                proc.kill()
        executor.shutdown(wait=False, cancel_futures=True)
        for proc in procs:
            with contextlib.suppress(Exception):
                proc.join(timeout=10)
    finally:
        if previous is not None:
            signal.signal(signal.SIGINT, previous)
