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
FAILURE_INVALID = "invalid_command"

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
    failure_classes: ClassVar[tuple[str, ...]] = (FAILURE_OVERLOAD, FAILURE_TIMEOUT, FAILURE_INVALID)
    time_limit_s: ClassVar[float] = 30.0
    gripper_opening: ClassVar[float] = 0.0
    """Initial finger opening, m."""

    # --- the trial ----------------------------------------------------------------------
    def sample(self, seed: int, perturbation: str | None = None) -> TaskInstance:
        if perturbation is not None and perturbation not in self.perturbations:
            raise ValueError(f"task '{self.name}' has no perturbation '{perturbation}'; "
                             f"it has: {', '.join(self.perturbations) or 'none'}")
        rng = np.random.default_rng(np.random.SeedSequence([int(seed), _stable_hash(self.name)]))
        return TaskInstance(seed=int(seed), params=self.draw(rng), perturbation=perturbation)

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
        """Adds task-side systems (markers, drag, perturbation drivers) to the station."""

    def set_initial_state(self, plant, plant_context, instance: TaskInstance) -> None:
        """Sets the objects' initial positions in a plant context (default: nothing)."""

    # --- judging --------------------------------------------------------------------------
    @abc.abstractmethod
    def make_monitor(self, station, instance: TaskInstance) -> "TaskMonitor":
        """The success monitor: a LeafSystem on privileged state (see TaskMonitor)."""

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


class TaskMonitor(LeafSystem):
    """Judges a trial from privileged simulator state, at a fixed rate.

    Subclasses implement `_check(context) -> (success_now: bool, failure: str | None)`, reading
    privileged ports (body poses, plant state, contact results) connected by the task. The monitor
    latches the first failure or the success; `outcome(context)` reads it. The controller's fault
    is an input too, so an overload fails every task the same way.
    """

    def __init__(self, rate_hz: float = 50.0):
        super().__init__()
        self._fault_port = self.DeclareVectorInputPort("controller_fault", 1)
        # [status (0 running, 1 success, 2 failure), failure code, time of decision]
        self._status = self.DeclareDiscreteState(np.zeros(3))
        self._failure_names: list[str] = [SUCCESS]
        self.DeclarePeriodicDiscreteUpdateEvent(1.0 / rate_hz, 0.0, self._update)

    def _code(self, failure: str) -> int:
        if failure not in self._failure_names:
            self._failure_names.append(failure)
        return self._failure_names.index(failure)

    def _update(self, context, state) -> None:
        status = context.get_discrete_state(self._status).get_value()
        if status[0] != 0:
            return
        fault = int(self._fault_port.Eval(context)[0])
        if fault == 1:
            new = [2.0, self._code(FAILURE_OVERLOAD), context.get_time()]
        elif fault == 2:
            new = [2.0, self._code(FAILURE_INVALID), context.get_time()]
        else:
            ok, failure = self._check(context)
            if failure is not None:
                new = [2.0, self._code(failure), context.get_time()]
            elif ok:
                new = [1.0, 0.0, context.get_time()]
            else:
                return
        state.get_mutable_vector(self._status).set_value(new)

    @abc.abstractmethod
    def _check(self, context) -> tuple[bool, str | None]:
        ...

    def decided(self, context) -> bool:
        return context.get_discrete_state(self._status).get_value()[0] != 0

    def outcome(self, context, timed_out: bool = False) -> Outcome:
        status, code, t = context.get_discrete_state(self._status).get_value()
        if status == 1:
            return Outcome(True, SUCCESS, {"decided_at_s": float(t), **self.details(context)})
        if status == 2:
            return Outcome(False, self._failure_names[int(code)], {"decided_at_s": float(t), **self.details(context)})
        return Outcome(False, FAILURE_TIMEOUT if timed_out else "undecided", self.details(context))

    def details(self, context) -> dict[str, Any]:
        """Task-specific measured figures for the summary (override)."""
        return {}


def _stable_hash(text: str) -> int:
    """A process-independent hash (Python's hash() is salted per process)."""
    h = 0
    for ch in text.encode():
        h = (h * 131 + ch) % (2**31 - 1)
    return h
