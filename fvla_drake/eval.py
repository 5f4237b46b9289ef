"""Closed-loop evaluation: N trials per task on held-out seeds, the paper's success table.

    python -m fvla_drake.eval --policy PATH_OR_NAME [--tasks all] [--trials 20]
        [--seed-start 1000000] [--perturb NAME] [--workers 2] [--html-failures] --out DIR
        [--backend processes|ray [--ray-address ADDR]]

Writes DIR/episodes.jsonl (one trial summary per line, appended as trials finish: `--resume`
skips the finished ones; each line also carries `force_log_sha256`, the digest of the trial's F/T
log, `force_log_digest`, so a rerun can be told bit-identical), DIR/summary.json ({"per_task": {task: {"trials", "successes",
"success_rate", "ci95", "failures": {class: count}}}, "average_success_rate", "average_ci95",
...}; `ci95` is the rate's 95 % Wilson interval, `fvla_drake.utils.significance`) and DIR/table.md
(the paper's layout: a row per policy, a column per task and Avg., each rate with its interval). `--policy expert` (or
`expert_position_only`) evaluates the scripted demonstrators. Evaluation seeds start at
EVAL_SEED_START: the dataset generator never uses those, and the command refuses seeds below it
for a learned policy, so no trial repeats a training episode.

Output folder. Every argument is checked before anything in DIR is touched. A non-empty DIR is
refused unless `--resume` (continue its trials) or `--overwrite` (replace its results) is given.
`--resume` must repeat the run's arguments (DIR/run.json: policy, perturbation, execution, time
limit, tasks, trials, seed start) and the summary counts exactly the requested trials; a torn
last line of episodes.jsonl (a run killed while appending) is dropped with a warning and that
trial runs again. The run holds DIR's lock (`fvla_drake.utils.lock`) throughout: a second run on
DIR is refused (exit 2) naming the first. run.json, summary.json and table.md are written
atomically. Exit codes: 0 done, 2 bad arguments or output folder.

`--backend ray` runs each trial as a Ray task (`fvla_drake.utils.ray_backend`) on the cluster at
`--ray-address`, or on a local Ray with `--workers` CPUs; a learned policy's checkpoint files go
to the workers through Ray's object store, so the nodes need the package, not the checkpoint.
The trials and their summaries are the process pool's (tests/test_ray_backend.py).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import multiprocessing as mp
import os
import shutil
import sys
import time
from collections import defaultdict
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path

import numpy as np

from fvla_drake.benchmark import BENCHMARK_VERSION
from fvla_drake.policy_runtime import load_policy_for_scenarios, read_execution, resolve_checkpoint
from fvla_drake.seeds import DEV_SEED_START, EVAL_SEED_START  # re-exported
from fvla_drake.systems.policy_system import PolicyExecutionConfig
from fvla_drake.tasks import TASK_NAMES, get_task
from fvla_drake.tasks.runner import run_episode
from fvla_drake.utils.atomic import atomic_write_json, atomic_write_text
from fvla_drake.utils.lock import LOCK_NAME, FolderLock, FolderLockedError
from fvla_drake.utils.ray_backend import add_backend_arguments, backend_problem
from fvla_drake.utils.significance import interval_text, rate_intervals
from fvla_drake.utils.workers import children_ignore_sigint, stop_workers, worker_init

__all__ = ["DEV_SEED_START", "EVAL_SEED_START", "TASK_COLUMNS", "main", "markdown_table", "summarize"]

TASK_COLUMNS = {"press_bottle": "Press bottle", "clean_vase": "Clean vase", "clean_board": "Clean board",
                "retrieve_plate": "Retri. plate", "assemble_gears": "Assem. gears"}

WORKER_MAX_TRIALS = 25
"""A pool of worker processes runs at most `workers * WORKER_MAX_TRIALS` trials, then a fresh pool
takes the next ones: a station with cameras leaves memory behind per episode
(docs/performance.md; fvla_drake.data.generate.WORKER_MAX_EPISODES)."""


class TrialsInterrupted(RuntimeError):
    """The trials stopped before they were all run (a worker died, or Ctrl-C): exit 1 or 130, the
    finished trials are in episodes.jsonl and `--resume` runs the rest."""

    def __init__(self, message: str, exit_code: int):
        super().__init__(message)
        self.exit_code = exit_code

_WORKER_POLICY = None


def _init_pool_worker(parent_pid: int, policy_name: str, execution: dict) -> None:
    """A pool worker: dies with the parent, leaves Ctrl-C to it (utils.workers), loads the policy."""
    worker_init(parent_pid)
    _init_worker(policy_name, execution)


def _init_worker(policy_name: str, execution: dict) -> None:
    global _WORKER_POLICY
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    if policy_name in ("expert", "expert_position_only"):
        _WORKER_POLICY = policy_name
        return
    _WORKER_POLICY = load_policy_for_scenarios(policy_name, PolicyExecutionConfig(**execution), threads=1)


def force_log_digest(force_log: tuple) -> str:
    """The first 16 hex digits of the SHA-256 of a trial's F/T log (its sample times and its
    [6, N] contact wrench, float64 bytes): two trials have the same digest only if their sensed
    wrench is the same to the bit, which the rounded summary fields cannot tell
    (`benchmarks/eval_rerun.py` compares it across machines)."""
    times, wrench = force_log
    h = hashlib.sha256(np.ascontiguousarray(times, np.float64).tobytes())
    h.update(np.ascontiguousarray(wrench, np.float64).tobytes())
    return h.hexdigest()[:16]


def _run_trial(job: tuple) -> dict:
    task, seed, perturb, html, limit = job
    r = run_episode(task, seed, policy=_WORKER_POLICY, perturb=perturb, html=html, time_limit_s=limit)
    s = dict(r.summary)
    s["force_log_sha256"] = force_log_digest(r.force_log)
    s["policy"] = _WORKER_POLICY if isinstance(_WORKER_POLICY, str) else _WORKER_POLICY.name
    s["details"] = {k: (float(v) if isinstance(v, (int, float)) or hasattr(v, "__float__") else v)
                    for k, v in s.get("details", {}).items()}
    return s


_RAY_WORKER_KEY = None


def checkpoint_files(policy: str) -> dict[str, bytes] | None:
    """The files of a learned policy's checkpoint directory ({relative path: bytes}), for Ray
    workers on other machines; None for a scripted policy."""
    if policy in ("expert", "expert_position_only"):
        return None
    root = resolve_checkpoint(policy)
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def _ray_trial(job: tuple, policy: str, execution: dict, files: dict[str, bytes] | None) -> dict:
    """One trial as a Ray task: the worker process loads the policy once (a learned one from the
    checkpoint's files sent by the driver, written once per machine to a folder named by their
    hash), then runs `_run_trial`. The summary names the policy as the driver's --policy."""
    global _RAY_WORKER_KEY, _WORKER_POLICY
    import dataclasses
    import hashlib
    import tempfile

    key = (policy, json.dumps(execution, sort_keys=True))
    if _RAY_WORKER_KEY != key:
        if files is None:
            _init_worker(policy, execution)
        else:
            digest = hashlib.sha256()
            for rel in sorted(files):
                digest.update(rel.encode() + b"\0" + hashlib.sha256(files[rel]).digest())
            folder = Path(tempfile.gettempdir()) / f"fvla_ray_checkpoint_{digest.hexdigest()[:20]}"
            if not folder.is_dir():
                tmp = Path(tempfile.mkdtemp(prefix=folder.name + ".", dir=folder.parent))
                for rel, data in files.items():
                    (tmp / rel).parent.mkdir(parents=True, exist_ok=True)
                    (tmp / rel).write_bytes(data)
                try:
                    os.replace(tmp, folder)          # atomic; another worker may have won the race
                except OSError:
                    shutil.rmtree(tmp, ignore_errors=True)
            _init_worker(str(folder), execution)
            _WORKER_POLICY = dataclasses.replace(_WORKER_POLICY, name=policy)
        _RAY_WORKER_KEY = key
    return _run_trial(job)


