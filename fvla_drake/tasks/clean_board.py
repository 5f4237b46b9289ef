"""clean_board: wipe the dirt off a flat board with a sponge, pressing with a regulated force.

Objects (written here, primitives only):
- the board: a 24 x 32 x 2 cm white plate on a stand, welded to the table. Its position and yaw
  are drawn per seed and visible; its top's height (+-2 cm about 6 cm) and a small tilt (+-1.5 deg
  about each horizontal axis) are drawn per seed and hidden: at 96 x 96 a pixel of the
  third-person views spans about 1 cm of the workspace, and a height seen from above is a depth.
- the dirt: `DirtMarkers` (fvla_drake/systems/dirt_markers.py), 40 brown patches on a jittered
  grid over the board's middle, a SceneGraph source of their own (cameras and Meshcat see them).
- the sponge: **the wiper starts in the hand**. A 7 x 4.5 x 5 cm sponge is welded to the
  gripper's base between the fingers (held closed on it); it protrudes 3 cm below the finger tips,
  so its wiping face is 4 cm beyond the TCP along the tool axis (S z). Its contact is a 4 x 3 grid
  of compliant spheres on that face (a box-on-box point contact is one point, on which a flat
  face rocks); the sponge is not part of the F/T sensor's tool model, as a held object is not.

Wipe rule (DirtMarkers): a marker under the sponge's face, touching it, is wiped while the
sponge's normal force on the board is inside `force_window_N`. The window's upper bound is what
makes the hidden height matter: a position-only wipe at a nominal height presses with the arm's
1200 N/m impedance times the height error, so too high a board is scrubbed too hard (no wipe),
too low a board is barely touched (no wipe).

Success: at least 90 % of the markers wiped, no overload. Failures: overload, timeout (the board
never touched), markers_left (touched, but < 90 % wiped when the episode ended) and excess_force
(the normal force above `excess_force_N` for `excess_time_s` in total: the board is scratched).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydrake.geometry import Box, CollisionFilterDeclaration, GeometrySet, Sphere
from pydrake.math import RigidTransform, RollPitchYaw, RotationMatrix
from pydrake.multibody.plant import CoulombFriction
from pydrake.multibody.tree import SpatialInertia, UnitInertia

from fvla_drake.systems.environment_state import pose_names, pose_values
from fvla_drake.robot_model import matrix_to_quat_wxyz, quat_wxyz_to_matrix
from fvla_drake.systems.cameras import VISUAL_GAP_M
from fvla_drake.systems.dirt_markers import DirtMarkerConfig, DirtMarkers
from fvla_drake.tasks.base import COMMON_FAILURES, FAILURE_TIMEOUT, TOOL_DOWN, Subtask, Task, contact_properties
from fvla_drake.tasks.expert import (GuardedMove, MoveTo, ScriptedExpert, Step, SurfacePath, arm_stiffness,
                                     position_press_depth)
from fvla_drake.tasks.monitor import TaskMonitor

FAILURE_MARKERS_LEFT = "markers_left"
"""The surface was touched, but fewer than `success_fraction` of the markers were wiped."""
FAILURE_EXCESS_FORCE = "excess_force"
"""The normal force stayed above `excess_force_N` for `excess_time_s` in total: scratched."""


# --- the sponge, shared with clean_vase -------------------------------------------------------
@dataclass(frozen=True)
class SpongeConfig:
    """The sponge held in the gripper. Frame P: the sponge's centre, axes parallel to S."""

    size: tuple[float, float, float] = (0.07, 0.045, 0.05)
    """Along S x (its length), S y (between the fingers), S z (the tool axis), m."""
    face_beyond_tcp: float = 0.04
    """The wiping face lies this far beyond the TCP along S z (3 cm below the finger tips)."""
    tcp_in_sensor: float = 0.15
    """The TCP's offset from S along S z (the URDF's gripper_base -> tcp), m."""
    mass: float = 0.03
    sphere_radius: float = 0.005
    grid: tuple[int, int] = (4, 3)
    """Contact spheres along S x and S y on the face."""
    stiffness_N_per_m: float = 6000.0
    """Point-contact stiffness of each sphere: a firm sponge (12 spheres: 72 kN/m on a flat face)."""
    dissipation_s_per_m: float = 10.0
    friction: tuple[float, float] = (0.5, 0.4)
    """Static, dynamic: a damp sponge on a painted surface."""
    rgba: tuple[float, float, float, float] = (0.98, 0.82, 0.18, 1.0)

    @property
    def center_in_sensor(self) -> float:
        return self.tcp_in_sensor + self.face_beyond_tcp - self.size[2] / 2

    @property
    def half_face(self) -> tuple[float, float]:
        return self.size[0] / 2, self.size[1] / 2

    def X_PF(self) -> RigidTransform:
        """The wiping face frame F in P: at the face's centre, z out of the face (along S z)."""
        return RigidTransform([0.0, 0.0, self.size[2] / 2])


