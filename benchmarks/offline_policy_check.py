"""Offline check of a checkpoint on recorded demonstrations: would the force-prompt supervisor
advance where the demonstrator did, and how close are the predicted actions?

    python benchmarks/offline_policy_check.py CHECKPOINT --data data/forcevla2_sim
        [--episodes-per-task 10] [--seed 0] [--threads 2]

For a seeded sample of episodes per task it runs the policy on

- every frame within `END_WINDOW` frames of the end of each subtask but the last: the supervisor
  advances when the predicted s_t reaches its threshold (the checkpoint's execution.json from
  `python -m fvla_drake.calibrate`, else 0.9), so "advances" counts the subtask ends where some
  frame of that window predicts s_t >= threshold;
- `EARLY_FRAMES` frames per episode sampled where the label is below 0.5: "early" counts those
  predicting s_t >= threshold, an advance far too soon;

and compares the first `replan_every` actions of each predicted chunk with the recorded ones:
position (mm) and, for hybrid variants, commanded force (N). The frames are training frames: this
measures the fit, not generalisation (the closed-loop evaluation on held-out seeds does that).
Last line: JSON.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import defaultdict
from pathlib import Path

import fvla_drake  # noqa: F401  (first: pins numpy's CPU dispatch, fvla_drake.cpu_dispatch)
import numpy as np

END_WINDOW = 5
EARLY_FRAMES = 20
DEFAULT_THRESHOLD = 0.9
SWEEP = (0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9)
"""Supervisor thresholds tabulated (advances at subtask ends vs early advances)."""
EXECUTED = 5
"""Actions executed per chunk (PolicyExecutionConfig.replan_every's default)."""


def _quantiles(x: np.ndarray) -> dict | None:
    if not len(x):
        return None
    return {f"p{q}": round(float(np.percentile(x, q)), 3) for q in (10, 50, 90)}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("checkpoint", type=Path)
    p.add_argument("--data", type=Path, required=True)
    p.add_argument("--episodes-per-task", type=int, default=10)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--batch", type=int, default=64)
    args = p.parse_args(argv)

    import torch

    from fvla_drake.data.reader import LeRobotV3Dataset, collate_samples
    from fvla_drake.policy import load_pretrained

    from fvla_drake.policy_runtime import read_execution

    torch.set_num_threads(args.threads)
    policy = load_pretrained(args.checkpoint).eval()
    threshold = float(read_execution(args.checkpoint).get("transition_threshold", DEFAULT_THRESHOLD))
    ds = LeRobotV3Dataset(args.data, chunk_size=policy.config.chunk_size, verify=False)
    rng = np.random.default_rng(args.seed)
    d = ds.data
    by_task = defaultdict(list)
    for e, ep in enumerate(ds.episodes):
        by_task[ep.task_name].append(e)

    results = {}
    pooled_peak: list[float] = []
    pooled_early: list[float] = []
    for task, eps in sorted(by_task.items()):
        pick = rng.choice(eps, size=min(args.episodes_per_task, len(eps)), replace=False)
        end_groups, early_idx, end_subtask = [], [], []
        for e in pick:
            lo = ds.episodes[e].from_index
            hi = lo + ds.episodes[e].length
            sub = np.asarray(d["subtask_index"][lo:hi])
            label = np.asarray(d["transition"][lo:hi])
            for s in np.unique(sub)[:-1]:
                last = lo + int(np.flatnonzero(sub == s)[-1])
                end_groups.append(list(range(max(lo, last - END_WINDOW + 1), last + 1)))
                end_subtask.append(int(s))
            low = np.flatnonzero(label < 0.5) + lo
            if low.size:
                early_idx += list(rng.choice(low, size=min(EARLY_FRAMES, low.size), replace=False))
        frames = sorted({i for g in end_groups for i in g} | set(int(i) for i in early_idx))
        pred_s, pos_err, force_err = {}, [], []
        for k in range(0, len(frames), args.batch):
            idx = frames[k:k + args.batch]
            samples = [ds[i] for i in idx]
            batch = collate_samples(samples)
            with torch.no_grad():
                out = policy.predict_action_chunk(batch, generator=torch.Generator().manual_seed(args.seed + k))
            for j, i in enumerate(idx):
                pred_s[i] = float(out["transition"][j])
            a_hat, a = out["action"][:, :EXECUTED].numpy(), batch["action"][:, :EXECUTED].numpy()
            valid = ~batch["action_is_pad"][:, :EXECUTED].numpy()
            pos_err.append(1e3 * np.linalg.norm(a_hat[..., :3] - a[..., :3], axis=-1)[valid])
            force_err.append(np.linalg.norm(a_hat[..., 7:10] - a[..., 7:10], axis=-1)[valid])
        peak_at_end = np.array([max(pred_s[i] for i in g) for g in end_groups])
        early_s = np.array([pred_s[int(i)] for i in early_idx])
        advances = list(peak_at_end >= threshold)
        early = list(early_s >= threshold)
        pe, fe = np.concatenate(pos_err), np.concatenate(force_err)
        results[task] = {
            "episodes": int(len(pick)), "subtask_ends": len(end_groups),
            "advances_at_subtask_end": round(float(np.mean(advances)), 3) if advances else None,
            "early_advance_frames": round(float(np.mean(early)), 3) if early else None,
            "position_error_mm": {"median": round(float(np.median(pe)), 2), "p90": round(float(np.percentile(pe, 90)), 2)},
            "force_error_N": {"median": round(float(np.median(fe)), 2), "p90": round(float(np.percentile(fe, 90)), 2)},
            "peak_s_at_subtask_end": _quantiles(peak_at_end),
            "advances_by_subtask": {str(k): round(float(np.mean(peak_at_end[np.array(end_subtask) == k] >= threshold)), 3)
                                    for k in sorted(set(end_subtask))},
            "median_peak_s_by_subtask": {str(k): round(float(np.median(peak_at_end[np.array(end_subtask) == k])), 3)
                                         for k in sorted(set(end_subtask))},
            "s_where_label_below_0.5": _quantiles(early_s),
            "threshold_sweep": {f"{th:.1f}": {"advances": round(float(np.mean(peak_at_end >= th)), 3) if len(peak_at_end) else None,
                                              "early": round(float(np.mean(early_s >= th)), 3) if len(early_s) else None}
                                for th in SWEEP},
        }
        pooled_peak.extend(peak_at_end.tolist())
        pooled_early.extend(early_s.tolist())
        r = results[task]
        print(f"{task:15s} advances {r['advances_at_subtask_end']} of {r['subtask_ends']} ends, early "
              f"{r['early_advance_frames']}, position error median {r['position_error_mm']['median']} mm, "
              f"force error median {r['force_error_N']['median']} N", flush=True)
    pk, er = np.array(pooled_peak), np.array(pooled_early)
    sweep = {f"{th:.1f}": {"advances": round(float(np.mean(pk >= th)), 3), "early": round(float(np.mean(er >= th)), 3)}
             for th in SWEEP} if pk.size and er.size else {}
    for th, v in sweep.items():
        print(f"threshold {th}: advances at {100 * v['advances']:.0f} % of subtask ends, "
              f"early on {100 * v['early']:.1f} % of frames with label < 0.5")
    print(json.dumps({"checkpoint": str(args.checkpoint), "variant": policy.config.variant, "threshold": threshold,
                      "per_task": results,
                      "threshold_sweep": sweep}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
