"""assemble_gears: pick a gear from the table and insert it onto a keyed shaft next to its mate.

Objects (written here, primitives only):
- the shaft: a 12 mm cylinder on a base plate, with a 2 mm key along it that starts 8 mm below
  the shaft's tip. The key's angle about the shaft is drawn per seed and is hidden: a 2 mm key on
  a 12 mm shaft is below what a 96 x 96 camera resolves.
- the gear: a rim (a 12-gon of boxes, 60 mm across corners), 11 spokes and a bore with 0.5 mm
  radial clearance (the spokes' inner faces form a 12-gon whose inscribed radius is the shaft's
  plus 0.5 mm) and one key slot where the twelfth spoke is missing. The slot admits the key
  within about +-6.5 degrees (a 2-D overlap check of the spoke and key boxes at the config
  sizes). Visual teeth are drawn round the rim; collision uses the rim.
- the neighbour gear: fixed beside the shaft at the distance where the teeth mesh (teeth are
  visual only: meshing is the right seat on the shaft, not tooth contact).

The tip of the shaft centres the bore; the key then stops the gear 8 mm above full depth unless
the slot is turned into line, under contact (the paper: "the bore's key slot must be turned
into line under contact"). Success: the gear within 1 mm of full depth and 2.5 mm of the axis
(Isaac Lab Factory's gear mesh rule), released.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from pydrake.geometry import Box, Cylinder
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.multibody.plant import CoulombFriction
from pydrake.multibody.tree import SpatialInertia

from fvla_drake.systems.environment_state import pose_names, pose_values
from fvla_drake.robot_model import matrix_to_quat_wxyz, quat_wxyz_to_matrix
from fvla_drake.systems.cameras import VISUAL_GAP_M
from fvla_drake.tasks.base import COMMON_FAILURES, FAILURE_TIMEOUT, FAILURE_UNDECIDED, TOOL_DOWN, Subtask, Task, TaskInstance, contact_properties
from fvla_drake.tasks.expert import PAD_BELOW_TCP_ROUNDED as PAD_BELOW_TCP
from fvla_drake.tasks.expert import Command, Gripper, GuardedMove, MoveTo, Obs, PressHold, Primitive, ScriptedExpert, Step, raised
from fvla_drake.tasks.monitor import HoldTimer, TaskMonitor

FAILURE_NOT_SEATED = "not_seated"
"""The trial ended with the gear lifted but not seated on the shaft (or not released)."""
FAILURE_GEAR_NOT_LIFTED = "gear_not_lifted"
"""The trial ended with the gear never lifted and away from the shaft: the grasp missed."""
FAILURE_GEAR_DROPPED = "gear_dropped"
"""The gear fell off the table."""


@dataclass(frozen=True)
class AssembleGearsConfig:
    shaft_radius: float = 0.006
    shaft_height: float = 0.040
    """Above the base plate's top, m."""
    radial_clearance: float = 0.0005
    """Bore minus shaft radius (issue: <= 0.5 mm)."""
    key_width: float = 0.002
    key_protrusion: float = 0.0025
    """How far the key stands out of the shaft, m."""
    key_start_below_tip: float = 0.008
    key_angle_range_deg: tuple[float, float] = (-90.0, 90.0)
    """Hidden: the key's angle about the shaft in W, drawn uniformly."""
    plate_size: tuple[float, float, float] = (0.08, 0.08, 0.01)
    gear_outer_radius: float = 0.030
    """Circumradius of the rim's 12-gon, m."""
    rim_thickness: float = 0.004
    gear_thickness: float = 0.012
    gear_mass: float = 0.06
    n_sides: int = 12
    neighbour_radius: float = 0.022
    shaft_x_range: tuple[float, float] = (0.56, 0.64)
    shaft_y_range: tuple[float, float] = (-0.06, 0.02)
    gear_x_range: tuple[float, float] = (0.46, 0.54)
    gear_y_range: tuple[float, float] = (-0.16, -0.10)
    gear_yaw_range_deg: tuple[float, float] = (-60.0, 60.0)
    """Visible: the gear's yaw on the table (its slot turns with it)."""
    seated_tolerance_m: float = 0.001
    """Full depth within 1 mm (Isaac Lab Factory)."""
    axis_tolerance_m: float = 0.0025
    """Centre within 2.5 mm of the shaft axis (Isaac Lab Factory)."""
    released_opening_m: float = 0.066
    settle_s: float = 0.5
    lifted_height_m: float = 0.02
    """A failed trial is `gear_not_lifted` (the grasp missed) when the gear's centre never rose this
    far above its resting height and the gear ended away from the shaft (farther than its radius)."""
    search_force_N: float = 6.0
    seat_force_N: float = 8.0
    search_speed_deg_s: float = 12.0
    search_margin_deg: float = 8.0
    grip_open_m: float = 0.078


