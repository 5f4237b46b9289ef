"""Dirt markers: flat coloured patches on a surface that a wiper removes by pressing over them.

The markers are geometry of their own SceneGraph source (not of the MultibodyPlant): one frame
and one thin disc per marker, with an illustration role (Meshcat, HTML replays) and a perception
role with a RenderLabel (the RGB cameras). They have no proximity role, so they never touch
anything. Each marker rides on one plant body (the board, the vase): its pose in W is that body's
pose times the marker's fixed pose on it. A wiped marker's frame is moved far below the table, so
it vanishes from the cameras and from the replay alike, from inside the diagram.

The wipe rule (robosuite's Wipe task, made force-aware): at each sample (50 Hz) a marker M is
wiped when all of these hold for the wiper's face frame F (origin at the centre of the wiper's
contact face, z the face's outward normal, towards the surface):
- M lies within the face's footprint: |x_FM| <= hx and |y_FM| <= hy;
- the face touches the surface at M: |z_FM| <= touch_tolerance (a sponge conforms by about that
  much, so a flat face wipes a curved surface over a strip, not only along one line);
- M faces the wiper: the marker's normal is within max_normal_angle of -z_F;
- the normal contact force between the wiper and the surface body (the sum over their contact
  points, privileged: from the plant's contact results) is inside the force window. robosuite
  counts contact above 1 N and fails above 60 N; here too light a touch does not clean and too
  hard a press does not either (the window's upper bound), which is what makes force matter.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.geometry import (Cylinder, FramePoseVector, GeometryFrame, GeometryInstance,
                              MakePhongIllustrationProperties, PerceptionProperties, RenderLabel,
                              Rgba)
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.multibody.plant import ContactResults
from pydrake.systems.framework import LeafSystem


@dataclass(frozen=True)
class DirtMarkerConfig:
    """Every number of the markers and of the wipe rule."""

    radius_m: float = 0.0065
    """Radius of one patch (a 1.3 cm spot: about one pixel of the 96 x 96 third-person views)."""
    thickness_m: float = 0.0006
    lift_m: float = 0.0008
    """The patch's centre stands this far off the surface (no z-fighting; on a curved surface a
    flat patch's rim sinks by r^2 / 2R, 0.4 mm for R = 5 cm)."""
    lift_step_m: float = 1e-5
    """Marker i stands a further i * lift_step_m off the surface: two overlapping markers are
    never coplanar (an exact depth tie is drawn in the renderer's order). Images only."""
    rgba: tuple[float, float, float, float] = (0.33, 0.22, 0.09, 1.0)
    """Dirt brown."""
    render_label: int = 30001
    """The markers' RenderLabel (plant geometry is labelled by body index, far below this)."""
    rate_hz: float = 50.0
    force_window_N: tuple[float, float] = (6.0, 20.0)
    """A marker is wiped only while the wiper's normal force on the surface is inside this."""
    touch_tolerance_m: float = 0.004
    """Largest gap (or overlap) between the wiper's face and a marker that still counts as touching."""
    max_normal_angle_deg: float = 45.0
    hidden_position_m: tuple[float, float, float] = (0.0, 0.0, -10.0)
    """Where a wiped marker's frame goes: far below the table, outside every camera's view."""


