"""Does a checkpoint find the gear in the images? An image-swap probe on recorded demonstrations.

    python benchmarks/visual_grounding.py [CHECKPOINT] [--data data/forcevla2_dev]
        [--leads 25,20,10] [--threads 1]

assemble_gears is the task whose first target is visible and small: the demonstrator closes the
gripper with the TCP over the gear's centre, the gear's position drawn per seed (8 x 6 cm) and
seen by the three cameras. For each gear episode of the dataset and each lead L (action steps
before the gripper closes, 10 Hz), the probe takes the frame L steps before the close and
predicts an action chunk from it; the chunk's step L is the policy's grasp target
(state + delta, m). Figures per lead:

- `error_mm`: median distance of that target from where the demonstrator grasped (the TCP at
  the close), with the frame's own images: how well the checkpoint fits;
- `swap_slope`: the frame's images are replaced by those of the next gear episode (another
  gear position; state, force, prompt kept) and the target's shift is regressed on the gear's
  shift: 1 = the target follows the gear in the images, 0 = the images are ignored;
- `swap_error_mm`: median distance of the swapped target from the other episode's gear.

A policy that uses the images for where, and the state for how, has slopes near 1 at every
lead. The frames are the dataset's: use development demonstrations (`--data`), not training
ones. Flow-sampler noise is seeded (`--seed`). Prints one line per lead, then one JSON object.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np


def _batch(samples: list[dict]):
    import torch
    return {k: (torch.stack([s[k] for s in samples]) if isinstance(samples[0][k], torch.Tensor) else [s[k] for s in samples])
            for k in samples[0]}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("checkpoint", nargs="?", default="forcevla2", help="checkpoint dir or shipped name")
    p.add_argument("--data", type=Path, default=Path("data/forcevla2_dev"))
    p.add_argument("--leads", default="25,20,10", help="action steps before the gripper closes")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    try:
        leads = [int(x) for x in args.leads.split(",")]
    except ValueError:
        p.error(f"--leads {args.leads!r}: expected comma-separated integers")
    if not leads or min(leads) < 1:
        p.error("--leads must be positive")

    import torch

    from fvla_drake.data.reader import LeRobotV3Dataset
    from fvla_drake.policy import load_pretrained
    from fvla_drake.policy_runtime import resolve_checkpoint

    torch.set_num_threads(args.threads)
    try:
        policy = load_pretrained(resolve_checkpoint(args.checkpoint)).eval()
    except ValueError as e:
        p.error(f"checkpoint {args.checkpoint!r}: {e}")
    horizon = policy.config.chunk_size
    if max(leads) >= horizon:
        p.error(f"--leads must be below the chunk size {horizon}")
    ds = LeRobotV3Dataset(args.data, chunk_size=horizon, verify=False)
    d = ds.data
    episodes = []          # (first index, close frame, p_WE xy at close)
    for ep in ds.episodes:
        if ep.task_name != "assemble_gears":
            continue
        lo = ep.from_index
        grip = np.asarray(d["action"][lo:lo + ep.length])[:, 13]
        closes = np.flatnonzero(grip < 0.5 * grip[0])
        if grip[0] <= 0 or not closes.size:
            continue
        close = int(closes[0])
        episodes.append((lo, close, np.asarray(d["observation.state"][lo + close])[:2]))
    if len(episodes) < 2:
        p.error(f"{args.data}: needs at least two assemble_gears episodes with a grasp, found {len(episodes)}")
    image_keys = [k for k in ds[episodes[0][0]] if k.startswith("observation.images.")]
    goal = np.array([g for *_, g in episodes])
    nxt = [(j + 1) % len(episodes) for j in range(len(episodes))]

    def targets(samples, starts, steps) -> np.ndarray:
        with torch.no_grad():
            out = policy.predict_action_chunk(_batch(samples), generator=torch.Generator().manual_seed(args.seed))
        a = out["action"].numpy()
        return starts + np.array([a[j, steps[j], :2] for j in range(len(samples))])

    per_lead = {}
    for lead in leads:
        frames = [lo + max(0, close - lead) for lo, close, _ in episodes]
        steps = [close - max(0, close - lead) for _, close, _ in episodes]
        starts = np.array([np.asarray(d["observation.state"][i])[:2] for i in frames])
        samples = [ds[i] for i in frames]
        own = targets(samples, starts, steps)
        swapped = []
        for j, s in enumerate(samples):
            s = dict(s)
            for k in image_keys:
                s[k] = samples[nxt[j]][k]
            swapped.append(s)
        sw = targets(swapped, starts, steps)
        dg, dp = goal[nxt] - goal, sw - own
        row = {
            "episodes": len(episodes),
            "travel_mm": round(float(np.median(np.linalg.norm(goal - starts, axis=1))) * 1e3, 1),
            "error_mm": round(float(np.median(np.linalg.norm(own - goal, axis=1))) * 1e3, 1),
            "swap_slope": round(float((dp * dg).sum() / (dg * dg).sum()), 3),
            "swap_error_mm": round(float(np.median(np.linalg.norm(sw - goal[nxt], axis=1))) * 1e3, 1),
        }
        per_lead[str(lead)] = row
        print(f"lead {lead:2d} steps ({lead / 10:.1f} s, TCP {row['travel_mm']} mm from the grasp): target error "
              f"{row['error_mm']} mm, image-swap slope {row['swap_slope']}, error vs the swapped gear "
              f"{row['swap_error_mm']} mm", flush=True)
    print(json.dumps({"checkpoint": args.checkpoint, "data": str(args.data), "per_lead": per_lead}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