CFG = AssembleGearsConfig()


class AssembleGears(Task):
    name = "assemble_gears"
    prompt = "insert the gear onto the shaft so that it meshes with the other gear"
    subtasks = (
        Subtask("grasp", "pick up the gear by its rim", contact=False),
        Subtask("carry", "carry the gear above the shaft"),
        Subtask("touch", "lower the gear onto the shaft until it rests on the key", contact=True, force_range_N=(0.0, 3.0)),
        Subtask("align", "press lightly with about 6 N and turn the gear until its slot drops over the key",
                contact=True, force_range_N=(0.0, 6.0)),
        Subtask("seat", "push the gear down to the base with about 8 N, then release it", contact=True,
                force_range_N=(0.0, 8.0)),
    )
    failure_classes = COMMON_FAILURES + (FAILURE_NOT_SEATED, FAILURE_GEAR_NOT_LIFTED, FAILURE_GEAR_DROPPED)
    time_limit_s = 40.0
    gripper_opening = 0.078

    def __init__(self, config: AssembleGearsConfig = CFG):
        self.cfg = config

    # --- the draw ---------------------------------------------------------------------------
    def draw(self, rng):
        c = self.cfg
        shaft = (float(rng.uniform(*c.shaft_x_range)), float(rng.uniform(*c.shaft_y_range)))
        return {
            "shaft_xy": shaft,
            "key_angle": float(np.radians(rng.uniform(*c.key_angle_range_deg))),
            "gear_xy": (float(rng.uniform(*c.gear_x_range)), float(rng.uniform(*c.gear_y_range))),
            "gear_yaw": float(np.radians(rng.uniform(*c.gear_yaw_range_deg))),
            "neighbour_dir": float(rng.uniform(0.2, 1.4)),
            "start_xy": (float(rng.uniform(0.46, 0.54)), float(rng.uniform(-0.06, 0.04))),
            "search_direction": float(rng.choice([-1.0, 1.0])),
            "carry_height": float(rng.uniform(0.10, 0.13)),
            "grip_force_hint": float(rng.uniform(0.9, 1.1)),
        }

    def initial_tcp_pose(self, instance):
        x, y = instance.params["start_xy"]
        return np.concatenate([[x, y, 0.22], TOOL_DOWN])

    # --- the objects ------------------------------------------------------------------------
    def add_objects(self, plant, parser, instance):
        c, p = self.cfg, instance.params
        friction = contact_properties(CoulombFriction(0.6, 0.5))      # hard plastic and steel
        world = plant.world_body()
        sx, sy = p["shaft_xy"]
        px, py, pz = c.plate_size
        X_WP = RigidTransform([sx, sy, pz / 2])
        plant.RegisterCollisionGeometry(world, X_WP, Box(px, py, pz), "gear_base_plate", friction)
        plant.RegisterVisualGeometry(world, X_WP, Box(px, py, pz), "gear_base_plate_visual", [0.35, 0.35, 0.4, 1])
        h = c.shaft_height
        X_WS = RigidTransform([sx, sy, pz + h / 2])
        shaft_id = plant.RegisterCollisionGeometry(world, X_WS, Cylinder(c.shaft_radius, h), "shaft", friction)
        gap = VISUAL_GAP_M                                  # visual only: the shaft stands off the plate
        plant.RegisterVisualGeometry(world, RigidTransform([sx, sy, pz + gap + (h - gap) / 2]), Cylinder(c.shaft_radius, h - gap),
                                     "shaft_visual", [0.75, 0.75, 0.78, 1])
        key_h = h - c.key_start_below_tip
        radial = c.key_protrusion + 0.0005
        r_key = c.shaft_radius + c.key_protrusion - radial / 2
        ka = p["key_angle"]
        X_WK = RigidTransform(RotationMatrix.MakeZRotation(ka), [sx + r_key * math.cos(ka), sy + r_key * math.sin(ka), pz + key_h / 2])
        key_id = plant.RegisterCollisionGeometry(world, X_WK, Box(radial, c.key_width, key_h), "shaft_key", friction)
        instance.extras["shaft_ids"] = [shaft_id, key_id]
        X_WKv = RigidTransform(X_WK.rotation(), X_WK.translation() + [0.0, 0.0, gap])      # off the shaft's bottom too
        plant.RegisterVisualGeometry(world, X_WKv, Box(radial, c.key_width, key_h - 2 * gap), "shaft_key_visual", [0.7, 0.7, 0.72, 1])
        # The neighbour gear, fixed, at meshing distance.
        d = c.gear_outer_radius * math.cos(math.pi / c.n_sides) + c.neighbour_radius + 0.003
        a = p["neighbour_dir"]
        X_WN = RigidTransform([sx + d * math.cos(a), sy + d * math.sin(a), pz + c.gear_thickness / 2])
        plant.RegisterCollisionGeometry(world, X_WN, Cylinder(c.neighbour_radius, c.gear_thickness), "neighbour_gear", friction)
        self._gear_visual(plant, world, X_WN, c.neighbour_radius, 14, [0.2, 0.6, 0.3, 1], "neighbour")
        # The gear (free body), lying flat on the table.
        gear = plant.AddRigidBody("gear", plant.AddModelInstance("gear"), SpatialInertia.SolidCylinderWithMass(
            c.gear_mass, c.gear_outer_radius, c.gear_thickness, [0, 0, 1]))
        instance.extras["gear_disc_ids"] = self._gear_collision(plant, gear, friction)
        self._gear_visual(plant, gear, RigidTransform(), c.gear_outer_radius * math.cos(math.pi / c.n_sides), 18,
                          [0.85, 0.6, 0.15, 1], "gear")
        gx, gy = p["gear_xy"]
        plant.SetDefaultFloatingBaseBodyPose(gear, RigidTransform(RotationMatrix.MakeZRotation(p["gear_yaw"]), [gx, gy, c.gear_thickness / 2 + 1e-4]))
        instance.extras["seated_z"] = pz + c.gear_thickness / 2
        instance.extras["shaft_tip_z"] = pz + h

    def _gear_collision(self, plant, gear, friction) -> list:
        """The gear's collision geometry: a solid disc for everything outside (fingers, table,
        plate, neighbour), and the slotted bore as boxes (a bore is not convex) for the shaft and
        its key. The disc is filtered against the shaft and key (add_systems), so the shaft meets
        only the bore. Returns the disc's geometry ids."""
        c = self.cfg
        n = c.n_sides
        half = math.pi / n
        t = c.gear_thickness
        r_bore = c.shaft_radius + c.radial_clearance
        R_out = c.gear_outer_radius * math.cos(half)
        disc = plant.RegisterCollisionGeometry(gear, RigidTransform(), Cylinder(R_out, t), "gear_disc", friction)
        spoke_w = 2 * r_bore * math.tan(half)
        spoke_len = R_out - c.rim_thickness / 2 - r_bore
        for k in range(1, n):                                   # k = 0 is the key slot
            a = k * 2 * half
            r = r_bore + spoke_len / 2
            X = RigidTransform(RotationMatrix.MakeZRotation(a), [r * math.cos(a), r * math.sin(a), 0])
            plant.RegisterCollisionGeometry(gear, X, Box(spoke_len, spoke_w, t), f"gear_spoke_{k}", friction)
        return [disc]

    def _gear_visual(self, plant, body, X_BG: RigidTransform, radius: float, teeth: int, rgba, name: str) -> None:
        t = self.cfg.gear_thickness
        plant.RegisterVisualGeometry(body, X_BG, Cylinder(radius, t * 0.95), f"{name}_disc", rgba)
        tooth = Box(0.004, 0.004, t * 0.95 - 2 * VISUAL_GAP_M)         # faces off the disc's
        for k in range(teeth):
            a = 2 * math.pi * k / teeth
            X = X_BG @ RigidTransform(RotationMatrix.MakeZRotation(a), [(radius + 0.0015) * math.cos(a), (radius + 0.0015) * math.sin(a), 0])
            plant.RegisterVisualGeometry(body, X, tooth, f"{name}_tooth_{k}", rgba)

    def add_systems(self, builder, parts, instance):
        self.apply_collision_filters(parts.plant, parts.scene_graph, parts.robot, instance)

    def apply_collision_filters(self, plant, scene_graph, robot, instance):
        """The gear's outer disc never meets the shaft or its key (only the bore does)."""
        from pydrake.geometry import CollisionFilterDeclaration, GeometrySet
        scene_graph.collision_filter_manager().Apply(CollisionFilterDeclaration().ExcludeBetween(
            GeometrySet(instance.extras["gear_disc_ids"]), GeometrySet(instance.extras["shaft_ids"])))

    # --- judging ----------------------------------------------------------------------------
    def make_monitor(self, station, instance):
        return AssembleGearsMonitor(station.plant, self.cfg, instance)

    # --- privileged labels ------------------------------------------------------------------
    environment_state_names = pose_names("gear") + ("shaft.x", "shaft.y", "shaft.z", "shaft.key_yaw")
    """The gear's pose; the shaft's axis (x, y), its tip's height z and the key's direction (rad)."""

    def environment_state_reader(self, plant, instance):
        gear = int(plant.GetBodyByName("gear").index())
        sx, sy = instance.params["shaft_xy"]
        shaft = [sx, sy, instance.extras["shaft_tip_z"], instance.params["key_angle"]]
        return {}, lambda poses, inputs: pose_values(poses[gear]) + shaft

    # --- the demonstrator -------------------------------------------------------------------
    def grasp_yaw(self, slot_angle: float) -> float:
        """Tool yaw for a rim grasp: the fingers (S's y) across a pair of rim faces, the slot
        close to the tool's yaw so that the key search stays inside the wrist's range."""
        half = math.pi / self.cfg.n_sides
        # faces at slot + half + k * 2 half; S y = (-sin psi, cos psi) along a face normal
        best = None
        for k in range(2 * self.cfg.n_sides):
            face = slot_angle + half + k * 2 * half
            psi = _wrap(face - math.pi / 2)
            if best is None or abs(_wrap(psi - slot_angle)) < abs(_wrap(best - slot_angle)):
                best = psi
        return best

    def make_expert(self, station, instance, mode="hybrid"):
        c, p = self.cfg, instance.params
        gx, gy = p["gear_xy"]
        sx, sy = p["shaft_xy"]
        slot0 = p["gear_yaw"]                                   # the slot is at the gear's angle 0
        psi_g = self.grasp_yaw(slot0)
        offset = _wrap(psi_g - slot0)                            # tool yaw minus slot angle, fixed by the grasp
        grip_z = PAD_BELOW_TCP + 0.002                           # pads 2 mm above the table
        lo, hi = np.radians(c.key_angle_range_deg) + np.radians([-c.search_margin_deg, c.search_margin_deg])
        if p["search_direction"] < 0:
            lo, hi = hi, lo
        pre = _pose(gx, gy, grip_z + 0.06, psi_g)
        at_gear = _pose(gx, gy, grip_z, psi_g)
        lifted = _pose(gx, gy, p["carry_height"], psi_g)
        tip = instance.extras["shaft_tip_z"]
        seated = instance.extras["seated_z"]
        gear = station.plant.GetBodyByName("gear")
        bodies = {"gear": int(gear.index())}

        def over_shaft(slot_angle: float, z_gear_bottom: float):
            def make(o: Obs, m):
                # Where the TCP must be so that the gear (as held now, privileged pose) is over the shaft.
                X_WG = o.poses["gear"]
                R_WE = quat_wxyz_to_matrix(o.ee_pose[3:])
                p_EG_W = X_WG.translation() - o.p
                psi = slot_angle + offset
                R_new = RotationMatrix.MakeZRotation(psi - _yaw(R_WE)).matrix()
                p_EG_new = R_new @ p_EG_W
                z_g = z_gear_bottom + c.gear_thickness / 2
                target = np.array([sx, sy, z_g]) - p_EG_new
                return MoveTo(_pose(target[0], target[1], target[2], psi), speed=0.08, ang_speed=0.8, tol=0.0015,
                              settle_s=0.4)
            return make

        plan = [
            Step(0, lambda o, m: MoveTo(pre, speed=0.15, gripper=c.grip_open_m, settle_s=0.2), "above the gear"),
            Step(0, lambda o, m: MoveTo(at_gear, speed=0.06, tol=0.002, settle_s=0.2), "around the rim"),
            Step(0, lambda o, m: Gripper(0.0, wait_s=1.2), "close"),
            Step(0, lambda o, m: MoveTo(lifted, speed=0.08, tol=0.004), "lift"),
            Step(1, over_shaft(lo if mode == "hybrid" else 0.0, tip + 0.012), "over the shaft"),
        ]
        if mode == "position_only":
            # Knows where the shaft and gear are, not the key: the slot at the nominal angle 0,
            # then straight down to full depth under position control, and release.
            plan += [
                Step(2, over_shaft(0.0, tip - c.key_start_below_tip + 0.002), "onto the key"),
                Step(3, over_shaft(0.0, tip - c.key_start_below_tip - 0.001), "key (nominal angle)"),
                Step(4, over_shaft(0.0, seated - c.gear_thickness / 2 - 0.001), "to full depth"),
                Step(4, lambda o, m: Gripper(c.grip_open_m, wait_s=1.0), "release"),
                Step(4, lambda o, m: MoveTo(raised(o.ee_pose, 0.06), speed=0.08, tol=0.005), "retract"),
            ]
        else:
            plan += [
                Step(2, lambda o, m: GuardedMove([0, 0, -1], speed=0.01, threshold=1.5, max_travel=0.03), "touch the key"),
                Step(3, lambda o, m: KeySearch(lo, hi, offset, c.search_force_N, np.radians(c.search_speed_deg_s), (sx, sy)), "turn into line"),
                Step(4, lambda o, m: PressHold(c.seat_force_N, hold_s=0.6, tolerance=1.5, timeout_s=6.0), "seat"),
                Step(4, lambda o, m: Gripper(c.grip_open_m, wait_s=1.0, wrench=[0, 0, -2.0, 0, 0, 0]), "release"),
                Step(4, lambda o, m: MoveTo(raised(o.ee_pose, 0.06), speed=0.08, tol=0.005), "retract"),
            ]
        return ScriptedExpert(plan, self.subtasks, bodies, self.initial_tcp_pose(instance), self.gripper_opening)


