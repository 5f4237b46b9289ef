"""Physics convergence: the hybrid demonstrator at the default plant step, half of it, and another
discrete contact approximation; with the contact-force statistics and the deepest penetration.

    python benchmarks/physics_convergence.py [--tasks all] [--seeds 10] [--workers 2]
        [--out results/physics_convergence]

For each task and each plant setting it runs the hybrid demonstrator on the same seeds and
reports the success rate, the peak and mean contact force measured by the F/T sensor while in
contact (|f| > 2 N), the deepest point-contact penetration seen (sampled at 100 Hz), and the
largest step-to-step jump of the sensed force (a numerical impact spike shows up there). The
controller runs at 1 kHz in every setting; only the plant's step changes. Last line: JSON.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import multiprocessing as mp
import os
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

SETTINGS = {
    "lagged_1ms": {"time_step": 1e-3, "discrete_contact_approximation": "lagged"},
    "lagged_0.5ms": {"time_step": 5e-4, "discrete_contact_approximation": "lagged"},
    "sap_1ms": {"time_step": 1e-3, "discrete_contact_approximation": "sap"},
}


def _trial(job):
    task, seed, setting = job
    from fvla_drake.config import PlantConfig, StationConfig
    from fvla_drake.tasks.runner import run_episode
    plant = dataclasses.replace(PlantConfig(), **SETTINGS[setting])
    depth = [0.0]

    def watch(t, d):
        st = d["station"]
        pc = st.plant.GetMyContextFromRoot(d["context"])
        results = st.plant.get_contact_results_output_port().Eval(pc)
        for i in range(results.num_point_pair_contacts()):
            depth[0] = max(depth[0], results.point_pair_contact_info(i).point_pair().depth)

    r = run_episode(task, seed, station_config=StationConfig(plant=plant), on_step=watch)
    t, w = r.force_log
    f = np.linalg.norm(w[:3], axis=0)
    contact = f > 2.0
    return {"task": task, "seed": seed, "setting": setting, "success": r.summary["success"],
            "failure": r.summary["failure"], "peak_force_N": float(f.max()) if f.size else 0.0,
            "mean_contact_force_N": float(f[contact].mean()) if contact.any() else 0.0,
            "max_force_jump_N": float(np.abs(np.diff(f)).max()) if f.size > 1 else 0.0,
            "max_penetration_mm": depth[0] * 1e3, "wall_time_s": r.summary["wall_time_s"],
            "sim_time_s": r.summary["sim_time_s"]}


def main(argv=None) -> int:
    from fvla_drake.tasks import TASK_NAMES
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--tasks", default="all")
    p.add_argument("--seeds", type=int, default=10)
    p.add_argument("--seed-start", type=int, default=0)
    p.add_argument("--settings", default=",".join(SETTINGS))
    p.add_argument("--workers", type=int, default=max(1, os.cpu_count() or 1))
    p.add_argument("--out", type=Path, default=Path("results/physics_convergence"))
    args = p.parse_args(argv)
    tasks = list(TASK_NAMES) if args.tasks == "all" else args.tasks.split(",")
    settings = args.settings.split(",")
    for s in settings:
        if s not in SETTINGS:
            p.error(f"unknown setting '{s}'; known: {', '.join(SETTINGS)}")
    jobs = [(t, s, k) for t in tasks for k in settings for s in range(args.seed_start, args.seed_start + args.seeds)]
    from tqdm import tqdm
    rows = []
    with mp.get_context("spawn").Pool(args.workers) as pool:
        for r in tqdm(pool.imap_unordered(_trial, jobs), total=len(jobs), desc="trials", file=sys.stderr):
            rows.append(r)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "episodes.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    agg = defaultdict(list)
    for r in rows:
        agg[(r["task"], r["setting"])].append(r)
    lines = ["| task | plant | success | peak force (N) | mean contact force (N) | max force jump (N/sample) | max penetration (mm) | RTF |",
             "|---|---|---|---|---|---|---|---|"]
    summary = []
    for (task, setting), rs in sorted(agg.items()):
        row = {"task": task, "setting": setting, "trials": len(rs),
               "success_rate": float(np.mean([r["success"] for r in rs])),
               "peak_force_N": float(np.mean([r["peak_force_N"] for r in rs])),
               "mean_contact_force_N": float(np.mean([r["mean_contact_force_N"] for r in rs])),
               "max_force_jump_N": float(np.max([r["max_force_jump_N"] for r in rs])),
               "max_penetration_mm": float(np.max([r["max_penetration_mm"] for r in rs])),
               "rtf": float(sum(r["sim_time_s"] for r in rs) / sum(r["wall_time_s"] for r in rs))}
        summary.append(row)
        lines.append(f"| {task} | {setting} | {100 * row['success_rate']:.0f} % | {row['peak_force_N']:.1f} | "
                     f"{row['mean_contact_force_N']:.2f} | {row['max_force_jump_N']:.1f} | {row['max_penetration_mm']:.2f} | {row['rtf']:.2f} |")
    cmd = "python benchmarks/physics_convergence.py " + " ".join(argv if argv is not None else sys.argv[1:])
    table = "\n".join(lines)
    (args.out / "table.md").write_text(f"Command: `{cmd}`\n\n{table}\n")
    (args.out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    print(table)
    print(json.dumps({"rows": summary}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
