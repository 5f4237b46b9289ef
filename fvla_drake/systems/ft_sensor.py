"""A 6-axis force/torque sensor modelled by a weld joint and its reaction force."""

from __future__ import annotations

import math

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform
from pydrake.multibody.math import SpatialForce
from pydrake.multibody.plant import MultibodyPlant
from pydrake.multibody.tree import Joint
from numba import njit
from pydrake.systems.framework import BasicVector, LeafSystem

from fvla_drake.config import GRAVITY, FTSensorConfig
from fvla_drake.robot_model import cross3


_NOISE_BLOCK = 1024


class ForceTorqueSensor(LeafSystem):
    """The wrench a real 6-axis F/T sensor reports, from a weld joint's reaction force.

    @system
    name: ForceTorqueSensor
    input_ports:
    - reaction_forces  (abstract list of SpatialForce: the plant's reaction_forces port)
    - body_poses       (abstract list of RigidTransform: the plant's body_poses port)
    output_ports:
    - wrench           (6: [fx, fy, fz, tx, ty, tz], N and Nm, in the sensor frame S)
    - contact_wrench   (6: the same with the tool's own weight removed)
    @endsystem

    Rate: sampled at `config.rate_hz` (300 Hz by default, the paper's sensor) and held between
    samples (zero-order hold); both outputs are state outputs, so they never feed through.

    The plant reports F_CJc_Jc: the force on the weld's CHILD body (the tool side) at the child's
    joint frame Jc, expressed in Jc. Jc is the sensor frame S. A real sensor reports the force
    that the tool exerts on the sensor, the opposite: `wrench = -F_CJc_Jc`, reordered force first.
    To that the sensor adds its bias and seeded Gaussian noise, then a first-order low-pass.

    `contact_wrench` subtracts what the tool's weight alone would read at the current sensor
    orientation R_WS (from forward kinematics, as a real robot computes it): the tool's mass and
    centre of mass are those of the bodies kinematically below the weld. Inertial forces of the
    accelerating tool are not removed, as on a real sensor. A grasped object is not part of the
    tool: its weight is contact.

    Noise is a pure function of (seed, sample index), so a simulation is reproducible whatever
    else shares the process, and a context re-run gives the same readings.
    """

    def __init__(self, plant: MultibodyPlant, weld_joint: Joint, config: FTSensorConfig | None = None,
                 tool_body_indices=None):
        super().__init__()
        config = config or FTSensorConfig()
        _validate(config)
        self._config = config
        self._joint_index = int(weld_joint.index())
        self._period = 1.0 / config.rate_hz
        self._noise_std = np.asarray(config.noise_std, dtype=float)
        self._bias = np.asarray(config.bias, dtype=float)
        self._has_noise = bool(np.any(self._noise_std))
        self._zeros6 = np.zeros(6)
        self._noise_block_index = -1
        self._noise_block = None
        self._alpha = 1.0 if config.cutoff_hz <= 0 else 1.0 - math.exp(-2 * math.pi * config.cutoff_hz * self._period)
        child = weld_joint.child_body()
        self._child_body_index = int(child.index())
        if tool_body_indices is None:
            tool_body_indices = _subtree_bodies(plant, child)
        ctx = plant.CreateDefaultContext()
        M_TJc_Jc = plant.CalcSpatialInertia(ctx, weld_joint.frame_on_child(), list(tool_body_indices))
        self.tool_mass = float(M_TJc_Jc.get_mass())
        self.p_SC = np.asarray(M_TJc_Jc.get_com()).copy()
        """The tool's centre of mass in S, m."""
        # X_BcJc: the child-side joint frame in the child body (identity for a URDF weld).
        self._X_BJc = weld_joint.frame_on_child().GetFixedPoseInBodyFrame()
        self._Jc_is_body = bool(self._X_BJc.IsExactlyIdentity())
        self._weight_W = np.array([0.0, 0.0, -GRAVITY * self.tool_mass])

        self._in_forces = self.DeclareAbstractInputPort("reaction_forces", AbstractValue.Make([SpatialForce()]))
        self._in_poses = self.DeclareAbstractInputPort("body_poses", AbstractValue.Make([RigidTransform()]))
        self._raw_index = self.DeclareDiscreteState(6)
        self._contact_index = self.DeclareDiscreteState(6)
        self.DeclareStateOutputPort("wrench", self._raw_index)
        self.DeclareStateOutputPort("contact_wrench", self._contact_index)
        self.DeclarePeriodicDiscreteUpdateEvent(self._period, 0.0, self._sample)

    @property
    def config(self) -> FTSensorConfig:
        return self._config

    def weight_wrench(self, R_WS: np.ndarray) -> np.ndarray:
        """What the tool's weight alone reads in S at orientation R_WS, [f; tau]."""
        f_S = R_WS.T @ np.array([0.0, 0.0, -GRAVITY * self.tool_mass])
        return np.concatenate([f_S, cross3(self.p_SC, f_S)])

    def _noise(self, sample: int) -> np.ndarray:
        """Noise of sample n: row n % 1024 of block n // 1024, a pure function of (seed, block)."""
        if not self._has_noise:
            return self._zeros6
        block = sample // _NOISE_BLOCK
        if block != self._noise_block_index:
            rng = np.random.Generator(np.random.PCG64([self._config.seed, block]))
            self._noise_block = rng.standard_normal((_NOISE_BLOCK, 6)) * self._noise_std
            self._noise_block_index = block
        return self._noise_block[sample % _NOISE_BLOCK]

    def _sample(self, context, discrete_state) -> None:
        # The update starts from the current state; the compiled kernel overwrites both groups.
        F_CJc_Jc = self._in_forces.Eval(context)[self._joint_index]
        sample = int(round(context.get_time() / self._period))
        X_WB = self._in_poses.Eval(context)[self._child_body_index]
        R_WS = (X_WB.rotation() if self._Jc_is_body else (X_WB @ self._X_BJc).rotation()).matrix()
        _sample_kernel(F_CJc_Jc.get_coeffs(), self._bias, self._noise(sample), sample == 0, self._alpha, R_WS,
                       self._weight_W, self.p_SC, discrete_state.get_mutable_vector(self._raw_index).get_mutable_value(),
                       discrete_state.get_mutable_vector(self._contact_index).get_mutable_value())


