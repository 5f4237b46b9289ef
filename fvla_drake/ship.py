"""Ship a trained run as the package's checkpoint (the scenarios' default policy).

    python -m fvla_drake.ship --run runs/forcevla2-30000 \\
        [--eval results/main_table/eval/forcevla2] [--dtype float32|float16] \\
        [--to fvla_drake/checkpoints/forcevla2]

Loads RUN/final through `load_pretrained` (so a malformed checkpoint is refused, never
copied), saves it again with `save_pretrained` (atomic; float16 halves the size and loads back
as float32) and writes `MODEL_CARD.md` beside it: the training command and settings, the
dataset's fingerprint, the parameter count, the file sizes and, with `--eval`, the closed-loop
success table the shipped weights were measured with. The checkpoint must stay within
`MAX_SHIPPED_MB` (the repository's limit). `fvla_drake.scenarios.common.default_policy()` picks
up `fvla_drake/checkpoints/forcevla2` automatically.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from fvla_drake.data.lerobot_v3 import atomic_write_bytes
from fvla_drake.policy_runtime import CHECKPOINTS_DIR

MAX_SHIPPED_MB = 50.0
"""Largest checkpoint committed to the repository, MB (issue 7)."""
DTYPES = ("float32", "float16")


class ShipError(ValueError):
    """The run cannot be shipped (exit code 2): the message names the problem."""


def dir_mb(path: Path) -> float:
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file()) / 1e6


def model_card(run: Path, to: Path, dtype: str, num_parameters: int, eval_dir: Path | None) -> str:
    cfg_path = run / "config.json"
    cfg = json.loads(cfg_path.read_text()) if cfg_path.is_file() else {}
    train = cfg.get("train", {})
    ds = cfg.get("dataset", {})
    lines = [
        f"# {to.name}: shipped checkpoint",
        "",
        f"Variant `{cfg.get('policy', {}).get('variant', train.get('variant', '?'))}`, "
        f"{num_parameters:,} parameters, weights stored as {dtype}.",
        "Built by this repository's own commands from data it generated; nothing was downloaded.",
        "",
        "## Training",
        "",
        "```",
        " ".join(cfg.get("command", ["(run config.json missing)"])),
        "```",
        "",
        f"- steps {train.get('steps')}, batch {train.get('batch_size')}, seed {train.get('seed')}, "
        f"augmentation {train.get('augment')}, device {cfg.get('device')}",
        f"- dataset: {ds.get('episodes')} episodes, {ds.get('frames')} frames, fingerprint "
        f"`{ds.get('fingerprint')}` (`python -m fvla_drake.data.generate` with the README's arguments)",
        f"- versions: {json.dumps(cfg.get('versions', {}))}",
        f"- shipped from `{run.as_posix()}/final` with `python -m fvla_drake.ship`",
        "",
    ]
    if eval_dir is not None:
        summary = json.loads((eval_dir / "summary.json").read_text())
        table = (eval_dir / "table.md").read_text().strip() if (eval_dir / "table.md").is_file() else ""
        lines += ["## Closed-loop evaluation (simulation)", "",
                  f"{summary.get('trials_per_task')} trials per task on held-out seeds from "
                  f"{summary.get('seed_start', 'the evaluation range')} (`{eval_dir.as_posix()}`):", "", table, ""]
        fails: dict[str, int] = {}
        for v in summary.get("per_task", {}).values():
            for k, n in v.get("failures", {}).items():
                fails[k] = fails.get(k, 0) + int(n)
        if fails:
            lines += ["Failures: " + ", ".join(f"{k} {n}" for k, n in sorted(fails.items())), ""]
    return "\n".join(lines) + "\n"


def ship(run: Path, to: Path, dtype: str = "float32", eval_dir: Path | None = None) -> Path:
    import torch

    from fvla_drake.policy import load_pretrained
    from fvla_drake.policy.checkpoint import CheckpointError

    if dtype not in DTYPES:
        raise ShipError(f"--dtype {dtype!r}: one of {', '.join(DTYPES)}")
    final = run / "final"
    if not final.is_dir():
        raise ShipError(f"{run}: no final/ checkpoint (is the training finished? "
                        f"`python -m fvla_drake.train ... --out {run} --resume` continues it)")
    if eval_dir is not None and not (eval_dir / "summary.json").is_file():
        raise ShipError(f"--eval {eval_dir}: no summary.json (run `python -m fvla_drake.eval` first)")
    try:
        policy = load_pretrained(final)
    except CheckpointError as e:
        raise ShipError(f"{final}: {e}") from None
    num_parameters = sum(p.numel() for p in policy.parameters())
    to.parent.mkdir(parents=True, exist_ok=True)
    from fvla_drake.policy_runtime import EXECUTION_FILE, read_execution
    try:
        execution = read_execution(final)        # the calibrated threshold travels with the weights
    except ValueError as e:
        raise ShipError(str(e)) from None
    policy.save_pretrained(to, dtype=torch.float16 if dtype == "float16" else torch.float32)
    if execution:
        atomic_write_bytes(to / EXECUTION_FILE, (final / EXECUTION_FILE).read_bytes())
    size = dir_mb(to)
    if size > MAX_SHIPPED_MB:
        raise ShipError(f"{to}: {size:.1f} MB is over the {MAX_SHIPPED_MB:g} MB limit (try --dtype float16)")
    card = model_card(run, to, dtype, num_parameters, eval_dir)
    if execution:
        card += (f"\nExecution settings (execution.json, chosen by `python -m fvla_drake.calibrate` on held-out "
                 f"development demonstrations): {json.dumps(execution)}.\n")
    card += f"\nSize on disk: {size:.2f} MB.\n"
    atomic_write_bytes(to / "MODEL_CARD.md", card.encode())
    return to


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m fvla_drake.ship", description=__doc__.split("\n")[0])
    p.add_argument("--run", type=Path, required=True, help="a training run directory (holds final/)")
    p.add_argument("--to", type=Path, default=CHECKPOINTS_DIR / "forcevla2",
                   help="where to ship it (default: the package's forcevla2 checkpoint)")
    p.add_argument("--dtype", default="float32", help="float32 (default) or float16")
    p.add_argument("--eval", type=Path, default=None, help="the evaluation of these weights (its summary goes into the card)")
    args = p.parse_args(argv)
    try:
        out = ship(args.run, args.to, args.dtype, args.eval)
    except ShipError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"shipped {args.run / 'final'} -> {out} ({dir_mb(out):.2f} MB, {args.dtype})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
