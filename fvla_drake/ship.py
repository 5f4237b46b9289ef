"""Ship a trained run as the package's checkpoint (the scenarios' default policy).

    python -m fvla_drake.ship --run runs/forcevla2-30000 \\
        [--eval results/main_table/eval/forcevla2] [--execution chosen.json] \\
        [--dtype float32|float16] [--to fvla_drake/checkpoints/forcevla2] [--force]

Loads RUN/final through `load_pretrained` (so a malformed checkpoint is refused, never
copied), saves it again with `save_pretrained` (float16 halves the size and loads back as
float32), writes `execution.json` and `MODEL_CARD.md` beside it (the training command and
settings, the dataset's fingerprint, the parameter count, the file sizes, the execution
settings and how they were chosen and, with `--eval`, the closed-loop success table the
shipped weights were measured with), and moves the whole directory into place at once.

Execution settings. RUN/final/execution.json (from `python -m fvla_drake.calibrate --write`)
travels with the weights; `--execution FILE` adds the settings chosen afterwards (on
development seeds), so neither file is edited by hand. FILE is either a JSON object of
PolicyExecutionConfig fields, e.g. ``{"temporal_ensemble": true}``, or an execution.json
document ``{"execution": {...}, "execution_choice": {field: how it was chosen}, ...}``; its
settings override the run's field by field, its other keys are added, and every setting is
checked (`policy_runtime.check_execution`). Shipping the package's own execution.json as
`--execution` reproduces it byte for byte.

An existing checkpoint at `--to` is replaced only with `--force`. The shipped files are mode
0644 (or the mode of the file each replaces), like the repository's. The checkpoint must stay
within `MAX_SHIPPED_MB` (the repository's limit); a refused ship leaves `--to` as it was.
`fvla_drake.scenarios.common.default_policy()` picks up `fvla_drake/checkpoints/forcevla2`
automatically.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import shutil
import stat
import sys
from pathlib import Path

import torch

from fvla_drake.policy.checkpoint import CheckpointError, publish_directory
from fvla_drake.policy.modeling import load_pretrained
from fvla_drake.policy_runtime import CHECKPOINTS_DIR, EXECUTION_FILE, check_execution, read_execution
from fvla_drake.systems.policy_system import PolicyExecutionConfig
from fvla_drake.utils.atomic import atomic_write_bytes, temporary_path

MAX_SHIPPED_MB = 50.0
"""Largest checkpoint committed to the repository, MB (issue 7)."""
DTYPES = ("float32", "float16")
SHIPPED_MODE = 0o644
"""Mode of a shipped file that replaces none (the repository's files are 0644)."""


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


def read_execution_input(path: Path) -> dict:
    """The `--execution` FILE as an execution.json document ({"execution": {...}, ...}), checked.

    Raises:
        ShipError: naming the file and the problem.
    """
    try:
        doc = json.loads(path.read_text())
    except OSError as e:
        raise ShipError(f"--execution {path}: cannot read ({e})") from None
    except json.JSONDecodeError as e:
        raise ShipError(f"--execution {path}: malformed JSON ({e})") from None
    if not isinstance(doc, dict):
        raise ShipError(f"--execution {path}: expected a JSON object of PolicyExecutionConfig fields "
                        "or an execution.json document {\"execution\": {...}}")
    if "execution" not in doc:
        doc = {"execution": doc}
    try:
        check_execution(doc["execution"], f"--execution {path}")
    except ValueError as e:
        raise ShipError(str(e)) from None
    choice = doc.get("execution_choice", {})
    fields = {f.name for f in dataclasses.fields(PolicyExecutionConfig)}
    if not (isinstance(choice, dict) and set(choice) <= fields and all(isinstance(v, str) for v in choice.values())):
        raise ShipError(f"--execution {path}: 'execution_choice' must map execution settings to how each was "
                        f"chosen (text), got {choice!r}")
    return doc


def merge_execution(run_doc: dict | None, given: dict | None) -> dict | None:
    """RUN/final/execution.json's document with `--execution`'s over it (settings field by field,
    other keys added or replaced); None when neither has one."""
    if run_doc is None and given is None:
        return None
    doc = {k: (dict(v) if isinstance(v, dict) else v) for k, v in (run_doc or {"execution": {}}).items()}
    for k, v in (given or {}).items():
        if k == "execution":
            doc["execution"].update(v)
        else:
            doc[k] = v
    return doc


def execution_card(doc: dict) -> str:
    """The model card's section on execution.json: the settings and how each was chosen."""
    lines = ["## Execution settings", "",
             f"`{EXECUTION_FILE}` (the default of the scenarios, `fvla_drake.eval` and `fvla_drake.traces` "
             f"for these weights): `{json.dumps(doc['execution'])}`.", ""]
    cal = doc.get("calibration")
    if isinstance(cal, dict) and "transition_threshold" in doc["execution"]:
        seeds = cal.get("episode_seeds") or ["?", "?"]
        on_time = cal.get("mean_on_time")
        lines.append(f"- transition_threshold: chosen by `python -m fvla_drake.calibrate` on held-out development "
                     f"demonstrations (`{cal.get('data')}`, {cal.get('episodes')} episodes, seeds {seeds[0]}-{seeds[-1]})"
                     + (f": {100 * on_time:.0f} % of subtask ends on time" if isinstance(on_time, (int, float)) else "")
                     + ".")
    for k, text in doc.get("execution_choice", {}).items():
        lines.append(f"- {k}: {text}")
    return "\n".join(lines).rstrip() + "\n"


def _shipped_modes(stage: Path, to: Path) -> None:
    """Each staged file gets the mode of the file it replaces, else SHIPPED_MODE."""
    for f in stage.iterdir():
        old = to / f.name
        mode = stat.S_IMODE(old.stat().st_mode) if old.is_file() else SHIPPED_MODE
        os.chmod(f, mode)


def ship(run: Path, to: Path, dtype: str = "float32", eval_dir: Path | None = None,
         execution: Path | None = None, force: bool = False) -> Path:
    """Ship RUN/final to `to` (see the module docstring); returns `to`.

    Raises:
        ShipError: the run cannot be shipped, or `to` holds a checkpoint and not `force`.
    """
    if dtype not in DTYPES:
        raise ShipError(f"--dtype {dtype!r}: one of {', '.join(DTYPES)}")
    final = run / "final"
    if not final.is_dir():
        raise ShipError(f"{run}: no final/ checkpoint (is the training finished? "
                        f"`python -m fvla_drake.train ... --out {run} --resume` continues it)")
    if eval_dir is not None and not (eval_dir / "summary.json").is_file():
        raise ShipError(f"--eval {eval_dir}: no summary.json (run `python -m fvla_drake.eval` first)")
    if to.exists() and not to.is_dir():
        raise ShipError(f"--to {to} exists and is not a directory")
    if to.is_dir() and any(to.iterdir()) and not force:
        raise ShipError(f"--to {to} already holds a checkpoint; pass --force to replace it, or choose another --to")
    given = read_execution_input(execution) if execution is not None else None
    try:
        policy = load_pretrained(final)
    except CheckpointError as e:
        raise ShipError(f"{final}: {e}") from None
    try:
        read_execution(final)                    # the calibrated threshold travels with the weights
    except ValueError as e:
        raise ShipError(str(e)) from None
    run_doc = json.loads((final / EXECUTION_FILE).read_text()) if (final / EXECUTION_FILE).is_file() else None
    doc = merge_execution(run_doc, given)
    num_parameters = sum(p.numel() for p in policy.parameters())
    to.parent.mkdir(parents=True, exist_ok=True)
    stage = temporary_path(to)
    try:
        policy.save_pretrained(stage, dtype=torch.float16 if dtype == "float16" else torch.float32)
        if given is None and run_doc is not None:          # as calibrate wrote it
            atomic_write_bytes(stage / EXECUTION_FILE, (final / EXECUTION_FILE).read_bytes())
        elif doc is not None:
            atomic_write_bytes(stage / EXECUTION_FILE, (json.dumps(doc, indent=1) + "\n").encode())
        size = dir_mb(stage)
        if size > MAX_SHIPPED_MB:
            raise ShipError(f"{to}: {size:.1f} MB is over the {MAX_SHIPPED_MB:g} MB limit (try --dtype float16)")
        card = model_card(run, to, dtype, num_parameters, eval_dir)
        if doc is not None:
            card += "\n" + execution_card(doc)
        card += f"\nSize on disk: {size:.2f} MB.\n"
        atomic_write_bytes(stage / "MODEL_CARD.md", card.encode())
        _shipped_modes(stage, to)
        publish_directory(stage, to)
    except BaseException:
        shutil.rmtree(stage, ignore_errors=True)
        raise
    return to


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m fvla_drake.ship", description=__doc__.split("\n")[0])
    p.add_argument("--run", type=Path, required=True, help="a training run directory (holds final/)")
    p.add_argument("--to", type=Path, default=CHECKPOINTS_DIR / "forcevla2",
                   help="where to ship it (default: the package's forcevla2 checkpoint)")
    p.add_argument("--dtype", default="float32", help="float32 (default) or float16")
    p.add_argument("--eval", type=Path, default=None, help="the evaluation of these weights (its summary goes into the card)")
    p.add_argument("--execution", type=Path, default=None,
                   help="execution settings chosen for these weights (JSON: PolicyExecutionConfig fields, or an "
                        "execution.json document with 'execution' and 'execution_choice'); over RUN/final's")
    p.add_argument("--force", action="store_true", help="replace the checkpoint already at --to")
    args = p.parse_args(argv)
    try:
        out = ship(args.run, args.to, args.dtype, args.eval, args.execution, args.force)
    except ShipError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"shipped {args.run / 'final'} -> {out} ({dir_mb(out):.2f} MB, {args.dtype})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
