"""Turns hybrid actions at the action rate into smooth 1 kHz set-points for the controller."""

from __future__ import annotations

import numpy as np
from pydrake.systems.framework import LeafSystem

from fvla_drake.config import RATES
from fvla_drake.systems.hybrid_kernel import interpolate_pose


class SetpointInterpolator(LeafSystem):
    """Linear (position) and spherical-linear (orientation) interpolation between action steps.

    @system
    name: SetpointInterpolator
    input_ports:
    - action        (14: [target p_WE (3), q_WE wxyz (4), target contact wrench in S (6),
                     gripper opening m (1)], absolute targets, held at the action rate)
    output_ports:
    - target_pose   (7: to the controller, moving smoothly at the control rate)
    - target_wrench (6)
    - gripper_command (1)
    @endsystem

    Rate: samples `action` every 1 / `action_hz` s (at `offset`, after the policy's step) and, at `control_hz`, moves the pose target
    from the previous action's pose to the new one over one action period (one period of
    latency, no steps at 1 kHz). The wrench and gripper targets are passed on at the action
    rate: the controller slews its force set-point and the gripper driver its fingers.
    """

    def __init__(self, initial_pose: np.ndarray, action_hz: float = RATES.frame_hz,
                 control_hz: float = RATES.plant_hz, initial_gripper: float = 0.06, offset: float = 0.0):
        super().__init__()
        pose0 = np.asarray(initial_pose, dtype=float)
        if pose0.shape != (7,):
            raise ValueError(f"initial_pose must have 7 values, got {pose0.shape}")
        self._period = 1.0 / action_hz
        self._dt = 1.0 / control_hz
        self.DeclareVectorInputPort("action", 14)
        # [previous pose (7), next pose (7), wrench (6), gripper (1), t_next_start (1)]
        x0 = np.concatenate([pose0, pose0, np.zeros(6), [initial_gripper], [0.0]])
        self._segment = self.DeclareDiscreteState(x0)
        # One state group per output, so that every output is a state output (no Python call
        # when the controller reads it at 1 kHz).
        self._pose = self.DeclareDiscreteState(pose0)
        self._wrench = self.DeclareDiscreteState(np.zeros(6))
        self._gripper = self.DeclareDiscreteState(np.array([float(initial_gripper)]))
        self.DeclareStateOutputPort("target_pose", self._pose)
        self.DeclareStateOutputPort("target_wrench", self._wrench)
        self.DeclareStateOutputPort("gripper_command", self._gripper)
        self.DeclarePeriodicDiscreteUpdateEvent(self._period, offset, self._sample)
        self.DeclarePeriodicDiscreteUpdateEvent(self._dt, 0.0, self._interpolate)

    def _sample(self, context, state) -> None:
        seg = state.get_mutable_vector(self._segment).get_mutable_value()
        action = self.get_input_port(0).Eval(context)
        seg[:7] = context.get_discrete_state(self._pose).get_value()   # start from where the set-point is now
        seg[7:14] = action[:7]
        seg[14:20] = action[7:13]
        seg[20] = action[13]
        seg[21] = context.get_time()

    def _interpolate(self, context, state) -> None:
        # The update starts from the current state: only what changes is written.
        seg = context.get_discrete_state(self._segment).get_value()
        wrench = state.get_mutable_vector(self._wrench).get_mutable_value()
        wrench[:] = seg[14:20]
        state.get_mutable_vector(self._gripper).get_mutable_value()[0] = seg[20]
        s = min(1.0, max(0.0, (context.get_time() - seg[21]) / self._period))
        state.get_mutable_vector(self._pose).get_mutable_value()[:] = interpolate_pose(seg[:7], seg[7:14], s)
