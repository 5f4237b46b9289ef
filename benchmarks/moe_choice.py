"""The cross-scale MoE's settings chosen on development data and seeds (issue 20, item 2).

    python benchmarks/moe_choice.py --data data/forcevla2_sim --dev-data data/forcevla2_dev
        [--arms base,no_balance,phase_gate,dense] [--steps 5000] [--trials 4] [--workers 2]
        [--threads 2] [--front-end DIR [--front-end-set KEY=VALUE ...]]
        [--runs runs/moe_choice] [--out results/moe_choice] [--plan]

Each arm is ForceVLA2 with one setting of its MoE changed from the default (sparse top-1 gating,
the Switch load-balancing loss at 0.01, a gate that reads each token alone):

| arm | change | the question |
|---|---|---|
| base | none | the reference |
| no_balance | `moe_aux_loss_weight=0` | the paper has no balance term; ours sends most visual tokens to the other experts |
| phase_gate | `moe_phase_gate=true` | a gate that also sees the sample's phase (wrench, pose, prompt clock) |
| dense | `moe_gating="softmax"` | every expert on every token, weighted |

For each arm, in order and resumably (each piece is skipped when its output is there, and a run
continues with `fvla_drake.train --resume`): train on `--data` (the same steps, batch, seed and
front end for every arm), calibrate the supervisor threshold on `--dev-data`
(`fvla_drake.calibrate --write`), then evaluate `--trials` trials per task on **development
seeds** (from `seeds.DEV_SEED_START`; the evaluation seeds stay untouched for the reported table).
The report (`OUT/table.md`, `OUT/summary.json`) gives each arm's success per task with its 95 %
Wilson interval, its final training loss, and the routing per token group in free space and in
contact (`experiments.routing_table` of its trials): the paper's claim, measured, is that the
force expert's weight on the force and state tokens rises in contact and the visual expert
dominates the visual tokens in free space. Every command run is appended to `OUT/commands.sh`
with its wall time. The last line printed is the JSON summary.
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
from fvla_drake.experiments import ExperimentError, Sweep, _front_end_overrides, routing_table
from fvla_drake.policy.configuration import make_config
from fvla_drake.seeds import DEV_SEED_START
from fvla_drake.utils.significance import interval_text, rate_intervals

ARMS: dict[str, dict] = {
    "base": {},
    "no_balance": {"moe_aux_loss_weight": 0.0},
    "phase_gate": {"moe_phase_gate": True},
    "dense": {"moe_gating": "softmax"},
}
"""Each arm's PolicyConfig overrides of ForceVLA2 (one MoE setting each)."""


def arm_commands(arm: str, args: argparse.Namespace, fe: tuple) -> list[list[str]]:
    """The commands still to run for `arm` (train, calibrate, evaluate), in order."""
    py = sys.executable
    run = args.runs / f"{arm}-{args.steps}"
    final = run / "final"
    out = args.out / "eval" / arm
    cmds = []
    if not final.is_dir():
        cmd = [py, "-m", "fvla_drake.train", "--config", "forcevla2", "--data", str(args.data), "--out", str(run),
               "--steps", str(args.steps), "--no-progress"]
        for key, value in ARMS[arm].items():
            cmd += ["--set", f"{key}={json.dumps(value)}"]
        cmd += Sweep(front_end=args.front_end, front_end_overrides=fe).front_end_flags()   # the sweep's own flags
        if args.threads:
            cmd += ["--threads", str(args.threads)]
        if (run / "checkpoints" / "last").exists():
            cmd.append("--resume")
        cmds.append(cmd)
    if not (final / "execution.json").is_file():
        cmds.append([py, "-m", "fvla_drake.calibrate", str(final), "--data", str(args.dev_data), "--write",
                     "--out", str(run / "calibration.json"), "--no-progress"])
    summary = out / "summary.json"
    done = summary.is_file() and json.loads(summary.read_text()).get("trials_per_task") == args.trials
    if not done:
        cmds.append([py, "-m", "fvla_drake.eval", "--policy", str(final), "--trials", str(args.trials),
                     "--seed-start", str(DEV_SEED_START), "--workers", str(args.workers), "--name", arm,
                     "--out", str(out), "--resume"])
    return cmds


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
                     "final_loss": final_loss(args.runs / f"{arm}-{args.steps}"),
                     "routing_groups": routing.get("groups"), "claim": claim(routing.get("groups"))}
    tasks = [t for t in TASK_COLUMNS if any(t in r["per_task"] for r in rows.values())]
    lines = [f"# MoE settings on development seeds (issue 20, item 2)", "",
             f"ForceVLA2, {args.steps} steps on `{args.data}`, {args.trials} trials per task on development seeds "
             f"from {DEV_SEED_START:,}; front end: {args.front_end or 'the default (trained from scratch)'}. "
             "Made by `benchmarks/moe_choice.py` (commands in `commands.sh`).", "",
             "| arm | change | " + " | ".join(tasks) + " | avg | final loss |",
             "|---|---|" + "---|" * len(tasks) + "---|---|"]
    for arm, r in rows.items():
        cells = [f"{100 * r['per_task'][t]:.0f} [{interval_text(r['ci95']['per_task'].get(t))}]" if t in r["per_task"]
                 else "-" for t in tasks]
        change = ", ".join(f"{k}={v}" for k, v in r["overrides"].items()) or "-"
        loss = f"{r['final_loss']:.4f}" if r["final_loss"] is not None else "-"
        lines.append(f"| {arm} | {change} | " + " | ".join(cells) +
                     f" | {100 * r['average']:.0f} [{interval_text(r['ci95']['average'])}] | {loss} |")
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
               "data": str(args.data), "front_end": str(args.front_end) if args.front_end else None, "arms": rows}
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
    p.add_argument("--threads", type=int, default=None, help="torch threads of a training run")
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
        if args.steps < 1 or args.trials < 1 or args.workers < 1:
            raise ExperimentError("--steps, --trials and --workers must be >= 1")
        for flag, path in (("--data", args.data), ("--dev-data", args.dev_data)):
            if not (path / "meta" / "info.json").is_file():
                raise ExperimentError(f"{flag} {path}: not a dataset (no meta/info.json); make it with "
                                      "python -m fvla_drake.data.generate (README)")
        fe = _front_end_overrides(args.front_end, args.front_end_sets)
        for arm in arms:
            make_config("forcevla2", **{**ARMS[arm], **dict(fe)})
        for arm in arms:
            while True:
                todo = arm_commands(arm, args, fe)
                if not todo:
                    break
                if args.plan:
                    for cmd in todo:
                        print(f"[{arm}] {shlex.join(cmd)}")
                    break
                cmd = todo[0]
                print(f"[{arm}] {shlex.join(cmd)}", flush=True)
                t0 = time.perf_counter()
                rc = subprocess.call(cmd)
                args.out.mkdir(parents=True, exist_ok=True)
                with open(args.out / "commands.sh", "a") as f:
                    f.write(f"# {time.strftime('%Y-%m-%dT%H:%M:%S')}  exit {rc}  {time.perf_counter() - t0:.0f} s\n"
                            f"{shlex.join(cmd)}\n")
                if rc != 0:
                    raise ExperimentError(f"[{arm}] exit {rc}: {shlex.join(cmd)} (rerun to resume)")
        if args.plan:
            return 0
    except (ExperimentError, ValueError, TypeError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    summary = report(args, arms)
    print((args.out / "table.md").read_text())
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
