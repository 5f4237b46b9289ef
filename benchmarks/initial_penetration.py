"""How many draws of each task start with an object inside another, and does `sample` avoid them?

    python benchmarks/initial_penetration.py [--per-task 10000] [--seed-start 0] [--tasks all]

For each task and each seed of `--seed-start .. + --per-task`: the seed's first draw (what v1's
`Task.sample` gave) is checked with `fvla_drake.tasks.scene_check` (a signed-distance query on the
plant as `add_objects` builds it, the robot at the start), then `Task.sample` (which redraws from
the same stream) and its instance is checked again. Prints one line per task, then one JSON
object: per task the seeds checked, `first_draw_penetrating` (= the seeds whose instance v2
changes), the deepest first-draw penetration (mm) and its pair, `penetrating_after_sample` (must
be 0), the most draws a seed needed, and the check's cost (ms per check, this machine, one core).
"""

from __future__ import annotations

import argparse
import json
import time

import fvla_drake  # noqa: F401  (first: pins numpy's CPU dispatch, fvla_drake.cpu_dispatch)
import numpy as np

from common import cpu_name


def run_task(name: str, seeds: range) -> dict:
    from fvla_drake.tasks import get_task
    from fvla_drake.tasks.base import TaskInstance, _stable_hash
    from fvla_drake.tasks.scene_check import penetration_check

    task = get_task(name)
    t0 = time.perf_counter()
    check = penetration_check(task)
    build_s = time.perf_counter() - t0
    first_bad, after_bad, deepest, most_draws, checks = [], [], None, 1, 0
    t0 = time.perf_counter()
    for seed in seeds:
        rng = np.random.default_rng(np.random.SeedSequence([seed, _stable_hash(task.name)]))
        first = TaskInstance(seed=seed, params=task.draw(rng))
        found = check.penetrations(first)
        checks += 1
        if found:
            first_bad.append(seed)
            if deepest is None or found[0].distance_m < deepest.distance_m:
                deepest = found[0]
            instance = task.sample(seed)
            draws = 1
            while True:                                   # count the draws sample made
                draws += 1
                if task.draw(rng) == instance.params:
                    break
            most_draws = max(most_draws, draws)
            checks += draws
        else:
            instance = first
        if check.penetrations(instance):
            after_bad.append(seed)
        checks += 1
    wall = time.perf_counter() - t0
    return {"task": name, "seeds": len(seeds), "first_draw_penetrating": len(first_bad),
            "first_draw_penetrating_seeds": first_bad[:50],
            "deepest_first_draw_mm": round(deepest.distance_m * 1e3, 2) if deepest else None,
            "deepest_pair": f"{deepest.a} / {deepest.b}" if deepest else None,
            "penetrating_after_sample": len(after_bad), "most_draws": most_draws,
            "check_ms": round(wall / checks * 1e3, 2), "build_s": round(build_s, 2), "wall_s": round(wall, 1)}


def main(argv=None) -> None:
    from fvla_drake.tasks import TASK_NAMES
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--per-task", type=int, default=10_000)
    p.add_argument("--seed-start", type=int, default=0)
    p.add_argument("--tasks", default="all", help="comma-separated task names, or all")
    args = p.parse_args(argv)
    names = TASK_NAMES if args.tasks == "all" else tuple(args.tasks.split(","))
    unknown = [n for n in names if n not in TASK_NAMES]
    if unknown or args.per_task < 1:
        p.error(f"unknown task(s) {unknown}; known: {', '.join(TASK_NAMES)}" if unknown else "--per-task must be >= 1")
    rows = []
    for name in names:
        row = run_task(name, range(args.seed_start, args.seed_start + args.per_task))
        rows.append(row)
        print(f"{name}: {row['first_draw_penetrating']} of {row['seeds']} first draws penetrate "
              f"(deepest {row['deepest_first_draw_mm']} mm, {row['deepest_pair']}); after sample: "
              f"{row['penetrating_after_sample']}; {row['check_ms']} ms per check", flush=True)
    print(json.dumps({"benchmark": "initial_penetration", "seed_start": args.seed_start, "cpu": cpu_name(), "tasks": rows, "ok": all(r["penetrating_after_sample"] == 0 for r in rows)}))


if __name__ == "__main__":
    main()
