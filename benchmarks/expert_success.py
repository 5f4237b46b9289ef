"""Success of the scripted demonstrators over N seeds per task: the benchmark's sanity table.

    python benchmarks/expert_success.py [--tasks all] [--seeds 50] [--seed-start 0]
        [--modes expert,expert_position_only] [--perturb] [--workers 2] [--out results/expert_success]

For every task and mode (and, with --perturb, every perturbation of the task with the hybrid
expert) it runs one trial per seed in worker processes, writes `episodes.jsonl` (one summary per
trial, appended as trials finish, so an interrupted run resumes with --resume), `summary.json`
and `table.md`, and prints the table; its last line is the JSON summary.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import sys
import time
from collections import defaultdict
from pathlib import Path


def _trial(args: tuple) -> dict:
    task, seed, mode, perturb = args
    from fvla_drake.tasks.runner import run_episode
    r = run_episode(task, seed, policy=mode, perturb=perturb)
    s = dict(r.summary)
    s["details"] = {k: (float(v) if hasattr(v, "__float__") else v) for k, v in s.get("details", {}).items()}
    return s


def _key(s: dict) -> tuple:
    return (s["task"], s["policy"], s["perturb"], s["seed"])


def main(argv: list[str] | None = None) -> int:
    from fvla_drake.tasks import TASK_NAMES, get_task
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--tasks", default="all")
    p.add_argument("--seeds", type=int, default=50)
    p.add_argument("--seed-start", type=int, default=0)
    p.add_argument("--modes", default="expert,expert_position_only")
    p.add_argument("--perturb", action="store_true", help="also run each task's perturbations (hybrid expert)")
    p.add_argument("--workers", type=int, default=max(1, (os.cpu_count() or 2)))
    p.add_argument("--out", type=Path, default=Path("results/expert_success"))
    p.add_argument("--resume", action="store_true", help="skip trials already in OUT/episodes.jsonl")
    args = p.parse_args(argv)
    tasks = list(TASK_NAMES) if args.tasks == "all" else args.tasks.split(",")
    for t in tasks:
        if t not in TASK_NAMES:
            p.error(f"unknown task '{t}'; known: {', '.join(TASK_NAMES)}")
    modes = args.modes.split(",")
    for m in modes:
        if m not in ("expert", "expert_position_only"):
            p.error(f"unknown mode '{m}'")
    if args.seeds < 1 or args.workers < 1:
        p.error("--seeds and --workers must be >= 1")

    jobs = []
    for t in tasks:
        seeds = range(args.seed_start, args.seed_start + args.seeds)
        for m in modes:
            jobs += [(t, s, m, None) for s in seeds]
        if args.perturb:
            for pert in get_task(t).perturbations:
                jobs += [(t, s, "expert", pert) for s in seeds]
    args.out.mkdir(parents=True, exist_ok=True)
    log = args.out / "episodes.jsonl"
    done: dict[tuple, dict] = {}
    if args.resume and log.exists():
        for line in log.read_text().splitlines():
            if line.strip():
                s = json.loads(line)
                done[_key(s)] = s
    elif log.exists():
        log.unlink()
    todo = [j for j in jobs if (j[0], j[2], j[3], j[1]) not in done]
    from tqdm import tqdm
    t0 = time.perf_counter()
    with open(log, "a") as f, tqdm(total=len(jobs), initial=len(jobs) - len(todo), desc="trials", file=sys.stderr) as bar:
        if args.workers == 1:
            results = map(_trial, todo)
            pool = None
        else:
            pool = mp.get_context("spawn").Pool(args.workers)
            results = pool.imap_unordered(_trial, todo)
        for s in results:
            done[_key(s)] = s
            f.write(json.dumps(s) + "\n")
            f.flush()
            bar.update(1)
        if pool is not None:
            pool.close()
            pool.join()
    wall = time.perf_counter() - t0

    rows: dict[tuple, dict] = defaultdict(lambda: {"trials": 0, "successes": 0, "failures": defaultdict(int),
                                                   "sim_time_s": 0.0, "wall_time_s": 0.0})
    for (task, mode, pert, _), s in done.items():
        if task not in tasks:
            continue
        r = rows[(task, mode, pert)]
        r["trials"] += 1
        r["successes"] += int(s["success"])
        if not s["success"]:
            r["failures"][s["failure"]] += 1
        r["sim_time_s"] += s["sim_time_s"]
        r["wall_time_s"] += s["wall_time_s"]
    summary = {"seeds": args.seeds, "seed_start": args.seed_start, "wall_time_s": round(wall, 1), "rows": []}
    lines = ["| task | demonstrator | perturbation | success | trials | failures | real-time factor |",
             "|---|---|---|---|---|---|---|"]
    for (task, mode, pert), r in sorted(rows.items(), key=lambda kv: (kv[0][0], kv[0][1], kv[0][2] or "")):
        rate = r["successes"] / r["trials"]
        rtf = r["sim_time_s"] / max(r["wall_time_s"], 1e-9)
        fails = ", ".join(f"{k} {v}" for k, v in sorted(r["failures"].items())) or "-"
        name = "hybrid" if mode == "expert" else "position-only"
        lines.append(f"| {task} | {name} | {pert or '-'} | {100 * rate:.0f} % | {r['trials']} | {fails} | {rtf:.2f} |")
        summary["rows"].append({"task": task, "demonstrator": name, "perturbation": pert, "trials": r["trials"],
                                "successes": r["successes"], "success_rate": round(rate, 4),
                                "failures": dict(r["failures"]), "real_time_factor": round(rtf, 3)})
    table = "\n".join(lines)
    cmd = "python benchmarks/expert_success.py " + " ".join(argv if argv is not None else sys.argv[1:])
    (args.out / "table.md").write_text(f"Command: `{cmd}`\n\n{table}\n")
    (args.out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    print(table)
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
