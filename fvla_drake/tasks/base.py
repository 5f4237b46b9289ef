"""What every task provides, and the pieces the five tasks share.

A task is: its objects (added to the plant), a seeded draw of its initial state and hidden
physical parameters, a prompt with 3-5 subtasks (each with its force prompt), task-side systems
(e.g. dirt markers), a success monitor on privileged simulator state, named perturbations, and
a scripted hybrid force-position demonstrator. `fvla_drake.tasks.runner` runs any of them on the
station with any policy; nothing outside `tasks/` special-cases a task.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np
from pydrake.systems.framework import LeafSystem

from fvla_drake.robot_model import matrix_to_quat_wxyz

# Failure classes shared by every task (a task adds its own).
SUCCESS = "none"
FAILURE_OVERLOAD = "overload"
"""The controller's latched overload fault: the paper's "arm overload"."""
FAILURE_TIMEOUT = "timeout"
"""The trial ended (its time limit, or the demonstrator's plan) without a decision."""
FAILURE_INVALID = "invalid_command"
"""The controller's latched fault on a command it cannot execute (non-finite, out of range)."""
FAILURE_UNDECIDED = "undecided"
"""What a monitor reports while a trial runs undecided (never a final failure class)."""
COMMON_FAILURES = (FAILURE_OVERLOAD, FAILURE_TIMEOUT, FAILURE_INVALID)
"""The failure classes of every task, in the order each task's `failure_classes` starts with."""

EXPERT_MODES = ("hybrid", "position_only")
POLICY_EXPERTS = {"expert": "hybrid", "expert_position_only": "position_only"}
"""Scenario --policy names of the scripted demonstrators."""

TOOL_DOWN = matrix_to_quat_wxyz(np.diag([-1.0, 1.0, -1.0]))
"""q_WE of a tool pointing straight down (S z = -W z), fingers closing along W y (the home pose)."""


RIGID_STIFFNESS_N_PER_M = 1.0e6
"""Point-contact stiffness of hard task parts (metal, hard plastic). Without it Drake estimates
one stiffness for every geometry from the heaviest body (~3.6e4 N/m here), and a 60 g gear pushed
at 60 N sinks 3 mm into its shaft's key: through it."""
RIGID_DISSIPATION_S_PER_M = 5.0
"""Hunt-Crossley dissipation of those parts."""


def contact_properties(friction, stiffness: float = RIGID_STIFFNESS_N_PER_M,
                       dissipation: float = RIGID_DISSIPATION_S_PER_M):
    """ProximityProperties for a task geometry: point stiffness, dissipation and friction."""
    from pydrake.geometry import AddContactMaterial, ProximityProperties
    props = ProximityProperties()
    AddContactMaterial(dissipation, stiffness, friction, props)
    return props


@dataclass(frozen=True)
class Subtask:
    name: str
    force_prompt: str
    """Short text naming the subtask and its physical goal (the paper's force prompt)."""
    contact: bool = False
    """Whether the subtask is a contact subtask (the force term of s_hat_t applies)."""
    force_range_N: tuple[float, float] = (0.0, 1.0)
    """[n, m] of the force term of s_hat_t (clip and normalise the contact force magnitude)."""
    dwell_s: float = 0.0
    """Time the subtask's goal must be held before it is complete (0: none)."""


@dataclass
class TaskInstance:
    """One seeded draw: everything that differs between trials of a task."""

    seed: int
    params: dict[str, Any]
    """Object poses and hidden physical parameters (privileged: never shown to a policy)."""
    perturbation: str | None = None
    extras: dict[str, Any] = field(default_factory=dict)


@dataclass
class Outcome:
    success: bool
    failure: str
    """SUCCESS ("none") or a failure class."""
    details: dict[str, Any] = field(default_factory=dict)


class Task(abc.ABC):
    """Base class of the five tasks."""

    name: ClassVar[str]
    prompt: ClassVar[str]
    subtasks: ClassVar[tuple[Subtask, ...]]
    perturbations: ClassVar[tuple[str, ...]] = ()
    failure_classes: ClassVar[tuple[str, ...]] = COMMON_FAILURES
    time_limit_s: ClassVar[float] = 30.0
    gripper_opening: ClassVar[float] = 0.0
    """Initial finger opening, m."""

    # --- the trial ----------------------------------------------------------------------
    max_draws: ClassVar[int] = 100
    """`sample` gives up after this many draws that all start with an object inside another."""

    def sample(self, seed: int, perturbation: str | None = None) -> TaskInstance:
        """The seed's instance: `draw` from the seed's own generator, redrawn from the same
        generator (the next draw of the stream) while the instance starts with an object inside
        another (`fvla_drake.tasks.scene_check`: a signed-distance query on the plant as
        `add_objects` builds it). A seed whose first draw is free gives that draw.

        Raises:
            ValueError: an unknown perturbation, or `max_draws` draws in a row that all penetrate
                (the message names the task, the seed and the last draw's deepest pair).
        """
        if perturbation is not None and perturbation not in self.perturbations:
            raise ValueError(f"task '{self.name}' has no perturbation '{perturbation}'; "
                             f"it has: {', '.join(self.perturbations) or 'none'}")
        from fvla_drake.tasks.scene_check import penetration_check
        rng = np.random.default_rng(np.random.SeedSequence([int(seed), _stable_hash(self.name)]))
        check = penetration_check(self)
        found = []
        for _ in range(self.max_draws):
            instance = TaskInstance(seed=int(seed), params=self.draw(rng), perturbation=perturbation)
            found = check.penetrations(instance)
            if not found:
                return instance
        raise ValueError(f"task '{self.name}' seed {int(seed)}: every one of {self.max_draws} draws starts with an "
                         f"object inside another (the last: {found[0]}); widen the task's ranges or move its "
                         "objects apart in its config")

    @abc.abstractmethod
    def draw(self, rng: np.random.Generator) -> dict[str, Any]:
        """The randomised initial state and hidden parameters, from `rng` only."""

    @abc.abstractmethod
    def initial_tcp_pose(self, instance: TaskInstance) -> np.ndarray:
        """Where the TCP starts, [p, q wxyz] (the robot starts there, at rest)."""

    @abc.abstractmethod
    def add_objects(self, plant, parser, instance: TaskInstance) -> None:
        """Adds the task's models to the plant before it is finalised."""

    def add_systems(self, builder, parts, instance: TaskInstance) -> None:
        """Adds task-side systems (markers, drag, perturbation drivers) to the station. A task
        with collision filters applies them here with `apply_collision_filters`."""

    def apply_collision_filters(self, plant, scene_graph, robot, instance: TaskInstance) -> None:
        """Excludes the collision pairs the task never lets touch (default: none), on a finalised
        plant built with `add_objects(instance)`. The station (`add_systems`) and the initial
        penetration check (fvla_drake/tasks/scene_check.py) both apply them."""

    def set_initial_state(self, plant, plant_context, instance: TaskInstance) -> None:
        """Sets the objects' initial positions in a plant context (default: nothing)."""

    # --- judging --------------------------------------------------------------------------
    @abc.abstractmethod
    def make_monitor(self, station, instance: TaskInstance) -> "TaskMonitor":
        """The success monitor: a LeafSystem on privileged state (see tasks/monitor.py)."""

    # --- privileged labels ----------------------------------------------------------------
    environment_state_names: ClassVar[tuple[str, ...]] = ()
    """The fields of the task's privileged world state, the dataset's `observation.environment_state`
    (object poses as `obj.x` .. `obj.qz` in W, m and wxyz; targets; the dirt left)."""

    def environment_state_reader(self, plant, instance: TaskInstance):
        """(further station outputs the values need {name: size}, fn(body_poses, inputs) -> the
        values of `environment_state_names`), for `fvla_drake.systems.environment_state.EnvironmentState`."""
        raise NotImplementedError(f"task '{self.name}' defines no environment state")

    def make_environment_state(self, station, instance: TaskInstance) -> LeafSystem:
        """The EnvironmentState system of this trial (inputs named as the station outputs they read)."""
        from fvla_drake.systems.environment_state import EnvironmentState
        inputs, fn = self.environment_state_reader(station.plant, instance)
        return EnvironmentState(self.environment_state_names, fn, inputs)

    # --- the demonstrator -----------------------------------------------------------------
    @abc.abstractmethod
    def make_expert(self, station, instance: TaskInstance, mode: str = "hybrid") -> LeafSystem:
        """The scripted demonstrator (see tasks/expert.py). `mode`:
        - "hybrid": the hybrid force-position demonstrator (finds hidden parameters by force);
        - "position_only": the same plan and the same privileged knowledge of what a camera could
          see (object poses), but none of the hidden physical parameters, executed with pure
          position control: force axes replaced by position targets from nominal values."""

    # --- helpers --------------------------------------------------------------------------
    @classmethod
    def force_prompts(cls) -> list[str]:
        return [s.force_prompt for s in cls.subtasks]

    @classmethod
    def prompt_table(cls) -> str:
        rows = [f"| {i} | {s.name} | {s.force_prompt} |" for i, s in enumerate(cls.subtasks)]
        return "| # | subtask | force prompt |\n|---|---|---|\n" + "\n".join(rows)


def _stable_hash(text: str) -> int:
    """A process-independent hash (Python's hash() is salted per process)."""
    h = 0
    for ch in text.encode():
        h = (h * 131 + ch) % (2**31 - 1)
    return h


def __getattr__(name: str):
    # TaskMonitor moved to fvla_drake.tasks.monitor (which imports this module); old imports still work.
    if name == "TaskMonitor":
        from fvla_drake.tasks.monitor import TaskMonitor
        return TaskMonitor
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
