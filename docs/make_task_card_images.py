"""The camera pictures of the task cards in docs/tasks.md.

    nice python docs/make_task_card_images.py [--tasks all|press_bottle,clean_vase,...] [--seed 0]
        [--out docs/images/tasks]

Runs one hybrid-demonstrator episode (`policy="expert"`) per task with the three cameras on and
frame recording on (`fvla_drake.tasks.runner.run_episode(..., cameras=True, record=True)`), and
saves the first and the last recorded frame of every camera (`fvla_drake.config.CAMERA_NAMES`)
as `<out>/<task>_<camera>_{start,end}.png`, upscaled 3x with nearest-neighbour interpolation
from the policy's 96 x 96 (so the pixels a policy sees stay visible). Prints each file it writes
and, per task, the episode's outcome and wall time.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import cv2
import numpy as np

SCALE = 3
"""Nearest-neighbour upscaling of the 96 x 96 camera frames."""


def save_png(path: Path, rgb: np.ndarray) -> None:
    big = cv2.resize(rgb, (rgb.shape[1] * SCALE, rgb.shape[0] * SCALE), interpolation=cv2.INTER_NEAREST)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), cv2.cvtColor(big, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_PNG_COMPRESSION, 9]):
        raise OSError(f"could not write {path}")


def main(argv: list[str] | None = None) -> int:
    from fvla_drake.config import CAMERA_NAMES
    from fvla_drake.tasks import TASK_NAMES
    from fvla_drake.tasks.runner import run_episode

    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--tasks", default="all", help="'all' or a comma-separated list of task names")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=Path(__file__).resolve().parent / "images" / "tasks")
    args = p.parse_args(argv)
    tasks = list(TASK_NAMES) if args.tasks == "all" else [t.strip() for t in args.tasks.split(",") if t.strip()]
    for t in tasks:
        if t not in TASK_NAMES:
            p.error(f"unknown task '{t}'; known: {', '.join(TASK_NAMES)}")

    t_all = time.perf_counter()
    for task in tasks:
        t0 = time.perf_counter()
        result = run_episode(task, args.seed, policy="expert", cameras=True, record=True)
        frames = result.frames or []
        if not frames:
            raise RuntimeError(f"{task}: the episode recorded no frames")
        s = result.summary
        for label, frame in (("start", frames[0]), ("end", frames[-1])):
            for cam in CAMERA_NAMES:
                path = args.out / f"{task}_{cam}_{label}.png"
                save_png(path, frame[f"image_{cam}"])
                print(f"wrote {path} (t = {frame['t']:.1f} s)", flush=True)
        print(f"{task} seed {args.seed}: success={s['success']} failure={s['failure']} "
              f"sim_time={s['sim_time_s']} s frames={len(frames)} wall={time.perf_counter() - t0:.1f} s", flush=True)
    print(f"total wall time {time.perf_counter() - t_all:.1f} s", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