SPONGE = SpongeConfig()


def add_sponge(plant, sponge: SpongeConfig = SPONGE):
    """Welds the sponge to the gripper's base (its own model instance "sponge"); returns the body."""
    model = plant.AddModelInstance("sponge")
    sx, sy, sz = sponge.size
    body = plant.AddRigidBody("sponge", model, SpatialInertia(sponge.mass, np.zeros(3), UnitInertia.SolidBox(sx, sy, sz)))
    # Visual only: VISUAL_GAP_M inside its collision extent, off the gripper faces it touches.
    plant.RegisterVisualGeometry(body, RigidTransform(), Box(sx - 2 * VISUAL_GAP_M, sy - 2 * VISUAL_GAP_M, sz - 2 * VISUAL_GAP_M), "sponge_visual", list(sponge.rgba))
    props = contact_properties(CoulombFriction(*sponge.friction), stiffness=sponge.stiffness_N_per_m,
                               dissipation=sponge.dissipation_s_per_m)
    r = sponge.sphere_radius
    nx, ny = sponge.grid
    for i, x in enumerate(np.linspace(-sx / 2 + r, sx / 2 - r, nx)):
        for j, y in enumerate(np.linspace(-sy / 2 + r, sy / 2 - r, ny)):
            plant.RegisterCollisionGeometry(body, RigidTransform([x, y, sz / 2 - r]), Sphere(r), f"sponge_{i}{j}", props)
    plant.WeldFrames(plant.GetFrameByName("gripper_base"), body.body_frame(),
                     RigidTransform([0.0, 0.0, sponge.center_in_sensor]))
    return body


def exclude_sponge_robot_collisions(plant, scene_graph, robot) -> None:
    """The sponge sits between the fingers: it never collides with the robot's own geometry."""
    sponge = GeometrySet(plant.GetCollisionGeometriesForBody(plant.GetBodyByName("sponge")))
    robot_geoms = []
    for b in plant.GetBodyIndices(robot):
        robot_geoms += plant.GetCollisionGeometriesForBody(plant.get_body(b))
    scene_graph.collision_filter_manager().Apply(
        CollisionFilterDeclaration().ExcludeBetween(sponge, GeometrySet(robot_geoms)))


def add_dirt_markers(builder, parts, surface_body, p_BM, n_BM, config: DirtMarkerConfig,
                     sponge: SpongeConfig = SPONGE) -> DirtMarkers:
    """Adds the markers to the station, wired to the plant and SceneGraph, and exports their
    state as the station outputs `dirt_wiped` (N) and `dirt_wipe_force` (1) for the monitor."""
    plant = parts.plant
    markers = builder.AddNamedSystem("dirt_markers", DirtMarkers(
        plant, parts.scene_graph, surface_body, p_BM, n_BM, plant.GetBodyByName("sponge"), sponge.X_PF(),
        sponge.half_face, config))
    markers.connect(builder, plant, parts.scene_graph)
    builder.ExportOutput(markers.GetOutputPort("wiped"), "dirt_wiped")
    builder.ExportOutput(markers.GetOutputPort("wipe_force"), "dirt_wipe_force")
    parts.extras["dirt_markers"] = markers
    return markers


DIRT_FIELDS = ("dirt.markers_left", "dirt.x", "dirt.y", "dirt.z")
"""The dirt left on a surface: how many markers are not wiped yet, and their centroid in W (m;
of all markers once none is left)."""


def dirt_state_reader(plant, surface: str, p_BM: np.ndarray, extra=None):
    """An environment-state reader of a surface body's pose and its dirt (`DIRT_FIELDS`), from
    the station's `dirt_wiped` output; `extra(poses)` appends further values."""
    body = int(plant.GetBodyByName(surface).index())
    p_BM = np.asarray(p_BM, dtype=np.float64)

    def values(poses, inputs):
        X_WB = poses[body]
        left = np.asarray(inputs["dirt_wiped"]) <= 0.5
        p_WM = X_WB.multiply(p_BM[left].T if left.any() else p_BM.T).T
        out = pose_values(X_WB) + [float(left.sum()), *p_WM.mean(axis=0).tolist()]
        return out + (list(extra(poses)) if extra is not None else [])
    return {"dirt_wiped": len(p_BM)}, values


