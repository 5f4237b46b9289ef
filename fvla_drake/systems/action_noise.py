"""DART-style noise on the executed free-space motion of a demonstration (data generation only)."""

from __future__ import annotations

import math

import numpy as np
from pydrake.systems.framework import LeafSystem

from fvla_drake.config import RATES, ActionNoiseConfig, ControllerConfig


NOISE_MODES = ("held", "ou")


class ActionNoise(LeafSystem):
    """Adds a random horizontal offset to the pose target of an absolute hybrid action.

    @system
    name: ActionNoise
    input_ports:
    - action    (14: absolute [target p_WE (3, m), q_WE wxyz (4), target contact wrench in S
                 (6, N and Nm), gripper opening (1, m)], from the demonstrator)
    - contact_wrench (6: the F/T sensor's contact wrench in S, N and Nm; optional: unconnected,
                 no sensed contact)
    - perturbable (1: the demonstrator's say, 1 = its current motion may be perturbed, 0 = not,
                 e.g. a search through a medium; optional: unconnected, always 1)
    output_ports:
    - action    (14: the same, with p_WE[0:2] + offset (m); the other 12 values passed on)
    - offset    (2: the current offset, m, for logs and tests)
    @endsystem

    Rate: the offset is a discrete state updated at the action rate (10 Hz) at `offset_s`
    (between the demonstrator's step and the interpolator's sample); the output is the input
    plus the held offset (direct feedthrough). The offset is active while the action is a
    free-space transfer (no force axis: every |target force| below the controller's axis
    threshold; the commanded position moving horizontally at least `min_speed_m_s`; the gripper
    command unchanged; the sensed contact force at most `release_force_N`; the demonstrator's `perturbable` flag set). Mode "held" also counts a fast vertical move (a descent or a lift at
    `min_speed_m_s` or more, 3-D; the guarded approaches are slower) as a move, whose holds last
    at most `descent_hold_max_s`: a move's first step draws an offset (norm uniform in
    `hold_norm_range` x `sigma_m`, direction uniform) and a hold time; the offset stays constant
    until that time has passed or the move ends, then is released to zero at once; while a
    transfer runs with none, a new one starts with probability `hold_rate_hz` x dt per step (a
    descent gets only the one at its start). Mode "ou": an Ornstein-Uhlenbeck process of stationary std `sigma_m` and correlation
    time `tau_s` while active, decaying with `decay_tau_s` otherwise. The norm is clipped to
    `max_offset_m`. Step k's draws come from numpy Generator([seed, k]), so a trial is a function
    of its seed.

    The recorder of a demonstration reads the demonstrator's clean action, not this output:
    the dataset's action labels are the expert's command, its states the perturbed motion.
    """

    def __init__(self, config: ActionNoiseConfig, rate_hz: float = RATES.frame_hz, offset_s: float = 1.5e-3,
                 force_threshold_N: float = ControllerConfig().force_axis_threshold_N):
        super().__init__()
        check_config(config)
        self._cfg = config
        self._dt = 1.0 / rate_hz
        self._force_threshold = float(force_threshold_N)
        self._in = self.DeclareVectorInputPort("action", 14)
        self._wrench = self.DeclareVectorInputPort("contact_wrench", 6)
        self._perturbable = self.DeclareVectorInputPort("perturbable", 1)
        # [offset x, offset y, previous commanded p (3), previous gripper, have previous,
        #  hold time left (s), active at the previous step]
        self._state = self.DeclareDiscreteState(np.zeros(9))
        self.DeclareVectorOutputPort("action", 14, self._output)
        self.DeclareVectorOutputPort("offset", 2, lambda c, o: o.SetFromVector(c.get_discrete_state(self._state).get_value()[:2]),
                                     {self.discrete_state_ticket(self._state)})
        self.DeclarePeriodicDiscreteUpdateEvent(self._dt, offset_s, self._update)

    def _output(self, context, out) -> None:
        action = np.array(self._in.Eval(context), dtype=float)
        action[:2] += context.get_discrete_state(self._state).get_value()[:2]
        out.SetFromVector(action)

    def active(self, action: np.ndarray, previous_p: np.ndarray, previous_gripper: float) -> bool:
        """Whether `action` is a free-space transfer (see the class docstring)."""
        speed = float(np.linalg.norm(action[:2] - previous_p[:2])) / self._dt
        return bool(self._free(action, previous_gripper) and speed >= self._cfg.min_speed_m_s)

    def descending(self, action: np.ndarray, previous_p: np.ndarray, previous_gripper: float) -> bool:
        """Whether `action` is a fast vertical free-space move ("held": see the class docstring)."""
        speed = float(np.linalg.norm(action[:3] - previous_p)) / self._dt
        return bool(self._free(action, previous_gripper) and speed >= self._cfg.min_speed_m_s)

    def _free(self, action: np.ndarray, previous_gripper: float) -> bool:
        return bool(np.all(np.abs(action[7:10]) <= self._force_threshold) and abs(action[13] - previous_gripper) < 1e-6)

    def _update(self, context, state) -> None:
        c = self._cfg
        x = context.get_discrete_state(self._state).get_value().copy()
        action = np.asarray(self._in.Eval(context), dtype=float)
        delta = x[:2]
        touching = self._wrench.HasValue(context) and \
            float(np.linalg.norm(np.asarray(self._wrench.Eval(context))[:3])) > c.release_force_N
        if self._perturbable.HasValue(context) and float(self._perturbable.Eval(context)[0]) < 0.5:
            touching = True                               # the demonstrator forbids it: as in contact
        active = bool(x[6] > 0 and c.sigma_m > 0 and not touching and self.active(action, x[2:5], x[5]))
        k = int(round(context.get_time() / self._dt))
        if c.mode == "ou":
            if active:
                a = math.exp(-self._dt / c.tau_s)
                draw = np.random.default_rng([int(c.seed), k]).standard_normal(2)
                delta = a * delta + c.sigma_m * math.sqrt(1.0 - a * a) * draw
            else:
                delta = math.exp(-self._dt / c.decay_tau_s) * delta
        else:
            moving = bool(x[6] > 0 and c.sigma_m > 0 and not touching and self.descending(action, x[2:5], x[5]))
            delta, x[7] = self._held(delta, float(x[7]), active, moving, bool(x[8] > 0), k)
            active = moving
        norm = float(np.linalg.norm(delta))
        if norm > c.max_offset_m:
            delta = delta * (c.max_offset_m / norm)
        x[:2] = delta
        x[2:5] = action[:3]
        x[5] = action[13]
        x[6] = 1.0
        x[8] = 1.0 if active else 0.0
        state.get_mutable_vector(self._state).set_value(x)

    def _held(self, delta: np.ndarray, left_s: float, transfer: bool, moving: bool, was_moving: bool, k: int):
        """One step of the held offset: (offset, hold time left). `transfer`: a horizontal
        free-space transfer; `moving`: any fast free-space move (a transfer, a descent, a lift)."""
        c = self._cfg
        if not moving:
            return np.zeros(2), 0.0                       # the move ended: released at once
        if not transfer:
            left_s = min(left_s, c.descent_hold_max_s)    # a descent: its hold ends early
        if left_s > 0:
            left_s -= self._dt
            return (delta, left_s) if left_s > 1e-9 else (np.zeros(2), 0.0)
        rng = np.random.default_rng([int(c.seed), k, 1])
        u = rng.random(4)
        if was_moving and (not transfer or u[0] >= c.hold_rate_hz * self._dt):
            return np.zeros(2), 0.0                       # no new hold this step (a descent: only at its start)
        lo, hi = c.hold_norm_range
        norm = c.sigma_m * (lo + (hi - lo) * u[1])
        angle = 2.0 * math.pi * u[2]
        d0, d1 = c.hold_duration_range_s
        duration = d0 + (d1 - d0) * u[3]
        if not transfer:
            duration = min(duration, c.descent_hold_max_s)
        return norm * np.array([math.cos(angle), math.sin(angle)]), duration


def check_config(config: ActionNoiseConfig) -> None:
    """Raises ValueError naming the bad field of an ActionNoiseConfig."""
    c = config
    if c.mode not in NOISE_MODES:
        raise ValueError(f"ActionNoise: mode must be one of {', '.join(NOISE_MODES)}, got '{c.mode}'")
    if not (c.sigma_m >= 0 and c.tau_s > 0 and c.decay_tau_s > 0 and c.max_offset_m >= 0 and c.seed >= 0):
        raise ValueError(f"ActionNoise: sigma_m, max_offset_m and seed must be >= 0 and the time constants > 0, "
                         f"got {c}")
    if not c.release_force_N > 0:
        raise ValueError(f"ActionNoise: release_force_N must be > 0 N, got {c.release_force_N}")
    lo, hi = c.hold_norm_range
    d0, d1 = c.hold_duration_range_s
    if not (0 <= lo <= hi and 0 < d0 <= d1 and c.hold_rate_hz >= 0):
        raise ValueError(f"ActionNoise: hold_norm_range must be 0 <= lo <= hi, hold_duration_range_s 0 < lo <= hi "
                         f"and hold_rate_hz >= 0, got {c.hold_norm_range}, {c.hold_duration_range_s}, {c.hold_rate_hz}")
