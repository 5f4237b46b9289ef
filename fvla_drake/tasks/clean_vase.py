"""clean_vase: wipe the dirt off the curved side of a vase, pressing along its surface normal.

Objects (written here, primitives only):
- the vase: a ceramic cylinder (31 cm tall) with a neck and a lip, standing on the table on a
  rocker joint: a revolute joint about the horizontal axis through its foot that is perpendicular
  to the direction from the robot to the vase, held by a stiff plant-side PD drive (target 0
  unless perturbed). Visible and drawn per seed: the foot's position (as a camera estimates it),
  the vase's tilt (up to 6 deg, any direction) and the dirt band's azimuth and height. Hidden and
  drawn per seed: the exact radius (+-1 cm about 5.5 cm) and where the foot really is relative to
  the camera's estimate (+-1 cm in x and y): about one pixel of the 96 x 96 third-person views.
- the dirt: `DirtMarkers`, 24 patches in a band on the side facing the robot, the same wipe rule
  as clean_board (see fvla_drake/systems/dirt_markers.py).
- the sponge: the wiper starts in the hand, welded between the fingers (see clean_board.py). The
  sponge's length (S x) runs along the vase's axis; the tool axis (S z) points into the vase,
  along minus the surface normal: the sponge presses sideways, and as it slides round the vase
  the tool turns with the normal.

The demonstrator wipes in two arcs round the vase at two heights, force-controlled along the
tool axis: it finds the surface by touch, then the force axis follows it wherever it is, which is
what the hidden radius and offset require. Position-only, it wipes at the nominal radius about
the estimated axis: the arm's 1200 N/m impedance turns a centimetre of surface error into 12 N.

Perturbation `vase_rotate`: one second after the sponge first touches the vase, the rocker turns
the vase by `rock_angle_rad` (5 deg) about its foot, towards or away from the robot (drawn per
seed), over `rock_ramp_s`: at the dirt band (20-23 cm up) the surface moves ~2 cm along the arm's
original pressing direction and its normal tilts 5 deg away from it. Force control keeps pressing; a
position-only wipe scrubs too hard or loses contact.

Success: at least 90 % of the markers wiped, no overload. Failures: overload, timeout (never
touched), markers_left, excess_force (see clean_board.py).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from pydrake.common.eigen_geometry import AngleAxis
from pydrake.geometry import CollisionFilterDeclaration, Cylinder, GeometrySet
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.multibody.plant import CoulombFriction
from pydrake.multibody.tree import FixedOffsetFrame, PdControllerGains, RevoluteJoint, SpatialInertia
from pydrake.systems.framework import LeafSystem

from fvla_drake.systems.environment_state import pose_names
from fvla_drake.tasks.clean_board import DIRT_FIELDS, dirt_state_reader
from fvla_drake.robot_model import matrix_to_quat_wxyz, quat_wxyz_to_matrix
from fvla_drake.systems.cameras import VISUAL_GAP_M
from fvla_drake.systems.dirt_markers import DirtMarkerConfig
from fvla_drake.tasks.base import COMMON_FAILURES, Subtask, Task, TaskInstance, contact_properties
from fvla_drake.tasks.clean_board import (FAILURE_EXCESS_FORCE, FAILURE_MARKERS_LEFT, SPONGE, SpongeConfig,
                                          WipeMonitor, add_dirt_markers, add_sponge, exclude_sponge_robot_collisions)
from fvla_drake.tasks.expert import (GuardedMove, MoveTo, ScriptedExpert, Step, SurfacePath, arm_stiffness,
                                     position_press_depth)


@dataclass(frozen=True)
class CleanVaseConfig:
    """Every number of the task, once."""

    height: float = 0.31
    radius_nominal: float = 0.055
    radius_spread: float = 0.010
    """Hidden: the radius is nominal +- this, m (about one pixel of the third-person views at
    the vase, per side; see docs/tasks.md for how it was chosen)."""
    foot_offset_spread: float = 0.010
    """Hidden: the true foot is the camera's estimate + this (uniform, in x and in y), m."""
    mass: float = 0.6
    neck_radius_ratio: float = 0.6
    neck_height: float = 0.03
    lip_radius_ratio: float = 0.8
    lip_height: float = 0.008
    rgba: tuple[float, float, float, float] = (0.25, 0.45, 0.70, 1.0)
    """Glazed blue: the brown dirt stands out."""
    friction: tuple[float, float] = (0.5, 0.4)
    x_range: tuple[float, float] = (0.67, 0.72)
    y_range: tuple[float, float] = (-0.06, 0.04)
    """Visible: the foot's centre as the cameras estimate it, m. With a horizontal tool the
    Rizon's wrist hangs low: these ranges and the band's height keep every link >= 1.8 cm above
    the table and every joint >= 0.12 rad inside its limits over the whole plan, perturbed too
    (checked kinematically over 25 seeds)."""
    tilt_max_rad: float = 0.105
    """Visible: tilt of the vase's axis from the vertical, uniform in [0, this] (6 deg), in a
    uniformly drawn direction."""
    yaw_range_rad: tuple[float, float] = (-0.2, 0.2)
    """Visible: the dirt band's centre azimuth about the axis, from the side facing the robot."""
    band_height_range: tuple[float, float] = (0.20, 0.23)
    """Visible: the dirt band's centre height along the axis, m."""
    marker_rows: tuple[float, ...] = (-0.034, 0.0, 0.034)
    """Heights of the marker rows about the band's centre, m."""
    marker_half_span_rad: float = 0.52
    """Markers span +-this azimuth about the band's centre (30 deg)."""
    markers_per_row: int = 8
    marker_jitter: tuple[float, float] = (0.004, 0.03)
    """Uniform jitter of each marker: height (m), azimuth (rad)."""
    markers: DirtMarkerConfig = DirtMarkerConfig(force_window_N=(8.0, 17.0))
    """The wipe window, 12 N -4/+5 N, as clean_board's: a position-only wipe's force is about
    12 N plus 1 N per mm of surface error (see docs/tasks.md for how it was chosen)."""
    success_fraction: float = 0.9
    excess_force_N: float = 35.0
    excess_time_s: float = 0.3
    contact_threshold_N: float = 1.0
    # The rocker and the perturbation.
    rock_kp: float = 300.0
    """Nm/rad: the rocker's drive (12 N at 15 cm tips the vase by 6 mrad)."""
    rock_kd: float = 4.0
    rock_effort_limit: float = 50.0
    rock_limit_rad: float = 0.35
    rock_angle_rad: float = 0.09
    """Perturbation vase_rotate: how far the vase turns about its foot (5 deg): the dirt band
    moves ~2 cm along the pressing direction, and the sponge's 7 cm face, held at the planned
    orientation, stays within the touch tolerance along its length (3 mm)."""
    rock_ramp_s: float = 2.5
    rock_trigger_after_s: float = 1.0
    """...starting this long after the sponge first presses on the vase."""
    rocker_rate_hz: float = 100.0
    # The demonstrator.
    target_force_N: float = 12.0
    force_jitter_N: float = 0.5
    stroke_heights: tuple[float, ...] = (0.02, -0.02)
    """Arc heights about the band's centre, m (a 7 cm sponge: 3 cm overlap)."""
    stroke_height_jitter: float = 0.003
    sweep_half_span_rad: float = 0.44
    """The tool's azimuth sweeps +-this about the band's centre (25 deg): the flat face wipes a
    strip of about +-20 deg of the surface about its tangent line."""
    sweep_jitter_rad: float = 0.03
    arc_step_rad: float = 0.07
    """Waypoint spacing along an arc (4 deg)."""
    wipe_speed_range: tuple[float, float] = (0.035, 0.05)
    """TCP speed along the arcs, m/s."""
    descend_speed_range: tuple[float, float] = (0.02, 0.03)
    approach_clearance_range: tuple[float, float] = (0.025, 0.04)
    """Stand-off beyond the largest possible surface before the touch, m."""
    guard_threshold_N: float = 2.0
    guard_extra_travel: float = 0.02
    """The guarded approach may go this far beyond the nearest possible surface, m."""
    approach_speed: float = 0.12
    approach_ang_speed: float = 0.6
    approach_tol: float = 0.004
    approach_settle_s: float = 0.2
    retreat_distance: float = 0.06
    retreat_speed: float = 0.1
    retreat_tol: float = 0.01
    start_position: tuple[float, float, float] = (0.50, 0.0, 0.18)
    """The TCP starts here, the tool already horizontal along +x of W, the sponge's length
    down: the runner's IK from the home posture then lands, for every start within
    +-`start_jitter`, in the arm's configuration family (wrist joint 6 near 4 rad) that reaches
    every wiping pose of the task continuously and inside the joint limits."""
    start_jitter: float = 0.01


