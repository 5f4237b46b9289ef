"""What images cost: rendering per frame, and the policy's training step, at candidate sizes;
optionally a recorded episode's wall time against another checkout (the v1 code).

- render: the three cameras of a task's first scene (`task_cameras`, at each size) rendered
  `--frames` times, each after moving the arm a little (so the render SceneGraph's poses change
  and nothing is served from a cache); milliseconds per frame of three views.
- model: one ForceVLA2 training step at batch 32 (forward, backward, AdamW) with `image_size`
  set to each size (the policy's own resolution; the processor resizes the stored images).
- episodes (with `--compare PATH`): `run_episode(task, seed, record=True)` of every task, each in
  its own process, alternating PATH's code and this checkout's: seconds of the process's CPU time
  (`time.process_time()`, every thread; on a shared machine wall time follows the load), wall
  time beside it.

Prints a summary, then JSON on the last line (with the CPU's name).

    python benchmarks/render_speed.py [--sizes 96 128 160] [--compare /work/v1 --seed 4]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

from common import cpu_name


def render_ms(task: str, size: int, frames: int) -> float:
    import dataclasses

    from fvla_drake.config import StationConfig, task_cameras
    from fvla_drake.tasks.runner import make_episode_sim
    cams = [dataclasses.replace(c, width=size, height=size) for c in task_cameras(task)]
    sim = make_episode_sim(task, 0, cameras=True, station_config=StationConfig(cameras=cams))
    ctx = sim.simulator.get_mutable_context()
    plant = sim.station.plant
    plant_ctx = plant.GetMyMutableContextFromRoot(ctx)
    q0 = plant.GetPositions(plant_ctx, sim.station.robot).copy()
    sensors = [sim.station.diagram.GetSubsystemByName(f"camera_{c.name}") for c in cams]
    times = []
    for k in range(frames + 2):
        q = q0.copy()
        q[0] += 1e-3 * (k + 1)
        plant.SetPositions(plant_ctx, sim.station.robot, q)
        t0 = time.perf_counter()
        for s in sensors:
            s.color_image_output_port().Eval(s.GetMyContextFromRoot(ctx))
        if k >= 2:
            times.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(times)


def train_step_s(size: int, repeats: int) -> float:
    import warnings

    import torch

    from fvla_drake.policy.configuration import make_config
    from fvla_drake.policy.modeling import build_policy
    from fvla_drake.policy.testing import SYNTHETIC_PROMPTS, synthetic_batch
    torch.set_num_threads(2)
    torch.manual_seed(0)
    warnings.simplefilter("ignore")
    cfg = make_config("forcevla2", image_size=size)
    policy = build_policy(cfg, list(SYNTHETIC_PROMPTS))
    gen = torch.Generator().manual_seed(0)
    policy.train()
    opt = policy.make_optimizer()
    batch = synthetic_batch(cfg, 32, gen)
    times = []
    for i in range(2 + repeats):
        t0 = time.perf_counter()
        opt.zero_grad(set_to_none=True)
        loss, _ = policy(batch)
        loss.backward()
        opt.step()
        if i >= 2:
            times.append(time.perf_counter() - t0)
    return statistics.median(times)


EPISODE = ("import time; from fvla_drake.tasks.runner import run_episode; t0 = time.perf_counter(); "
           "c0 = time.process_time(); run_episode({task!r}, {seed}, record=True); "
           "print(time.process_time() - c0, time.perf_counter() - t0)")


def episode_s(code: Path, task: str, seed: int) -> tuple[float, float]:
    """(CPU s, wall s) of one recorded episode run with `code` on PYTHONPATH."""
    env = {**os.environ, "PYTHONPATH": str(code), "OMP_NUM_THREADS": "1"}
    out = subprocess.run([sys.executable, "-c", EPISODE.format(task=task, seed=seed)], env=env, check=True,
                         capture_output=True, text=True).stdout
    cpu, wall = out.strip().splitlines()[-1].split()
    return float(cpu), float(wall)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[96, 128, 160])
    ap.add_argument("--task", default="assemble_gears", help="the scene rendered")
    ap.add_argument("--frames", type=int, default=20)
    ap.add_argument("--train-repeats", type=int, default=3)
    ap.add_argument("--no-model", action="store_true")
    ap.add_argument("--compare", type=Path, help="another checkout (e.g. /work/v1) to time episodes against")
    ap.add_argument("--seed", type=int, default=4)
    args = ap.parse_args(argv)
    result = {"cpu": cpu_name(), "render_ms_per_frame_3_views": {}, "train_step_s_batch32": {}}
    for s in args.sizes:
        result["render_ms_per_frame_3_views"][s] = round(render_ms(args.task, s, args.frames), 2)
        print(f"render {s}px: {result['render_ms_per_frame_3_views'][s]} ms per frame (3 views)", flush=True)
    if not args.no_model:
        for s in args.sizes:
            result["train_step_s_batch32"][s] = round(train_step_s(s, args.train_repeats), 3)
            print(f"forcevla2 training step at image_size {s}: {result['train_step_s_batch32'][s]} s", flush=True)
    if args.compare is not None:
        from fvla_drake.tasks import TASK_NAMES
        here = Path(__file__).resolve().parents[1]
        rows = {}
        for task in TASK_NAMES:
            (a, aw), (b, bw) = episode_s(args.compare, task, args.seed), episode_s(here, task, args.seed)
            rows[task] = {"compare_cpu_s": round(a, 2), "this_cpu_s": round(b, 2),
                          "compare_wall_s": round(aw, 2), "this_wall_s": round(bw, 2)}
            print(f"{task}: {args.compare} {a:.1f} s CPU ({aw:.1f} wall), this checkout {b:.1f} s CPU ({bw:.1f} wall)",
                  flush=True)
        total_a = sum(r["compare_cpu_s"] for r in rows.values())
        total_b = sum(r["this_cpu_s"] for r in rows.values())
        result["episodes"] = {"seed": args.seed, "compare": str(args.compare), "per_task": rows,
                              "total_compare_cpu_s": round(total_a, 2), "total_this_cpu_s": round(total_b, 2),
                              "change": round(total_b / total_a - 1, 3)}
    print(json.dumps(result))
    return result


if __name__ == "__main__":
    main()
