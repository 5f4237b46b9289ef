"""Choose a checkpoint's force-prompt threshold on held-out demonstrations, and store it with it.

    python -m fvla_drake.calibrate CHECKPOINT --data data/forcevla2_dev [--write]

The paper switches to the next subtask "when [s_t] exceeds a threshold" (section 3.2.2) and gives
no value. A trained head's s_t need not reach the labels' 0.9 where a subtask ends (a BCE-fit
head predicts the label's expectation given what it sees, and the labels' peak at a contact
subtask's end lasts one or two 10 Hz frames), so the threshold belongs to the checkpoint: this
command picks it on development demonstrations that neither the training set nor any evaluation
shares (seeds 500000+: `python -m fvla_drake.data.generate --tasks all --episodes-per-task 10
--out data/forcevla2_dev --seed 500000`), and never on evaluation seeds (refused).

Method (teacher-forced, like the dataset's supervisor): the transition head runs on every frame
(`ForceVLA2Policy.predict_transition`, the conditioning alone). Each subtask segment of each
episode but the last one (whose end is the episode's end) is then, for a threshold th,

- ``on_time``: the first frame with s_t >= th lies within the last `ON_TIME_FRAMES` frames of
  the segment (the supervisor would advance where the demonstrator did, within 0.5 s);
- ``early``: it lies before them (the supervisor would switch the force prompt too soon);
- ``missed``: no frame of the segment reaches th (the supervisor would stay, and the policy
  would go on under the old prompt: what made the first ForceVLA2 run time out and overload).

The chosen threshold maximises the mean over tasks of the on-time fraction (ties: the higher
threshold). `--write` stores it in CHECKPOINT/execution.json, which `fvla_drake.eval`, the
scenarios and the traces read (`policy_runtime.read_execution`); `--transition-threshold`
overrides it there.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from fvla_drake.data.reader import LeRobotV3Dataset, collate_samples
from fvla_drake.policy.checkpoint import CheckpointError
from fvla_drake.policy.modeling import load_pretrained
from fvla_drake.policy_runtime import EXECUTION_FILE
from fvla_drake.seeds import DEV_SEED_START, EVAL_SEED_START, evaluation_seed_episodes
from fvla_drake.utils.atomic import atomic_write_bytes

ON_TIME_FRAMES = 5
"""Frames (0.5 s at 10 Hz) before a subtask's end within which advancing counts as on time."""
GRID: tuple[float, ...] = tuple(round(0.30 + 0.05 * k, 2) for k in range(14))
"""Thresholds tried: 0.30, 0.35, ..., 0.95."""
CALIBRATION_FORMAT_VERSION = 1


class CalibrationError(ValueError):
    """Bad input for a calibration (the message says what)."""


def segments(subtask_index: np.ndarray, episode_from: np.ndarray, episode_length: np.ndarray) -> list[tuple[int, int, int, int]]:
    """(episode, subtask, first frame, end frame exclusive) of every subtask segment that another
    segment follows in its episode (dataset-wide frame indices)."""
    out = []
    for e, (lo, n) in enumerate(zip(episode_from.tolist(), episode_length.tolist())):
        sub = np.asarray(subtask_index[lo:lo + n])
        cuts = [0, *(np.flatnonzero(sub[1:] != sub[:-1]) + 1).tolist(), n]
        for a, b in zip(cuts[:-2], cuts[1:-1]):
            out.append((e, int(sub[a]), lo + a, lo + b))
    return out


def classify(s: np.ndarray, threshold: float, on_time_frames: int = ON_TIME_FRAMES) -> str:
    """``on_time`` / ``early`` / ``missed`` for one segment's predicted s_t (see module doc)."""
    hits = np.flatnonzero(np.asarray(s) >= threshold)
    if not hits.size:
        return "missed"
    return "on_time" if hits[0] >= len(s) - on_time_frames else "early"


def sweep(s_all: np.ndarray, segs: list[tuple[int, int, int, int]], task_of_episode: list[str],
          grid=GRID, on_time_frames: int = ON_TIME_FRAMES) -> dict:
    """{threshold: {task: {"on_time", "early", "missed": fractions, "segments": n}}}."""
    table: dict = {}
    for th in grid:
        counts: dict = defaultdict(lambda: {"on_time": 0, "early": 0, "missed": 0})
        for e, _, lo, hi in segs:
            counts[task_of_episode[e]][classify(s_all[lo:hi], th, on_time_frames)] += 1
        table[f"{th:.2f}"] = {
            task: {**{k: round(v / sum(c.values()), 4) for k, v in c.items()}, "segments": sum(c.values())}
            for task, c in sorted(counts.items())
        }
    return table


def choose(table: dict) -> tuple[float, float]:
    """(threshold, its mean on-time fraction over tasks); ties go to the higher threshold."""
    if not table:
        raise CalibrationError("no subtask ends to calibrate on")
    scored = [(float(np.mean([r["on_time"] for r in rows.values()])), float(th)) for th, rows in table.items() if rows]
    if not scored:
        raise CalibrationError("no subtask ends to calibrate on")
    best, th = max(scored)
    return th, best


def predict_all(policy, ds, batch_size: int = 64, progress: bool = True) -> np.ndarray:
    """s_t of the checkpoint on every frame of `ds` (teacher-forced observations)."""
    out = np.zeros(len(ds), dtype=np.float32)
    keys = None
    for k in tqdm(range(0, len(ds), batch_size), desc="s_t", disable=not progress, file=sys.stderr):
        samples = [ds[i] for i in range(k, min(k + batch_size, len(ds)))]
        keys = keys or [key for key in samples[0] if key not in ("action", "action_is_pad")]
        batch = collate_samples(samples, keys)
        with torch.no_grad():
            out[k:k + len(samples)] = policy.predict_transition(batch)["transition"].numpy()
    return out


