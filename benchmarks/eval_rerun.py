"""Rerun a committed evaluation on this machine and compare it trial by trial (issue 25 item 10).

    python benchmarks/eval_rerun.py results/expert_eval_seeds/v2/hybrid --out results/cross_cpu/hybrid_amd \
        [--workers 2] [--code DIR]

Reads the committed folder's `run.json` (policy, tasks, trials, first seed, perturbation, execution
settings), runs `python -m fvla_drake.eval` with exactly those arguments into `--out` (resumable:
an interrupted rerun continues with `--resume`), then compares each trial's summary in the two
`episodes.jsonl` files, matched by (task, seed): every field except the wall-clock ones
(`WALL_FIELDS`) that both sides have. A trial is *identical* when every compared field is equal
as written (floats as eval rounds them, 3 decimals for forces); where both carry the F/T log's
digest (`force_log_sha256`, written by eval since 2026-12-24) the report also counts the trials
whose sensed wrench is the same to the bit; otherwise the report names the fields that differ and
the largest difference of each numeric one, and whether the outcome (success, failure class)
agrees. `--code DIR` runs another checkout's fvla_drake (e.g. a `git worktree` at the commit
that wrote the committed folder), so a difference of code can be told from one of the CPU;
`--tasks` reruns a subset of the reference's tasks.

Prints a summary, then one JSON object on the last line with this machine's CPU name (lscpu),
the committed folder's CPU where its commands.sh names one, and the counts. Writes the same
object to `OUT/comparison.json`.
"""

from __future__ import annotations

import argparse
import json
import re
import subprocess
import sys
from pathlib import Path

from common import REPO, cpu_name, env_for

WALL_FIELDS = frozenset({"wall_time_s"})
"""Summary fields that measure the machine, not the trial."""
DIGEST_FIELD = "force_log_sha256"
"""The trial's F/T-log digest (`fvla_drake.eval.force_log_digest`): equal only when bit-identical.
References written before it existed lack it: only the fields both sides have are compared."""


def eval_command(run: dict, ref: Path, out: Path, workers: int) -> list[str]:
    """The `fvla_drake.eval` command that reproduces `run` (a committed run.json)."""
    policy = run["policy"]
    if policy != "expert" and not Path(policy).exists() and (ref / policy).exists():
        policy = str(ref / policy)
    cmd = [sys.executable, "-m", "fvla_drake.eval", "--policy", str(policy), "--tasks", ",".join(run["tasks"]),
           "--trials", str(run["trials"]), "--seed-start", str(run["seed_start"]), "--workers", str(workers),
           "--out", str(out)]
    if run.get("perturb"):
        cmd += ["--perturb", run["perturb"]]
    if run.get("time_limit") is not None:
        cmd += ["--time-limit", str(run["time_limit"])]
    ex = run.get("execution") or {}
    if "replan_every" in ex:
        cmd += ["--replan-every", str(ex["replan_every"])]
    if "temporal_ensemble" in ex:
        cmd += ["--temporal-ensemble" if ex["temporal_ensemble"] else "--no-temporal-ensemble"]
    if ex.get("transition_every_step") is False:
        cmd += ["--transition-at-replan-only"]
    if "transition_threshold" in ex:
        cmd += ["--transition-threshold", str(ex["transition_threshold"])]
    if ex.get("replan_on_prompt_change") is False:
        cmd += ["--no-replan-on-prompt-change"]
    return cmd


def read_trials(path: Path) -> dict[tuple[str, int], dict]:
    trials = {}
    for line in path.read_text().splitlines():
        if line.strip():
            row = json.loads(line)
            trials[(row["task"], int(row["seed"]))] = row
    return trials


def flatten(row: dict, prefix: str = "") -> dict[str, object]:
    out = {}
    for key, val in row.items():
        if key in WALL_FIELDS:
            continue
        if isinstance(val, dict):
            out |= flatten(val, f"{prefix}{key}.")
        else:
            out[f"{prefix}{key}"] = val
    return out