def summarize(episodes: list[dict], tasks: list[str]) -> dict:
    per_task = {}
    for task in tasks:
        rows = [e for e in episodes if e["task"] == task]
        fails: dict[str, int] = defaultdict(int)
        for e in rows:
            if not e["success"]:
                fails[e["failure"]] += 1
        n = len(rows)
        ok = sum(int(e["success"]) for e in rows)
        per_task[task] = {"trials": n, "successes": ok, "success_rate": round(ok / n, 4) if n else None,
                          "failures": dict(sorted(fails.items()))}
    rates = [v["success_rate"] for v in per_task.values() if v["success_rate"] is not None]
    overload = sum(v["failures"].get("overload", 0) for v in per_task.values())
    summary = {"per_task": per_task, "average_success_rate": round(sum(rates) / len(rates), 4) if rates else None,
               "overload_failures": overload}
    intervals = rate_intervals(summary)
    for task, ci in intervals["per_task"].items():
        per_task[task]["ci95"] = ci
    summary["average_ci95"] = intervals["average"]
    return summary


def rate_cell(rate: float | None, ci95) -> str:
    """A table's success cell: the rate in % and its 95 % Wilson interval, "90.0 [70–97]"."""
    if rate is None:
        return "-"
    return f"{100 * rate:.1f}" + ("" if ci95 is None else f" [{interval_text(ci95)}]")