def calibrate(checkpoint: Path, data: Path, batch_size: int = 64, progress: bool = True) -> dict:
    """The sweep and the chosen threshold of `checkpoint` on the demonstrations in `data`."""
    policy = load_pretrained(checkpoint).eval()
    if not policy.config.predict_transition:
        raise CalibrationError(f"{checkpoint}: variant {policy.config.variant!r} has no transition head "
                               "(nothing to calibrate)")
    ds = LeRobotV3Dataset(data, chunk_size=policy.config.chunk_size, verify=False)
    held = evaluation_seed_episodes(ds.episodes)
    if held:
        raise CalibrationError(f"--data {data}: {len(held)} episode(s) use evaluation seeds "
                               f"({EVAL_SEED_START}..{DEV_SEED_START - 1}, e.g. {held[0]}); never tune on them")
    t0 = time.perf_counter()
    s_all = predict_all(policy, ds, batch_size, progress)
    segs = segments(ds.data["subtask_index"], *ds.episode_bounds)
    tasks = [ep.task_name for ep in ds.episodes]
    table = sweep(s_all, segs, tasks)
    th, score = choose(table)
    label_peak = [float(ds.data["transition"][lo:hi].max()) for _, _, lo, hi in segs]
    # the same rule on the labels s_hat: what a head that fit them exactly would do
    label_table = sweep(np.asarray(ds.data["transition"], np.float32), segs, tasks)
    label_on_time = {t: float(np.mean([r[t]["on_time"] for t in r])) for t, r in label_table.items()}
    return {
        "format_version": CALIBRATION_FORMAT_VERSION,
        "transition_threshold": th,
        "mean_on_time": round(score, 4),
        "checkpoint": str(checkpoint),
        "data": str(data),
        "episodes": len(ds.episodes),
        "frames": len(ds),
        "episode_seeds": [min(int(e.seed) for e in ds.episodes), max(int(e.seed) for e in ds.episodes)],
        "on_time_frames": ON_TIME_FRAMES,
        "segments": len(segs),
        "label_peak_p10_p50": [round(float(np.percentile(label_peak, q)), 3) for q in (10, 50)],
        "sweep": table,
        "label_mean_on_time": {t: round(v, 4) for t, v in label_on_time.items()},
        "seconds": round(time.perf_counter() - t0, 1),
    }


def write_execution(checkpoint: Path, result: dict) -> Path:
    """CHECKPOINT/execution.json: the chosen threshold and how it was chosen (atomic)."""
    doc = {"execution": {"transition_threshold": result["transition_threshold"]},
           "calibration": {k: v for k, v in result.items() if k != "transition_threshold"}}
    path = Path(checkpoint) / EXECUTION_FILE
    atomic_write_bytes(path, (json.dumps(doc, indent=1) + "\n").encode())
    return path


def sweep_markdown(result: dict) -> str:
    """The sweep as a table: on-time / early / missed per task at each threshold."""
    tasks = sorted(next(iter(result["sweep"].values())))
    ref = result.get("label_mean_on_time", {})
    lines = ["| threshold | " + " | ".join(tasks) + " | mean on time | labels s_hat: mean on time |",
             "|---|" + "---|" * (len(tasks) + 2)]
    for th, rows in result["sweep"].items():
        cells = [f"{100 * rows[t]['on_time']:.0f} / {100 * rows[t]['early']:.0f} / {100 * rows[t]['missed']:.0f}"
                 for t in tasks]
        mark = " **chosen**" if float(th) == result["transition_threshold"] else ""
        label = f"{100 * ref[th]:.0f} %" if th in ref else "-"
        lines.append(f"| {th}{mark} | " + " | ".join(cells)
                     + f" | {100 * np.mean([rows[t]['on_time'] for t in tasks]):.0f} % | {label} |")
    return ("\n".join(lines) + "\n\nCells: % of subtask ends on time / early / missed (first s_t >= threshold "
            f"within the last {result.get('on_time_frames', ON_TIME_FRAMES)} frames / before / never). The last "
            "column applies the same rule to the demonstrations' own labels.")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m fvla_drake.calibrate", description=__doc__.split("\n")[0])
    p.add_argument("checkpoint", type=Path, help="a checkpoint directory (e.g. runs/forcevla2-30000/final)")
    p.add_argument("--data", type=Path, required=True, help="held-out development demonstrations (LeRobot v3)")
    p.add_argument("--write", action="store_true", help="store the threshold in CHECKPOINT/execution.json")
    p.add_argument("--out", type=Path, default=None, help="also write the full result as JSON here")
    p.add_argument("--threads", type=int, default=2, help="torch threads")
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    if not (args.data / "meta" / "info.json").is_file():
        p.error(f"--data {args.data}: not a dataset (no meta/info.json)")
    try:
        result = calibrate(args.checkpoint, args.data, args.batch, progress=not args.no_progress)
    except (CalibrationError, CheckpointError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(sweep_markdown(result))
    print(f"chosen transition_threshold {result['transition_threshold']:.2f}: "
          f"{100 * result['mean_on_time']:.0f} % of subtask ends on time (mean over tasks), "
          f"{result['segments']} ends in {result['episodes']} episodes")
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_bytes(args.out, (json.dumps(result, indent=1) + "\n").encode())
    if args.write:
        print(f"wrote {write_execution(args.checkpoint, result)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
