"""Torque-level hybrid force-position controller for the Rizon 4s."""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin
from pydrake.systems.framework import BasicVector, LeafSystem

from fvla_drake.config import ControllerConfig
from fvla_drake.robot_model import NUM_ARM_JOINTS, RizonModel
from fvla_drake.systems import hybrid_kernel as kernel
from fvla_drake.systems.hybrid_kernel import FAULT_INVALID_COMMAND, FAULT_NONE, FAULT_OVERLOAD
FAULT_NAMES = {FAULT_NONE: "none", FAULT_OVERLOAD: "overload", FAULT_INVALID_COMMAND: "invalid_command"}


class HybridForcePositionController(LeafSystem):
    """Hybrid force-position control in a task frame, computed from the controller's own model.

    @system
    name: HybridForcePositionController
    input_ports:
    - robot_state      (14: arm q rad, v rad/s)
    - measured_wrench  (6: contact wrench in the sensor frame S, [f N; tau Nm], from the F/T sensor)
    - target_pose      (7: target p_WE m, q_WE wxyz)
    - target_wrench    (6: target contact wrench, what the F/T sensor should read, in S; optional, 0)
    - selection        (6: 1 = force-controlled axis of the task frame, 0 = position; optional:
                        by default derived from target_wrench by the paper's threshold rule)
    output_ports:
    - joint_torques    (7: Nm, saturated at the effort limits)
    - fault            (1: 0 none, 1 overload, 2 invalid command; latched)
    - active_selection (6: the selection in force this step)
    @endsystem

    Rate: a periodic discrete update at `config.rate_hz` (1 kHz) computes the torques from the
    inputs sampled at that instant; the outputs are state outputs (a real 1 kHz loop's one-sample
    delay), so the controller never feeds through and costs one Python call per step.

    The task frame T is the target pose: its origin is the TCP E's target, its axes those of the
    target orientation (the sensor frame S is parallel to E, so a target wrench "in S" is read in T).
    With e the pose error and V the TCP's spatial velocity, both in T,
      position axes: F = K e - D V                    (task-space impedance)
      force axes:    F = f* + Kp_f (f* - f) + Ki_f int(f* - f) dt - D_f V
    where f is the wrench the tool applies to the world (minus the sensor's contact reading,
    moved from S's origin to E's) and f* the set-point, slewed towards the target at a bounded
    rate and started from the measured value when an axis switches to force control (bumpless).
    Then tau = J^T F + N (K_null (q0 - q) - D_null v) + h(q, v), N the dynamically consistent
    null-space projector, J, M, h from Pinocchio (not from the simulated plant).

    Safety: a contact wrench beyond the overload limits, or a non-finite or malformed command,
    latches the fault output; from then on the arm softly holds the pose it had at the fault.
    """

    def __init__(self, model: RizonModel, config: ControllerConfig | None = None,
                 initial_q: np.ndarray | None = None):
        super().__init__()
        config = config or ControllerConfig()
        validate_controller_config(config)
        self._config = config
        self._model = model
        self._dt = 1.0 / config.rate_hz
        self._thresh = np.array([config.force_axis_threshold_N] * 3 + [config.force_axis_threshold_Nm] * 3)
        self._zeros6 = np.zeros(6)
        self._zeros7 = np.zeros(NUM_ARM_JOINTS)
        q_init = np.asarray(config.nominal_posture if initial_q is None else initial_q, dtype=float)
        X_WS = model.frame_pose(q_init, "gripper_base")
        X_WE = model.frame_pose(q_init, "tcp")
        p_SE = (X_WS.inverse() * X_WE).translation.copy()   # E's origin in S: the TCP offset
        tau_max = model.effort_limit.copy()
        self._gains = kernel.pack_gains(config, p_SE, tau_max, self._dt)

        n = NUM_ARM_JOINTS
        self._in_state = self.DeclareVectorInputPort("robot_state", 2 * n)
        self._in_wrench = self.DeclareVectorInputPort("measured_wrench", 6)
        self._in_pose = self.DeclareVectorInputPort("target_pose", 7)
        self._in_target_wrench = self.DeclareVectorInputPort("target_wrench", 6)
        self._in_selection = self.DeclareVectorInputPort("selection", 6)

        h0 = model.evaluate(q_init, np.zeros(n)).h
        memory = np.zeros(kernel.MEM_SIZE)
        memory[kernel.MEM_HOLD:kernel.MEM_HOLD + 7] = model.ee_pose(q_init)
        self._tau = self.DeclareDiscreteState(np.clip(h0, -tau_max, tau_max))
        self._mem = self.DeclareDiscreteState(memory)
        self.DeclareStateOutputPort("joint_torques", self._tau)
        self.DeclareVectorOutputPort("fault", 1, self._calc_fault, {self.discrete_state_ticket(self._mem)})
        self.DeclareVectorOutputPort("active_selection", 6, self._calc_selection,
                                     {self.discrete_state_ticket(self._mem)})
        self.DeclarePeriodicDiscreteUpdateEvent(self._dt, 0.0, self._update)
        # Compile (or load from numba's cache) now, not inside the first simulation step.
        self._step(np.concatenate([q_init, np.zeros(n)]), np.zeros(6), model.ee_pose(q_init), self._zeros6,
                   self._zeros6, True, memory.copy(), np.zeros(n))

    @property
    def config(self) -> ControllerConfig:
        return self._config

    def selection_from_wrench(self, target_wrench: np.ndarray) -> np.ndarray:
        """The paper's rule: an axis whose |target| exceeds the threshold is force-controlled."""
        return (np.abs(np.asarray(target_wrench, dtype=float)) > self._thresh).astype(float)

    def _calc_fault(self, context, output) -> None:
        output.SetFromVector(context.get_discrete_state(self._mem).get_value()[kernel.MEM_FAULT:kernel.MEM_FAULT + 1])

    def _calc_selection(self, context, output) -> None:
        output.SetFromVector(context.get_discrete_state(self._mem).get_value()[kernel.MEM_SEL:kernel.MEM_SEL + 6])

    def _step(self, x, reading, target, wrench_cmd, selection, use_threshold, mem, tau) -> None:
        """Evaluates the model (Pinocchio) and runs the compiled step; writes `mem` and `tau` in place."""
        model, data = self._model.model, self._model.data
        q = x[:NUM_ARM_JOINTS]
        # What the step reads, without computeAllTerms' mass matrix, centre of mass, energies and
        # Jacobian time derivative: nle = rnea(q, v, 0) (gravity + Coriolis: computeAllTerms' nle
        # bit for bit, where nonLinearEffects is not), the joint Jacobians and placements.
        nle = pin.rnea(model, data, q, x[NUM_ARM_JOINTS:], self._zeros7)
        pin.computeJointJacobians(model, data, q)
        pin.updateFramePlacements(model, data)
        Minv = pin.computeMinverse(model, data, q)     # upper triangle; the kernel mirrors it
        J = pin.getFrameJacobian(model, data, self._model.ee_id, pin.LOCAL_WORLD_ALIGNED)  # [Jv; Jw]
        X_WE = data.oMf[self._model.ee_id]
        kernel.controller_step(x, J, Minv, nle, X_WE.rotation, X_WE.translation,
                               data.oMf[self._model.sensor_id].rotation, reading, target, wrench_cmd,
                               selection, use_threshold, mem, self._gains, tau)

    def _update(self, context, state) -> None:
        # The update's state starts as a copy of the current one: the kernel updates it in place.
        x = self._in_state.Eval(context)
        wrench_cmd = (self._in_target_wrench.Eval(context) if self._in_target_wrench.HasValue(context)
                      else self._zeros6)
        has_selection = self._in_selection.HasValue(context)
        selection = self._in_selection.Eval(context) if has_selection else self._zeros6
        self._step(x, self._in_wrench.Eval(context), self._in_pose.Eval(context), wrench_cmd, selection,
                   not has_selection, state.get_mutable_vector(self._mem).get_mutable_value(),
                   state.get_mutable_vector(self._tau).get_mutable_value())