CFG = CleanVaseConfig()


def _subtasks(c: CleanVaseConfig) -> tuple[Subtask, ...]:
    f = c.target_force_N
    return (
        Subtask("approach", "bring the sponge level with the dirt on the side of the vase"),
        Subtask("touch", "move the sponge towards the vase until it touches its side", contact=True,
                force_range_N=(0.0, c.guard_threshold_N)),
        Subtask("wipe", f"wipe round the vase pressing with about {f:.0f} N along its surface normal", contact=True,
                force_range_N=(0.0, f)),
        Subtask("retreat", "pull the sponge back from the clean vase"),
    )


class CleanVase(Task):
    name = "clean_vase"
    prompt = "wipe the dirt off the side of the vase with the sponge"
    subtasks = _subtasks(CFG)
    perturbations = ("vase_rotate",)
    failure_classes = COMMON_FAILURES + (FAILURE_MARKERS_LEFT, FAILURE_EXCESS_FORCE)
    time_limit_s = 25.0
    gripper_opening = SPONGE.size[1]

    def __init__(self, config: CleanVaseConfig = CFG, sponge: SpongeConfig = SPONGE):
        self.cfg = config
        self.sponge = sponge

    # --- the draw ---------------------------------------------------------------------------
    def draw(self, rng):
        c = self.cfg
        n = len(c.marker_rows) * c.markers_per_row
        jh, ja = c.marker_jitter
        return {
            "x": float(rng.uniform(*c.x_range)),
            "y": float(rng.uniform(*c.y_range)),
            "tilt": float(rng.uniform(0.0, c.tilt_max_rad)),
            "tilt_direction": float(rng.uniform(-math.pi, math.pi)),
            "yaw": float(rng.uniform(*c.yaw_range_rad)),
            "band_height": float(rng.uniform(*c.band_height_range)),
            "marker_jitter": np.column_stack([rng.uniform(-jh, jh, n), rng.uniform(-ja, ja, n)]).tolist(),
            # hidden
            "radius": float(c.radius_nominal + rng.uniform(-c.radius_spread, c.radius_spread)),
            "foot_offset": rng.uniform(-c.foot_offset_spread, c.foot_offset_spread, 2).tolist(),
            # the perturbation's direction: +1 tips the vase away from the robot
            "rock_sign": float(rng.choice([-1.0, 1.0])),
            # demonstrator variation
            "press_force": float(c.target_force_N + rng.uniform(-c.force_jitter_N, c.force_jitter_N)),
            "stroke_jitter": rng.uniform(-c.stroke_height_jitter, c.stroke_height_jitter, len(c.stroke_heights)).tolist(),
            "sweep_jitter": rng.uniform(-c.sweep_jitter_rad, c.sweep_jitter_rad, 2).tolist(),
            "first_sweep_sign": float(rng.choice([-1.0, 1.0])),
            "wipe_speed": float(rng.uniform(*c.wipe_speed_range)),
            "descend_speed": float(rng.uniform(*c.descend_speed_range)),
            "approach_clearance": float(rng.uniform(*c.approach_clearance_range)),
            "start_jitter": rng.uniform(-c.start_jitter, c.start_jitter, 3).tolist(),
        }

    # --- geometry ---------------------------------------------------------------------------
    @staticmethod
    def facing_yaw(x: float, y: float) -> float:
        """Yaw of the horizontal direction from the robot's base to the vase."""
        return math.atan2(y, x)

    def X_WV(self, params, true_pose: bool = True) -> RigidTransform:
        """The vase frame V: origin at the foot's centre, z along the vase's axis, -x (before the
        tilt) pointing towards the robot. `true_pose` False gives the camera's estimate."""
        dx, dy = params["foot_offset"] if true_pose else (0.0, 0.0)
        x, y = params["x"] + dx, params["y"] + dy
        b = params["tilt_direction"]
        tilt = RotationMatrix(AngleAxis(params["tilt"], np.array([-math.sin(b), math.cos(b), 0.0])))
        R = tilt @ RotationMatrix.MakeZRotation(self.facing_yaw(params["x"], params["y"]))
        return RigidTransform(R, [x, y, 0.0])

    @staticmethod
    def normal_V(phi: float) -> np.ndarray:
        """Outward surface normal in V at azimuth `phi` from V's -x axis (the side facing the robot)."""
        return np.array([-math.cos(phi), -math.sin(phi), 0.0])

    def marker_geometry(self, params) -> tuple[np.ndarray, np.ndarray]:
        """p_VM (on the true surface) and n_VM, N x 3 each."""
        c = self.cfg
        R = params["radius"]
        jit = np.asarray(params["marker_jitter"])
        phis = np.linspace(-c.marker_half_span_rad, c.marker_half_span_rad, c.markers_per_row)
        p, n = [], []
        k = 0
        for row in c.marker_rows:
            for phi in phis:
                a = params["yaw"] + phi + jit[k, 1]
                nrm = self.normal_V(a)
                p.append(R * nrm + np.array([0.0, 0.0, params["band_height"] + row + jit[k, 0]]))
                n.append(nrm)
                k += 1
        return np.array(p), np.array(n)

    def tool_pose(self, X_WV: RigidTransform, phi: float, height: float, tcp_radius: float) -> np.ndarray:
        """TCP pose [p, q] at azimuth `phi` and `height` on the axis, `tcp_radius` from it: the
        tool axis S z along minus the surface normal, the sponge's length S x down the axis."""
        n_V = self.normal_V(phi)
        R_WV = X_WV.rotation().matrix()
        z = -(R_WV @ n_V)
        x = -R_WV[:, 2]
        R_WS = np.column_stack([x, np.cross(z, x), z])
        p = X_WV.multiply(tcp_radius * n_V + np.array([0.0, 0.0, height]))
        return np.concatenate([p, matrix_to_quat_wxyz(R_WS)])

    def sweep(self, params) -> tuple[float, float]:
        """The first arc's start and end azimuths (the second arc runs back)."""
        c = self.cfg
        a0 = params["yaw"] - c.sweep_half_span_rad + params["sweep_jitter"][0]
        a1 = params["yaw"] + c.sweep_half_span_rad + params["sweep_jitter"][1]
        return (a0, a1) if params["first_sweep_sign"] > 0 else (a1, a0)

    def nominal_tcp_radius(self) -> float:
        return self.cfg.radius_nominal + self.sponge.face_beyond_tcp

    def initial_tcp_pose(self, instance):
        c, p = self.cfg, instance.params
        z, x = np.array([1.0, 0.0, 0.0]), np.array([0.0, 0.0, -1.0])
        q = matrix_to_quat_wxyz(np.column_stack([x, np.cross(z, x), z]))
        return np.concatenate([np.asarray(c.start_position) + np.asarray(p["start_jitter"]), q])

    def add_objects(self, plant, parser, instance):
        c, p = self.cfg, instance.params
        model = plant.AddModelInstance("vase")
        R, H = p["radius"], c.height
        vase = plant.AddRigidBody("vase", model, SpatialInertia.SolidCylinderWithMass(c.mass, R, H, [0, 0, 1]).Shift([0, 0, -H / 2]))
        plant.RegisterCollisionGeometry(vase, RigidTransform([0, 0, H / 2]), Cylinder(R, H), "vase",
                                        contact_properties(CoulombFriction(*c.friction)))
        plant.RegisterVisualGeometry(vase, RigidTransform([0, 0, H / 2]), Cylinder(R, H), "vase_visual", list(c.rgba))
        rn = R * c.neck_radius_ratio
        gap = VISUAL_GAP_M                       # neck and lip stand off the faces below them
        plant.RegisterVisualGeometry(vase, RigidTransform([0, 0, H + gap + (c.neck_height - gap) / 2]),
                                     Cylinder(rn, c.neck_height - gap), "vase_neck_visual", list(c.rgba))
        plant.RegisterVisualGeometry(vase, RigidTransform([0, 0, H + c.neck_height + gap + (c.lip_height - gap) / 2]),
                                     Cylinder(R * c.lip_radius_ratio, c.lip_height - gap), "vase_lip_visual", list(c.rgba))
        # The rocker: frame F at the true foot, y horizontal and perpendicular to robot -> vase.
        X_WV = self.X_WV(p)
        X_WF = RigidTransform(RotationMatrix.MakeZRotation(self.facing_yaw(p["x"], p["y"])), X_WV.translation())
        F = plant.AddFrame(FixedOffsetFrame("vase_rocker_base", plant.world_frame(), X_WF, model))
        M = plant.AddFrame(FixedOffsetFrame("vase_rocker_top", vase.body_frame(), X_WV.inverse() @ X_WF, model))
        joint = plant.AddJoint(RevoluteJoint("vase_rocker", F, M, [0.0, 1.0, 0.0],
                                             pos_lower_limit=-c.rock_limit_rad, pos_upper_limit=c.rock_limit_rad))
        actuator = plant.AddJointActuator("vase_rocker_drive", joint, effort_limit=c.rock_effort_limit)
        actuator.set_controller_gains(PdControllerGains(p=c.rock_kp, d=c.rock_kd))
        add_sponge(plant, self.sponge)

    def add_systems(self, builder, parts, instance):
        plant = parts.plant
        self.apply_collision_filters(plant, parts.scene_graph, parts.robot, instance)
        p_VM, n_VM = self.marker_geometry(instance.params)
        markers = add_dirt_markers(builder, parts, plant.GetBodyByName("vase"), p_VM, n_VM, self.cfg.markers, self.sponge)
        rocker = builder.AddNamedSystem("vase_rocker_driver", VaseRocker(self.cfg, instance))
        builder.Connect(markers.GetOutputPort("wipe_force"), rocker.get_input_port())
        builder.Connect(rocker.get_output_port(), plant.get_desired_state_input_port(plant.GetModelInstanceByName("vase")))
        parts.extras["vase_rocker"] = rocker

    def apply_collision_filters(self, plant, scene_graph, robot, instance):
        """The sponge never collides with the hand; the vase stands in the table on its rocker
        (its tilted foot's rim dips into the top)."""
        exclude_sponge_robot_collisions(plant, scene_graph, robot)
        vase = GeometrySet(plant.GetCollisionGeometriesForBody(plant.GetBodyByName("vase")))
        world = GeometrySet(plant.GetCollisionGeometriesForBody(plant.world_body()))
        scene_graph.collision_filter_manager().Apply(CollisionFilterDeclaration().ExcludeBetween(vase, world))

    def make_monitor(self, station, instance):
        c = self.cfg
        return WipeMonitor(len(c.marker_rows) * c.markers_per_row, c.success_fraction, c.excess_force_N,
                           c.excess_time_s, c.markers.force_window_N, c.contact_threshold_N)

    # --- privileged labels ------------------------------------------------------------------
    environment_state_names = pose_names("vase") + DIRT_FIELDS + ("vase.radius",)
    """The vase's foot frame V (its true pose: hidden foot offset, tilt; it turns with
    `vase_rotate`), the dirt band left and the hidden radius (m)."""

    def environment_state_reader(self, plant, instance):
        radius = instance.params["radius"]
        return dirt_state_reader(plant, "vase", self.marker_geometry(instance.params)[0], lambda poses: [radius])

    # --- the demonstrator -------------------------------------------------------------------
    def arc(self, X_WV: RigidTransform, a0: float, a1: float, height: float, tcp_radius: float) -> list[np.ndarray]:
        n = max(1, int(math.ceil(abs(a1 - a0) / self.cfg.arc_step_rad)))
        return [self.tool_pose(X_WV, a, height, tcp_radius) for a in np.linspace(a0, a1, n + 1)]

    def wipe_path(self, params, X_WV: RigidTransform, tcp_radius: float) -> list[np.ndarray]:
        """Both arcs, the second at the other height and back, joined at the far end."""
        c = self.cfg
        a0, a1 = self.sweep(params)
        h = [params["band_height"] + s + j for s, j in zip(c.stroke_heights, params["stroke_jitter"])]
        path = self.arc(X_WV, a0, a1, h[0], tcp_radius)
        for k in range(1, len(h)):
            start, end = (a1, a0) if k % 2 else (a0, a1)
            path += self.arc(X_WV, start, end, h[k], tcp_radius)
        return path

    def make_expert(self, station, instance, mode="hybrid"):
        if mode not in ("hybrid", "position_only"):
            raise ValueError(f"unknown expert mode '{mode}'")
        c, p = self.cfg, instance.params
        X_vis = self.X_WV(p, true_pose=False)
        r_tcp = self.nominal_tcp_radius()
        worst = c.radius_spread + math.sqrt(2.0) * c.foot_offset_spread
        a0, _ = self.sweep(p)
        h0 = p["band_height"] + c.stroke_heights[0] + p["stroke_jitter"][0]
        above = self.tool_pose(X_vis, a0, h0, r_tcp + worst + p["approach_clearance"])
        speed = p["wipe_speed"]
        ang_speed = speed / r_tcp

        def retreat(o, m):
            goal = o.ee_pose.copy()
            goal[3:] = m.target[3:]
            axis = quat_wxyz_to_matrix(goal[3:])[:, 2]
            goal[:3] = goal[:3] - c.retreat_distance * axis
            return MoveTo(goal, speed=c.retreat_speed, tol=c.retreat_tol)

        approach = Step(0, lambda o, m: MoveTo(above, speed=c.approach_speed, ang_speed=c.approach_ang_speed,
                                               tol=c.approach_tol, settle_s=c.approach_settle_s), "level with the first arc")
        if mode == "position_only":
            # Sees the vase's pose as the cameras estimate it, not its exact radius or where its
            # foot really is: wipes at the nominal radius about the estimated axis, pressed in by
            # the depth that gives the target force at the arm's stiffness, position control only.
            touch = self.tool_pose(X_vis, a0, h0, r_tcp)
            depth = position_press_depth(p["press_force"], arm_stiffness(station))
            path = self.wipe_path(p, X_vis, r_tcp - depth)
            plan = [approach,
                    Step(1, lambda o, m: SurfacePath([touch], force=0.0, speed=p["descend_speed"]),
                         "to the nominal surface"),
                    Step(2, lambda o, m: SurfacePath(path, force=0.0, speed=speed, ang_speed=ang_speed),
                         "wipe at nominal depth"),
                    Step(3, retreat, "retreat")]
        else:
            travel = worst * 2 + p["approach_clearance"] + c.guard_extra_travel

            def wipe(o, m):
                # The arcs at the radius where the sponge found the surface (about the estimated
                # axis); the force axis then follows the surface wherever it really is.
                R_WV, p_WV = X_vis.rotation().matrix(), X_vis.translation()
                d = o.p - p_WV
                radial = d - R_WV[:, 2] * float(R_WV[:, 2] @ d)
                return SurfacePath(self.wipe_path(p, X_vis, float(np.linalg.norm(radial))), force=p["press_force"],
                                   speed=speed, ang_speed=ang_speed)

            direction = quat_wxyz_to_matrix(above[3:])[:, 2]          # along the tool axis, into the vase
            plan = [approach,
                    Step(1, lambda o, m: GuardedMove(direction, speed=p["descend_speed"], threshold=c.guard_threshold_N,
                                                     max_travel=travel), "find the vase"),
                    Step(2, wipe, "wipe"),
                    Step(3, retreat, "retreat")]
        bodies = {"vase": int(station.plant.GetBodyByName("vase").index())}
        return ScriptedExpert(plan, self.subtasks, bodies, self.initial_tcp_pose(instance), self.gripper_opening)


