"""The training loss of checkpoints on held-out development demonstrations, per task and paired.

    python -m fvla_drake.dev_loss CKPT [CKPT ...] --data data/forcevla2_dev [--seed 0] [--out FILE.json]

What it measures: the quantity a run trains (the flow-matching loss of the action chunk, and the
s_t head's loss where the variant has one), on demonstrations that no training set and no
evaluation shares (seeds 500,000+; evaluation seeds are refused), with the model in inference
mode (its EMA weights as saved, no dropout, no augmentation). It is the cheap, low-noise way to
compare settings of one method (issue 20: the MoE's balance term, gate and gating) before paying
for closed-loop trials, whose 20-trial rates have +-20-point intervals.

Paired by construction: frame i of the dataset always gets the same flow noise and flow time,
drawn from ``derive_seed(seed, STREAM_NOISE, i)`` (`fvla_drake.training.rng`, the training run's
noise stream; another --seed, another draw), whatever the batch size and whichever checkpoint is
scored, so two checkpoints of the same action shape are compared on identical draws and their
difference is the models', not the noise's. Per task, the flow loss is the mean over every valid
(unpadded) action step of every frame, as in training; the transition loss the mean over frames.
The overall figures weight the five tasks equally (as the tables' averages do) and also by frames.

Prints one line per checkpoint and a Markdown table; the JSON (also `--out`) is the last line.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from fvla_drake.data.reader import DatasetError, LeRobotV3Dataset, collate_samples
from fvla_drake.policy.checkpoint import CheckpointError
from fvla_drake.policy.modeling import load_pretrained
from fvla_drake.seeds import evaluation_seed_episodes
from fvla_drake.training.rng import STREAM_NOISE, derive_seed
from fvla_drake.utils.atomic import atomic_write_bytes

DEV_LOSS_FORMAT_VERSION = 1


class DevLossError(ValueError):
    """Bad input for a development-loss measurement (the message says what and how to fix it)."""


def frame_draw(policy, index: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(noise [H, A], flow time []) of dataset frame `index`: a function of (seed, index) alone."""
    cfg = policy.config
    gen = torch.Generator().manual_seed(derive_seed(seed, STREAM_NOISE, index))
    noise = torch.randn((cfg.chunk_size, cfg.model_action_dim), generator=gen)
    return noise, policy.sample_time(1, generator=gen)[0]


def score(policy, ds: LeRobotV3Dataset, seed: int = 0, batch_size: int = 64, progress: bool = True) -> dict:
    """Per-task development losses of `policy` on `ds` (see the module docstring)."""
    device = next(policy.parameters()).device
    tasks = [ep.task_name for ep in ds.episodes]
    bounds = list(zip(*ds.episode_bounds))
    frames_of: dict[str, list[int]] = {}
    for task, (lo, n) in zip(tasks, bounds):
        frames_of.setdefault(task, []).extend(range(int(lo), int(lo) + int(n)))
    per_task: dict[str, dict] = {}
    keys = None
    bar = tqdm(total=len(ds), desc="dev loss", disable=not progress, file=sys.stderr)
    for task in sorted(frames_of):
        idx = frames_of[task]
        flow_sum = valid_sum = trans_sum = 0.0
        for k in range(0, len(idx), batch_size):
            part = idx[k:k + batch_size]
            samples = [ds[i] for i in part]
            keys = keys or list(samples[0])
            batch = collate_samples(samples, keys)
            draws = [frame_draw(policy, i, seed) for i in part]
            noise = torch.stack([d[0] for d in draws]).to(device)
            t = torch.stack([d[1] for d in draws]).to(device)
            with torch.no_grad():
                _, valid = policy.processor.prepare_targets(batch)
                _, info = policy(batch, noise=noise, time=t)
            n_valid = float(valid.sum())
            flow_sum += info["flow_loss"] * n_valid
            valid_sum += n_valid
            if "transition_loss" in info:
                trans_sum += info["transition_loss"] * len(part)
            bar.update(len(part))
        row = {"frames": len(idx), "episodes": tasks.count(task),
               "flow_loss": flow_sum / max(valid_sum, 1.0)}
        if policy.config.predict_transition:
            row["transition_loss"] = trans_sum / len(idx)
        per_task[task] = row
    bar.close()
    frames = sum(r["frames"] for r in per_task.values())
    out = {"per_task": per_task,
           "flow_loss": float(np.mean([r["flow_loss"] for r in per_task.values()])),
           "flow_loss_frame_weighted": sum(r["flow_loss"] * r["frames"] for r in per_task.values()) / frames}
    if policy.config.predict_transition:
        out["transition_loss"] = float(np.mean([r["transition_loss"] for r in per_task.values()]))
    return out


