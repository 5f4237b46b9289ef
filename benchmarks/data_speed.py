"""Dataset layer speed: writer episodes/s and reader samples/s (random access, with augmentation).

    python benchmarks/data_speed.py [--episodes 20] [--frames 200] [--size 96] [--samples 2000]
        [--gen-episodes 4] [--gen-workers 1] [--gen-tasks press_bottle]
        [--baseline-code DIR | --no-baseline]

Builds a synthetic dataset (fvla_drake.data.synthetic; three 96 x 96 views, the policy's
resolution) in a temporary directory, times the writer (encode + parquet + commit, one
process), `finalize`, opening the reader (memmap frame cache build included) and random access
to training samples with and without the anchors.md augmentation. Prints a JSON object on its
last line. The generator's episodes/hour (simulation + writing) is measured by
`generator_benchmark` (`--gen-episodes` per task of `--gen-tasks`, `--gen-workers`), with each
worker's real-time factor, and the same generation run with the v1 code in the same run (issue 25,
item 8): `--baseline-code DIR` names a checkout of `fvla_drake.benchmark.V1_COMMIT`; by default
it is `<this repository>-v1-<commit>` next to this repository, made with `git worktree add` when
absent. The JSON names the CPU (lscpu's model name): figures from different CPUs do not compare.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import fvla_drake  # noqa: F401  (first: pins numpy's CPU dispatch, fvla_drake.cpu_dispatch)
import numpy as np
import torch

from fvla_drake.data.augment import ImageAugmentation
from fvla_drake.data.lerobot_v3 import DatasetSpec, LeRobotV3Writer
from fvla_drake.data.reader import LeRobotV3Dataset
from fvla_drake.data.synthetic import make_synthetic_episode

from common import REPO, cpu_name, ensure_baseline, env_for


def _rss_mb() -> dict[str, float]:
    """This process's anonymous and file-backed resident memory, MB (Linux /proc)."""
    out = {}
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            key, _, val = line.partition(":")
            if key in ("RssAnon", "RssFile", "VmHWM"):
                out[key] = float(val.split()[0]) / 1024.0
    except OSError:
        pass
    return out


cpu_model = cpu_name
_env_for = env_for


def _warm_up(code: Path) -> None:
    """One short trial in a throw-away process: compiles (or loads) the code's numba kernels, so
    that their first compilation in a fresh checkout is not timed."""
    subprocess.run([sys.executable, "-c", "from fvla_drake.tasks.runner import run_episode; "
                    "run_episode('press_bottle', 0, time_limit_s=0.3, record=True)"],
                   cwd=code, env=_env_for(code), capture_output=True, text=True, check=True)


def run_generator(code: Path, tasks: str, episodes: int, workers: int) -> dict:
    """`python -m fvla_drake.data.generate --tasks TASKS --episodes-per-task N --workers K --seed 0`
    with `code` on PYTHONPATH, into a temporary directory, timed end to end (interpreter start,
    worker start, simulation with the cameras, conversion, encoding, commit, finalize)."""
    tmp = Path(tempfile.mkdtemp(prefix="fvla_gen_speed_"))
    cmd = [sys.executable, "-m", "fvla_drake.data.generate", "--tasks", tasks,
           "--episodes-per-task", str(episodes), "--workers", str(workers),
           "--seed", "0", "--out", str(tmp / "ds"), "--no-progress"]
    try:
        t0 = time.perf_counter()
        proc = subprocess.run(cmd, capture_output=True, text=True, cwd=code, env=_env_for(code))
        wall = time.perf_counter() - t0
        if proc.returncode != 0:
            raise RuntimeError(f"generation with {code} failed ({proc.returncode}): {proc.stderr.strip()[-2000:]}")
        summary = json.loads(proc.stdout.strip().splitlines()[-1])
        sim_s = {}
        for f in sorted((tmp / "ds" / ".fvla" / "generate").glob("episode_*.json")):
            e = json.loads(f.read_text())
            sim_s[e["episode_index"]] = sum(float(a.get("sim_time_s", 0.0)) for a in e.get("attempts", []))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    # The CLI's summary has the means; the per-episode simulated time is in the generation log.
    n = summary["generated"]
    sim_total = sum(sim_s.values())
    trial_wall = summary["mean_trial_wall_s"] * n
    worker_wall = summary["mean_episode_wall_s"] * n
    return {
        "code": str(code), "tasks": tasks, "episodes": n, "workers": summary["workers"],
        "wall_s": round(wall, 2), "episodes_per_hour": round(n / wall * 3600.0, 1),
        "frames_per_episode": round(summary["frames"] / summary["episodes"], 1),
        "sim_s_per_episode": round(sim_total / n, 2),
        "trial_s_per_episode": summary["mean_trial_wall_s"],
        "worker_s_per_episode": summary["mean_episode_wall_s"],
        # Each episode runs whole in one worker: a worker's real-time factor is simulated seconds
        # over the seconds it spent on them, in the simulator alone and with recording/writing.
        "worker_rtf_simulation": round(sim_total / trial_wall, 3) if trial_wall else None,
        "worker_rtf_with_writing": round(sim_total / worker_wall, 3) if worker_wall else None,
        "outside_simulator_share": round(1.0 - trial_wall / worker_wall, 3) if worker_wall else None,
    }