def markdown_row(name: str, summary: dict, tasks: list[str]) -> str:
    """A row of success cells with their 95 % intervals (computed from the counts, so a summary
    written before the intervals were stored gets them too)."""
    ci = rate_intervals(summary)
    cells = [rate_cell(summary["per_task"][t]["success_rate"], ci["per_task"].get(t)) for t in tasks]
    avg = rate_cell(summary["average_success_rate"], ci["average"])
    return f"| {name} | " + " | ".join(cells) + f" | {avg} |"


def markdown_table(name: str, summary: dict, tasks: list[str]) -> str:
    head = "| Method | " + " | ".join(TASK_COLUMNS.get(t, t) for t in tasks) + " | Avg. |"
    sep = "|---|" + "---|" * (len(tasks) + 1)
    return "\n".join([head, sep, markdown_row(name, summary, tasks),
                      "", "Success in %, with its 95 % Wilson interval in brackets."])


RESULT_FILES = ("episodes.jsonl", "summary.json", "table.md", "run.json")
"""What an evaluation writes into DIR (besides replays/ with --html-failures and the lock file)."""


class EvalUsageError(ValueError):
    """The arguments or the output folder do not describe a run that can start or resume (exit 2)."""


def read_episode_log(log: Path) -> tuple[list[dict], str | None]:
    """The trials of DIR/episodes.jsonl, and a warning when its last line was torn.

    A run killed while appending leaves at most its last line incomplete: that line is dropped
    (the trial is run again) and the warning says so. A malformed line before the last is not
    a torn write: EvalUsageError names it.
    """
    text = log.read_text()
    lines = text.split("\n")
    episodes, warning = [], None
    for i, line in enumerate(lines):
        if not line.strip():
            continue
        try:
            e = json.loads(line)
            if not isinstance(e, dict) or "task" not in e or "seed" not in e:
                raise ValueError("not a trial record")
        except ValueError as exc:
            if i == len(lines) - 1:             # no newline after it: the write was cut short
                warning = (f"{log}: dropped its torn last line ({len(line)} bytes, {exc}); "
                           "that trial runs again")
                continue
            raise EvalUsageError(f"--resume: {log} line {i + 1} is malformed ({exc}); it is not a torn "
                                 "last write, so the log is damaged: fix or delete that line, or start "
                                 "over with --overwrite") from None
        episodes.append(e)
    return episodes, warning


def _check_output(out: Path, resume: bool, overwrite: bool) -> bool:
    """Whether OUT holds anything (besides its lock file); refuses to write into a non-empty
    OUT without --resume or --overwrite."""
    if out.exists() and not out.is_dir():
        raise EvalUsageError(f"--out {out} exists and is not a directory")
    held = out.is_dir() and any(p.name != LOCK_NAME for p in out.iterdir())
    if held and not (resume or overwrite):
        raise EvalUsageError(f"--out {out} exists and is not empty; pass --resume to continue its trials, "
                             "--overwrite to replace its results, or choose another --out")
    return held


def _check_resume(out: Path, settings: dict, episodes: list[dict], wanted: set[tuple[str, int]]) -> None:
    """A resume continues the same run: the same settings (run.json) and no trial outside the
    requested tasks and seeds (so the summary never mixes two runs)."""
    settings_path = out / "run.json"
    if settings_path.is_file():
        try:
            old = json.loads(settings_path.read_text())
            if not isinstance(old, dict):
                raise ValueError("not a JSON object")
        except ValueError as e:
            raise EvalUsageError(f"--resume: {settings_path} is unreadable ({e}); start over with --overwrite "
                                 "or choose another --out") from None
        # keys an older run.json lacks are checked through its trials below; one without a
        # benchmark version was run on benchmark v1
        old.setdefault("benchmark_version", 1)
        diff = [f"{k}: {old[k]!r} -> {v!r}" for k, v in settings.items()
                if (k in old or k not in RESUME_KEYS_ADDED) and old.get(k) != v]
        if diff:
            raise EvalUsageError(f"--resume: {out} holds trials run with other settings ({'; '.join(diff)}); "
                                 "resume with the same arguments, use another --out, or --overwrite to start over")
    outside = sorted({(e["task"], e["seed"]) for e in episodes} - wanted)
    if outside:
        shown = ", ".join(f"{t} seed {s}" for t, s in outside[:3])
        raise EvalUsageError(f"--resume: {out} holds {len(outside)} trial(s) outside the requested tasks and seeds "
                             f"(e.g. {shown}); resume with the same --tasks, --trials and --seed-start, "
                             "use another --out, or --overwrite to start over")