class VaseRocker(LeafSystem):
    """Holds the vase upright on its rocker, and turns it for the `vase_rotate` perturbation.

    @system
    name: VaseRocker
    input_ports:
    - wipe_force    (1: the sponge's normal force on the vase, N: from DirtMarkers)
    output_ports:
    - desired_state (2: [rocker q rad, rocker v rad/s] for the rocker's PD drive)
    @endsystem

    Rate: 100 Hz. State: [first-contact time (-1 before), turn start time (-1 before)]. Once
    the sponge has pressed (force above the contact threshold) for `rock_trigger_after_s`, the
    target turns by `rock_sign * rock_angle_rad` along a smooth (cosine) profile over
    `rock_ramp_s`; the desired velocity is that profile's derivative. This is the environment
    acting, not a controller: it may read anything.
    """

    def __init__(self, cfg: CleanVaseConfig, instance: TaskInstance):
        super().__init__()
        self._cfg = cfg
        self._active = instance.perturbation == "vase_rotate"
        self._angle = cfg.rock_angle_rad * float(instance.params["rock_sign"])
        self.DeclareVectorInputPort("wipe_force", 1)
        self._state = self.DeclareDiscreteState(np.array([-1.0, -1.0]))
        self.DeclareVectorOutputPort("desired_state", 2, self._calc,
                                     {self.discrete_state_ticket(self._state), self.time_ticket()})
        self.DeclarePeriodicDiscreteUpdateEvent(1.0 / cfg.rocker_rate_hz, 0.0, self._update)

    def turn_started_at(self, context) -> float | None:
        t = context.get_discrete_state(self._state).get_value()[1]
        return None if t < 0 else float(t)

    def _update(self, context, state):
        x = context.get_discrete_state(self._state).get_value().copy()
        if not self._active or x[1] >= 0:
            return
        t = context.get_time()
        if x[0] < 0 and self.get_input_port().Eval(context)[0] > self._cfg.contact_threshold_N:
            x[0] = t
        if x[0] >= 0 and t - x[0] >= self._cfg.rock_trigger_after_s:
            x[1] = t
        state.get_mutable_vector(self._state).set_value(x)

    def _calc(self, context, output):
        t0 = context.get_discrete_state(self._state).get_value()[1]
        if t0 < 0:
            output.SetFromVector([0.0, 0.0])
            return
        T = self._cfg.rock_ramp_s
        s = min(1.0, (context.get_time() - t0) / T)
        q = self._angle * 0.5 * (1.0 - math.cos(math.pi * s))
        v = self._angle * 0.5 * math.pi / T * math.sin(math.pi * s) if s < 1.0 else 0.0
        output.SetFromVector([q, v])
