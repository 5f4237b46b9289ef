"""The controller's own model of the Rizon 4s, in Pinocchio.

A real controller has only its own model of the arm, never the simulator's state: this module
loads the same URDF that the simulated plant is built from, locks the gripper fingers at their
mid stroke (their weight then counts as part of the tool), and gives the kinematics and
dynamics the controller and the EE-pose sensor need. Drake is not imported here.

Jacobians are returned in Drake's row order, angular first: `J_WE = [J_w; J_v]` (6 x 7), with
the velocity of frame E's origin, both expressed in W. (Pinocchio orders linear first.)
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pinocchio as pin

from fvla_drake.assets.make_rizon4s_urdf import URDF_PATH, FINGER_STROKE
from fvla_drake.config import ORIENTATION_HEMISPHERE_REF

ARM_JOINTS: tuple[str, ...] = tuple(f"joint{i}" for i in range(1, 8))
FINGER_JOINTS: tuple[str, ...] = ("left_finger_joint", "right_finger_joint")
NUM_ARM_JOINTS = 7
EE_FRAME = "tcp"
SENSOR_FRAME = "gripper_base"
"""The measuring weld's child frame: the F/T sensor frame S."""
FLANGE_FRAME = "flange"
BASE_FRAME = "base_link"


@dataclass
class Kinematics:
    """One evaluation of the model at (q, v)."""

    X_WE: pin.SE3
    J_WE: np.ndarray
    """6 x 7, angular rows first (Drake's order), expressed in W, at E's origin."""
    V_WE: np.ndarray
    """Spatial velocity [w; v] of E in W."""
    M: np.ndarray
    """Joint-space mass matrix, 7 x 7."""
    Minv: np.ndarray
    """Its inverse (articulated-body algorithm), 7 x 7."""
    h: np.ndarray
    """Gravity + Coriolis + centrifugal torques, 7."""
    R_WS: np.ndarray
    """Orientation of the sensor frame S in W (S and E are parallel)."""


class RizonModel:
    """Pinocchio model of the arm with the gripper locked, for one base pose in the world."""

    def __init__(self, urdf_path: str | Path = URDF_PATH, X_WB: pin.SE3 | None = None,
                 finger_lock: float = FINGER_STROKE / 2):
        urdf_path = Path(urdf_path)
        if not urdf_path.is_file():
            raise ValueError(f"robot model file not found: {urdf_path}")
        full = pin.buildModelFromUrdf(str(urdf_path))
        lock_ids = [full.getJointId(n) for n in FINGER_JOINTS]
        q_lock = pin.neutral(full)
        for jid in lock_ids:
            q_lock[full.joints[jid].idx_q] = finger_lock
        self.model = pin.buildReducedModel(full, lock_ids, q_lock)
        if X_WB is not None:
            # Put the base where the plant welds it: gravity is then in W.
            self.model.jointPlacements[1] = X_WB * self.model.jointPlacements[1]
            for fid in range(1, self.model.nframes):  # frame 0 is the universe, W itself
                f = self.model.frames[fid]
                if f.parentJoint == 0:
                    f.placement = X_WB * f.placement
        self.data = self.model.createData()
        self.ee_id = self.model.getFrameId(EE_FRAME)
        self.sensor_id = self.model.getFrameId(SENSOR_FRAME)
        self.flange_id = self.model.getFrameId(FLANGE_FRAME)
        self.lower = self.model.lowerPositionLimit.copy()
        self.upper = self.model.upperPositionLimit.copy()
        self.effort_limit = self.model.effortLimit.copy()
        iu = np.triu_indices(self.model.nv, 1)
        self._upper, self._lower = iu, (iu[1], iu[0])
        self._ang_first = np.array([3, 4, 5, 0, 1, 2])
        names = [self.model.names[i] for i in range(1, self.model.njoints)]
        if tuple(names) != ARM_JOINTS:
            raise ValueError(f"unexpected arm joints in {urdf_path}: {names}")

    @property
    def nq(self) -> int:
        return self.model.nq

    def frame_pose(self, q: np.ndarray, frame: str) -> pin.SE3:
        pin.framesForwardKinematics(self.model, self.data, q)
        return self.data.oMf[self.model.getFrameId(frame)].copy()

    def frame_jacobian(self, q: np.ndarray, frame: str) -> np.ndarray:
        """6 x 7 Jacobian of `frame`'s origin, angular rows first, expressed in W."""
        fid = self.model.getFrameId(frame)
        J = pin.computeFrameJacobian(self.model, self.data, q, fid, pin.LOCAL_WORLD_ALIGNED)
        return np.vstack([J[3:], J[:3]])

    def ee_pose(self, q: np.ndarray) -> np.ndarray:
        """[p_WE (3), q_WE (4, wxyz, in the reference hemisphere)]."""
        pin.framesForwardKinematics(self.model, self.data, q)
        return se3_to_pose7(self.data.oMf[self.ee_id])

    def evaluate(self, q: np.ndarray, v: np.ndarray) -> Kinematics:
        """Everything the controller needs, in one pass over the tree."""
        model, data = self.model, self.data
        pin.computeAllTerms(model, data, q, v)   # kinematics, Jacobians, M (upper), nle
        pin.updateFramePlacements(model, data)
        pin.computeMinverse(model, data, q)      # upper triangle
        lo, up = self._lower, self._upper
        M = data.M.copy()
        M[lo] = M[up]
        Minv = data.Minv.copy()
        Minv[lo] = Minv[up]
        J = pin.getFrameJacobian(model, data, self.ee_id, pin.LOCAL_WORLD_ALIGNED)
        J_WE = J[self._ang_first]
        return Kinematics(X_WE=data.oMf[self.ee_id].copy(), J_WE=J_WE, V_WE=J_WE @ v, M=M, Minv=Minv,
                          h=data.nle.copy(), R_WS=data.oMf[self.sensor_id].rotation.copy())