RESUME_KEYS_ADDED = ("tasks", "trials", "seed_start")
"""run.json keys added after its first version; an older run.json's trials are checked instead."""


def _run_trials_on_ray(jobs: list[tuple], workers: int, address: str | None, policy: str, execution: dict,
                       record) -> None:
    """`_run_trials` with each trial a Ray task (`_ray_trial`), `record` taking each summary here as
    it arrives; a trial that raised, or whose worker died after Ray's retries, stops the run
    (TrialsInterrupted, exit 1: the recorded trials stay, `--resume` runs the rest)."""
    from fvla_drake.utils.ray_backend import run_on_ray

    def as_error(job: tuple, exc: BaseException) -> TrialsInterrupted:
        return TrialsInterrupted(f"{job[0]} seed {job[1]}: {type(exc).__name__}: {exc}", 1)

    try:
        _, error = run_on_ray(_ray_trial, jobs, args=(policy, execution, checkpoint_files(policy)),
                              workers=workers, address=address, max_calls=WORKER_MAX_TRIALS,
                              on_result=record, on_error=as_error)
    except KeyboardInterrupt:
        raise TrialsInterrupted("interrupted", 130) from None
    if error is not None:
        raise error


def _run_trials(jobs: list[tuple], workers: int, policy: str, execution: dict, record) -> None:
    """Run the trials, `record` (in this process) taking each summary as it arrives.

    With one worker they run here; otherwise in spawn process pools of fresh workers, a pool per
    `workers * WORKER_MAX_TRIALS` trials. A worker that dies (killed, out of memory) stops the run
    instead of leaving it waiting for a trial that never comes (what `multiprocessing.Pool` did);
    Ctrl-C kills the workers and stops it too. Either raises TrialsInterrupted; the trials already
    recorded stay recorded.
    """
    if workers == 1 or len(jobs) <= 1:
        _init_worker(policy, execution)
        try:
            for job in jobs:
                record(_run_trial(job))
        except KeyboardInterrupt:
            raise TrialsInterrupted("interrupted", 130) from None
        return
    ctx = mp.get_context("spawn")
    n = min(workers, len(jobs))
    wave = n * WORKER_MAX_TRIALS
    for first in range(0, len(jobs), wave):
        part = jobs[first:first + wave]
        executor = ProcessPoolExecutor(max_workers=min(n, len(part)), mp_context=ctx, initializer=_init_pool_worker,
                                       initargs=(os.getpid(), policy, execution))
        try:
            with children_ignore_sigint():
                futures = {executor.submit(_run_trial, job): job for job in part}
            for fut in as_completed(futures):
                try:
                    summary = fut.result()
                except BrokenProcessPool as e:
                    task, seed = futures[fut][:2]
                    raise TrialsInterrupted(f"a worker process died while trials were running (killed, or out "
                                            f"of memory?), e.g. {task} seed {seed}: {e}", 1) from None
                record(summary)
        except KeyboardInterrupt:
            stop_workers(executor)
            raise TrialsInterrupted("interrupted", 130) from None
        except BaseException:
            stop_workers(executor)
            raise
        executor.shutdown(wait=True, cancel_futures=True)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m fvla_drake.eval", description=__doc__.split("\n")[0],
                                epilog="example: fvla-eval --policy forcevla2 --tasks all --trials 20 "
                                       "--out results/my_eval   (the shipped checkpoint on the evaluation seeds)")
    p.add_argument("--policy", required=True, help="checkpoint directory, shipped checkpoint name, or 'expert'")
    p.add_argument("--tasks", default="all", help="'all' or a comma-separated list")
    p.add_argument("--trials", type=int, default=20, help="trials per task (the paper's 20)")
    p.add_argument("--seed-start", type=int, default=EVAL_SEED_START)
    p.add_argument("--perturb", default=None, help="a perturbation of the chosen task(s)")
    p.add_argument("--workers", type=int, default=max(1, os.cpu_count() or 1))
    add_backend_arguments(p, "trials")
    defaults = PolicyExecutionConfig()
    # Execution settings: PolicyExecutionConfig's defaults, then the checkpoint's execution.json,
    # then these flags where given (None: not given).
    p.add_argument("--replan-every", type=int, default=None,
                   help=f"a new chunk every K action steps (default: execution.json's, else {defaults.replan_every})")
    p.add_argument("--temporal-ensemble", action=argparse.BooleanOptionalAction, default=None,
                   help="ACT-style temporal ensembling of the stored chunks (default: execution.json's, else off)")
    p.add_argument("--transition-at-replan-only", action="store_true", default=None,
                   help="evaluate s_t only with each new chunk, not on every action step")
    p.add_argument("--transition-threshold", type=float, default=None,
                   help="s_t at which the supervisor advances the subtask (default: the checkpoint's "
                        f"execution.json, from `python -m fvla_drake.calibrate`, else {defaults.transition_threshold})")
    p.add_argument("--no-replan-on-prompt-change", action="store_true", default=None,
                   help="finish the current chunk when the force prompt changes")
    p.add_argument("--html-failures", action="store_true", help="write an HTML replay of every failed trial")
    p.add_argument("--name", default=None, help="row name in the table (default: the policy)")
    p.add_argument("--time-limit", type=float, default=None, help="override the tasks' time limits, s (smoke tests)")
    p.add_argument("--resume", action="store_true",
                   help="continue the trials in OUT (the same arguments as the run that wrote them)")
    p.add_argument("--overwrite", action="store_true", help="replace the results in a non-empty OUT")
    p.add_argument("--out", type=Path, required=True)
    args = p.parse_args(argv)

    # --- every argument is checked before anything in OUT is touched
    tasks = list(TASK_NAMES) if args.tasks == "all" else [t.strip() for t in args.tasks.split(",") if t.strip()]
    if not tasks:
        p.error("--tasks: no task given; 'all' or a comma-separated list")
    for t in tasks:
        if t not in TASK_NAMES:
            p.error(f"unknown task '{t}'; known: {', '.join(TASK_NAMES)}")
    if len(set(tasks)) != len(tasks):
        p.error(f"--tasks lists a task twice: {args.tasks}")
    if args.perturb is not None:
        for t in tasks:
            if args.perturb not in get_task(t).perturbations:
                p.error(f"task '{t}' has no perturbation '{args.perturb}'")
    if args.trials < 1 or args.workers < 1 or (args.replan_every is not None and args.replan_every < 1):
        p.error("--trials, --workers and --replan-every must be >= 1")
    if args.transition_threshold is not None and not 0.0 < args.transition_threshold <= 1.0:
        p.error(f"--transition-threshold must be in (0, 1], got {args.transition_threshold}")
    if args.time_limit is not None and not (args.time_limit > 0 and math.isfinite(args.time_limit)):
        p.error(f"--time-limit must be > 0, got {args.time_limit}")
    if args.resume and args.overwrite:
        p.error("--resume continues the trials in OUT, --overwrite replaces them: pass one")
    problem = backend_problem(args.backend, args.ray_address)
    if problem is not None:
        p.error(problem)
    scripted = args.policy in ("expert", "expert_position_only")
    if not scripted and args.seed_start < EVAL_SEED_START:
        p.error(f"--seed-start {args.seed_start} overlaps the dataset's seeds (< {EVAL_SEED_START}); "
                "evaluation seeds must be held out")
    if args.seed_start < 0:
        p.error(f"--seed-start must be >= 0, got {args.seed_start}")
    stored = {}
    if not scripted:
        try:                                    # fail here, once, with a clear message
            from fvla_drake.policy.checkpoint import read_config    # (torch: a learned policy's only)
            read_config(resolve_checkpoint(args.policy))
            stored = read_execution(resolve_checkpoint(args.policy))
        except ValueError as e:
            p.error(f"--policy {args.policy!r}: {e}")
    given = {"replan_every": args.replan_every, "temporal_ensemble": args.temporal_ensemble,
             "transition_every_step": False if args.transition_at_replan_only else None,
             "transition_threshold": args.transition_threshold,
             "replan_on_prompt_change": False if args.no_replan_on_prompt_change else None}
    execution = {k: getattr(defaults, k) for k in given}
    execution.update(stored)
    execution.update({k: v for k, v in given.items() if v is not None})
    seeds = range(args.seed_start, args.seed_start + args.trials)
    # what the trials in OUT were run with: a resumed run must match it, or its table would mix two
    settings = {"policy": args.policy, "perturb": args.perturb, "execution": execution,
                "time_limit": args.time_limit, "tasks": tasks, "trials": args.trials,
                "seed_start": args.seed_start, "benchmark_version": BENCHMARK_VERSION}
    try:
        _check_output(args.out, args.resume, args.overwrite)
        with FolderLock(args.out, "fvla_drake.eval"):
            return _run(args, tasks, seeds, execution, settings, argv)
    except (EvalUsageError, FolderLockedError) as e:
        p.error(str(e))