class WipeMonitor(TaskMonitor):
    """Success: at least `success_fraction` of the markers wiped. Failures: excess_force (the
    normal force above `excess_force_N` for `excess_time_s` in total), and at the end markers_left
    (the surface was touched) or timeout (it never was).

    @system
    name: WipeMonitor
    input_ports:
    - controller_fault (1)
    - dirt_wiped       (N: the DirtMarkers' wiped flags)
    - dirt_wipe_force  (1: the wiper's normal force on the surface, N)
    @endsystem

    Memory (times summed over the monitor's ticks, s): excess_time (force above the excess
    limit), contact_time (above the contact threshold), window_time (inside the wipe window),
    and peak_force (N).
    """

    memory_fields = {"excess_time": 0.0, "contact_time": 0.0, "window_time": 0.0, "peak_force": 0.0}

    def __init__(self, num_markers: int, success_fraction: float, excess_force_N: float, excess_time_s: float,
                 force_window_N: tuple[float, float], contact_threshold_N: float, rate_hz: float = 50.0):
        super().__init__(rate_hz)
        self._n = num_markers
        self._success_fraction = success_fraction
        self._excess_N, self._excess_s = excess_force_N, excess_time_s
        self._window = force_window_N
        self._contact_N = contact_threshold_N
        self._dt = 1.0 / rate_hz
        self._wiped = self.DeclareVectorInputPort("dirt_wiped", num_markers)
        self._force = self.DeclareVectorInputPort("dirt_wipe_force", 1)

    def track(self, context, mem, t) -> None:
        f = float(self._force.Eval(context)[0])
        mem.excess_time += self._dt if f > self._excess_N else 0.0
        mem.contact_time += self._dt if f > self._contact_N else 0.0
        mem.window_time += self._dt if self._window[0] <= f <= self._window[1] else 0.0
        mem.peak_force = max(mem.peak_force, f)

    def wiped_fraction(self, context) -> float:
        return float(np.mean(self._wiped.Eval(context) > 0.5))

    def check(self, context, mem):
        if mem.excess_time >= self._excess_s:
            return False, FAILURE_EXCESS_FORCE
        return self.wiped_fraction(context) >= self._success_fraction - 1e-9, None

    def outcome(self, context, timed_out=False):
        out = super().outcome(context, timed_out)
        if not out.success and out.failure == FAILURE_TIMEOUT and self.memory(context).contact_time > 0:
            out.failure = FAILURE_MARKERS_LEFT
        return out

    def details(self, context):
        mem = self.memory(context)
        return {"wiped_fraction": round(self.wiped_fraction(context), 4),
                "markers_wiped": int(np.sum(self._wiped.Eval(context) > 0.5)), "markers_total": self._n,
                "contact_time_s": round(float(mem.contact_time), 3), "time_in_window_s": round(float(mem.window_time), 3),
                "peak_wipe_force_N": round(float(mem.peak_force), 3)}


