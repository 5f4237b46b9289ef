"""Loading a trained policy for the scenarios and the evaluation: checkpoint -> PolicySystem."""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from fvla_drake.systems.policy_system import PolicyExecutionConfig, PolicySystem

CHECKPOINTS_DIR = Path(__file__).resolve().parent / "checkpoints"
"""Checkpoints shipped with the package, selectable by name (e.g. `--policy forcevla2`)."""


@dataclass
class LoadedPolicy:
    """A checkpoint loaded once, from which one PolicySystem per trial is made."""

    name: str
    path: Path
    policy: object
    execution: PolicyExecutionConfig = field(default_factory=PolicyExecutionConfig)

    @property
    def variant(self) -> str:
        return self.policy.config.variant

    def cameras(self, task: str) -> list:
        """The cameras this policy was trained with for `task`: its config's record of the
        dataset's `fvla_cameras`, or benchmark v1's cameras for a checkpoint without one."""
        from fvla_drake.config import cameras_from_dicts, v1_cameras
        record = getattr(self.policy.config, "cameras", None)
        if record is None:
            return v1_cameras()
        if task not in record:
            raise ValueError(f"checkpoint {self.path}: its camera record has no task '{task}' "
                             f"(recorded: {', '.join(sorted(record))})")
        return cameras_from_dicts(record[task], f"checkpoint {self.path}, cameras of '{task}'")

    def make_system(self, task, station) -> PolicySystem:
        pose0 = station.model.ee_pose(np.asarray(station.config.initial_q))
        return PolicySystem(self.policy, task.prompt, pose0, station.config.initial_gripper_opening,
                            execution=PolicyExecutionConfig(**vars(self.execution)),
                            camera_names=station.camera_names)


def resolve_checkpoint(path_or_name: str) -> Path:
    """A checkpoint directory from a path, or the name of one shipped in fvla_drake/checkpoints."""
    p = Path(path_or_name)
    if p.is_dir():
        return p
    shipped = CHECKPOINTS_DIR / path_or_name
    if shipped.is_dir():
        return shipped
    known = sorted(d.name for d in CHECKPOINTS_DIR.iterdir() if d.is_dir()) if CHECKPOINTS_DIR.is_dir() else []
    raise ValueError(f"no checkpoint directory '{path_or_name}' (and no shipped checkpoint of that name; "
                     f"shipped: {', '.join(known) or 'none'})")


EXECUTION_FILE = "execution.json"
"""Optional file of a checkpoint: {"execution": {PolicyExecutionConfig field: value}, ...}, the
settings chosen for these weights (the supervisor threshold of `python -m fvla_drake.calibrate`)."""


def check_execution(settings: object, source: str) -> dict:
    """`settings` as PolicyExecutionConfig keyword arguments, checked: known fields only, each of its
    field's type (a bool for a switch, an int for a count, a number for a threshold), valid values.

    Args:
        settings: the candidate {field: value} (e.g. the "execution" object of execution.json).
        source: what to name in an error (a file).

    Raises:
        ValueError: naming `source` and the problem.
    """
    if not isinstance(settings, dict):
        raise ValueError(f"{source}: execution settings must be a JSON object of PolicyExecutionConfig "
                         f"fields, got {type(settings).__name__}")
    fields = {f.name: f for f in dataclasses.fields(PolicyExecutionConfig)}
    unknown = sorted(set(settings) - set(fields))
    if unknown:
        raise ValueError(f"{source}: unknown execution settings {unknown}; known: {sorted(fields)}")
    defaults = PolicyExecutionConfig()
    for k, v in settings.items():
        want = type(getattr(defaults, k))
        ok = (isinstance(v, bool) if want is bool else
              isinstance(v, int) and not isinstance(v, bool) if want is int else
              isinstance(v, (int, float)) and not isinstance(v, bool) if want is float else isinstance(v, want))
        if not ok:
            raise ValueError(f"{source}: execution setting {k!r} must be {want.__name__}, got {v!r}")
    try:
        PolicyExecutionConfig(**settings).validate()
    except (TypeError, ValueError) as e:
        raise ValueError(f"{source}: {e}") from None
    return dict(settings)


def read_execution(checkpoint: str | Path) -> dict:
    """The execution settings stored with a checkpoint ({} without execution.json).

    Raises:
        ValueError: naming the file, for malformed JSON, unknown fields or invalid values.
    """
    path = Path(checkpoint) / EXECUTION_FILE
    if not path.is_file():
        return {}
    try:
        doc = json.loads(path.read_text())
        settings = doc["execution"]
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
        raise ValueError(f"{path}: malformed (expected {{\"execution\": {{...}}}}: {e})") from None
    return check_execution(settings, str(path))


INFERENCE_THREADS = 1
"""torch intra-op threads inside a simulation. With 2, every small op took ~7 ms (its OpenMP pool
fights the simulator's threads on 2 cores): closed-loop RTF 0.16 vs 1.59 with 1 (press_bottle,
default forcevla2, cameras on, measured)."""


def load_policy_for_scenarios(path_or_name: str, execution: PolicyExecutionConfig | None = None,
                              threads: int | None = INFERENCE_THREADS) -> LoadedPolicy:
    """Loads a checkpoint (CheckpointError, a ValueError, names what is wrong with it).

    Without `execution`, the checkpoint's own settings (execution.json, `read_execution`) over
    PolicyExecutionConfig's defaults."""
    import torch                                  # (torch: only where a learned policy runs)

    from fvla_drake.policy.modeling import load_pretrained
    if threads:
        torch.set_num_threads(threads)
    path = resolve_checkpoint(path_or_name)
    if execution is None:
        execution = PolicyExecutionConfig(**read_execution(path))
    policy = load_pretrained(path)
    policy.eval()
    return LoadedPolicy(name=str(path_or_name), path=path, policy=policy, execution=execution)
