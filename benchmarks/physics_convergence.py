"""Physics convergence: the hybrid demonstrator at the default plant step, half of it, and another
discrete contact approximation; with the contact-force statistics and the deepest penetration.

    python benchmarks/physics_convergence.py [--tasks all] [--seeds 10] [--workers 2]
        [--out results/physics_convergence] [--resume]

Each finished trial is appended to OUT/episodes.jsonl at once, so `--resume` after a kill runs
only the missing (task, seed, setting) trials.

For each task and each plant setting it runs the hybrid demonstrator on the same seeds and
reports the success rate, the peak and mean contact force measured by the F/T sensor while in
contact (|f| > 2 N), the deepest point-contact penetration seen (sampled at the 10 Hz action
rate, so a brief impact between samples can be deeper), and the
largest step-to-step jump of the sensed force (a numerical impact spike shows up there). The
controller runs at 1 kHz in every setting but `lagged_2ms`, where it runs with the plant at
500 Hz (see SETTINGS). Last line: JSON.

The 2 ms settings are run against the 1 ms reference on a few seeds (issue 25, item 8):

    python benchmarks/physics_convergence.py --tasks all --seeds 5 \
        --settings lagged_1ms,lagged_2ms,lagged_2ms_ctrl1k --workers 2 --resume \
        --out results/physics_convergence/step_2ms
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

import fvla_drake  # noqa: F401  (first: pins numpy's CPU dispatch, fvla_drake.cpu_dispatch)
import numpy as np

SETTINGS = {
    "lagged_1ms": {"time_step": 1e-3, "discrete_contact_approximation": "lagged"},
    "lagged_0.5ms": {"time_step": 5e-4, "discrete_contact_approximation": "lagged"},
    "sap_1ms": {"time_step": 1e-3, "discrete_contact_approximation": "sap"},
    "lagged_2ms": {"time_step": 2e-3, "discrete_contact_approximation": "lagged", "controller_hz": 500.0},
    "lagged_2ms_ctrl1k": {"time_step": 2e-3, "discrete_contact_approximation": "lagged"},
    "lagged_2ms_kdrot_half": {"time_step": 2e-3, "discrete_contact_approximation": "lagged",
                              "controller_hz": 500.0, "kd_pose_scale": (1.0, 1.0, 1.0, 0.5, 0.5, 0.5)},
}
"""Plant settings: PlantConfig fields, plus `controller_hz` where the torque controller runs at
another rate than the default 1 kHz. With a 2 ms plant step a 1 kHz controller computes every
second torque from the same plant state as the one before (only its integrator and slew move),
and only the torque held at a plant step acts: `lagged_2ms` runs both at 500 Hz,
`lagged_2ms_ctrl1k` keeps the specified 1 kHz controller. `kd_pose_scale` multiplies
`ControllerConfig.kd_pose` per axis: `lagged_2ms_kdrot_half` is the 500 Hz loop with half the
rotational task-space damping, which keeps the arm stable at 2 ms (step_2ms/gain_probe.py)."""


def _trial(job):
    task, seed, setting = job
    from fvla_drake.config import ControllerConfig, PlantConfig, StationConfig
    from fvla_drake.tasks.runner import run_episode
    setting_fields = dict(SETTINGS[setting])
    controller_hz = setting_fields.pop("controller_hz", None)
    kd_scale = setting_fields.pop("kd_pose_scale", None)
    plant = dataclasses.replace(PlantConfig(), **setting_fields)
    controller = ControllerConfig() if controller_hz is None else ControllerConfig(rate_hz=controller_hz)
    if kd_scale is not None:
        controller = dataclasses.replace(controller, kd_pose=tuple(float(k * s) for k, s in
                                                                   zip(controller.kd_pose, kd_scale)))
    depth = [0.0]

    def watch(t, d):
        st = d["station"]
        pc = st.plant.GetMyContextFromRoot(d["context"])
        results = st.plant.get_contact_results_output_port().Eval(pc)
        for i in range(results.num_point_pair_contacts()):
            depth[0] = max(depth[0], results.point_pair_contact_info(i).point_pair().depth)

    r = run_episode(task, seed, station_config=StationConfig(plant=plant, controller=controller),
                    on_step=watch)
    t, w = r.force_log
    f = np.linalg.norm(w[:3], axis=0)
    contact = f > 2.0
    return {"task": task, "seed": seed, "setting": setting, "success": r.summary["success"],
            "failure": r.summary["failure"], "peak_force_N": float(f.max()) if f.size else 0.0,
            "mean_contact_force_N": float(f[contact].mean()) if contact.any() else 0.0,
            "max_force_jump_N": float(np.abs(np.diff(f)).max()) if f.size > 1 else 0.0,
            "samples_over_overload": int((f > ControllerConfig().overload_force_N).sum()),
            "max_penetration_mm": depth[0] * 1e3, "wall_time_s": r.summary["wall_time_s"],
            "sim_time_s": r.summary["sim_time_s"]}


REFERENCE = "lagged_1ms"
"""The project's default plant (fvla_drake.config.PlantConfig): every other setting is compared
with it, seed by seed."""
FORCE_TOLERANCE = 0.10
"""Issue 8's target: force statistics within 10 % of the reference."""
EPISODES_FILE = "episodes.jsonl"