# --- the task ------------------------------------------------------------------------------
@dataclass(frozen=True)
class CleanBoardConfig:
    """Every number of the task, once."""

    board_size: tuple[float, float, float] = (0.24, 0.32, 0.02)
    """Along the board's x, y (the stroke direction) and thickness, m."""
    board_rgba: tuple[float, float, float, float] = (0.94, 0.94, 0.91, 1.0)
    stand_rgba: tuple[float, float, float, float] = (0.45, 0.45, 0.48, 1.0)
    stand_inset: float = 0.03
    """The stand is this much smaller than the board on each side, m."""
    board_friction: tuple[float, float] = (0.5, 0.4)
    board_mass: float = 2.0
    """kg (the board is welded: only its inertia's validity matters)."""
    x_range: tuple[float, float] = (0.52, 0.60)
    y_range: tuple[float, float] = (-0.12, 0.02)
    yaw_range_rad: tuple[float, float] = (-0.26, 0.26)
    """Visible: the board's centre and yaw (+-15 deg)."""
    top_height_nominal: float = 0.06
    top_height_spread: float = 0.02
    """Hidden: the top's height, nominal +- spread (the issue's +-2 cm)."""
    tilt_range_rad: float = 0.026
    """Hidden: roll and pitch of the board, each uniform in +-this (1.5 deg)."""
    marker_grid: tuple[int, int] = (5, 8)
    """Markers across (board x) and along (board y) the strokes."""
    marker_extent: tuple[float, float] = (0.13, 0.16)
    """The grid's span across and along, m (centred on the board)."""
    marker_jitter: float = 0.005
    """Uniform jitter of each marker about its grid point, m."""
    markers: DirtMarkerConfig = DirtMarkerConfig(force_window_N=(8.0, 17.0))
    """The wipe window, 12 N -4/+5 N (robosuite's Wipe: contact above 1 N, failure at 60 N; see
    docs/tasks.md for how it was chosen)."""
    success_fraction: float = 0.9
    excess_force_N: float = 35.0
    excess_time_s: float = 0.3
    contact_threshold_N: float = 1.0
    """robosuite Wipe's contact threshold: above it the sponge counts as touching."""
    # The demonstrator.
    target_force_N: float = 12.0
    """The force the demonstrator wipes with: inside the window with room on both sides."""
    force_jitter_N: float = 0.5
    stroke_offsets: tuple[float, ...] = (-0.055, 0.0, 0.055)
    """Across-stroke offsets of the three strokes (board x), m: 1.5 cm overlap of a 7 cm sponge."""
    stroke_offset_jitter: float = 0.004
    stroke_half_length: float = 0.11
    """Strokes run from -this to +this along the board's y, m (2.5 cm past the markers + sponge)."""
    wipe_speed_range: tuple[float, float] = (0.045, 0.065)
    descend_speed_range: tuple[float, float] = (0.02, 0.03)
    approach_clearance_range: tuple[float, float] = (0.03, 0.05)
    """Above the highest possible board top, m."""
    guard_threshold_N: float = 2.0
    guard_extra_travel: float = 0.02
    """The guarded descent may go this far below the lowest possible board top, m."""
    approach_speed: float = 0.15
    approach_ang_speed: float = 0.8
    approach_tol: float = 0.004
    approach_settle_s: float = 0.2
    lift_height: float = 0.06
    lift_speed: float = 0.1
    lift_tol: float = 0.01
    start_z: float = 0.26
    start_behind: float = 0.05
    """The TCP starts this far behind (towards the robot, in W x) the board's centre, m."""
    start_xy_jitter: float = 0.04


CFG = CleanBoardConfig()


def _subtasks(c: CleanBoardConfig) -> tuple[Subtask, ...]:
    f = c.target_force_N
    return (
        Subtask("approach", "move the sponge above the dirty area of the board"),
        Subtask("touch", "lower the sponge until it touches the board", contact=True, force_range_N=(0.0, c.guard_threshold_N)),
        Subtask("wipe", f"wipe the board in overlapping strokes pressing down with about {f:.0f} N", contact=True,
                force_range_N=(0.0, f)),
        Subtask("lift", "lift the sponge off the clean board"),
    )


