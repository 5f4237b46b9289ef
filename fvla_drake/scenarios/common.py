"""The command line shared by `python -m fvla_drake.scenarios.<task>`."""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from fvla_drake.config import RATES
from fvla_drake.tasks import TASK_NAMES
from fvla_drake.seeds import SCENARIO_DEFAULT_SEED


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
                    "HTML replay, and ends with one JSON line (the trial's summary).",
        epilog=f"example: fvla-scenario {task_name} --seed 3 --policy expert   (the same as "
               f"python -m fvla_drake.scenarios.{task_name} --seed 3 --policy expert)")
    default = default_policy()
    p.add_argument("--policy", default=default,
                   help="'expert' (the scripted hybrid force-position demonstrator), "
                        "'expert_position_only', a shipped checkpoint's name or a checkpoint directory "
                        f"(default: {default})")
    p.add_argument("--seed", type=int, default=SCENARIO_DEFAULT_SEED,
                   help="trial seed: object poses and hidden parameters (default "
                        f"{SCENARIO_DEFAULT_SEED}, the first evaluation scene: never a training scene)")
    p.add_argument("--perturb", default=None,
                   help="opt-in perturbation: " + (", ".join(task.perturbations) or "none for this task"))
    p.add_argument("--html", type=Path, default=None, help="replay path (default out/<task>_seed<seed>.html)")
    p.add_argument("--no-html", action="store_true", help="do not record a replay")
    p.add_argument("--summary", type=Path, default=None, help="also write the JSON summary to this file")
    p.add_argument("--video", type=Path, default=None, metavar="PATH",
                   help="also write an mp4 of what the policy saw: the camera views side by side, the measured "
                        "and commanded contact force over time, the subtask and its force prompt")
    p.add_argument("--station-config", type=Path, default=None, metavar="YAML",
                   help="station scenario overrides (fvla_drake.config.StationConfig fields, e.g. "
                        "'controller: {kp_null: 5.0}'); the trial still sets its start posture, gripper "
                        "opening, cameras and sensor seed")
    p.add_argument("--cameras", action="store_true", help="render the three cameras (the expert does not need them)")
    p.add_argument("--quiet", action="store_true", help="no progress line")
    return p


def unwritable_reason(path: Path) -> str | None:
    """Why a file could not be written at `path`, as far as can be told before writing (None: it
    can). Missing parent folders are fine (they are created); the nearest existing one must be a
    writable folder."""
    if path.is_dir():
        return "it is a directory"
    folder = path.absolute().parent
    while not folder.exists() and not folder.is_symlink() and folder != folder.parent:
        folder = folder.parent
    if not folder.is_dir():
        return f"{folder} is not a directory"
    if not os.access(folder, os.W_OK | os.X_OK):
        return f"the folder {folder} is not writable"
    return None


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
    html = None if args.no_html else (args.html or Path("out") / f"{task_name}_seed{args.seed}.html")
    # Before the trial: a path that cannot be written would otherwise lose it at the end.
    outputs = (("--html", html), ("--summary", args.summary), ("--video", args.video))
    for flag, path in outputs:
        reason = unwritable_reason(path) if path is not None else None
        if reason is not None:
            parser.error(f"{flag} {path}: cannot write there: {reason}")
    named = [(flag, path.absolute()) for flag, path in outputs if path is not None]
    for i, (flag_a, a) in enumerate(named):
        for flag_b, b in named[i + 1:]:
            if a == b:
                parser.error(f"{flag_a} and {flag_b} name the same file {a}")
    station_config = None
    if args.station_config is not None:
        from fvla_drake.config import ConfigError, load_station_config
        try:
            station_config = load_station_config(args.station_config)
        except ConfigError as e:
            parser.error(f"--station-config: {e}")

    from fvla_drake.tasks import get_task
    from fvla_drake.tasks.runner import make_episode_sim, simulate_episode
    from fvla_drake.utils.atomic import atomic_write_text
    task = get_task(task_name)
    policy = args.policy
    if policy not in SCRIPTED_POLICIES:
        from fvla_drake.policy_runtime import load_policy_for_scenarios
        try:
            policy = load_policy_for_scenarios(policy)
        except ValueError as e:
            parser.error(f"--policy {args.policy!r}: {e}")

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

    try:
        sim = make_episode_sim(task_name, args.seed, policy=policy, perturb=args.perturb, cameras=args.cameras,
                               html=html, station_config=station_config, record=args.video is not None)
    except ValueError as e:
        if station_config is None:
            raise
        parser.error(f"--station-config {args.station_config}: {e}")      # a station that does not build
    result = simulate_episode(sim, progress=progress, write_html=False)
    if not args.quiet and interactive:
        print(file=sys.stderr)
    summary = dict(result.summary)
    summary.pop("details", None)
    # The summary is printed whatever happens to the files; a file that fails is an error line.
    errors = []
    if html is not None:
        try:
            print(f"[{task_name}] replay: {sim.write_html()}", file=sys.stderr)
        except OSError as e:
            errors.append(f"could not write the replay --html {html}: {e.strerror or e}")
    if args.video is not None:
        from fvla_drake.trial_video import write_trial_video
        try:
            path = write_trial_video(args.video, result.frames, sim.station.camera_names,
                                     [st.name for st in task.subtasks], fps=RATES.frame_hz)
            print(f"[{task_name}] video: {path}", file=sys.stderr)
        except OSError as e:
            errors.append(f"could not write the video --video {args.video}: {e.strerror or e}")
    if args.summary:
        try:
            atomic_write_text(args.summary, json.dumps(result.summary, indent=2) + "\n")
        except OSError as e:
            errors.append(f"could not write the summary --summary {args.summary}: {e.strerror or e}")
    for error in errors:
        print(f"[{task_name}] error: {error}", file=sys.stderr)
    print(json.dumps(summary), flush=True)
    return 1 if errors else 0


def scenario_cli(argv: list[str] | None = None) -> int:
    """`fvla-scenario TASK [options]`: the console entry point for `python -m fvla_drake.scenarios.TASK`."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(f"usage: fvla-scenario TASK [options]\n\nRun one trial of a task (TASK: {', '.join(TASK_NAMES)}) "
              "and write its Meshcat HTML replay; `fvla-scenario TASK --help` lists the options.\n\n"
              "example: fvla-scenario assemble_gears --seed 3 --policy expert", file=sys.stdout)
        return 0 if argv else 2
    return main(argv[0], argv[1:])

