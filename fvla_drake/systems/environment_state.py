"""Privileged world state of a task's objects and targets, as one vector: the dataset's labels."""

from __future__ import annotations

from typing import Callable, Mapping, Sequence

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform
from pydrake.systems.framework import LeafSystem

POSE_FIELDS = ("x", "y", "z", "qw", "qx", "qy", "qz")
"""The fields of a world pose: p_WB (m) and q_WB (wxyz, w >= 0)."""


def pose_names(prefix: str) -> tuple[str, ...]:
    """`prefix.x` .. `prefix.qz`: the names of an object's world pose."""
    return tuple(f"{prefix}.{f}" for f in POSE_FIELDS)


def pose_values(X_WB: RigidTransform) -> list[float]:
    """[x, y, z, qw, qx, qy, qz] of a world pose, the quaternion in the w >= 0 hemisphere."""
    q = X_WB.rotation().ToQuaternion()
    wxyz = np.array([q.w(), q.x(), q.y(), q.z()])
    if wxyz[0] < 0:
        wxyz = -wxyz
    return [*X_WB.translation().tolist(), *wxyz.tolist()]


EnvironmentStateFn = Callable[[Sequence[RigidTransform], Mapping[str, np.ndarray]], Sequence[float]]
"""values = fn(body poses (indexed by BodyIndex), {extra input name: its value})."""


class EnvironmentState(LeafSystem):
    """The task's privileged world state (object poses, targets, the dirt left) as one vector.

    @system
    name: EnvironmentState
    input_ports:
    - body_poses         (abstract list of RigidTransform: the plant's body_poses, privileged)
    - (the task's further station outputs, by name, e.g. dirt_wiped (N))
    output_ports:
    - environment_state  (len(names): the values of `names`, SI units, quaternions wxyz w >= 0)
    @endsystem

    No state, no events: the output is computed from the inputs when it is read (the dataset's
    FrameRecorder, 10 Hz), so adding the system changes no trajectory. The task defines the
    fields and their values (`Task.environment_state_names`, `Task.environment_state_reader`).
    Only the recorder reads it: no policy is ever connected to it.
    """

    def __init__(self, names: Sequence[str], fn: EnvironmentStateFn, inputs: Mapping[str, int] | None = None):
        super().__init__()
        self.names = tuple(names)
        if not self.names:
            raise ValueError("EnvironmentState needs at least one field")
        self._fn = fn
        self._poses = self.DeclareAbstractInputPort("body_poses", AbstractValue.Make([RigidTransform()]))
        self._inputs = {name: self.DeclareVectorInputPort(name, int(size)) for name, size in (inputs or {}).items()}
        self.DeclareVectorOutputPort("environment_state", len(self.names), self._calc)

    def _calc(self, context, output) -> None:
        extra = {name: np.asarray(port.Eval(context)) for name, port in self._inputs.items()}
        values = np.asarray(self._fn(self._poses.Eval(context), extra), dtype=np.float64)
        if values.shape != (len(self.names),):
            raise ValueError(f"environment state: {values.shape[0] if values.ndim else 0} values for "
                             f"{len(self.names)} names {self.names}")
        output.SetFromVector(values)