class KeySearch(Primitive):
    """Press down with `force` N (tool axis force-controlled) and turn the gear about the shaft's
    axis, from slot angle `start` to `end` (rad, in W), until it drops over the key: the TCP sinks
    by `drop_m` below where the search began. Done then, or at `end` (not found). The TCP moves
    on a circle so that the held gear turns about the shaft, not about the TCP."""

    def __init__(self, start: float, end: float, offset: float, force: float, speed: float,
                 axis_xy, drop_m: float = 0.0025):
        self.start_angle, self.end_angle, self.offset = start, end, offset
        self.force, self.speed, self.drop_m = force, speed, drop_m
        self.axis_xy = np.asarray(axis_xy, dtype=float)
        self._z0 = None
        self._angle = start
        self._p_GE0 = None
        self.found = False

    def start(self, obs, target):
        # The TCP relative to the gear's axis (the gear sits on the shaft's tip, on its axis).
        self._p_GE0 = obs.p[:2] - obs.poses["gear"].translation()[:2]

    def step(self, obs, target, dt):
        if self._z0 is None:
            self._z0 = obs.p[2]
        pose = target.copy()
        if obs.p[2] < self._z0 - self.drop_m:
            self.found = True
            return Command(pose, np.array([0, 0, -self.force, 0, 0, 0])), True
        direction = 1.0 if self.end_angle >= self.start_angle else -1.0
        self._angle += direction * self.speed * dt
        done = (self._angle - self.end_angle) * direction >= 0
        self._angle = self.end_angle if done else self._angle
        R = RotationMatrix.MakeZRotation(self._angle + self.offset) @ RotationMatrix(quat_wxyz_to_matrix(TOOL_DOWN))
        pose[3:] = matrix_to_quat_wxyz(R.matrix())
        turn = self._angle - self.start_angle
        c, s = math.cos(turn), math.sin(turn)
        pose[:2] = self.axis_xy + np.array([c * self._p_GE0[0] - s * self._p_GE0[1], s * self._p_GE0[0] + c * self._p_GE0[1]])
        return Command(pose, np.array([0, 0, -self.force, 0, 0, 0])), done


