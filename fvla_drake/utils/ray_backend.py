"""Run independent jobs as Ray tasks, the results handled in this process as they arrive.

The `--backend ray` of `fvla_drake.data.generate` and `fvla_drake.eval` (and, through them,
`fvla_drake.experiments`): each job (an episode, a trial) is one Ray task on the cluster at
`--ray-address` (or on a local Ray instance started here with `--workers` CPUs). The task
function must write nothing itself and return its whole result (an episode's files in memory, a
trial's summary): the driver (this process) is the one writer, so Ray's retries of a task whose worker
died, or a task still running when the driver stops, cannot leave a half-written file. Jobs are
pure functions of their seeds, so a retried task returns the bytes the first try would have.

Every node needs this package installed (the same version, the same PyAV/FFmpeg build for the
same video bytes) and a CPU to give each task (`num_cpus=1`). Ray is an optional dependency:
`pip install 'fvla_drake[ray]'`.
"""

from __future__ import annotations

import os
from typing import Any, Callable, Sequence

RAY_MAX_RETRIES = 3
"""Times Ray reruns a task whose worker process died (killed, out of memory) before the run
stops with an error; a task that raised is not retried (its error is the job's)."""


class RayUnavailableError(RuntimeError):
    """Ray is not installed, or no cluster is reachable at the address given."""


BACKENDS = ("processes", "ray")
"""Where the jobs run: a pool of local worker processes (the default), or Ray tasks."""


def add_backend_arguments(parser, what: str) -> None:
    """The `--backend` and `--ray-address` options of a command whose jobs are `what`."""
    parser.add_argument("--backend", choices=BACKENDS, default="processes",
                        help=f"where {what} run: local worker processes (default) or Ray tasks "
                             "(pip install 'fvla_drake[ray]'); the same results either way")
    parser.add_argument("--ray-address", default=None, metavar="ADDR",
                        help="with --backend ray: a running cluster ('auto', 'ray://host:10001'); default: "
                             "$RAY_ADDRESS, else a local Ray with --workers CPUs")


def backend_problem(backend: str, address: str | None) -> str | None:
    """What is wrong with a `--backend` / `--ray-address` pair (a message naming the fix), or None."""
    if backend not in BACKENDS:
        return f"--backend must be one of {', '.join(BACKENDS)}, got {backend!r}"
    if address is not None and backend != "ray":
        return "--ray-address needs --backend ray"
    if backend == "ray":
        try:
            import_ray()
        except RayUnavailableError as exc:
            return str(exc)
    return None


def import_ray():
    """The `ray` module, or a RayUnavailableError that says how to install it."""
    try:
        import ray
    except ImportError:
        raise RayUnavailableError("--backend ray needs Ray: pip install 'fvla_drake[ray]' (or pip install ray)") from None
    return ray


def run_on_ray(fn: Callable[..., dict[str, Any]], jobs: Sequence[Any], *, args: tuple = (),
               workers: int, address: str | None, max_calls: int,
               on_result: Callable[[dict[str, Any]], None] | None,
               on_error: Callable[[Any, BaseException], BaseException],
               bar=None) -> tuple[list[dict[str, Any]], BaseException | None]:
    """Run `fn(job, *args)` for every job as a Ray task; `on_result` (here) takes each result as
    it arrives. The first failure cancels the tasks not finished (finished ones are still handed
    to `on_result`) and is returned as `on_error(job, exception)`.

    Args:
        workers: CPUs of the local Ray instance started when `address` is None.
        address: a running cluster's address ("auto", "ray://host:10001", "host:6379"), or None:
            $RAY_ADDRESS if set, else a local Ray started here.
        max_calls: tasks a Ray worker process runs before it is replaced (the memory bound of
            long runs, as the process pool's waves).
        bar: a tqdm bar to advance by one per finished job.

    Returns:
        (results in the order they finished, the first error or None).

    Raises:
        RayUnavailableError: Ray is not installed or the cluster cannot be reached.
    """
    ray = import_ray()
    address = address or os.environ.get("RAY_ADDRESS") or None   # Ray's own variable, as ray.init reads it
    started_here = not ray.is_initialized()
    if started_here:
        try:
            if address is None:
                ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False,
                         runtime_env={"env_vars": {"OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS", "1")}})
            else:
                ray.init(address=address, log_to_driver=False)
        except (ConnectionError, RuntimeError, ValueError) as exc:
            raise RayUnavailableError(f"--ray-address {address!r}: cannot connect to a Ray cluster there "
                                      f"({type(exc).__name__}: {exc}); start one with `ray start --head` "
                                      "or leave --ray-address out for a local one") from None
    remote = ray.remote(num_cpus=1, max_calls=max(1, max_calls), max_retries=RAY_MAX_RETRIES,
                        retry_exceptions=False)(fn)
    shared = [ray.put(a) for a in args]
    results: list[dict[str, Any]] = []
    error: BaseException | None = None
    pending: dict[Any, Any] = {}
    try:
        pending = {remote.remote(job, *shared): job for job in jobs}
        while pending:
            done, _ = ray.wait(list(pending), num_returns=1)
            ref = done[0]
            job = pending.pop(ref)
            try:
                r = ray.get(ref)
                if on_result is not None:
                    on_result(r)
            except ray.exceptions.TaskCancelledError:
                continue
            except Exception as exc:  # noqa: BLE001 - the first failure is reported, the rest cancelled
                if error is None:
                    error = on_error(job, _job_failure(ray, exc))
                    for other in pending:
                        ray.cancel(other, force=True)
                continue
            results.append(r)
            if bar is not None:
                bar.update(1)
    except BaseException:
        for other in pending:
            ray.cancel(other, force=True)
        raise
    finally:
        if started_here:
            ray.shutdown()
    return results, error


def _job_failure(ray, exc: BaseException) -> BaseException:
    """The exception a failed job stands for: the task's own (it raised), the death of its worker
    after Ray's retries, or what `on_result` raised here."""
    if isinstance(exc, ray.exceptions.RayTaskError):
        return exc.cause if getattr(exc, "cause", None) is not None else exc
    if isinstance(exc, ray.exceptions.RayError):
        first = str(exc).splitlines()[0] if str(exc) else ""
        return RuntimeError(f"a Ray worker died running it {RAY_MAX_RETRIES + 1} times ({type(exc).__name__}: {first})")
    return exc


__all__ = ["BACKENDS", "RAY_MAX_RETRIES", "RayUnavailableError", "add_backend_arguments", "backend_problem",
           "import_ray", "run_on_ray"]