def _key(r: dict) -> tuple:
    return (r["task"], r["seed"], r["setting"])


def load_done(path: Path) -> dict[tuple, dict]:
    """The trials already in `path` (one JSON object per line; a torn last line is dropped)."""
    done = {}
    if path.exists():
        for line in path.read_text().splitlines():
            try:
                r = json.loads(line)
            except json.JSONDecodeError:
                continue  # a line cut by a kill mid-write: that trial runs again
            done[_key(r)] = r
    return done


def _rel(a: float, b: float) -> float:
    """(a - b) / b; 0 when both are 0."""
    return 0.0 if a == b else (a - b) / b if b else float("inf")


def mcnemar_p(b: int, c: int) -> float:
    """Exact two-sided McNemar p-value of paired binary outcomes: b trials succeed only in the
    reference, c only in the other setting (under H0 each discordant pair goes either way with
    probability 1/2)."""
    from math import comb
    n = b + c
    if n == 0:
        return 1.0
    k = min(b, c)
    return min(1.0, 2.0 * sum(comb(n, i) for i in range(k + 1)) / 2.0 ** n)


def summarise(rows: list[dict], settings: list[str], overload_N: float) -> tuple[list[dict], str]:
    """Per (task, setting): success, force statistics and their paired change vs the reference."""
    by = defaultdict(dict)
    for r in rows:
        by[(r["task"], r["setting"])][r["seed"]] = r
    tasks = sorted({r["task"] for r in rows})
    lines = ["| task | plant | trials | success | peak force (N) | Δ peak | mean contact force (N) | Δ mean "
             "| max force jump (N/sample) | samples > overload | max penetration (mm) | RTF | McNemar p |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    summary = []
    for task in tasks:
        ref = by.get((task, REFERENCE), {})
        for setting in settings:
            rs = by.get((task, setting), {})
            if not rs:
                continue
            seeds = sorted(rs)
            paired = [s for s in seeds if s in ref]
            peak = float(np.mean([rs[s]["peak_force_N"] for s in seeds]))
            mean_f = float(np.mean([rs[s]["mean_contact_force_N"] for s in seeds]))
            row = {"task": task, "setting": setting, "trials": len(seeds),
                   "success_rate": float(np.mean([rs[s]["success"] for s in seeds])),
                   "peak_force_N": peak, "mean_contact_force_N": mean_f,
                   "max_force_jump_N": float(np.max([rs[s]["max_force_jump_N"] for s in seeds])),
                   "samples_over_overload": int(sum(rs[s].get("samples_over_overload", 0) for s in seeds)),
                   "max_penetration_mm": float(np.max([rs[s]["max_penetration_mm"] for s in seeds])),
                   "rtf": float(sum(rs[s]["sim_time_s"] for s in seeds) / sum(rs[s]["wall_time_s"] for s in seeds))}
            if setting != REFERENCE and paired:
                ref_peak = float(np.mean([ref[s]["peak_force_N"] for s in paired]))
                ref_mean = float(np.mean([ref[s]["mean_contact_force_N"] for s in paired]))
                row["paired_seeds"] = len(paired)
                row["peak_force_change"] = _rel(float(np.mean([rs[s]["peak_force_N"] for s in paired])), ref_peak)
                row["mean_contact_force_change"] = _rel(
                    float(np.mean([rs[s]["mean_contact_force_N"] for s in paired])), ref_mean)
                row["success_change"] = float(np.mean([rs[s]["success"] for s in paired])
                                              - np.mean([ref[s]["success"] for s in paired]))
                only_ref = sum(bool(ref[s]["success"]) and not rs[s]["success"] for s in paired)
                only_this = sum(bool(rs[s]["success"]) and not ref[s]["success"] for s in paired)
                row["discordant"] = [int(only_ref), int(only_this)]
                row["mcnemar_p"] = mcnemar_p(only_ref, only_this)
                row["success_within_noise"] = bool(row["mcnemar_p"] >= 0.05)
                row["forces_within_tolerance"] = bool(abs(row["peak_force_change"]) <= FORCE_TOLERANCE
                                                      and abs(row["mean_contact_force_change"]) <= FORCE_TOLERANCE)
            summary.append(row)

            def pct(k):
                return f"{100 * row[k]:+.1f} %" if k in row else "ref"
            lines.append(
                f"| {task} | {setting} | {len(seeds)} | {100 * row['success_rate']:.0f} % | {peak:.1f} | "
                f"{pct('peak_force_change')} | {mean_f:.2f} | {pct('mean_contact_force_change')} | "
                f"{row['max_force_jump_N']:.1f} | {row['samples_over_overload']} | "
                f"{row['max_penetration_mm']:.2f} | {row['rtf']:.2f} | "
                + (f"{row['mcnemar_p']:.2g} ({row['discordant'][0]}/{row['discordant'][1]})" if "mcnemar_p" in row else "ref")
                + " |")
    notes = (f"Overload limit: {overload_N:.0f} N (fvla_drake.config). Δ: paired change vs {REFERENCE} on the "
             "same seeds. McNemar p: exact paired test of the success rates (b/c: seeds that succeed only "
             f"with {REFERENCE} / only with the other setting); p >= 0.05: unchanged within the seeds' noise. "
             "Penetration is sampled at the 10 Hz action rate.")
    return summary, "\n".join(lines) + "\n\n" + notes


def main(argv=None) -> int:
    from fvla_drake.config import ControllerConfig
    from fvla_drake.tasks import TASK_NAMES
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--tasks", default="all")
    p.add_argument("--seeds", type=int, default=10)
    p.add_argument("--seed-start", type=int, default=0)
    p.add_argument("--settings", default=",".join(SETTINGS))
    p.add_argument("--workers", type=int, default=max(1, os.cpu_count() or 1))
    p.add_argument("--out", type=Path, default=Path("results/physics_convergence"))
    p.add_argument("--resume", action="store_true",
                   help="keep the trials already in OUT/episodes.jsonl and run only the missing ones")
    args = p.parse_args(argv)
    tasks = list(TASK_NAMES) if args.tasks == "all" else args.tasks.split(",")
    for t in tasks:
        if t not in TASK_NAMES:
            p.error(f"unknown task '{t}'; known: {', '.join(TASK_NAMES)}")
    settings = args.settings.split(",")
    for s in settings:
        if s not in SETTINGS:
            p.error(f"unknown setting '{s}'; known: {', '.join(SETTINGS)}")
    args.out.mkdir(parents=True, exist_ok=True)
    log = args.out / EPISODES_FILE
    if log.exists() and log.stat().st_size and not args.resume:
        p.error(f"{log} exists: pass --resume to continue it, or choose another --out")
    done = load_done(log) if args.resume else {}
    # seed-major: a run cut short still covers every task and setting on the same seeds
    jobs = [(t, s, k) for s in range(args.seed_start, args.seed_start + args.seeds)
            for t in tasks for k in settings if (t, s, k) not in done]
    from tqdm import tqdm
    with open(log, "a" if args.resume else "w") as f, mp.get_context("spawn").Pool(args.workers) as pool:
        for r in tqdm(pool.imap(_trial, jobs), total=len(jobs), desc="trials", file=sys.stderr):
            f.write(json.dumps(r) + "\n")
            f.flush()
            done[_key(r)] = r
    wanted = {(t, s, k) for t in tasks for s in range(args.seed_start, args.seed_start + args.seeds)
              for k in settings}
    rows = [r for k, r in sorted(done.items()) if k in wanted]
    summary, table = summarise(rows, settings, ControllerConfig().overload_force_N)
    cmd = "python benchmarks/physics_convergence.py " + " ".join(argv if argv is not None else sys.argv[1:])
    (args.out / "table.md").write_text(f"Command: `{cmd}`\n\n{table}\n")
    (args.out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    print(table)
    print(json.dumps({"rows": summary}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