def validate_controller_config(config: ControllerConfig) -> None:
    """Raises ValueError naming the first gain or limit that is negative, non-finite or mis-sized."""
    six = ("kp_pose", "kd_pose", "kp_force", "ki_force", "kd_force", "force_integral_limit", "force_slew_rate")
    for name in six:
        v = np.asarray(getattr(config, name), dtype=float)
        if v.shape != (6,):
            raise ValueError(f"ControllerConfig.{name} must have 6 entries [x, y, z, rx, ry, rz], got {v.shape[0] if v.ndim else v}")
        if not np.all(np.isfinite(v)) or np.any(v < 0):
            raise ValueError(f"ControllerConfig.{name} must be finite and >= 0, got {tuple(v)}")
    scalars = ("rate_hz", "integrate_above_N", "integrate_above_Nm", "force_axis_threshold_N", "force_axis_threshold_Nm", "kp_null", "kd_null",
               "overload_force_N", "overload_torque_Nm", "fault_gain_scale", "max_position_error_m",
               "max_rotation_error_rad")
    for name in scalars:
        v = float(getattr(config, name))
        if not math.isfinite(v) or v < 0:
            raise ValueError(f"ControllerConfig.{name} must be finite and >= 0, got {v}")
    if config.rate_hz <= 0:
        raise ValueError("ControllerConfig.rate_hz must be > 0")
    posture = np.asarray(config.nominal_posture, dtype=float)
    if posture.shape != (NUM_ARM_JOINTS,) or not np.all(np.isfinite(posture)):
        raise ValueError(f"ControllerConfig.nominal_posture must be {NUM_ARM_JOINTS} finite joint angles")
