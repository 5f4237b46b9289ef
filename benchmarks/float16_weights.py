"""Does a checkpoint stored in float16 evaluate like its float32 original? (issue 23: "commit the
weights of every evaluated run, float16 where the evaluation is unchanged, measured")

    python benchmarks/float16_weights.py [--policy forcevla2] [--tasks all] [--trials 2]
        [--seed-start 2000000] [--workers 1] [--out out/float16_weights]

Saves the checkpoint's weights as float16 (`save_pretrained(dtype=torch.float16)`, what
`fvla_drake.ship --dtype float16` and the experiment sweep's kept checkpoints store; they load
back as float32), then runs `fvla_drake.eval` with the original and with the copy on the same
development seeds (DEV_SEED_START+, never the evaluation seeds) and compares trial by trial:
outcome, failure class, subtasks completed, peak force. It also compares one action chunk of
the two on the same observation (max |difference|, in the action's units: m and N). The last line
is JSON: {"trials", "same_outcome", "same_failure", "same_subtasks", "max_peak_force_diff_N",
"chunk_max_abs_diff", "size_mb": [float32, float16], "cpu"}.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
from pathlib import Path

from common import REPO, cpu_name


def float16_copy(src: Path, dest: Path) -> None:
    """`src` (a checkpoint directory) saved again with float16 weights, its other files copied."""
    import torch

    from fvla_drake.policy.modeling import load_pretrained
    if dest.exists():
        shutil.rmtree(dest)
    policy = load_pretrained(src)
    policy.save_pretrained(dest, dtype=torch.float16)
    for f in src.iterdir():
        if f.is_file() and not (dest / f.name).exists():
            shutil.copyfile(f, dest / f.name)


def chunk_difference(a: Path, b: Path, seed: int) -> float:
    """Max |chunk_a - chunk_b| on one recorded observation of press_bottle (the same noise)."""
    import numpy as np

    from fvla_drake.policy_runtime import load_policy_for_scenarios
    from fvla_drake.tasks.runner import run_episode

    chunks = []
    for path in (a, b):
        loaded = load_policy_for_scenarios(str(path), threads=1)
        seen = []
        original = loaded.policy.predict_action_chunk

        def spy(batch, generator=None, noise=None, _original=original, _seen=seen):
            out = _original(batch, generator=generator, noise=noise)    # the PolicySystem seeds generator
            _seen.append(out["action"].detach().cpu().numpy().copy())
            raise _Stop
        loaded.policy.predict_action_chunk = spy
        try:
            run_episode("press_bottle", seed=seed, policy=loaded, html=None)
        except _Stop:
            pass
        if not seen:
            raise SystemExit(f"{path}: the policy was never asked for a chunk")
        chunks.append(seen[0])
    return float(np.max(np.abs(chunks[0] - chunks[1])))


class _Stop(Exception):
    """Ends the trial once the first chunk is seen."""


def run_eval(policy: Path, out: Path, args) -> list[dict]:
    cmd = [sys.executable, "-m", "fvla_drake.eval", "--policy", str(policy), "--tasks", args.tasks,
           "--trials", str(args.trials), "--seed-start", str(args.seed_start), "--workers", str(args.workers),
           "--out", str(out), "--resume"]
    print("+", " ".join(cmd), flush=True)
    subprocess.run(cmd, check=True, cwd=REPO, stdout=subprocess.DEVNULL)
    return [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines() if line.strip()]


def main() -> None:
    from fvla_drake.policy_runtime import resolve_checkpoint
    from fvla_drake.seeds import DEV_SEED_START
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--policy", default="forcevla2", help="a shipped checkpoint's name or a checkpoint directory")
    p.add_argument("--tasks", default="all")
    p.add_argument("--trials", type=int, default=2, help="trials per task")
    p.add_argument("--seed-start", type=int, default=DEV_SEED_START)
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--out", type=Path, default=Path("out/float16_weights"))
    args = p.parse_args()
    if args.seed_start < DEV_SEED_START:
        raise SystemExit(f"--seed-start {args.seed_start}: use development seeds (>= {DEV_SEED_START}); the "
                         "evaluation seeds are for the tables only")
    src = resolve_checkpoint(args.policy)
    args.out.mkdir(parents=True, exist_ok=True)
    half = args.out / "checkpoint_float16"
    float16_copy(src, half)
    full_eps = {(e["task"], e["seed"]): e for e in run_eval(src, args.out / "eval_float32", args)}
    half_eps = {(e["task"], e["seed"]): e for e in run_eval(half, args.out / "eval_float16", args)}
    rows = []
    for key, a in full_eps.items():
        b = half_eps[key]
        rows.append({"task": key[0], "seed": key[1], "success": [a["success"], b["success"]],
                     "failure": [a["failure"], b["failure"]],
                     "subtasks": [a["subtasks_completed"], b["subtasks_completed"]],
                     "max_force_N": [a["max_force_N"], b["max_force_N"]]})
        print(json.dumps(rows[-1]))
    size = [sum(f.stat().st_size for f in d.iterdir() if f.is_file()) / 1e6 for d in (src, half)]
    result = {
        "policy": str(args.policy), "trials": len(rows),
        "same_outcome": sum(r["success"][0] == r["success"][1] for r in rows),
        "same_failure": sum(r["failure"][0] == r["failure"][1] for r in rows),
        "same_subtasks": sum(r["subtasks"][0] == r["subtasks"][1] for r in rows),
        "max_peak_force_diff_N": round(max(abs(r["max_force_N"][0] - r["max_force_N"][1]) for r in rows), 3),
        "chunk_max_abs_diff": chunk_difference(src, half, args.seed_start),
        "size_mb": [round(s, 2) for s in size], "cpu": cpu_name(),
    }
    print(json.dumps(result))


if __name__ == "__main__":
    main()