def _run(args, tasks: list[str], seeds: range, execution: dict, settings: dict, argv) -> int:
    """The trials, under OUT's lock (main has checked the arguments)."""
    out: Path = args.out
    log = out / "episodes.jsonl"
    wanted = {(t, s) for t in tasks for s in seeds}
    done = {}
    if args.resume:
        logged, warning = read_episode_log(log) if log.exists() else ([], None)
        _check_resume(out, settings, logged, wanted)
        if warning:
            print(f"warning: {warning}", file=sys.stderr)
        done = {(e["task"], e["seed"]): e for e in logged}
        if log.exists() and (warning or not log.read_bytes().endswith(b"\n")):   # appends start on a line of their own
            atomic_write_text(log, "".join(json.dumps(e) + "\n" for e in done.values()))
    else:                                         # (--overwrite, or OUT holds none of eval's files)
        for name in RESULT_FILES:
            (out / name).unlink(missing_ok=True)
        shutil.rmtree(out / "replays", ignore_errors=True)
    atomic_write_json(out / "run.json", settings, indent=1)
    jobs = [(t, s, args.perturb, None, args.time_limit) for t in tasks for s in seeds if (t, s) not in done]

    from tqdm import tqdm
    t0 = time.perf_counter()
    with open(log, "a") as f, tqdm(total=len(wanted), initial=len(wanted) - len(jobs), desc="trials",
                                   file=sys.stderr) as bar:
        def record(e: dict) -> None:
            done[(e["task"], e["seed"])] = e
            f.write(json.dumps(e) + "\n")
            f.flush()
            bar.update(1)
            bar.set_postfix_str(f"{e['task']} {'ok' if e['success'] else e['failure']}")

        try:
            if args.backend == "ray" and jobs:
                _run_trials_on_ray(jobs, args.workers, args.ray_address, args.policy, execution, record)
            else:
                _run_trials(jobs, args.workers, args.policy, execution, record)
        except TrialsInterrupted as e:
            bar.close()
            print(f"error: {e}; the {len(done)} finished trials are in {log}: run the same command with "
                  "--resume to run the rest", file=sys.stderr)
            return e.exit_code
    episodes = [done[(t, s)] for t in tasks for s in seeds]       # exactly the requested trials
    if args.html_failures:
        _init_worker(args.policy, execution)
        for e in episodes:
            if not e["success"]:
                path = out / "replays" / f"{e['task']}_seed{e['seed']}.html"
                _run_trial((e["task"], e["seed"], args.perturb, path, args.time_limit))
                e["html"] = str(path)
    summary = summarize(episodes, tasks)
    summary.update({"benchmark_version": BENCHMARK_VERSION, "policy": args.policy, "perturb": args.perturb, "trials_per_task": args.trials,
                    "seed_start": args.seed_start, "execution": execution,
                    "wall_time_s": round(time.perf_counter() - t0, 1),    # of this invocation's trials
                    "trials_run_now": len(jobs),                            # the rest came from --resume
                    "trial_wall_time_s_sum": round(sum(float(e.get("wall_time_s", 0.0)) for e in episodes), 1)})
    name = args.name or Path(args.policy).name
    table = markdown_table(name, summary, tasks)
    cmd = "python -m fvla_drake.eval " + " ".join(argv if argv is not None else sys.argv[1:])
    atomic_write_json(out / "summary.json", summary, indent=2)
    atomic_write_text(out / "table.md", f"Benchmark v{BENCHMARK_VERSION}. Command: `{cmd}`\n\n{table}\n")
    print(table)
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
