"""DART-style noise on the executed free-space motion of a demonstration (data generation only)."""

from __future__ import annotations

import math

import numpy as np
from pydrake.systems.framework import LeafSystem

from fvla_drake.config import RATES, ActionNoiseConfig, ControllerConfig


class ActionNoise(LeafSystem):
    """Adds a smooth random horizontal offset to the pose target of an absolute hybrid action.

    @system
    name: ActionNoise
    input_ports:
    - action    (14: absolute [target p_WE (3, m), q_WE wxyz (4), target contact wrench in S
                 (6, N and Nm), gripper opening (1, m)], from the demonstrator)
    output_ports:
    - action    (14: the same, with p_WE[0:2] + offset (m); the other 12 values passed on)
    - offset    (2: the current offset, m, for logs and tests)
    @endsystem

    Rate: the offset is a discrete state updated at the action rate (10 Hz) at `offset_s`
    (between the demonstrator's step and the interpolator's sample); the output is the input
    plus the held offset (direct feedthrough). While the action is a free-space move (no force
    axis: every |target force| below the controller's axis threshold; the commanded position
    moving horizontally at least `min_speed_m_s`; the gripper command unchanged) the offset follows an
    Ornstein-Uhlenbeck process of stationary std `sigma_m` and correlation time `tau_s`;
    otherwise it decays with `decay_tau_s`. Its norm is clipped to `max_offset_m`. Step k's
    normal draw comes from numpy Generator([seed, k]), so a trial is a function of its seed.

    The recorder of a demonstration reads the demonstrator's clean action, not this output:
    the dataset's action labels are the expert's command, its states the perturbed motion.
    """

    def __init__(self, config: ActionNoiseConfig, rate_hz: float = RATES.frame_hz, offset_s: float = 1.5e-3,
                 force_threshold_N: float = ControllerConfig().force_axis_threshold_N):
        super().__init__()
        if not (config.sigma_m >= 0 and config.tau_s > 0 and config.decay_tau_s > 0 and config.max_offset_m >= 0
                and config.seed >= 0):
            raise ValueError(f"ActionNoise: sigma_m, max_offset_m and seed must be >= 0 and the time constants > 0, "
                             f"got {config}")
        self._cfg = config
        self._dt = 1.0 / rate_hz
        self._force_threshold = float(force_threshold_N)
        self._in = self.DeclareVectorInputPort("action", 14)
        # [offset x, offset y, previous commanded p (3), previous gripper, have previous]
        self._state = self.DeclareDiscreteState(np.zeros(7))
        self.DeclareVectorOutputPort("action", 14, self._output)
        self.DeclareVectorOutputPort("offset", 2, lambda c, o: o.SetFromVector(c.get_discrete_state(self._state).get_value()[:2]),
                                     {self.discrete_state_ticket(self._state)})
        self.DeclarePeriodicDiscreteUpdateEvent(self._dt, offset_s, self._update)

    def _output(self, context, out) -> None:
        action = np.array(self._in.Eval(context), dtype=float)
        action[:2] += context.get_discrete_state(self._state).get_value()[:2]
        out.SetFromVector(action)

    def active(self, action: np.ndarray, previous_p: np.ndarray, previous_gripper: float) -> bool:
        """Whether `action` is a free-space move (see the class docstring)."""
        speed = float(np.linalg.norm(action[:2] - previous_p[:2])) / self._dt
        return bool(np.all(np.abs(action[7:10]) <= self._force_threshold) and speed >= self._cfg.min_speed_m_s
                    and abs(action[13] - previous_gripper) < 1e-6)

    def _update(self, context, state) -> None:
        c = self._cfg
        x = context.get_discrete_state(self._state).get_value().copy()
        action = np.asarray(self._in.Eval(context), dtype=float)
        delta = x[:2]
        if x[6] > 0 and c.sigma_m > 0 and self.active(action, x[2:5], x[5]):
            a = math.exp(-self._dt / c.tau_s)
            k = int(round(context.get_time() / self._dt))
            draw = np.random.default_rng([int(c.seed), k]).standard_normal(2)
            delta = a * delta + c.sigma_m * math.sqrt(1.0 - a * a) * draw
        else:
            delta = math.exp(-self._dt / c.decay_tau_s) * delta
        norm = float(np.linalg.norm(delta))
        if norm > c.max_offset_m:
            delta = delta * (c.max_offset_m / norm)
        x[:2] = delta
        x[2:5] = action[:3]
        x[5] = action[13]
        x[6] = 1.0
        state.get_mutable_vector(self._state).set_value(x)
