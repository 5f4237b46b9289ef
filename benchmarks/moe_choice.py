"""The cross-scale MoE's settings chosen on development data and seeds (issue 20, item 2).

    python benchmarks/moe_choice.py --data data/forcevla2_sim --dev-data data/forcevla2_dev
        [--arms base,no_balance,phase_gate,dense,dense_no_balance] [--steps 5000] [--trials 4]
        [--workers 2] [--parallel-trainings 2] [--threads N] [--front-end DIR [--front-end-set KEY=VALUE ...]]
        [--runs runs/moe_choice] [--out results/moe_choice] [--plan]

Each arm is ForceVLA2 with one setting of its MoE changed from `base`, the settings before this
choice (sparse top-1 gating, the Switch load-balancing loss at 0.01, a gate that reads each token
alone); every arm passes all three settings explicitly. The choice made with it (2026-12-24:
`no_balance`, now PolicyConfig's default) is in results/moe_choice and docs/policy.md.

| arm | change | the question |
|---|---|---|
| base | none (`moe_gating="topk"`, `moe_aux_loss_weight=0.01`, `moe_phase_gate=false`) | the reference |
| no_balance | `moe_aux_loss_weight=0` | the paper has no balance term; ours sends most visual tokens to the other experts |
| phase_gate | `moe_phase_gate=true` | a gate that also sees the sample's phase (wrench, pose, prompt clock) |
| dense | `moe_gating="softmax"` | every expert on every token, weighted |
| dense_no_balance | `moe_gating="softmax"`, `moe_aux_loss_weight=0` | dense gating without the balance term |

Resumably (each piece is skipped when its output is there, and a run continues with
`fvla_drake.train --resume`): first every arm's training on `--data` (the same steps, batch, seed
and front end for every arm), `--parallel-trainings` of them at once (each with `--threads`, by
default the 2 cores shared out); then for each arm: calibrate the supervisor threshold on `--dev-data`
(`fvla_drake.calibrate --write`), score its development loss there (`fvla_drake.dev_loss`, every
arm on the same per-frame noise: paired), evaluate `--trials` trials per task on **development
seeds** (from `seeds.DEV_SEED_START`; the evaluation seeds stay untouched for the reported table),
and keep its final weights in float16 (`OUT/checkpoints/ARM-STEPS`, `fvla_drake.ship --dtype
float16`, a few MB: committed, so the choice can be rechecked without retraining).

The report (`OUT/table.md`, `OUT/summary.json`) gives each arm's development flow and transition
loss, its success per task with its 95 % Wilson interval, its final training loss, and the routing
per token group in free space and in contact (`experiments.routing_table` of its trials): the
paper's claim, measured, is that the force expert's weight on the force and state tokens rises in
contact and the visual expert dominates the visual tokens in free space. The rule (`CHOICE_RULE`):
the arm with the lowest development flow loss (the trained quantity, paired, far less noisy than
20 trials a task, whose intervals overlap at this budget); the success rates are reported beside it
as the closed-loop check. Every command run is appended to `OUT/commands.sh` with its wall time.
The last line printed is the JSON summary.
"""

from __future__ import annotations

import argparse
import csv
import json
import shlex
import subprocess
import sys
import time
from pathlib import Path

from fvla_drake.eval import TASK_COLUMNS
from fvla_drake.experiments import (CORES, ExperimentError, Sweep, _front_end_overrides, append_command_log,
                                    keep_float16, routing_table, run_parallel, training_threads)
from fvla_drake.policy.configuration import make_config
from fvla_drake.seeds import DEV_SEED_START
from fvla_drake.utils.significance import interval_text, rate_intervals

_BEFORE = {"moe_gating": "topk", "moe_aux_loss_weight": 0.01, "moe_phase_gate": False}
"""The MoE's settings before this choice (the `base` arm); each arm gives all three explicitly,
so an arm's run is the same whatever PolicyConfig's defaults are now."""
ARMS: dict[str, dict] = {
    "base": dict(_BEFORE),
    "no_balance": {**_BEFORE, "moe_aux_loss_weight": 0.0},
    "phase_gate": {**_BEFORE, "moe_phase_gate": True},
    "dense": {**_BEFORE, "moe_gating": "softmax"},
    "dense_no_balance": {**_BEFORE, "moe_gating": "softmax", "moe_aux_loss_weight": 0.0},
}
"""Each arm's PolicyConfig settings of the MoE (one changed from `base`, or two)."""
CHOICE_RULE = "lowest development flow loss (task mean, fvla_drake.dev_loss, paired noise)"


