"""The paper's force-prompt state machine: the current subtask and its force prompt."""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import LeafSystem

from fvla_drake.config import RATES

DEFAULT_TRANSITION_THRESHOLD = 0.9
"""s_t at which the subtask advances (paper section 3.2.2: "when it exceeds a threshold", no
value given); a learned policy's own value lives in its PolicyExecutionConfig."""


class ForcePromptSupervisor(LeafSystem):
    """Holds the current subtask of a task's list and advances it on the transition indicator.

    @system
    name: ForcePromptSupervisor
    input_ports:
    - transition     (1: s_t in [0, 1], the predicted or scripted transition indicator)
    output_ports:
    - subtask_index  (1: 0 .. n-1; n once the last subtask is done)
    - force_prompt   (abstract str: the current subtask's force prompt; once the last subtask
                      is done, still the last subtask's prompt)
    @endsystem

    Rate: a periodic update at `rate_hz` (the action rate, 10 Hz). When s_t exceeds `threshold`
    the subtask advances by one and the indicator must fall below the threshold again before the
    next advance (the paper: "transitions to the next subtask and resets s_t to 0"), so a held
    high s_t cannot skip several subtasks. The same system serves scripted runs (the
    demonstrator raises s_t to 1 when it finishes a subtask) and learned runs (the policy's
    predicted s_t), so recorded and learned prompts come from one place.

    After the last transition `subtask_index` reads n (done) but `force_prompt` holds the last
    subtask's prompt: every prompt a policy is given in closed loop is one the dataset holds
    (the recorded episodes end at the last transition, on that prompt), and its prompt clock
    (the time since the prompt last changed) runs on instead of restarting.
    """

    def __init__(self, force_prompts: Sequence[str], threshold: float = DEFAULT_TRANSITION_THRESHOLD, rate_hz: float = RATES.frame_hz,
                 offset: float = 0.0):
        super().__init__()
        prompts = [str(p) for p in force_prompts]
        if not prompts:
            raise ValueError("ForcePromptSupervisor needs at least one subtask")
        if not (0.0 < threshold <= 1.0):
            raise ValueError(f"transition threshold must be in (0, 1], got {threshold}")
        self._prompts = prompts
        self._threshold = float(threshold)
        self.DeclareVectorInputPort("transition", 1)
        # state: [subtask index, armed (1 when s_t has been below the threshold since the last advance)]
        self._state = self.DeclareDiscreteState(np.array([0.0, 1.0]))
        self.DeclareVectorOutputPort("subtask_index", 1, self._calc_index, {self.discrete_state_ticket(self._state)})
        self.DeclareAbstractOutputPort("force_prompt", lambda: AbstractValue.Make(""), self._calc_prompt,
                                       {self.discrete_state_ticket(self._state)})
        self.DeclarePeriodicDiscreteUpdateEvent(1.0 / rate_hz, offset, self._update)

    @property
    def force_prompts(self) -> list[str]:
        return list(self._prompts)

    @property
    def num_subtasks(self) -> int:
        return len(self._prompts)

    def _update(self, context, state) -> None:
        index, armed = context.get_discrete_state(self._state).get_value()
        s = float(self.get_input_port(0).Eval(context)[0])
        if not math.isfinite(s):
            s = 0.0
        if s >= self._threshold and armed > 0.5 and index < len(self._prompts):
            index, armed = index + 1, 0.0
        elif s < self._threshold:
            armed = 1.0
        state.get_mutable_vector(self._state).set_value([index, armed])

    def _calc_index(self, context, output) -> None:
        output.SetFromVector(context.get_discrete_state(self._state).get_value()[:1])

    def _calc_prompt(self, context, output) -> None:
        i = int(context.get_discrete_state(self._state).get_value()[0])
        output.set_value(self._prompts[min(i, len(self._prompts) - 1)])
