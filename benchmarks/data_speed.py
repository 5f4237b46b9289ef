"""Dataset layer speed: writer episodes/s and reader samples/s (random access, with augmentation).

    python benchmarks/data_speed.py [--episodes 20] [--frames 200] [--size 96] [--samples 2000]
        [--gen-episodes 4] [--gen-workers 1]

Builds a synthetic dataset (fvla_drake.data.synthetic; three 96 x 96 views, the policy's
resolution) in a temporary directory, times the writer (encode + parquet + commit, one
process), `finalize`, opening the reader (memmap frame cache build included) and random access
to training samples with and without the anchors.md augmentation. Prints a JSON object on its
last line. The generator's episodes/hour (simulation + writing, on press_bottle) is measured by
`generator_benchmark` (`--gen-episodes`, `--gen-workers`).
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

import numpy as np
import torch

from fvla_drake.data.augment import ImageAugmentation
from fvla_drake.data.lerobot_v3 import DatasetSpec, LeRobotV3Writer
from fvla_drake.data.reader import LeRobotV3Dataset
from fvla_drake.data.synthetic import make_synthetic_episode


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


def generator_benchmark(args: argparse.Namespace) -> dict | None:
    """The generation CLI's speed on real episodes: `python -m fvla_drake.data.generate --tasks
    press_bottle --episodes-per-task <--gen-episodes> --workers <--gen-workers> --seed 0` into a
    temporary directory, timed end to end (interpreter start, worker start, simulation with
    the three cameras, conversion, encoding, commit, finalize). None with `--gen-episodes 0`."""
    if args.gen_episodes <= 0:
        return None
    tmp = Path(tempfile.mkdtemp(prefix="fvla_gen_speed_"))
    cmd = [sys.executable, "-m", "fvla_drake.data.generate", "--tasks", "press_bottle",
           "--episodes-per-task", str(args.gen_episodes), "--workers", str(args.gen_workers),
           "--seed", "0", "--out", str(tmp / "ds"), "--no-progress"]
    try:
        t0 = time.perf_counter()
        proc = subprocess.run(cmd, capture_output=True, text=True,
                              cwd=Path(__file__).resolve().parents[1])
        wall = time.perf_counter() - t0
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    if proc.returncode != 0:
        raise RuntimeError(f"generation failed ({proc.returncode}): {proc.stderr.strip()[-2000:]}")
    summary = json.loads(proc.stdout.strip().splitlines()[-1])
    n = summary["generated"]
    return {
        "generator_task": "press_bottle",
        "generator_episodes": n,
        "generator_workers": summary["workers"],
        "generator_wall_s": round(wall, 2),
        "generator_episodes_per_hour": round(n / wall * 3600.0, 1),
        "generator_frames_per_episode": round(summary["frames"] / summary["episodes"], 1),
        "generator_trial_s_per_episode": summary["mean_trial_wall_s"],
        "generator_worker_s_per_episode": summary["mean_episode_wall_s"],
    }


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
                   help="press_bottle episodes for the generator's episodes/hour (0: skip)")
    p.add_argument("--gen-workers", type=int, default=1, help="generator worker processes")
    args = p.parse_args()
    torch.set_num_threads(1)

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