@njit(cache=True)
def _sample_kernel(F_coeffs, bias, noise, first, alpha, R_WS, weight_W, p_SC, raw, contact):
    """One sample, in place: raw <- low-pass(-F reordered [f; tau] + bias + noise), contact <- raw
    minus the tool's weight at R_WS. F_coeffs: Drake's SpatialForce coefficients [tau; f]; `raw`
    holds the previous filtered sample on entry. The same operations, in the same order, as
    the numpy expressions of `ForceTorqueSensor.weight_wrench`."""
    f_S = np.empty(3)
    for i in range(3):
        # R_WS.T @ weight_W with weight_W = [0, 0, -g m]: the two zero products add exactly 0.
        f_S[i] = R_WS[0, i] * weight_W[0] + R_WS[1, i] * weight_W[1] + R_WS[2, i] * weight_W[2]
    w = np.empty(6)
    w[0], w[1], w[2] = f_S[0], f_S[1], f_S[2]
    w[3] = p_SC[1] * f_S[2] - p_SC[2] * f_S[1]
    w[4] = p_SC[2] * f_S[0] - p_SC[0] * f_S[2]
    w[5] = p_SC[0] * f_S[1] - p_SC[1] * f_S[0]
    for i in range(6):
        true_i = -F_coeffs[i + 3] if i < 3 else -F_coeffs[i - 3]
        measured = true_i + bias[i] + noise[i]
        filtered = measured if first else raw[i] + alpha * (measured - raw[i])
        raw[i] = filtered
        contact[i] = filtered - w[i]


def _validate(config: FTSensorConfig) -> None:
    if not (math.isfinite(config.rate_hz) and config.rate_hz > 0):
        raise ValueError(f"FTSensorConfig.rate_hz must be positive and finite, got {config.rate_hz}")
    for name in ("noise_std", "bias"):
        v = np.asarray(getattr(config, name), dtype=float)
        if v.shape != (6,) or not np.all(np.isfinite(v)):
            raise ValueError(f"FTSensorConfig.{name} must be 6 finite numbers, got {getattr(config, name)}")
    if np.any(np.asarray(config.noise_std) < 0):
        raise ValueError(f"FTSensorConfig.noise_std must be >= 0, got {config.noise_std}")
    if not math.isfinite(config.cutoff_hz):
        raise ValueError(f"FTSensorConfig.cutoff_hz must be finite, got {config.cutoff_hz}")


def _subtree_bodies(plant: MultibodyPlant, root) -> list:
    """`root` and every body of its model instance whose joint path to the world passes through it."""
    instance = root.model_instance()
    parent_of = {}
    for j in plant.GetJointIndices(instance):
        joint = plant.get_joint(j)
        parent_of[int(joint.child_body().index())] = int(joint.parent_body().index())
    out = []
    for b in plant.GetBodyIndices(instance):
        k = int(b)
        while k in parent_of and k != int(root.index()):
            k = parent_of[k]
        if k == int(root.index()):
            out.append(b)
    return out