def run_dir(arm: str, args: argparse.Namespace) -> Path:
    return args.runs / f"{arm}-{args.steps}"


def train_command(arm: str, args: argparse.Namespace, fe: tuple) -> list[str] | None:
    """`arm`'s training command, or None when its run is finished."""
    run = run_dir(arm, args)
    if (run / "final").is_dir():
        return None
    cmd = [sys.executable, "-m", "fvla_drake.train", "--config", "forcevla2", "--data", str(args.data),
           "--out", str(run), "--steps", str(args.steps), "--no-progress"]
    for key, value in ARMS[arm].items():
        cmd += ["--set", f"{key}={json.dumps(value)}"]
    cmd += Sweep(front_end=args.front_end, front_end_overrides=fe).front_end_flags()   # the sweep's own flags
    threads = training_threads(args.threads, args.parallel_trainings)
    if threads:
        cmd += ["--threads", str(threads)]
    if (run / "checkpoints" / "last").exists():
        cmd.append("--resume")
    return cmd


def dev_loss_path(arm: str, args: argparse.Namespace) -> Path:
    return args.out / "dev_loss" / f"{arm}.json"


def kept_dir(arm: str, args: argparse.Namespace) -> Path:
    """OUT/checkpoints/ARM-STEPS: the arm's final weights in float16 (committed)."""
    return args.out / "checkpoints" / run_dir(arm, args).name


def arm_commands(arm: str, args: argparse.Namespace, fe: tuple) -> list[list[str]]:
    """The commands still to run for `arm` (train, calibrate, score, evaluate), in order."""
    py = sys.executable
    final = run_dir(arm, args) / "final"
    out = args.out / "eval" / arm
    cmds = []
    train = train_command(arm, args, fe)
    if train is not None:
        cmds.append(train)
    if not (final / "execution.json").is_file():
        cmds.append([py, "-m", "fvla_drake.calibrate", str(final), "--data", str(args.dev_data), "--write",
                     "--out", str(run_dir(arm, args) / "calibration.json"), "--no-progress"])
    if not dev_loss_path(arm, args).is_file():
        cmds.append([py, "-m", "fvla_drake.dev_loss", str(final), "--data", str(args.dev_data),
                     "--out", str(dev_loss_path(arm, args)), "--no-progress"])
    summary = out / "summary.json"
    done = summary.is_file() and json.loads(summary.read_text()).get("trials_per_task") == args.trials
    if not done:
        cmds.append([py, "-m", "fvla_drake.eval", "--policy", str(final), "--trials", str(args.trials),
                     "--seed-start", str(DEV_SEED_START), "--workers", str(args.workers), "--name", arm,
                     "--out", str(out), "--resume"])
    return cmds


def keep_weights(arm: str, args: argparse.Namespace) -> Path | None:
    """The arm's float16 copy, written or refreshed once its run is finished (`experiments.keep_float16`)."""
    return keep_float16(run_dir(arm, args), kept_dir(arm, args))


def log_command(args: argparse.Namespace, cmd: list[str], rc: int, seconds: float) -> None:
    append_command_log(args.out / "commands.sh", cmd, rc, seconds)


def run_trainings(arms: list[str], args: argparse.Namespace, fe: tuple) -> None:
    """Every unfinished arm's training, `args.parallel_trainings` at a time (each resumable)."""
    jobs = [(arm, cmd) for arm in arms if (cmd := train_command(arm, args, fe)) is not None]
    failed = run_parallel(jobs, args.parallel_trainings, lambda _arm, cmd, rc, s: log_command(args, cmd, rc, s))
    if failed:
        raise ExperimentError("; ".join(failed) + " (rerun to resume)")


