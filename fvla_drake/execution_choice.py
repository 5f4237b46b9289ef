"""A checkpoint's chunk execution, chosen on development seeds and written into its execution.json.

    # 1. each candidate, evaluated on the development seeds (never the evaluation seeds):
    python -m fvla_drake.eval --policy CKPT --trials 10 --seed-start 2000000 --out DIR/<candidate> \\
        --resume <candidate's flags>                     # (`candidate_flags`; the sweep does this)
    # 2. the choice:
    python -m fvla_drake.execution_choice CKPT --evals DIR [--trials 10] [--write]

The candidates (`EXECUTION_CANDIDATES`, in order) are the two that results/execution_dev found
worth keeping on v1: a new chunk every 5 action steps with its first 5 actions executed (the
default, openpi's LIBERO example) and ACT's temporal ensemble (a chunk every step, each step's
target the exp(-0.1 age)-weighted mean of every stored chunk's prediction for it); replanning
every step or every 10 trailed there. Every method of a table gets the same candidates, the same
development seeds and trials.

The rule (`CHOICE_RULE`): the highest mean success over the tasks; a tie keeps the earlier
candidate (the default). The paired comparison on the same development seeds (trials only one
candidate solved, and the exact sign test) is reported beside it, so a reader sees when the
choice rests on trial noise. `--write` merges the chosen settings into CKPT/execution.json (the
calibrated threshold and its record kept) with an "execution_choice" entry for each setting the
candidates differ in (`CHOSEN_FIELDS`: the temporal ensemble) saying how it was chosen, which `fvla_drake.ship` carries into the model card; `DIR/choice.json` (written
atomically) holds the table. The last line printed is the choice as JSON.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from fvla_drake.policy_runtime import EXECUTION_FILE, check_execution
from fvla_drake.seeds import DEV_SEED_START
from fvla_drake.utils.atomic import atomic_write_bytes
from fvla_drake.utils.significance import p_text, paired_comparison

EXECUTION_CANDIDATES: dict[str, dict] = {
    "replan5": {"replan_every": 5, "temporal_ensemble": False},
    "ensemble": {"replan_every": 5, "temporal_ensemble": True},
}
"""Candidate name -> the PolicyExecutionConfig fields it sets (the default first: it wins ties)."""
CHOICE_RULE = "the highest mean success over the tasks on the development seeds; a tie keeps the default"
CHOSEN_FIELDS = tuple(k for k in dict.fromkeys(k for c in EXECUTION_CANDIDATES.values() for k in c)
                      if len({c.get(k) for c in EXECUTION_CANDIDATES.values()}) > 1)
"""The settings the candidates differ in: what the choice decides (and records how)."""
CHOICE_FILE = "choice.json"


class ExecutionChoiceError(ValueError):
    """The candidates' evaluations cannot be compared (missing, unfinished, wrong seeds or
    settings); the message names the directory and what to run."""


def candidate_flags(name: str) -> list[str]:
    """The `fvla_drake.eval` flags that run candidate `name` (every field given explicitly, so the
    candidate's evaluation does not change when the checkpoint's execution.json does)."""
    if name not in EXECUTION_CANDIDATES:
        raise ExecutionChoiceError(f"unknown execution candidate {name!r}; known: {', '.join(EXECUTION_CANDIDATES)}")
    c = EXECUTION_CANDIDATES[name]
    return ["--replan-every", str(c["replan_every"]),
            "--temporal-ensemble" if c["temporal_ensemble"] else "--no-temporal-ensemble"]


def _read_candidate(folder: Path, name: str, trials: int) -> tuple[dict, list[dict]]:
    summary_path, log, run = folder / "summary.json", folder / "episodes.jsonl", folder / "run.json"
    if not summary_path.is_file() or not log.is_file():
        raise ExecutionChoiceError(f"{folder}: no finished evaluation of candidate {name!r}; run "
                                   f"python -m fvla_drake.eval --policy CKPT --trials {trials} --seed-start "
                                   f"{DEV_SEED_START} --out {folder} --resume {' '.join(candidate_flags(name))}")
    try:
        summary = json.loads(summary_path.read_text())
        episodes = [json.loads(line) for line in log.read_text().splitlines() if line.strip()]
    except json.JSONDecodeError as e:
        raise ExecutionChoiceError(f"{folder}: malformed evaluation files ({e}); rerun its evaluation with --resume") from None
    if summary.get("seed_start") != DEV_SEED_START:
        raise ExecutionChoiceError(f"{folder}: evaluated from seed {summary.get('seed_start')}, not the development "
                                   f"seeds ({DEV_SEED_START}+): an execution is never chosen on evaluation seeds")
    try:
        time_limit = json.loads(run.read_text()).get("time_limit") if run.is_file() else None
    except json.JSONDecodeError:
        time_limit = None
    if time_limit is not None:
        raise ExecutionChoiceError(f"{folder}: evaluated with --time-limit {time_limit} (a smoke test); the choice "
                                   "needs the tasks' own time limits")
    if summary.get("perturb") is not None:
        raise ExecutionChoiceError(f"{folder}: evaluated under perturbation {summary['perturb']!r}; "
                                   "the choice is made on the unperturbed tasks")
    short = {t: v["trials"] for t, v in summary["per_task"].items() if v["trials"] != trials}
    if summary.get("trials_per_task") != trials or short:
        raise ExecutionChoiceError(f"{folder}: {summary.get('trials_per_task')} trials per task "
                                   f"({short or 'as run'}), {trials} asked; finish it with fvla_drake.eval --resume")
    wrong = {k: summary["execution"].get(k) for k, v in EXECUTION_CANDIDATES[name].items()
             if summary["execution"].get(k) != v}
    if wrong:
        raise ExecutionChoiceError(f"{folder}: ran with {wrong}, not candidate {name!r}'s "
                                   f"{EXECUTION_CANDIDATES[name]}")
    return summary, episodes


def choose(evals: Path, trials: int) -> dict:
    """The choice among the candidates evaluated under `evals`/<candidate>/.

    Returns {"chosen", "execution" (the chosen fields), "rule", "trials_per_task",
    "seed_start", "tasks", "candidates": {name: {"average_success_rate", "per_task": {task:
    rate}, "policy"}}, "paired": {name: paired_comparison(chosen, name)["all"] counts}, "text"}.

    Raises:
        ExecutionChoiceError: a candidate's evaluation missing, unfinished or not comparable.
    """
    read = {name: _read_candidate(evals / name, name, trials) for name in EXECUTION_CANDIDATES}
    policies = {s.get("policy") for s, _ in read.values()}
    if len(policies) != 1:
        raise ExecutionChoiceError(f"{evals}: the candidates evaluated different checkpoints {sorted(map(str, policies))}")
    tasks = [sorted(s["per_task"]) for s, _ in read.values()]
    if any(t != tasks[0] for t in tasks):
        raise ExecutionChoiceError(f"{evals}: the candidates ran different tasks {tasks}")
    rates = {name: s["average_success_rate"] for name, (s, _) in read.items()}
    chosen = max(EXECUTION_CANDIDATES, key=lambda n: (rates[n], -list(EXECUTION_CANDIDATES).index(n)))
    paired = {}
    for name, (_, eps) in read.items():
        if name != chosen:
            c = paired_comparison(read[chosen][1], eps)["all"]
            paired[name] = {k: c[k] for k in ("pairs", "a_only", "b_only", "p")}
    first, last = DEV_SEED_START, DEV_SEED_START + trials - 1
    others = "; ".join(f"{n} {100 * rates[n]:.0f} % (+{p['a_only']} −{p['b_only']} trials, sign test p {p_text(p['p'])})"
                       for n, p in paired.items())
    text = (f"chosen on the development seeds {first:,}-{last:,} ({trials} trial{'s' if trials != 1 else ''} per task, "
            f"{evals.as_posix()}): {chosen} {100 * rates[chosen]:.0f} % against {others}; rule: {CHOICE_RULE}")
    return {"chosen": chosen, "execution": dict(EXECUTION_CANDIDATES[chosen]), "rule": CHOICE_RULE,
            "trials_per_task": trials, "seed_start": DEV_SEED_START, "tasks": tasks[0],
            "candidates": {n: {"average_success_rate": rates[n], "policy": s.get("policy"),
                               "per_task": {t: v["success_rate"] for t, v in s["per_task"].items()}}
                           for n, (s, _) in read.items()},
            "paired": paired, "text": text}


def write_choice(checkpoint: Path, result: dict) -> Path:
    """Merge the chosen settings into CHECKPOINT/execution.json (atomically): its other settings
    (the calibrated threshold) and records kept, "execution_choice" saying how each was chosen."""
    path = Path(checkpoint) / EXECUTION_FILE
    doc = {"execution": {}}
    if path.is_file():
        try:
            doc = json.loads(path.read_text())
        except json.JSONDecodeError as e:
            raise ExecutionChoiceError(f"{path}: malformed JSON ({e}); rewrite it with python -m fvla_drake.calibrate "
                                       f"{checkpoint} --write") from None
    doc.setdefault("execution", {}).update(result["execution"])
    check_execution(doc["execution"], str(path))
    choice = doc.setdefault("execution_choice", {})
    for k in CHOSEN_FIELDS:
        choice[k] = result["text"]
    atomic_write_bytes(path, (json.dumps(doc, indent=1) + "\n").encode())
    return path


def is_chosen(checkpoint: Path) -> bool:
    """Whether CHECKPOINT/execution.json records the choice (of every field in `CHOSEN_FIELDS`)."""
    path = Path(checkpoint) / EXECUTION_FILE
    if not path.is_file():
        return False
    try:
        choice = json.loads(path.read_text()).get("execution_choice", {})
    except json.JSONDecodeError:
        return False
    return isinstance(choice, dict) and set(CHOSEN_FIELDS) <= set(choice)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m fvla_drake.execution_choice", description=__doc__.split("\n")[0])
    p.add_argument("checkpoint", type=Path, help="the checkpoint directory whose execution is chosen")
    p.add_argument("--evals", type=Path, required=True,
                   help=f"folder of the candidates' development evaluations: EVALS/<{'|'.join(EXECUTION_CANDIDATES)}>/")
    p.add_argument("--trials", type=int, default=10, help="trials per task each candidate ran (default 10)")
    p.add_argument("--write", action="store_true", help="merge the choice into CHECKPOINT/execution.json")
    args = p.parse_args(argv)
    if not (args.checkpoint / "config.json").is_file():
        p.error(f"{args.checkpoint}: not a checkpoint directory (no config.json)")
    if args.trials < 1:
        p.error(f"--trials must be >= 1, got {args.trials}")
    try:
        result = choose(args.evals, args.trials)
        if args.write:
            result["written"] = write_choice(args.checkpoint, result).as_posix()
    except (ExecutionChoiceError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    atomic_write_bytes(args.evals / CHOICE_FILE, (json.dumps(result, indent=1) + "\n").encode())
    print(result["text"])
    print(json.dumps({k: result[k] for k in ("chosen", "execution", "candidates", "paired")}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
