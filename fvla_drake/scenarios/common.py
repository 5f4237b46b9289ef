"""The command line shared by `python -m fvla_drake.scenarios.<task>`."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from fvla_drake.tasks import TASK_NAMES


def task_perturbations(task_name: str) -> tuple[str, ...]:
    from fvla_drake.tasks import get_task
    return tuple(get_task(task_name).perturbations)


SCRIPTED_POLICIES = ("expert", "expert_position_only")
"""The scripted demonstrators (fvla_drake.tasks.expert): hybrid, and the position-only variant."""
SHIPPED_DEFAULT = "forcevla2"
"""The checkpoint a scenario runs by default once it ships in fvla_drake/checkpoints/."""


def default_policy() -> str:
    """The shipped ForceVLA2 when the package holds it, otherwise the hybrid demonstrator."""
    from fvla_drake.policy_runtime import CHECKPOINTS_DIR
    return SHIPPED_DEFAULT if (CHECKPOINTS_DIR / SHIPPED_DEFAULT).is_dir() else "expert"


def build_parser(task_name: str) -> argparse.ArgumentParser:
    from fvla_drake.tasks import get_task
    task = get_task(task_name)
    p = argparse.ArgumentParser(
        prog=f"python -m fvla_drake.scenarios.{task_name}",
        description=f"Run one trial of {task_name}: '{task.prompt}'. Prints progress, writes a Meshcat "
                    "HTML replay, and ends with one JSON line (the trial's summary).")
    default = default_policy()
    p.add_argument("--policy", default=default,
                   help="'expert' (the scripted hybrid force-position demonstrator), "
                        "'expert_position_only', a shipped checkpoint's name or a checkpoint directory "
                        f"(default: {default})")
    p.add_argument("--seed", type=int, default=0, help="trial seed: object poses and hidden parameters (default 0)")
    p.add_argument("--perturb", default=None,
                   help="opt-in perturbation: " + (", ".join(task.perturbations) or "none for this task"))
    p.add_argument("--html", type=Path, default=None, help="replay path (default out/<task>_seed<seed>.html)")
    p.add_argument("--no-html", action="store_true", help="do not record a replay")
    p.add_argument("--summary", type=Path, default=None, help="also write the JSON summary to this file")
    p.add_argument("--cameras", action="store_true", help="render the three cameras (the expert does not need them)")
    p.add_argument("--quiet", action="store_true", help="no progress line")
    return p


def main(task_name: str, argv: list[str] | None = None) -> int:
    if task_name not in TASK_NAMES:
        print(f"error: unknown task '{task_name}'; known: {', '.join(TASK_NAMES)}", file=sys.stderr)
        return 2
    parser = build_parser(task_name)
    args = parser.parse_args(argv)
    if args.seed < 0:
        parser.error(f"--seed must be >= 0, got {args.seed}")
    if args.perturb is not None and args.perturb not in task_perturbations(task_name):
        parser.error(f"task '{task_name}' has no perturbation '{args.perturb}'; it has: "
                     f"{', '.join(task_perturbations(task_name)) or 'none'}")
    from fvla_drake.tasks import get_task
    from fvla_drake.tasks.runner import run_episode
    task = get_task(task_name)
    policy = args.policy
    if policy not in SCRIPTED_POLICIES:
        from fvla_drake.policy_runtime import load_policy_for_scenarios
        try:
            policy = load_policy_for_scenarios(policy)
        except ValueError as e:
            parser.error(f"--policy {args.policy!r}: {e}")
    html = None if args.no_html else (args.html or Path("out") / f"{task_name}_seed{args.seed}.html")

    interactive = sys.stderr.isatty()
    shown = {"subtask": None}

    def progress(t: float, subtask: int, _msg: str) -> None:
        """A terminal sees one line rewritten at the action rate; a log one line per subtask."""
        if args.quiet or (not interactive and subtask == shown["subtask"]):
            return
        shown["subtask"] = subtask
        name = task.subtasks[subtask].name if subtask < len(task.subtasks) else "done"
        text = f"[{task_name}] t={t:5.1f} s  subtask {min(subtask + 1, len(task.subtasks))}/{len(task.subtasks)} {name:<12}"
        print(f"\r{text}" if interactive else text, end="" if interactive else "\n", file=sys.stderr, flush=True)

    result = run_episode(task_name, args.seed, policy=policy, perturb=args.perturb, cameras=args.cameras,
                         html=html, progress=progress)
    if not args.quiet and interactive:
        print(file=sys.stderr)
    summary = dict(result.summary)
    summary.pop("details", None)
    if result.html is not None:
        print(f"[{task_name}] replay: {result.html}", file=sys.stderr)
    line = json.dumps(summary)
    if args.summary:
        args.summary.parent.mkdir(parents=True, exist_ok=True)
        args.summary.write_text(json.dumps(result.summary, indent=2) + "\n")
    print(line)
    return 0