def generator_benchmark(args: argparse.Namespace) -> dict | None:
    """The generation CLI's speed on real episodes with this code and, unless `--no-baseline`,
    with the v1 code on the same tasks and seeds, one after the other in this run. None with
    `--gen-episodes 0`."""
    if args.gen_episodes <= 0:
        return None
    baseline = None if args.no_baseline else ensure_baseline(args.baseline_code)
    codes = [REPO] + ([baseline] if baseline is not None else [])
    for code in codes:
        _warm_up(code)
    if args.together:
        from concurrent.futures import ThreadPoolExecutor
        with ThreadPoolExecutor(len(codes)) as ex:
            runs = list(ex.map(lambda c: run_generator(c, args.gen_tasks, args.gen_episodes, args.gen_workers), codes))
    else:
        runs = [run_generator(code, args.gen_tasks, args.gen_episodes, args.gen_workers) for code in codes]
    cur = runs[0]
    out = {
        "generator_tasks": args.gen_tasks,
        "generator_episodes": cur["episodes"],
        "generator_workers": cur["workers"],
        "generator_wall_s": cur["wall_s"],
        "generator_episodes_per_hour": cur["episodes_per_hour"],
        "generator_frames_per_episode": cur["frames_per_episode"],
        "generator_trial_s_per_episode": cur["trial_s_per_episode"],
        "generator_worker_s_per_episode": cur["worker_s_per_episode"],
        "generator_worker_rtf_simulation": cur["worker_rtf_simulation"],
        "generator_worker_rtf_with_writing": cur["worker_rtf_with_writing"],
        "generator_outside_simulator_share": cur["outside_simulator_share"],
        "generator_runs": runs,
        "generator_runs_together": bool(args.together),
    }
    if baseline is not None:
        base = runs[1]
        out["baseline_code"] = str(baseline)
        out["baseline_episodes_per_hour"] = base["episodes_per_hour"]
        out["baseline_worker_rtf_simulation"] = base["worker_rtf_simulation"]
        out["speedup_vs_v1_end_to_end"] = round(base["wall_s"] / cur["wall_s"], 3)
        out["speedup_vs_v1_simulation"] = round(base["trial_s_per_episode"] / cur["trial_s_per_episode"], 3)
    return out


