"""How predictable is the transition label s_hat from what the robot measures?

    python benchmarks/transition_probe.py --train data/forcevla2_sim --dev data/forcevla2_dev
        [--steps 3000] [--seed 0] [--threads 2]

A reference for the policy's s_t head: a small MLP (2 x 256, GELU) trained on the training
frames' measured quantities alone, no images — the contact wrench in S (scaled by FORCE_SCALE),
the EE pose and gripper opening, the time since the force prompt started (the features of
`PolicyConfig.prompt_time_scales_s`) and an embedding of the force prompt — with the same BCE on
the soft labels, then judged on the development demonstrations by `fvla_drake.calibrate`'s rule
(first s_t >= threshold within the last 0.5 s of a subtask: on time; before: early; never:
missed; best threshold of its grid). Three input sets show what each measurement contributes:
all, without the prompt clock, without the wrench. Last line: JSON. Measured figures:
results/README.md.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import fvla_drake  # noqa: F401  (first: pins numpy's CPU dispatch, fvla_drake.cpu_dispatch)
import numpy as np

INPUT_SETS = {"wrench+pose+clock": "fpt", "wrench+pose": "fp", "pose+clock": "pt"}


def features(ds, prompts: dict, use: str):
    import torch

    from fvla_drake.config import FORCE_SCALE
    from fvla_drake.policy.configuration import PolicyConfig
    from fvla_drake.policy.processor import prompt_time_features

    d = ds.data
    cols = []
    if "f" in use:
        cols.append(d["observation.force"] / np.asarray(FORCE_SCALE, np.float32))
    if "p" in use:
        cols.append(d["observation.state"])
    if "t" in use:
        cols.append(prompt_time_features(torch.from_numpy(ds.prompt_time), PolicyConfig().prompt_time_scales_s).numpy())
    pid = np.array([prompts.setdefault(ds.force_prompts[c], len(prompts)) for c in ds.prompt_codes])
    return (torch.tensor(np.concatenate(cols, 1), dtype=torch.float32), torch.tensor(pid),
            torch.tensor(d["transition"], dtype=torch.float32))


def probe(train, dev, use: str, steps: int, seed: int) -> dict:
    import torch
    import torch.nn as nn
    import torch.nn.functional as F

    from fvla_drake import calibrate as C

    prompts: dict = {}
    X, P, Y = features(train, prompts, use)
    Xd, Pd, Yd = features(dev, prompts, use)
    mu, sd = X.mean(0), X.std(0) + 1e-3
    X, Xd = (X - mu) / sd, (Xd - mu) / sd
    torch.manual_seed(seed)
    emb = nn.Embedding(len(prompts), 32)
    mlp = nn.Sequential(nn.Linear(X.shape[1] + 32, 256), nn.GELU(), nn.Linear(256, 256), nn.GELU(), nn.Linear(256, 1))
    opt = torch.optim.AdamW([*emb.parameters(), *mlp.parameters()], 1e-3)
    gen = torch.Generator().manual_seed(seed)
    for _ in range(steps):
        j = torch.randint(0, len(X), (256,), generator=gen)
        loss = F.binary_cross_entropy_with_logits(mlp(torch.cat([X[j], emb(P[j])], 1)).squeeze(-1), Y[j])
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        s = torch.sigmoid(mlp(torch.cat([Xd, emb(Pd)], 1)).squeeze(-1)).numpy()
    segs = C.segments(dev.data["subtask_index"], *dev.episode_bounds)
    table = C.sweep(s, segs, [e.task_name for e in dev.episodes])
    th, score = C.choose(table)
    return {"threshold": th, "mean_on_time": round(score, 4), "mae": round(float(np.abs(s - Yd.numpy()).mean()), 4),
            "per_task_on_time": {t: r["on_time"] for t, r in table[f"{th:.2f}"].items()}}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--train", type=Path, required=True)
    p.add_argument("--dev", type=Path, required=True)
    p.add_argument("--steps", type=int, default=3000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=2)
    args = p.parse_args(argv)
    import torch

    from fvla_drake import calibrate as C
    from fvla_drake.data.reader import LeRobotV3Dataset

    torch.set_num_threads(args.threads)
    t0 = time.perf_counter()
    train = LeRobotV3Dataset(args.train, verify=False, load_frames=False)
    dev = LeRobotV3Dataset(args.dev, verify=False, load_frames=False)
    segs = C.segments(dev.data["subtask_index"], *dev.episode_bounds)
    label_table = C.sweep(np.asarray(dev.data["transition"], np.float32), segs, [e.task_name for e in dev.episodes])
    out = {"labels": {"threshold": C.choose(label_table)[0], "mean_on_time": round(C.choose(label_table)[1], 4)}}
    print(f"labels s_hat themselves: {100 * out['labels']['mean_on_time']:.0f} % of subtask ends on time", flush=True)
    for name, use in INPUT_SETS.items():
        out[name] = probe(train, dev, use, args.steps, args.seed)
        r = out[name]
        print(f"{name:18s}: {100 * r['mean_on_time']:.0f} % on time at threshold {r['threshold']:.2f}, "
              f"MAE {r['mae']:.3f}", flush=True)
    out["seconds"] = round(time.perf_counter() - t0, 1)
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