_HEMISPHERE = np.asarray(ORIENTATION_HEMISPHERE_REF)


def se3_to_pose7(X: pin.SE3) -> np.ndarray:
    """[p, q wxyz], q in the reference hemisphere (config.ORIENTATION_HEMISPHERE_REF)."""
    return np.concatenate([X.translation, matrix_to_quat_wxyz(X.rotation)])


def quat_wxyz_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrix of a (not necessarily unit) quaternion [w, x, y, z]."""
    quat = pin.Quaternion(float(q[0]), float(q[1]), float(q[2]), float(q[3]))
    quat.normalize()
    return quat.toRotationMatrix()


def cross3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a x b for 3-vectors (numpy's cross costs ~15 us a call, too much at 1 kHz)."""
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def matrix_to_quat_wxyz(R: np.ndarray) -> np.ndarray:
    """Quaternion [w, x, y, z] of R, in the reference hemisphere (q . REF >= 0, config.py)."""
    quat = pin.Quaternion(np.asarray(R, dtype=float))
    wxyz = np.array([quat.w, quat.x, quat.y, quat.z])
    return -wxyz if wxyz @ _HEMISPHERE < 0 else wxyz


def rotation_error(R_WT: np.ndarray, R_WE: np.ndarray) -> np.ndarray:
    """Axis-angle vector (in W) that rotates E onto the target T: log(R_WT R_WE^T)."""
    return pin.log3(R_WT @ R_WE.T)


def inverse_kinematics(model: "RizonModel", pose: np.ndarray, q_seed: np.ndarray, iterations: int = 200,
                       tol: float = 1e-7) -> np.ndarray:
    """Joint angles putting the TCP at `pose` [p, q wxyz]: damped least squares from `q_seed`,
    kept inside the joint limits. Raises ValueError if the pose is not reached (unreachable)."""
    q = np.asarray(q_seed, dtype=float).copy()
    target = pin.SE3(quat_wxyz_to_matrix(pose[3:]), np.asarray(pose[:3], dtype=float))
    err = np.inf
    for _ in range(iterations):
        X = model.frame_pose(q, EE_FRAME)
        e = np.concatenate([target.translation - X.translation, pin.log3(target.rotation @ X.rotation.T)])
        err = float(np.linalg.norm(e))
        if err < tol:
            return q
        J = model.frame_jacobian(q, EE_FRAME)          # [w; v]
        Jva = np.vstack([J[3:], J[:3]])
        dq = Jva.T @ np.linalg.solve(Jva @ Jva.T + 1e-6 * np.eye(6), e)
        q = np.clip(q + dq, model.lower + 1e-3, model.upper - 1e-3)
    if err > 1e-4:
        raise ValueError(f"inverse kinematics did not reach the pose {np.round(pose, 4)} (error {err:.2e})")
    return q
