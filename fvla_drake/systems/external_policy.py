"""The agent slot of a Gymnasium environment: an action from outside the diagram, executed as the
closed loop executes a learned policy's (`fvla_drake.gym`)."""

from __future__ import annotations

import numpy as np
from pydrake.common.value import AbstractValue, Value
from pydrake.systems.framework import LeafSystem

from fvla_drake.config import CAMERA_NAMES, GRIPPER_MAX_OPENING_M, RATES
from fvla_drake.policy.labels import chunk_to_absolute
from fvla_drake.systems.policy_system import declare_observation_ports, padded_history


class ExternalPolicy(LeafSystem):
    """Takes the dataset's 14-D relative action and s_t as input ports and puts out what a
    `PolicySystem` would: the absolute hybrid action and s_t; and the observation a policy trained
    on the dataset reads, keyed by the dataset's feature names.

    @system
    name: ExternalPolicy
    input_ports:
    - camera_<name>   (ImageRgba8U, one per camera: the station's sampled cameras)
    - ee_pose         (7: p_WE m, q_WE wxyz)
    - contact_wrench  (6: N, Nm in S; sampled at 300 Hz into the force history)
    - gripper_opening (1: m)
    - force_prompt    (abstract str: from the ForcePromptSupervisor)
    - command         (14: the dataset's `action`, relative to the observation's state:
                       [dp (3, m, W), dq (4, wxyz), target contact wrench (6, N / Nm, S),
                       gripper target (1, m)])
    - command_transition (1: the dataset's `transition`, s_t in [0, 1], to the supervisor)
    output_ports:
    - action          (14: absolute [target pose (7), target wrench in S (6), gripper (1)])
    - transition      (1: s_t, to the supervisor)
    - done            (1: always 0)
    - observation     (abstract dict: `observation.images.<name>` (H x W x 3 uint8),
                       `observation.state` (8, float32: p_WE, q_WE, opening),
                       `observation.force` (6, float32), `observation.force_history`
                       (6 x `history_samples`, float32, oldest sample first, [fx..tz] per
                       sample, padded with the oldest), `observation.prompt_time` (1, float32:
                       s since the force prompt last changed, in action steps), `force_prompt`
                       and `task` (str))
    @endsystem

    Rate: an unrestricted periodic update at the action rate with offset `offset_s` (1 ms, the
    PolicySystem's: after the camera sample of that instant) latches the command, converted to
    absolute targets relative to the state the observation held (`observation.state`, float32,
    as the PolicySystem converts a chunk), and s_t; a second at the F/T sensor's rate (offset 0)
    keeps the force history. Before the first update the action holds the initial pose with no
    force and the initial gripper opening. A command that is not 14 finite numbers, or an s_t
    outside [0, 1], raises ValueError at the update (the environment checks first).
    """

    def __init__(self, task_prompt: str, initial_pose: np.ndarray, initial_gripper: float,
                 rate_hz: float = RATES.frame_hz, offset_s: float = 1e-3, camera_names=CAMERA_NAMES,
                 history_samples: int = RATES.force_samples_per_frame):
        super().__init__()
        self._prompt = str(task_prompt)
        self._rate_hz = float(rate_hz)
        self._cams = tuple(camera_names)
        self._hist_len = int(history_samples)
        self._ee, self._wrench, self._grip, self._prompt_port = declare_observation_ports(self, self._cams)
        self._command = self.DeclareVectorInputPort("command", 14)
        self._command_transition = self.DeclareVectorInputPort("command_transition", 1)
        pose0 = np.asarray(initial_pose, dtype=float)
        self._out = self.DeclareDiscreteState(np.concatenate([pose0, np.zeros(6), [initial_gripper], [0.0]]))
        self._mem = self.DeclareAbstractState(AbstractValue.Make(_Memory()))
        self.DeclareVectorOutputPort("action", 14, lambda c, o: o.SetFromVector(c.get_discrete_state(self._out).get_value()[:14]),
                                     {self.discrete_state_ticket(self._out)})
        self.DeclareVectorOutputPort("transition", 1, lambda c, o: o.SetFromVector(c.get_discrete_state(self._out).get_value()[14:15]),
                                     {self.discrete_state_ticket(self._out)})
        self.DeclareVectorOutputPort("done", 1, lambda c, o: o.SetFromVector([0.0]))
        self.DeclareAbstractOutputPort("observation", lambda: Value[object]({}), self._calc_observation)
        self.DeclarePeriodicUnrestrictedUpdateEvent(1.0 / rate_hz, offset_s, self._update)
        self.DeclarePeriodicUnrestrictedUpdateEvent(1.0 / RATES.ft_sensor_hz, 0.0, self._sample_force)

    @property
    def camera_names(self) -> tuple[str, ...]:
        return self._cams

    def _state(self, context) -> np.ndarray:
        pose = np.asarray(self._ee.Eval(context), dtype=np.float64)
        return np.concatenate([pose, self._grip.Eval(context)]).astype(np.float32)

    def _prompt_time(self, mem: "_Memory", prompt: str) -> float:
        """The PolicySystem's clock: action steps since the prompt changed, in s."""
        since = mem.step if prompt != mem.prompt else mem.prompt_since_step
        return (mem.step - since) / self._rate_hz

    def _calc_observation(self, context, value) -> None:
        mem: _Memory = context.get_abstract_state(self._mem).get_value()
        obs = {}
        for name in self._cams:
            img = self.GetInputPort(f"camera_{name}").Eval(context)
            obs[f"observation.images.{name}"] = np.array(img.data[:, :, :3], dtype=np.uint8, copy=True)
        obs["observation.state"] = self._state(context)
        obs["observation.force"] = np.asarray(self._wrench.Eval(context), dtype=np.float32).copy()
        obs["observation.force_history"] = padded_history(mem.history, self._hist_len).reshape(-1)
        prompt = str(self._prompt_port.Eval(context))
        obs["observation.prompt_time"] = np.array([self._prompt_time(mem, prompt)], dtype=np.float32)
        obs["force_prompt"] = prompt
        obs["task"] = self._prompt
        value.set_value(obs)

    def _sample_force(self, context, state) -> None:
        mem = state.get_mutable_abstract_state(self._mem).get_value()
        mem.history.append(np.array(self._wrench.Eval(context), dtype=np.float32))
        del mem.history[:-2 * self._hist_len]

    def _update(self, context, state) -> None:
        mem: _Memory = state.get_mutable_abstract_state(self._mem).get_value()
        out = state.get_mutable_discrete_state(self._out).get_mutable_value()
        command = np.asarray(self._command.Eval(context), dtype=np.float64)
        s_t = float(self._command_transition.Eval(context)[0])
        if not np.all(np.isfinite(command)):
            raise ValueError(f"ExternalPolicy: the command has non-finite entries: {command.tolist()}")
        if not 0.0 <= s_t <= 1.0:
            raise ValueError(f"ExternalPolicy: the transition s_t must be in [0, 1], got {s_t}")
        prompt = str(self._prompt_port.Eval(context))
        if prompt != mem.prompt:
            mem.prompt, mem.prompt_since_step = prompt, mem.step
        target = chunk_to_absolute(command[None], self._state(context))
        out[:3] = target["p_WE"][0]
        q = target["q_WE"][0]
        out[3:7] = -q if q[0] < 0 else q          # w >= 0, as the PolicySystem's targets
        out[7:13] = target["wrench_S"][0]
        out[13] = float(np.clip(target["gripper"][0], 0.0, GRIPPER_MAX_OPENING_M))
        out[14] = s_t
        mem.step += 1


class _Memory:
    def __init__(self):
        self.step = 0
        self.prompt: str | None = None
        self.prompt_since_step = 0
        self.history: list = []

    def __deepcopy__(self, memo):          # Drake clones abstract state (context copies)
        new = _Memory()
        new.step, new.prompt, new.prompt_since_step = self.step, self.prompt, self.prompt_since_step
        new.history = [h.copy() for h in self.history]
        return new