def compare(ref: dict[tuple[str, int], dict], new: dict[tuple[str, int], dict]) -> dict:
    """Trial-by-trial comparison of two evaluations' summaries (see the module docstring)."""
    missing = sorted(set(ref) - set(new))
    extra = sorted(set(new) - set(ref))
    identical, differing, outcome_same = 0, [], 0
    field_max: dict[str, float] = {}
    one_sided: set[str] = set()
    bit_identical = bit_compared = 0
    for key in sorted(set(ref) & set(new)):
        a, b = flatten(ref[key]), flatten(new[key])
        one_sided |= set(a) ^ set(b)           # e.g. a digest an older reference does not carry
        diff = sorted(k for k in set(a) & set(b) if a[k] != b[k])
        if DIGEST_FIELD in a and DIGEST_FIELD in b:
            bit_compared += 1
            bit_identical += a[DIGEST_FIELD] == b[DIGEST_FIELD]
        same_outcome = (a.get("success"), a.get("failure")) == (b.get("success"), b.get("failure"))
        outcome_same += same_outcome
        if not diff:
            identical += 1
            continue
        differing.append({"task": key[0], "seed": key[1], "fields": diff, "same_outcome": same_outcome})
        for k in diff:
            x, y = a.get(k), b.get(k)
            if isinstance(x, (int, float)) and isinstance(y, (int, float)) and not isinstance(x, bool):
                field_max[k] = max(field_max.get(k, 0.0), abs(float(x) - float(y)))
    return {"compared": len(set(ref) & set(new)), "identical": identical, "differing": len(differing),
            "same_outcome": outcome_same, "force_log_compared": bit_compared, "force_log_identical": bit_identical,
            "fields_in_one_only": sorted(one_sided), "missing_in_rerun": [list(k) for k in missing],
            "extra_in_rerun": [list(k) for k in extra], "max_abs_difference": field_max,
            "differing_trials": differing}


CPU_NAME = re.compile(r"(Intel\(R\)[^,;]*|AMD EPYC[^,;]*)")
"""A CPU's model name as the project's commands.sh files write it."""


def committed_cpu(ref: Path) -> str | None:
    """The CPU that made the committed folder: the `cpu` of its comparison.json where it is itself
    a rerun, else the first CPU name its commands.sh (or its parent's) writes, if any."""
    comparison = ref / "comparison.json"
    if comparison.is_file():
        return json.loads(comparison.read_text()).get("cpu")
    for path in (ref / "commands.sh", ref.parent / "commands.sh"):
        if path.is_file():
            found = CPU_NAME.search(path.read_text())
            if found:
                return found.group(1).strip()
    return None


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("reference", type=Path, help="a committed evaluation folder (run.json, episodes.jsonl)")
    ap.add_argument("--out", type=Path, required=True, help="where the rerun writes its evaluation")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--code", type=Path, default=None, help="another checkout's fvla_drake to run (default: this one)")
    ap.add_argument("--tasks", default=None, help="rerun and compare only these of the reference's tasks (comma-separated)")
    args = ap.parse_args(argv)

    ref = args.reference
    for name in ("run.json", "episodes.jsonl"):
        if not (ref / name).is_file():
            ap.error(f"{ref} has no {name}: pass a folder written by `python -m fvla_drake.eval`")
    if args.code is not None and not (args.code / "fvla_drake" / "eval.py").is_file():
        ap.error(f"--code {args.code}: no fvla_drake/eval.py there; pass a checkout (git worktree add DIR COMMIT)")
    run = json.loads((ref / "run.json").read_text())
    if args.tasks:
        chosen = [t for t in args.tasks.split(",") if t]
        unknown = sorted(set(chosen) - set(run["tasks"]))
        if unknown:
            ap.error(f"--tasks: {', '.join(unknown)} not in the reference's tasks ({', '.join(run['tasks'])})")
        run = {**run, "tasks": chosen}
    code = (args.code or REPO).resolve()
    cmd = eval_command(run, ref.resolve(), args.out.resolve(), args.workers)
    if (args.out / "episodes.jsonl").is_file():
        cmd.append("--resume")
    print("rerun:", " ".join(cmd[1:]), flush=True)
    # run in `code` itself: `python -m` puts the working directory first on sys.path
    proc = subprocess.run(cmd, cwd=code, env=env_for(code))
    if proc.returncode != 0:
        raise SystemExit(f"the rerun failed (exit {proc.returncode}); run the same command again to resume it")

    reference = {k: v for k, v in read_trials(ref / "episodes.jsonl").items() if k[0] in run["tasks"]}
    result = compare(reference, read_trials(args.out / "episodes.jsonl"))
    result = {"cpu": cpu_name(), "reference": str(ref), "reference_cpu": committed_cpu(ref),
              "code": str(code), **result}
    print(f"{result['compared']} trials compared: {result['identical']} identical in every field, "
          f"{result['differing']} differ ({result['same_outcome']} with the same outcome)")
    if result["force_log_compared"]:
        print(f"  F/T logs bit-identical in {result['force_log_identical']} of {result['force_log_compared']}")
    if result["fields_in_one_only"]:
        print(f"  not compared (on one side only): {', '.join(result['fields_in_one_only'])}")
    for k, v in sorted(result["max_abs_difference"].items()):
        print(f"  {k}: largest difference {v:.6g}")
    (args.out / "comparison.json").write_text(json.dumps(result, indent=1) + "\n")
    print(json.dumps(result))
    return result


if __name__ == "__main__":
    main()