class DirtMarkers(LeafSystem):
    """Dirt markers on one plant body, wiped by another body's face under a normal force window.

    @system
    name: DirtMarkers
    input_ports:
    - body_poses       (abstract list of RigidTransform: the plant's body_poses port)
    - contact_results  (abstract ContactResults: the plant's contact_results port)
    output_ports:
    - geometry_pose    (abstract FramePoseVector: to scene_graph.get_source_pose_port(source_id))
    - wiped            (N: 1.0 for each wiped marker, else 0.0)
    - wipe_force       (1: normal contact force between wiper and surface at the last sample, N)
    @endsystem

    Rate: a periodic discrete update at `config.rate_hz` (50 Hz) samples the poses and the contact
    force and latches newly wiped markers; every output is computed from that state only (the
    surface body's pose is held in the state too), so the markers' poses are recomputed at 50 Hz,
    not at every plant step, and no output feeds through from the plant (no algebraic loop with
    SceneGraph, whose query the plant's contact depends on). This is the environment, not a
    controller: it reads privileged state.
    """

    def __init__(self, plant, scene_graph, surface_body, p_BM: np.ndarray, n_BM: np.ndarray, wiper_body,
                 X_PF: RigidTransform, wiper_half_extents: tuple[float, float],
                 config: DirtMarkerConfig | None = None, name: str = "dirt_markers"):
        """`surface_body` B carries the markers at p_BM (N x 3, on the surface) with outward
        normals n_BM (N x 3). `wiper_body` P's contact face is the frame F at X_PF, with
        half-extents (hx, hy) along F's x and y. The plant must be finalized."""
        super().__init__()
        self.set_name(name)
        self.config = config = config or DirtMarkerConfig()
        p_BM = np.atleast_2d(np.asarray(p_BM, dtype=float))
        n_BM = np.atleast_2d(np.asarray(n_BM, dtype=float))
        if p_BM.ndim != 2 or p_BM.shape[1] != 3 or p_BM.shape != n_BM.shape or len(p_BM) == 0:
            raise ValueError(f"p_BM and n_BM must both be N x 3 with N >= 1, got {p_BM.shape} and {n_BM.shape}")
        lo, hi = config.force_window_N
        if not (0.0 <= lo < hi):
            raise ValueError(f"DirtMarkerConfig.force_window_N must be 0 <= lo < hi, got {config.force_window_N}")
        if not (config.rate_hz > 0 and config.touch_tolerance_m >= 0 and min(wiper_half_extents) > 0):
            raise ValueError("DirtMarkers: rate_hz, touch_tolerance_m and wiper_half_extents must be positive")
        n_BM = n_BM / np.linalg.norm(n_BM, axis=1, keepdims=True)
        self.num_markers = n = len(p_BM)
        self._p_BM, self._n_BM = p_BM, n_BM
        self._surface = int(surface_body.index())
        self._wiper = int(wiper_body.index())
        self._X_PF = X_PF
        self._hx, self._hy = (float(v) for v in wiper_half_extents)
        self._cos_max = math.cos(math.radians(config.max_normal_angle_deg))
        self._X_hidden = RigidTransform(np.asarray(config.hidden_position_m, dtype=float))

        # Each patch's pose on the body: its disc axis (z) along the surface normal.
        self._X_BM = []
        for i, (p, nrm) in enumerate(zip(p_BM, n_BM)):
            self._X_BM.append(RigidTransform(_rotation_with_z(nrm), p + (config.lift_m + i * config.lift_step_m) * nrm))

        # SceneGraph: a source of our own, one frame + one disc per marker.
        self.source_id = scene_graph.RegisterSource(name)
        self.frame_ids = []
        self.geometry_ids = []
        rgba = Rgba(*config.rgba)
        for i in range(n):
            frame_id = scene_graph.RegisterFrame(self.source_id, GeometryFrame(f"{name}_{i}"))
            geometry_id = scene_graph.RegisterGeometry(self.source_id, frame_id, GeometryInstance(
                RigidTransform(), Cylinder(config.radius_m, config.thickness_m), f"{name}_{i}"))
            scene_graph.AssignRole(self.source_id, geometry_id, MakePhongIllustrationProperties(config.rgba))
            perception = PerceptionProperties()
            perception.AddProperty("phong", "diffuse", rgba)
            perception.AddProperty("label", "id", RenderLabel(config.render_label))
            scene_graph.AssignRole(self.source_id, geometry_id, perception)
            self.frame_ids.append(frame_id)
            self.geometry_ids.append(geometry_id)

        # State: [wiped (N), wipe force (1), X_WB (R row-major 9, p 3)], from the default context.
        X_WB0 = plant.EvalBodyPoseInWorld(plant.CreateDefaultContext(), surface_body)
        x0 = np.concatenate([np.zeros(n), [0.0], _pack(X_WB0)])
        self._n = n
        self._state = self.DeclareDiscreteState(x0)
        ticket = {self.discrete_state_ticket(self._state)}
        self._poses_in = self.DeclareAbstractInputPort("body_poses", AbstractValue.Make([RigidTransform()]))
        self._contact_in = self.DeclareAbstractInputPort("contact_results", AbstractValue.Make(ContactResults()))
        self.DeclareAbstractOutputPort("geometry_pose", lambda: AbstractValue.Make(FramePoseVector()),
                                       self._calc_poses, prerequisites_of_calc=ticket)
        self.DeclareVectorOutputPort("wiped", n, self._calc_wiped, prerequisites_of_calc=ticket)
        self.DeclareVectorOutputPort("wipe_force", 1, self._calc_force, prerequisites_of_calc=ticket)
        self.DeclarePeriodicDiscreteUpdateEvent(1.0 / config.rate_hz, 0.0, self._update)

    # --- wiring ---------------------------------------------------------------------------
    def connect(self, builder, plant, scene_graph) -> None:
        """Wires the plant's body poses and contact results in, and the poses to SceneGraph."""
        builder.Connect(plant.get_body_poses_output_port(), self.GetInputPort("body_poses"))
        builder.Connect(plant.get_contact_results_output_port(), self.GetInputPort("contact_results"))
        builder.Connect(self.GetOutputPort("geometry_pose"), scene_graph.get_source_pose_port(self.source_id))

    # --- queries --------------------------------------------------------------------------
    def wiped(self, context) -> np.ndarray:
        return context.get_discrete_state(self._state).get_value()[:self._n] > 0.5

    def wiped_fraction(self, context) -> float:
        return float(np.mean(self.wiped(context)))

    def marker_positions_in_world(self, X_WB: RigidTransform) -> np.ndarray:
        """p_WM of every marker (N x 3) for a surface pose X_WB."""
        return self._p_BM @ X_WB.rotation().matrix().T + X_WB.translation()

    def set_wiped(self, context, wiped) -> None:
        """Sets the wiped flags in a context (for constructed test states)."""
        x = context.get_mutable_discrete_state(self._state).get_mutable_value()
        x[:self._n] = np.asarray(wiped, dtype=float)

    # --- the rule -------------------------------------------------------------------------
    def normal_force(self, contact_results) -> float:
        """Sum of the normal force magnitudes over the wiper-surface contact points, N."""
        total = 0.0
        w, s = self._wiper, self._surface
        for i in range(contact_results.num_point_pair_contacts()):
            info = contact_results.point_pair_contact_info(i)
            a, b = int(info.bodyA_index()), int(info.bodyB_index())
            if (a == w and b == s) or (a == s and b == w):
                total += abs(float(np.dot(info.contact_force(), info.point_pair().nhat_BA_W)))
        return total

    def under_wiper(self, X_WB: RigidTransform, X_WP: RigidTransform) -> np.ndarray:
        """Which markers the wiper's face covers and touches, for these poses (N booleans)."""
        R_WB, p_WB = X_WB.rotation().matrix(), X_WB.translation()
        X_WF = X_WP @ self._X_PF
        R_WF, p_WF = X_WF.rotation().matrix(), X_WF.translation()
        p_FM = (self._p_BM @ R_WB.T + p_WB - p_WF) @ R_WF          # rows: R_FW (p_WM - p_WF)
        facing = (self._n_BM @ R_WB.T) @ R_WF[:, 2] <= -self._cos_max
        tol = self.config.touch_tolerance_m
        return ((np.abs(p_FM[:, 0]) <= self._hx) & (np.abs(p_FM[:, 1]) <= self._hy)
                & (np.abs(p_FM[:, 2]) <= tol) & facing)

    def _update(self, context, discrete_state) -> None:
        x = context.get_discrete_state(self._state).get_value().copy()
        poses = self._poses_in.Eval(context)
        X_WB = poses[self._surface]
        force = self.normal_force(self._contact_in.Eval(context))
        lo, hi = self.config.force_window_N
        if lo <= force <= hi:
            newly = self.under_wiper(X_WB, poses[self._wiper])
            x[:self._n] = np.maximum(x[:self._n], newly.astype(float))
        x[self._n] = force
        x[self._n + 1:] = _pack(X_WB)
        discrete_state.get_mutable_vector(self._state).set_value(x)

    # --- outputs --------------------------------------------------------------------------
    def _calc_poses(self, context, value) -> None:
        x = context.get_discrete_state(self._state).get_value()
        X_WB = _unpack(x[self._n + 1:])
        poses = value.get_mutable_value()
        poses.clear()
        for i, frame_id in enumerate(self.frame_ids):
            poses.set_value(frame_id, self._X_hidden if x[i] > 0.5 else X_WB @ self._X_BM[i])

    def _calc_wiped(self, context, output) -> None:
        output.SetFromVector(context.get_discrete_state(self._state).get_value()[:self._n])

    def _calc_force(self, context, output) -> None:
        output.SetFromVector(context.get_discrete_state(self._state).get_value()[self._n:self._n + 1])


def _rotation_with_z(z: np.ndarray) -> RotationMatrix:
    """A rotation whose z axis is the unit vector `z` (the rest is arbitrary but fixed)."""
    z = np.asarray(z, dtype=float) / np.linalg.norm(z)
    helper = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    return RotationMatrix(np.column_stack([x, np.cross(z, x), z]))


def _pack(X: RigidTransform) -> np.ndarray:
    return np.concatenate([X.rotation().matrix().reshape(-1), X.translation()])


def _unpack(v: np.ndarray) -> RigidTransform:
    return RigidTransform(RotationMatrix(np.asarray(v[:9]).reshape(3, 3)), np.asarray(v[9:12]))