def open_dev_data(data: Path, chunk_size: int) -> LeRobotV3Dataset:
    """The development dataset, refused where it holds evaluation scenes."""
    try:
        ds = LeRobotV3Dataset(data, chunk_size=chunk_size, verify=False)
    except DatasetError as e:
        raise DevLossError(f"--data {data}: {e}") from None
    held = evaluation_seed_episodes(ds.episodes)
    if held:
        raise DevLossError(f"--data {data}: {len(held)} episode(s) use evaluation seeds (e.g. {held[0]}); "
                           "never choose on them: pass development demonstrations (generate --seed 500000)")
    return ds


def dev_loss(checkpoints: list[Path], data: Path, seed: int = 0, batch_size: int = 64,
             progress: bool = True) -> dict:
    """{checkpoint: score(...)} for every checkpoint on `data`, each on the same per-frame draws."""
    if batch_size < 1:
        raise DevLossError(f"--batch-size must be at least 1, got {batch_size}")
    if seed < 0:
        raise DevLossError(f"--seed must be non-negative, got {seed}")
    if not checkpoints:
        raise DevLossError("name at least one checkpoint directory")
    results, datasets = {}, {}
    t0 = time.perf_counter()
    for ckpt in checkpoints:
        try:
            policy = load_pretrained(ckpt).eval()
        except (CheckpointError, FileNotFoundError) as e:
            raise DevLossError(f"{ckpt}: {e}") from None
        h = policy.config.chunk_size
        if h not in datasets:
            datasets[h] = open_dev_data(data, h)
        row = score(policy, datasets[h], seed, batch_size, progress)
        row["variant"] = policy.config.variant
        results[str(ckpt)] = row
    ds = next(iter(datasets.values()))
    return {"format_version": DEV_LOSS_FORMAT_VERSION, "data": str(data), "seed": seed,
            "episodes": len(ds.episodes), "frames": len(ds),
            "episode_seeds": [min(int(e.seed) for e in ds.episodes), max(int(e.seed) for e in ds.episodes)],
            "checkpoints": results, "seconds": round(time.perf_counter() - t0, 1)}


def markdown(result: dict) -> str:
    """One row per checkpoint: the flow loss per task, the means, the transition loss."""
    first = next(iter(result["checkpoints"].values()))
    tasks = sorted(first["per_task"])
    lines = ["| checkpoint | " + " | ".join(tasks) + " | flow (task mean) | flow (frames) | transition |",
             "|---|" + "---|" * (len(tasks) + 3)]
    for name, row in result["checkpoints"].items():
        cells = [f"{row['per_task'][t]['flow_loss']:.4f}" if t in row["per_task"] else "-" for t in tasks]
        tr = f"{row['transition_loss']:.4f}" if "transition_loss" in row else "-"
        lines.append(f"| {name} | " + " | ".join(cells)
                     + f" | {row['flow_loss']:.4f} | {row['flow_loss_frame_weighted']:.4f} | {tr} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m fvla_drake.dev_loss", description=__doc__.split("\n\n")[0],
                                 epilog="example: python -m fvla_drake.dev_loss runs/a/final runs/b/final "
                                        "--data data/forcevla2_dev --out results/x/dev_loss.json")
    ap.add_argument("checkpoints", nargs="+", type=Path, help="checkpoint directories (a run's final/ or step_N/)")
    ap.add_argument("--data", type=Path, required=True, help="development demonstrations (seeds 500000+)")
    ap.add_argument("--seed", type=int, default=0, help="the per-frame noise draw (default 0)")
    ap.add_argument("--batch-size", type=int, default=64)
    ap.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's)")
    ap.add_argument("--out", type=Path, default=None, help="also write the JSON here (atomically)")
    ap.add_argument("--no-progress", action="store_true")
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    try:
        result = dev_loss(args.checkpoints, args.data, args.seed, args.batch_size, not args.no_progress)
    except DevLossError as e:
        print(f"dev_loss: {e}", file=sys.stderr)
        return 2
    for name, row in result["checkpoints"].items():
        extra = f", transition {row['transition_loss']:.4f}" if "transition_loss" in row else ""
        print(f"{name}: flow {row['flow_loss']:.4f} (task mean){extra}")
    print(markdown(result))
    text = json.dumps(result)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_bytes(args.out, (json.dumps(result, indent=1) + "\n").encode())
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
