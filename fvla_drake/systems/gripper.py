"""Driver of the AG-95-like parallel gripper."""

from __future__ import annotations

import math

import numpy as np
from pydrake.systems.framework import LeafSystem

from fvla_drake.config import GRIP_FORCE_RANGE_N, GRIPPER_MAX_OPENING_M, GripperConfig


class GripperDriver(LeafSystem):
    """Position target with a force limit, as the AG-95's own controller takes it.

    @system
    name: GripperDriver
    input_ports:
    - command        (1: target opening between the finger pads, m, clipped to [0, GRIPPER_MAX_OPENING_M])
    output_ports:
    - desired_state  (4: [q_left, q_right, v_left, v_right], m and m/s, per finger)
    @endsystem

    Rate: a periodic update at `config.rate_hz` (100 Hz) moves each finger's target towards
    half the commanded opening at most `config.max_speed`; the output is a state output.

    The plant's own PD actuators on the finger joints (gains `config.kp`, `config.kd`, effort
    limit `config.grip_force_N`, set by the station) track that target implicitly inside the
    contact solver, so the grip force saturates at the configured limit when the fingers close
    on an object, as the real gripper's force setting does.
    """

    def __init__(self, config: GripperConfig | None = None, initial_opening: float = 0.06):
        super().__init__()
        config = config or GripperConfig()
        validate_gripper_config(config)
        self._config = config
        self._dt = 1.0 / config.rate_hz
        self.DeclareVectorInputPort("command", 1)
        half = float(np.clip(initial_opening, 0.0, GRIPPER_MAX_OPENING_M)) / 2
        self._state = self.DeclareDiscreteState(np.array([half, half, 0.0, 0.0]))
        self.DeclareStateOutputPort("desired_state", self._state)
        self.DeclarePeriodicDiscreteUpdateEvent(self._dt, 0.0, self._update)

    def _update(self, context, state) -> None:
        cmd = float(self.get_input_port(0).Eval(context)[0])
        x = context.get_discrete_state(self._state).get_value()
        if not math.isfinite(cmd):
            cmd = x[0] + x[1]                       # hold on a malformed command
        goal = float(np.clip(cmd, 0.0, GRIPPER_MAX_OPENING_M)) / 2
        step = self._config.max_speed * self._dt
        q = x[:2] + np.clip(goal - x[:2], -step, step)
        v = (q - x[:2]) / self._dt
        state.get_mutable_vector(self._state).set_value(np.concatenate([q, v]))


def validate_gripper_config(config: GripperConfig) -> None:
    lo, hi = GRIP_FORCE_RANGE_N
    if not (lo <= config.grip_force_N <= hi):
        raise ValueError(f"GripperConfig.grip_force_N must be within the AG-95 range {lo}-{hi} N, got {config.grip_force_N}")
    for name in ("kp", "kd", "max_speed", "rate_hz"):
        v = float(getattr(config, name))
        if not (math.isfinite(v) and v > 0):
            raise ValueError(f"GripperConfig.{name} must be positive and finite, got {v}")