class CleanBoard(Task):
    name = "clean_board"
    prompt = "wipe the dirt off the board with the sponge"
    subtasks = _subtasks(CFG)
    perturbations = ()
    failure_classes = COMMON_FAILURES + (FAILURE_MARKERS_LEFT, FAILURE_EXCESS_FORCE)
    time_limit_s = 30.0
    gripper_opening = SPONGE.size[1]
    """The fingers closed on the sponge."""

    def __init__(self, config: CleanBoardConfig = CFG, sponge: SpongeConfig = SPONGE):
        self.cfg = config
        self.sponge = sponge

    # --- the draw ---------------------------------------------------------------------------
    def draw(self, rng):
        c = self.cfg
        nx, ny = c.marker_grid
        return {
            "x": float(rng.uniform(*c.x_range)),
            "y": float(rng.uniform(*c.y_range)),
            "yaw": float(rng.uniform(*c.yaw_range_rad)),
            # hidden
            "top_height": float(c.top_height_nominal + rng.uniform(-c.top_height_spread, c.top_height_spread)),
            "roll": float(rng.uniform(-c.tilt_range_rad, c.tilt_range_rad)),
            "pitch": float(rng.uniform(-c.tilt_range_rad, c.tilt_range_rad)),
            "marker_jitter": rng.uniform(-c.marker_jitter, c.marker_jitter, size=(nx * ny, 2)).tolist(),
            # demonstrator variation
            "press_force": float(c.target_force_N + rng.uniform(-c.force_jitter_N, c.force_jitter_N)),
            "stroke_jitter": rng.uniform(-c.stroke_offset_jitter, c.stroke_offset_jitter, size=len(c.stroke_offsets)).tolist(),
            "wipe_speed": float(rng.uniform(*c.wipe_speed_range)),
            "descend_speed": float(rng.uniform(*c.descend_speed_range)),
            "approach_clearance": float(rng.uniform(*c.approach_clearance_range)),
            "first_stroke_sign": float(rng.choice([-1.0, 1.0])),
            "start_xy": rng.uniform(-c.start_xy_jitter, c.start_xy_jitter, size=2).tolist(),
        }

    # --- geometry ---------------------------------------------------------------------------
    def X_WB(self, params) -> RigidTransform:
        """The board's top-face centre frame B (true pose: with the hidden height and tilt)."""
        return RigidTransform(RollPitchYaw(params["roll"], params["pitch"], params["yaw"]),
                              [params["x"], params["y"], params["top_height"]])

    def visible_X_WB(self, params) -> RigidTransform:
        """What a camera gives: the board's position and yaw, no tilt, the nominal top height."""
        return RigidTransform(RollPitchYaw(0.0, 0.0, params["yaw"]), [params["x"], params["y"], self.cfg.top_height_nominal])

    def marker_positions(self, params) -> np.ndarray:
        """p_BM on the board's top, N x 3."""
        c = self.cfg
        nx, ny = c.marker_grid
        ex, ey = c.marker_extent
        xs, ys = np.meshgrid(np.linspace(-ex / 2, ex / 2, nx), np.linspace(-ey / 2, ey / 2, ny), indexing="ij")
        p = np.column_stack([xs.ravel(), ys.ravel(), np.zeros(nx * ny)])
        p[:, :2] += np.asarray(params["marker_jitter"])
        return p

    def tool_rotation(self, params) -> np.ndarray:
        """R_WS for wiping: tool down, the sponge's length (S x) across the strokes (board x)."""
        return RotationMatrix.MakeZRotation(params["yaw"]).matrix() @ quat_wxyz_to_matrix(TOOL_DOWN)

    def initial_tcp_pose(self, instance):
        p = instance.params
        dx, dy = p["start_xy"]
        return np.concatenate([[p["x"] - self.cfg.start_behind + dx, p["y"] + dy, self.cfg.start_z], TOOL_DOWN])

    def add_objects(self, plant, parser, instance):
        c, p = self.cfg, instance.params
        model = plant.AddModelInstance("board")
        sx, sy, sz = c.board_size
        board = plant.AddRigidBody("board", model, SpatialInertia(c.board_mass, np.zeros(3), UnitInertia.SolidBox(sx, sy, sz)))
        X_top = RigidTransform([0.0, 0.0, -sz / 2])          # the body frame is the top-face centre
        plant.RegisterCollisionGeometry(board, X_top, Box(sx, sy, sz), "board",
                                        contact_properties(CoulombFriction(*c.board_friction)))
        plant.RegisterVisualGeometry(board, X_top, Box(sx, sy, sz), "board_visual", list(c.board_rgba))
        stand_h = p["top_height"] - sz
        X_stand = RigidTransform([0.0, 0.0, -sz - stand_h / 2])
        # Visual only: VISUAL_GAP_M between the stand and the board above it and the table below.
        plant.RegisterVisualGeometry(board, X_stand, Box(sx - 2 * c.stand_inset, sy - 2 * c.stand_inset, stand_h - 2 * VISUAL_GAP_M),
                                     "board_stand_visual", list(c.stand_rgba))
        plant.WeldFrames(plant.world_frame(), board.body_frame(), self.X_WB(p))
        add_sponge(plant, self.sponge)

    def add_systems(self, builder, parts, instance):
        self.apply_collision_filters(parts.plant, parts.scene_graph, parts.robot, instance)
        p_BM = self.marker_positions(instance.params)
        n_BM = np.tile([0.0, 0.0, 1.0], (len(p_BM), 1))
        add_dirt_markers(builder, parts, parts.plant.GetBodyByName("board"), p_BM, n_BM, self.cfg.markers, self.sponge)

    def apply_collision_filters(self, plant, scene_graph, robot, instance):
        """The sponge never collides with the hand that holds it."""
        exclude_sponge_robot_collisions(plant, scene_graph, robot)

    def make_monitor(self, station, instance):
        c = self.cfg
        return WipeMonitor(int(np.prod(c.marker_grid)), c.success_fraction, c.excess_force_N, c.excess_time_s,
                           c.markers.force_window_N, c.contact_threshold_N)

    # --- privileged labels ------------------------------------------------------------------
    environment_state_names = pose_names("board") + DIRT_FIELDS
    """The board's top-face centre (its true pose: hidden height and tilt) and the dirt left."""

    def environment_state_reader(self, plant, instance):
        return dirt_state_reader(plant, "board", self.marker_positions(instance.params))

    # --- the demonstrator -------------------------------------------------------------------
    def stroke_points(self, params, X_WB: RigidTransform, tcp_height: float) -> list[np.ndarray]:
        """TCP waypoints of the boustrophedon in W at a given TCP height, with the tool pose."""
        c = self.cfg
        q = matrix_to_quat_wxyz(self.tool_rotation(params))
        L = c.stroke_half_length
        sign = params["first_stroke_sign"]
        points = []
        for k, (off, jit) in enumerate(zip(c.stroke_offsets, params["stroke_jitter"])):
            ends = (-L, L) if (k % 2 == 0) == (sign > 0) else (L, -L)
            for y in ends:
                p = X_WB.multiply(np.array([off + jit, y, 0.0]))
                points.append(np.concatenate([[p[0], p[1], tcp_height], q]))
        return points

    def make_expert(self, station, instance, mode="hybrid"):
        if mode not in ("hybrid", "position_only"):
            raise ValueError(f"unknown expert mode '{mode}'")
        c, p = self.cfg, instance.params
        face = self.sponge.face_beyond_tcp
        highest_top = c.top_height_nominal + c.top_height_spread
        X_vis = self.visible_X_WB(p)
        above_z = highest_top + face + p["approach_clearance"]
        first = self.stroke_points(p, X_vis, above_z)[0]

        def lift(o, m):
            goal = o.ee_pose.copy()
            goal[3:] = m.target[3:]
            goal[2] = max(goal[2] + c.lift_height, above_z)
            return MoveTo(goal, speed=c.lift_speed, tol=c.lift_tol)

        approach = Step(0, lambda o, m: MoveTo(first, speed=c.approach_speed, ang_speed=c.approach_ang_speed,
                                               tol=c.approach_tol, settle_s=c.approach_settle_s), "above the first stroke")
        if mode == "position_only":
            # Sees the board's position and yaw, not its exact height or tilt: wipes at the
            # nominal height, pressed in by the depth that gives the target force at the arm's
            # stiffness, under position control on every axis.
            touch_z = c.top_height_nominal + face
            depth = position_press_depth(p["press_force"], arm_stiffness(station))
            touch = first.copy()
            touch[2] = touch_z
            strokes = self.stroke_points(p, X_vis, touch_z - depth)
            plan = [approach,
                    # (done when the commanded pose gets there: a board higher than nominal stops
                    # the sponge short of it, pressing)
                    Step(1, lambda o, m: SurfacePath([touch], force=0.0, speed=p["descend_speed"]), "to the nominal top"),
                    Step(2, lambda o, m: SurfacePath(strokes, force=0.0, speed=p["wipe_speed"]), "wipe at nominal depth"),
                    Step(3, lift, "lift")]
        else:
            travel = above_z - (c.top_height_nominal - c.top_height_spread + face) + c.guard_extra_travel

            def wipe(o, m):
                # The strokes at the height where the sponge found the board (the force axis
                # follows the surface from there; the position target only sets the path).
                return SurfacePath(self.stroke_points(p, X_vis, float(o.p[2])), force=p["press_force"],
                                   speed=p["wipe_speed"])

            plan = [approach,
                    Step(1, lambda o, m: GuardedMove([0, 0, -1], speed=p["descend_speed"], threshold=c.guard_threshold_N,
                                                     max_travel=travel), "find the board"),
                    Step(2, wipe, "wipe"),
                    Step(3, lift, "lift")]
        bodies = {"board": int(station.plant.GetBodyByName("board").index())}
        return ScriptedExpert(plan, self.subtasks, bodies, self.initial_tcp_pose(instance), self.gripper_opening)