def _time_samples(ds: LeRobotV3Dataset, n: int, seed: int) -> float:
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, len(ds), size=n)
    ds[int(idx[0])]  # warm-up
    t0 = time.perf_counter()
    for i in idx:
        ds[int(i)]
    return n / (time.perf_counter() - t0)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--frames", type=int, default=200)
    p.add_argument("--size", type=int, default=96, help="image side, pixels")
    p.add_argument("--samples", type=int, default=2000, help="random samples timed per mode")
    p.add_argument("--keep", type=Path, default=None, help="write the dataset here and keep it")
    p.add_argument("--gen-episodes", type=int, default=4,
                   help="episodes per task of --gen-tasks for the generator's episodes/hour (0: skip)")
    p.add_argument("--gen-workers", type=int, default=1, help="generator worker processes")
    p.add_argument("--gen-tasks", default="press_bottle", help="the generator's --tasks (all or a list)")
    p.add_argument("--baseline-code", type=Path, default=None, metavar="DIR",
                   help="a checkout of fvla_drake.benchmark.V1_COMMIT to time the same generation with "
                        "(default: <repo>-v1-<commit> next to this repository, made with git worktree add)")
    p.add_argument("--no-baseline", action="store_true", help="do not time the v1 code")
    p.add_argument("--together", action="store_true",
                   help="run this code's and the v1 code's generation at the same time (on a machine "
                        "shared with other work, both then see the same load)")
    p.add_argument("--skip-synthetic", action="store_true",
                   help="only the generator's figures (no synthetic writer/reader measurements)")
    args = p.parse_args()
    if args.baseline_code is not None and args.no_baseline:
        p.error("--baseline-code and --no-baseline exclude each other")
    torch.set_num_threads(1)

    if args.skip_synthetic:
        result = {"benchmark": "data_speed", "machine": f"{platform.machine()} {os.cpu_count()} cpus",
                  "cpu": cpu_model()}
        result.update(generator_benchmark(args) or {})
        print(json.dumps(result))
        return
    tmp = Path(tempfile.mkdtemp(prefix="fvla_data_speed_"))
    root = args.keep or tmp / "ds"
    try:
        episodes = [make_synthetic_episode(f"task_{i % 5}", seed=i, length=args.frames,
                                           image_shape=(args.size, args.size))
                    for i in range(args.episodes)]
        writer = LeRobotV3Writer(root, DatasetSpec(image_shape=(args.size, args.size)))
        t0 = time.perf_counter()
        for i, ep in enumerate(episodes):
            writer.write_episode(ep, i)
        t_write = time.perf_counter() - t0
        t0 = time.perf_counter()
        writer.finalize(expected_episodes=args.episodes)
        t_finalize = time.perf_counter() - t0
        del episodes

        mem_before = _rss_mb()
        t0 = time.perf_counter()
        ds = LeRobotV3Dataset(root, frame_cache="memmap", cache_dir=tmp / "cache")
        t_open_memmap = time.perf_counter() - t0
        sps_plain = _time_samples(ds, args.samples, 0)
        ds.transform = ImageAugmentation()
        sps_aug = _time_samples(ds, args.samples, 1)
        mem = _rss_mb()

        t0 = time.perf_counter()
        lru = LeRobotV3Dataset(root, frame_cache="lru", transform=ImageAugmentation())
        t_open_lru = time.perf_counter() - t0
        sps_lru_aug = _time_samples(lru, args.samples, 2)

        n_frames = len(ds)
        cache_bytes = sum(f.stat().st_size for f in (tmp / "cache").glob("*.u8"))
        video_bytes = sum(f.stat().st_size for f in root.glob("videos/*/*/*.mp4"))
        numeric_bytes = sum(a.nbytes for a in ds.data.values())
        full_frames = 1000 * 250
        result = {
            "benchmark": "data_speed",
            "machine": f"{platform.machine()} {os.cpu_count()} cpus, torch threads 1",
            "cpu": cpu_model(),
            "episodes": args.episodes,
            "frames_per_episode": args.frames,
            "image_size": args.size,
            "writer_episodes_per_s": round(args.episodes / t_write, 2),
            "writer_frames_per_s": round(args.episodes * args.frames / t_write, 1),
            "finalize_s": round(t_finalize, 3),
            "reader_open_s_memmap_incl_cache_build": round(t_open_memmap, 3),
            "reader_open_s_lru": round(t_open_lru, 3),
            "reader_samples_per_s_memmap": round(sps_plain, 1),
            "reader_samples_per_s_memmap_augmented": round(sps_aug, 1),
            "reader_samples_per_s_lru_augmented": round(sps_lru_aug, 1),
            "video_kb_per_frame_3_views": round(video_bytes / n_frames / 1024, 2),
            "frame_cache_bytes_per_frame": cache_bytes // n_frames,
            "numeric_bytes_per_frame": numeric_bytes // n_frames,
            "rss_anon_mb": round(mem.get("RssAnon", float("nan")), 1),
            "reader_rss_anon_delta_mb": round(mem.get("RssAnon", float("nan"))
                                              - mem_before.get("RssAnon", float("nan")), 1),
            "rss_file_mb": round(mem.get("RssFile", float("nan")), 1),
            "full_dataset_estimate": {
                "frames": full_frames,
                "frame_cache_gb_on_disk": round(cache_bytes / n_frames * full_frames / 1e9, 2),
                "numeric_gb_in_ram": round(numeric_bytes / n_frames * full_frames / 1e9, 3),
                "videos_gb": round(video_bytes / n_frames * full_frames / 1e9, 2),
            },
            "generator_episodes_per_hour": None,
        }
        gen = generator_benchmark(args)
        if gen:
            result.update(gen)
        print(json.dumps(result))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