def final_loss(run: Path) -> float | None:
    """The last logged training loss of a run (its loss.csv), or None."""
    path = run / "loss.csv"
    if not path.is_file():
        return None
    rows = list(csv.DictReader(path.open()))
    return float(rows[-1]["loss"]) if rows else None


def claim(groups: dict | None) -> dict:
    """The paper's routing claim on one arm's per-group gates: the force expert's weight on the
    force and state tokens in contact minus in free space (> 0: rises), and whether the visual
    expert has the largest weight on the visual tokens in free space."""
    if not groups:
        return {}
    out = {}
    for grp in ("force", "state"):
        g = groups.get(grp) or {}
        if g.get("force_contact") is not None and g.get("force_free") is not None:
            out[f"force_expert_on_{grp}_tokens_contact_minus_free"] = round(g["force_contact"] - g["force_free"], 4)
    v = groups.get("visual") or {}
    free = {e: v.get(f"{e}_free") for e in ("visual", "state", "force")}
    if all(x is not None for x in free.values()):
        out["visual_expert_dominates_visual_tokens_in_free_space"] = max(free, key=free.get) == "visual"
    return out


def dev_losses(arm: str, args: argparse.Namespace) -> dict:
    """The arm's development flow and transition loss (task means), None where not scored."""
    path = dev_loss_path(arm, args)
    if not path.is_file():
        return {"dev_flow_loss": None, "dev_transition_loss": None}
    row = next(iter(json.loads(path.read_text())["checkpoints"].values()))
    return {"dev_flow_loss": row["flow_loss"], "dev_transition_loss": row.get("transition_loss")}


def choose(rows: dict) -> str | None:
    """The arm CHOICE_RULE picks (None when no arm has been scored)."""
    scored = {arm: r["dev_flow_loss"] for arm, r in rows.items() if r.get("dev_flow_loss") is not None}
    return min(scored, key=scored.get) if scored else None


