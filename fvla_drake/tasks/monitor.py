"""The success monitor every task builds on: a named memory, a hold timer, the latched decision.

A task's monitor subclasses `TaskMonitor`, names the fields of its memory (`memory_fields`:
name -> initial value; Drake's `namedview`, as in `pydrake/examples/gym/envs/cart_pole.py`),
updates them on privileged state in `track`, and judges in `check`. The base latches the first
failure or the success and reads the controller's fault, so an overload fails every task alike.
"""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np
from pydrake.common.containers import namedview
from pydrake.systems.framework import LeafSystem

from fvla_drake.tasks.base import (FAILURE_INVALID, FAILURE_OVERLOAD, FAILURE_TIMEOUT, FAILURE_UNDECIDED, SUCCESS,
                                   Outcome)

RUNNING, SUCCEEDED, FAILED = 0.0, 1.0, 2.0
"""Values of the decision's `status` field."""
FAULT_OVERLOAD, FAULT_INVALID = 1, 2
"""Values of the controller's `controller_fault` output (see fvla_drake.systems)."""

Decision = namedview("Decision", ("status", "failure_code", "decided_at"))
"""The monitor's latched decision: status (RUNNING, SUCCEEDED, FAILED), the failure's code (an
index into the monitor's failure names) and the time of the decision, s."""


class HoldTimer:
    """How long a condition has held, in two fields of a monitor's memory: `since` (the time the
    condition became true, -1 while it is false) and, if named, `longest` (the longest hold so
    far, s)."""

    def __init__(self, since: str, longest: str | None = None):
        self.since, self.longest = since, longest

    def update(self, mem, t: float, holding: bool) -> None:
        """One tick at time t: starts, continues or resets the hold."""
        since = getattr(mem, self.since)
        if holding and since < 0:
            setattr(mem, self.since, t)
        elif not holding:
            setattr(mem, self.since, -1.0)
        since = getattr(mem, self.since)
        if self.longest is not None and since >= 0:
            setattr(mem, self.longest, max(getattr(mem, self.longest), t - since))

    def held(self, mem, t: float, duration: float) -> bool:
        """Whether the condition has held, without a break, for `duration` at time t."""
        since = getattr(mem, self.since)
        return bool(since >= 0 and t - since >= duration)


class TaskMonitor(LeafSystem):
    """Judges a trial from privileged simulator state, at a fixed rate.

    @system
    name: TaskMonitor
    input_ports:
    - controller_fault (1: 0 none, 1 overload, 2 invalid command)
    - (the task's privileged ports, named as the station outputs they read)
    @endsystem

    State: two discrete groups, updated by periodic discrete updates at `rate_hz` (offset 0):
    the decision (`Decision`: latched once status is not RUNNING) and, when `memory_fields` is
    not empty, the task's memory (`self.Memory`, a namedview of those fields). Both updates of a
    tick read the state before it: the decision at a tick judges the memory of the tick before.

    Subclasses set `memory_fields`, declare their input ports, and implement `track(context,
    mem, t)` (update the named memory in place) and `check(context, mem) -> (success_now,
    failure or None)`; `outcome` may refine a failure at the end, `details` reports figures.
    """

    memory_fields: ClassVar[dict[str, float]] = {}
    """The memory's fields, in order, with their initial values."""

    def __init__(self, rate_hz: float = 50.0):
        super().__init__()
        self._fault_port = self.DeclareVectorInputPort("controller_fault", 1)
        self._status = self.DeclareDiscreteState(np.zeros(3))
        self._failure_names: list[str] = [SUCCESS]
        self.DeclarePeriodicDiscreteUpdateEvent(1.0 / rate_hz, 0.0, self._update)
        self.Memory = namedview(f"{type(self).__name__}Memory", tuple(self.memory_fields))
        self._mem = None
        if self.memory_fields:
            self._mem = self.DeclareDiscreteState(self.initial_memory()[:])
            self.DeclarePeriodicDiscreteUpdateEvent(1.0 / rate_hz, 0.0, self._track)

    # --- the memory ---------------------------------------------------------------------------
    def initial_memory(self):
        """A fresh memory (a named view of a new array)."""
        return self.Memory(np.array(list(self.memory_fields.values()), dtype=float))

    def memory(self, context):
        """The memory in `context`, read-only (a named view of a copy)."""
        return self.Memory(np.array(context.get_discrete_state(self._mem).get_value()))

    def _track(self, context, state) -> None:
        mem = self.Memory(context.get_discrete_state(self._mem).get_value().copy())
        self.track(context, mem, context.get_time())
        state.get_mutable_vector(self._mem).set_value(mem[:])

    def track(self, context, mem, t: float) -> None:
        """Updates the named memory `mem` in place for the tick at time t (override)."""

    # --- the decision -------------------------------------------------------------------------
    def _code(self, failure: str) -> int:
        if failure not in self._failure_names:
            self._failure_names.append(failure)
        return self._failure_names.index(failure)

    def _update(self, context, state) -> None:
        status = context.get_discrete_state(self._status).get_value()
        if status[0] != RUNNING:
            return
        fault = int(self._fault_port.Eval(context)[0])
        if fault == FAULT_OVERLOAD:
            new = [FAILED, self._code(FAILURE_OVERLOAD), context.get_time()]
        elif fault == FAULT_INVALID:
            new = [FAILED, self._code(FAILURE_INVALID), context.get_time()]
        else:
            ok, failure = self.check(context, self.memory(context) if self._mem is not None else None)
            if failure is not None:
                new = [FAILED, self._code(failure), context.get_time()]
            elif ok:
                new = [SUCCEEDED, 0.0, context.get_time()]
            else:
                return
        state.get_mutable_vector(self._status).set_value(new)

    def check(self, context, mem) -> tuple[bool, str | None]:
        """(success now, a failure class or None), from the memory of the tick before."""
        raise NotImplementedError

    def decision(self, context):
        """The latched decision in `context` (a named view of a copy)."""
        return Decision(np.array(context.get_discrete_state(self._status).get_value()))

    def decided(self, context) -> bool:
        return context.get_discrete_state(self._status).get_value()[0] != RUNNING

    def outcome(self, context, timed_out: bool = False) -> Outcome:
        d = self.decision(context)
        if d.status == SUCCEEDED:
            return Outcome(True, SUCCESS, {"decided_at_s": float(d.decided_at), **self.details(context)})
        if d.status == FAILED:
            return Outcome(False, self._failure_names[int(d.failure_code)],
                           {"decided_at_s": float(d.decided_at), **self.details(context)})
        return Outcome(False, FAILURE_TIMEOUT if timed_out else FAILURE_UNDECIDED, self.details(context))

    def details(self, context) -> dict[str, Any]:
        """Task-specific measured figures for the summary (override)."""
        return {}