class AssembleGearsMonitor(TaskMonitor):
    """Success: the gear seated within `seated_tolerance_m` of full depth, within
    `axis_tolerance_m` of the axis, upright (< 5 deg) and released, for `settle_s`. gear_dropped:
    it fell off the table. At the end of a trial left undecided: gear_not_lifted (never lifted,
    away from the shaft) or not_seated.

    @system
    name: AssembleGearsMonitor
    input_ports:
    - controller_fault (1)
    - body_poses       (abstract: the gear's pose, privileged)
    - gripper_opening  (1: m)
    @endsystem

    Memory: ok_since (s, -1 while not seated), max_height (the gear centre's highest z, m),
    min_depth_error (m).
    """

    memory_fields = {"ok_since": -1.0, "max_height": 0.0, "min_depth_error": 1.0}

    def __init__(self, plant, cfg: AssembleGearsConfig, instance: TaskInstance):
        super().__init__()
        self._cfg = cfg
        self._gear = int(plant.GetBodyByName("gear").index())
        self._seated_z = instance.extras["seated_z"]
        self._axis = np.array(instance.params["shaft_xy"])
        self._rest_z = cfg.gear_thickness / 2           # the gear's centre lying flat on the table
        self.DeclareAbstractInputPort("body_poses", _poses_value())
        self.DeclareVectorInputPort("gripper_opening", 1)
        self._seated = HoldTimer("ok_since")

    def gear_errors(self, X_WG: RigidTransform) -> tuple[float, float, float]:
        """(depth error m, distance from the axis m, tilt deg) of gear pose X_WG."""
        p = X_WG.translation()
        depth = abs(p[2] - self._seated_z)
        radial = float(np.linalg.norm(p[:2] - self._axis))
        tilt = float(np.degrees(math.acos(min(1.0, X_WG.rotation().matrix()[2, 2]))))
        return depth, radial, tilt

    def track(self, context, mem, t):
        X_WG = self.GetInputPort("body_poses").Eval(context)[self._gear]
        depth, radial, tilt = self.gear_errors(X_WG)
        released = self.GetInputPort("gripper_opening").Eval(context)[0] >= self._cfg.released_opening_m
        ok = depth <= self._cfg.seated_tolerance_m and radial <= self._cfg.axis_tolerance_m and tilt < 5.0 and released
        self._seated.update(mem, t, ok)
        mem.max_height = max(mem.max_height, X_WG.translation()[2])
        mem.min_depth_error = min(mem.min_depth_error, depth)

    def check(self, context, mem):
        X_WG = self.GetInputPort("body_poses").Eval(context)[self._gear]
        if X_WG.translation()[2] < -0.05:
            return False, FAILURE_GEAR_DROPPED
        return self._seated.held(mem, context.get_time(), self._cfg.settle_s), None

    def outcome(self, context, timed_out=False):
        out = super().outcome(context, timed_out)
        if not out.success and out.failure in (FAILURE_TIMEOUT, FAILURE_UNDECIDED) and timed_out:
            out.failure = FAILURE_GEAR_NOT_LIFTED if self.never_lifted(context) else FAILURE_NOT_SEATED
        return out

    def never_lifted(self, context) -> bool:
        """The grasp missed: the gear never rose `lifted_height_m` and lies away from the shaft."""
        max_z = self.memory(context).max_height
        _, radial, _ = self.gear_errors(self.GetInputPort("body_poses").Eval(context)[self._gear])
        return bool(max_z - self._rest_z < self._cfg.lifted_height_m and radial > self._cfg.gear_outer_radius)

    def details(self, context):
        X_WG = self.GetInputPort("body_poses").Eval(context)[self._gear]
        depth, radial, tilt = self.gear_errors(X_WG)
        max_z = self.memory(context).max_height
        return {"depth_error_mm": round(depth * 1e3, 2), "axis_error_mm": round(radial * 1e3, 2), "tilt_deg": round(tilt, 2),
                "max_lift_mm": round(max(0.0, max_z - self._rest_z) * 1e3, 1)}


def _poses_value():
    from pydrake.common.value import AbstractValue
    return AbstractValue.Make([RigidTransform()])


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def _yaw(R: np.ndarray) -> float:
    """Yaw of a downward tool: the angle of its x axis about W's z, relative to TOOL_DOWN."""
    R0 = quat_wxyz_to_matrix(TOOL_DOWN)
    D = R @ R0.T
    return math.atan2(D[1, 0], D[0, 0])


def _pose(x: float, y: float, z: float, psi: float) -> np.ndarray:
    R = RotationMatrix.MakeZRotation(psi) @ RotationMatrix(quat_wxyz_to_matrix(TOOL_DOWN))
    return np.concatenate([[x, y, z], matrix_to_quat_wxyz(R.matrix())])