def report(args: argparse.Namespace, arms: list[str]) -> dict:
    rows = {}
    for arm in arms:
        out = args.out / "eval" / arm
        summary_path = out / "summary.json"
        if not summary_path.is_file():
            continue
        s = json.loads(summary_path.read_text())
        routing = routing_table(out / "episodes.jsonl").get("all", {})
        rows[arm] = {"overrides": ARMS[arm], "per_task": {t: v["success_rate"] for t, v in s["per_task"].items()},
                     "average": s["average_success_rate"], "ci95": rate_intervals(s),
                     "trials_per_task": s.get("trials_per_task"),
                     "final_loss": final_loss(run_dir(arm, args)), **dev_losses(arm, args),
                     "routing_groups": routing.get("groups"), "claim": claim(routing.get("groups"))}
    tasks = [t for t in TASK_COLUMNS if any(t in r["per_task"] for r in rows.values())]
    lines = [f"# MoE settings on development seeds (issue 20, item 2)", "",
             f"ForceVLA2, {args.steps} steps on `{args.data}`, {args.trials} trials per task on development seeds "
             f"from {DEV_SEED_START:,}; front end: {args.front_end or 'the default (trained from scratch)'}. "
             "Made by `benchmarks/moe_choice.py` (commands in `commands.sh`).", "",
             "| arm | change | dev flow loss | dev transition loss | " + " | ".join(tasks) + " | avg | final loss |",
             "|---|---|---|---|" + "---|" * len(tasks) + "---|---|"]
    chosen = choose(rows)
    for arm, r in rows.items():
        cells = [f"{100 * r['per_task'][t]:.0f} [{interval_text(r['ci95']['per_task'].get(t))}]" if t in r["per_task"]
                 else "-" for t in tasks]
        change = ", ".join(f"{k}={v}" for k, v in r["overrides"].items() if _BEFORE.get(k) != v) or "-"
        loss = f"{r['final_loss']:.4f}" if r["final_loss"] is not None else "-"
        dev = " | ".join(f"{r[k]:.4f}" if r.get(k) is not None else "-" for k in ("dev_flow_loss", "dev_transition_loss"))
        name = f"**{arm}** (chosen)" if arm == chosen else arm
        lines.append(f"| {name} | {change} | {dev} | " + " | ".join(cells) +
                     f" | {100 * r['average']:.0f} [{interval_text(r['ci95']['average'])}] | {loss} |")
    lines += ["", f"Chosen by the rule ({CHOICE_RULE}): {chosen or 'none yet (no arm scored)'}."]
    lines += ["", "Routing per token group (mean weight of each expert, free space / in contact):", "",
              "| arm | token group | visual expert | state expert | force expert |", "|---|---|---|---|---|"]
    for arm, r in rows.items():
        for grp, g in (r["routing_groups"] or {}).items():
            def pair(e):
                a, b = g.get(f"{e}_free"), g.get(f"{e}_contact")
                return f"{a:.3f} / {b:.3f}" if a is not None and b is not None else "-"
            lines.append(f"| {arm} | {grp} | {pair('visual')} | {pair('state')} | {pair('force')} |")
    lines += ["", "The paper's claim per arm: " + "; ".join(f"{arm}: {json.dumps(r['claim'])}" for arm, r in rows.items())]
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "table.md").write_text("\n".join(lines) + "\n")
    summary = {"steps": args.steps, "trials_per_task": args.trials, "seed_start": DEV_SEED_START,
               "data": str(args.data), "front_end": str(args.front_end) if args.front_end else None,
               "rule": CHOICE_RULE, "chosen": chosen, "arms": rows}
    (args.out / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    return summary


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", type=Path, required=True, help="the training set")
    p.add_argument("--dev-data", type=Path, required=True, help="development demonstrations (threshold calibration)")
    p.add_argument("--arms", default=",".join(ARMS), help=f"comma-separated, of {', '.join(ARMS)}")
    p.add_argument("--steps", type=int, default=5000)
    p.add_argument("--trials", type=int, default=4, help="trials per task on development seeds")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--parallel-trainings", type=int, default=1, metavar="N",
                   help="arms trained at once (default 1)")
    p.add_argument("--threads", type=int, default=None,
                   help=f"torch threads of a training run (default: torch's, or the {CORES} cores shared among parallel trainings)")
    p.add_argument("--front-end", type=Path, default=None, metavar="DIR")
    p.add_argument("--front-end-set", dest="front_end_sets", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--runs", type=Path, default=Path("runs/moe_choice"))
    p.add_argument("--out", type=Path, default=Path("results/moe_choice"))
    p.add_argument("--plan", action="store_true", help="print the commands still to run, run nothing")
    args = p.parse_args(argv)
    try:
        arms = [a.strip() for a in args.arms.split(",") if a.strip()]
        bad = [a for a in arms if a not in ARMS]
        if bad or not arms:
            raise ExperimentError(f"--arms: unknown {', '.join(bad) or '(none given)'}; known: {', '.join(ARMS)}")
        if args.steps < 1 or args.trials < 1 or args.workers < 1 or args.parallel_trainings < 1:
            raise ExperimentError("--steps, --trials, --workers and --parallel-trainings must be >= 1")
        for flag, path in (("--data", args.data), ("--dev-data", args.dev_data)):
            if not (path / "meta" / "info.json").is_file():
                raise ExperimentError(f"{flag} {path}: not a dataset (no meta/info.json); make it with "
                                      "python -m fvla_drake.data.generate (README)")
        fe = _front_end_overrides(args.front_end, args.front_end_sets)
        for arm in arms:
            make_config("forcevla2", **{**ARMS[arm], **dict(fe)})
        if args.plan:
            for arm in arms:
                for cmd in arm_commands(arm, args, fe):
                    print(f"[{arm}] {shlex.join(cmd)}")
            return 0
        run_trainings(arms, args, fe)
        for arm in arms:
            while todo := arm_commands(arm, args, fe):
                cmd = todo[0]
                print(f"[{arm}] {shlex.join(cmd)}", flush=True)
                t0 = time.perf_counter()
                rc = subprocess.call(cmd)
                log_command(args, cmd, rc, time.perf_counter() - t0)
                if rc != 0:
                    raise ExperimentError(f"[{arm}] exit {rc}: {shlex.join(cmd)} (rerun to resume)")
            keep_weights(arm, args)
    except (ExperimentError, ValueError, TypeError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    summary = report(args, arms)
    print((args.out / "table.md").read_text())
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
