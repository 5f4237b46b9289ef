"""retrieve_plate: find a plate buried edge-up in a sand box by touch, grasp it and lift it out.

Objects (written here, primitives only): an open box (floor and four walls, rigid, visible) filled
with sand, and a rigid rectangular plate buried in it on its long edge, just above the box floor,
carried by the sand. The sand has
no collision geometry: it is an opaque visual slab (seen by every camera and by the replay) that
hides the plate, and a resistance (`fvla_drake.systems.sand_drag.SandDrag`) acting on the gripper
and on the plate while they are below its surface. The sand holds the buried plate in place and
upright (elastically, up to its yield force) and lets a tool sweep through it against a steady,
depth-dependent drag.

Hidden (vision cannot resolve them, privileged): where the plate is in the box (its centre and its
yaw), how tall it is (so how deep its top edge lies under the surface) and how strongly the sand
resists (its resistivity). Visible: the box's place and the sand's surface.

The scripted demonstrator (hybrid) does what an operator with force feedback does: it sweeps the
closed gripper through the sand along lanes until the F/T sensor feels more resistance than the
sand's own drag (the plate), feels along the plate a second time to get its direction, touches
its top edge from above, turns the fingers across the plate's thickness, straddles the edge and
grips (a finger landing on the edge is felt, located from the sensed torque and corrected; a grip
that closes on nothing, or that does not carry the plate when pulled, is retried), then lifts the
plate clear of the sand and holds it. The position-only demonstrator sees the box but not the
plate: it grasps at the nominal place (the box centre, the nominal yaw and height) with position
control only, which holds for the seeds where the plate happens to lie under its fingers.

Success: the plate's lowest point held at least `lift_clearance_m` above the sand's surface, in
contact with the fingers, for `hold_s`. Failures: overload, invalid_command (the controller's
latched faults), plate_dropped (the plate was out of the sand and fell back), and, for a trial
that ends undecided, plate_not_found (the gripper never touched the plate), plate_not_lifted (it
touched it but the plate never left the sand) or timeout.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.geometry import Box, Sphere
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.multibody.plant import ContactResults, CoulombFriction
from pydrake.multibody.tree import SpatialInertia

from fvla_drake.assets.make_rizon4s_urdf import FINGER_SIZE, GRIPPER_BASE_SIZE, TCP_Z
from fvla_drake.robot_model import matrix_to_quat_wxyz
from fvla_drake.systems.sand_drag import SandBed, SandBody, SandDrag
from fvla_drake.tasks.base import TOOL_DOWN, Outcome, Subtask, Task, TaskMonitor
from fvla_drake.tasks.expert import Command, ExpertMemory, Gripper, MoveTo, Obs, Primitive, ScriptedExpert, Step

PAD_BELOW_TCP = GRIPPER_BASE_SIZE[2] + FINGER_SIZE[2] - TCP_Z
"""m: the finger pads' lower ends lie this far below the TCP (URDF: 1 cm)."""
CLOSED_BLOCK_HALF = (FINGER_SIZE[0] / 2, FINGER_SIZE[1])
"""Half extents (m) along S x and S y of the closed finger pair's footprint (two pads side by side)."""

FAILURE_NOT_FOUND = "plate_not_found"
FAILURE_PLATE_DROPPED = "plate_dropped"
FAILURE_NOT_LIFTED = "plate_not_lifted"


@dataclass(frozen=True)
class RetrievePlateConfig:
    """Every number of the task, once (SI units)."""

    # --- the box and the sand (visible) -----------------------------------------------------
    box_x_range: tuple[float, float] = (0.53, 0.59)
    """Box centre x in W, m (seen by the cameras)."""
    box_y_range: tuple[float, float] = (-0.08, -0.02)
    box_inner_size: tuple[float, float] = (0.28, 0.36)
    """Inside of the box, x and y, m: wide enough in y that the gripper's 12 cm base, turned by up
    to 30 deg over a plate near the box's side, clears the walls (flush with the sand) when the
    fingers reach deep."""
    wall_thickness: float = 0.01
    floor_thickness: float = 0.01
    sand_depth: float = 0.10
    """From the box floor to the sand's surface, m."""
    wall_above_sand: float = 0.0
    """The walls' top edge above the sand's surface, m: a box filled to the brim, so that the
    gripper's 12 cm wide base passes over the walls at the ends of a sweep lane."""
    box_friction: tuple[float, float] = (0.6, 0.5)
    sand_rgba: tuple[float, float, float, float] = (0.78, 0.68, 0.47, 1.0)
    """Opaque: the buried plate is invisible to every camera."""
    box_rgba: tuple[float, float, float, float] = (0.45, 0.32, 0.20, 1.0)

    # --- the sand's resistance (SandDrag) ---------------------------------------------------
    resistivity_N_per_m3: float = 1.0e5
    """Nominal zeta: resistive stress per unit depth (dry sand, resistive force theory)."""
    resistivity_factor_range: tuple[float, float] = (0.7, 1.3)
    """Hidden: the sand's resistivity is the nominal times a factor drawn uniformly here."""
    yield_displacement_m: float = 0.002
    """Elastic range of the sand before it flows around a body, m."""
    damping_time_s: float = 0.004
    """Kelvin-Voigt damping time constant of the sand's elastic range, s."""
    bearing_factor: float = 3.0
    """Sand resists a body pushed down into it this many times more than one pushed sideways
    (resistive force theory's intrusion coefficients are 2-3x the lateral ones); it is what
    carries the buried plate's weight."""
    plate_grid: tuple[int, int, int] = (4, 1, 3)
    """SandDrag sample points over the plate (length, thickness, height)."""
    finger_grid: tuple[int, int, int] = (1, 1, 4)
    palm_grid: tuple[int, int, int] = (2, 2, 3)

    # --- the plate (hidden: where it is, how tall) ------------------------------------------
    plate_length: float = 0.12
    plate_thickness: float = 0.012
    plate_height_range: tuple[float, float] = (0.067, 0.083)
    """Hidden: the plate's height, so its top edge lies 1.2-2.8 cm under the surface."""
    plate_floor_gap: float = 0.005
    """The buried plate's bottom edge lies this far above the box floor, m: the sand carries it."""
    plate_density: float = 2300.0
    """kg/m^3 (ceramic): 0.22-0.28 kg."""
    plate_friction: tuple[float, float] = (0.6, 0.5)
    plate_foot_radius: float = 0.003
    """Collision spheres at the plate's four bottom corners, m ..."""
    plate_foot_protrusion: float = 0.0005
    """... standing out of its bottom face by this, m."""
    plate_rgba: tuple[float, float, float, float] = (0.92, 0.92, 0.88, 1.0)
    plate_x_offset: float = 0.05
    """Hidden: the plate centre's offset from the box centre, uniform in +-this along x, m."""
    plate_y_offset: float = 0.07
    """... and along y, m."""
    plate_yaw_range_deg: float = 30.0
    """Hidden: the plate's long axis turned from W x by a uniform angle in +-this, deg."""

    # --- success ----------------------------------------------------------------------------
    lift_clearance_m: float = 0.05
    """The plate's lowest point must be this far above the sand (issue: >= 5 cm) ..."""
    hold_s: float = 1.0
    """... for this long (issue: 1 s)."""
    drop_distance_m: float = 0.03
    """Once out of the sand, a plate that falls this far below its highest point was dropped."""
    monitor_rate_hz: float = 50.0
    time_limit_s: float = 30.0

    # --- the demonstrator -------------------------------------------------------------------
    start_x_range: tuple[float, float] = (0.45, 0.55)
    start_y_range: tuple[float, float] = (-0.10, 0.0)
    start_z: float = 0.30
    approach_speed: float = 0.15
    approach_clearance_range: tuple[float, float] = (0.02, 0.04)
    """Height of the TCP above the sand when over the first lane, m (per-seed variation)."""
    entry_speed: float = 0.05
    """Vertical speed into the sand, m/s."""
    lane_x: float = 0.04
    """The two sweep lanes run at box x +- this, m: each meets plates centred within +-6 cm of it
    (at the largest yaw), so together they cover the box's +-5 cm."""
    lane_jitter: float = 0.005
    """Per-seed variation of the lanes' x, m."""
    lane_y_extent: float = 0.125
    """Sweeps run from box y - this to box y + this, m (the plate lies within +-10.5 cm)."""
    sweep_pad_depth: float = 0.04
    """The pads' lower ends sweep this far below the surface (the deepest top edge is 2.8 cm);
    the gripper's base then stays 1 cm above the sand and the walls."""
    sweep_speed_range: tuple[float, float] = (0.055, 0.07)
    transfer_speed: float = 0.08
    """Speed of moves inside the sand between probes, m/s."""
    probe_margin_range_N: tuple[float, float] = (2.5, 3.5)
    """Contact when the resistance exceeds the learned sand drag by this, N (per-seed)."""
    probe_skip_s: float = 0.3
    """A probe ignores this first part of its motion (acceleration) ..."""
    probe_learn_s: float = 0.5
    """... then learns the sand's drag (a linear fit over its travel) for this long."""
    probe_limit_N: float = 8.0
    """While a lateral probe still learns, a resistance above this is contact (the fingers' sweep
    drag is at most ~5 N), N."""
    vertical_probe_limit_N: float = 10.0
    """A vertical probe stops at any resistance above this, N (the pads' ends meet at most ~5 N
    of sand at the grasp depth, the sand bearing three times its drag)."""
    sand_tol_m: float = 0.006
    """Arrival tolerance of moves with the fingers in the sand (the drag makes the TCP lag), m."""
    air_tol_m: float = 0.004
    """Arrival tolerance of moves in free space, m."""
    fine_tol_m: float = 0.003
    """Arrival tolerance of the moves that place the fingers over the edge, m."""
    lift_tol_m: float = 0.006
    """Arrival tolerance of the lift (the plate's weight makes the TCP sag), m."""
    settle_s: float = 0.1
    """Pause after a move before the next probe, s."""
    pause_s: float = 0.2
    """Pause after the pull (the sensor then reads the load at rest), s."""
    probe_settle_tol_m: float = 0.008
    """A probe that met nothing ends once the tool is this close to its end of travel, m ..."""
    probe_settle_s: float = 0.5
    """... or this long after its target got there, s."""
    backoff_m: float = 0.025
    """After a contact, back away from the plate by this, m."""
    second_touch_shift_m: float = 0.03
    """The second touch is this far along the lane line (towards the box centre), m; the grasp
    goes between the two touches. With the plate centre within +-5 cm of the box centre, the
    second touch lands at least 1.4 cm inside the plate's end even when the first was on the far
    side of the plate's centre."""
    second_touch_speed: float = 0.03
    second_touch_extra_m: float = 0.02
    """Travel allowed past the expected face for the second touch, m."""
    top_probe_start_m: float = 0.005
    """The top-edge probe starts with the pads this far above the surface, m."""
    top_probe_speed: float = 0.02
    top_probe_rise_N: float = 1.4
    """Contact when the upward force rises by this in one action step, N: the plate, carried by
    the sand's bearing, loads the tool at the arm's 1200 N/m x 2 cm/s = 2.4 N per 0.1 s; the
    sand's own drag grows by < 0.4 N per step."""
    grasp_clearance_m: float = 0.01
    """The open fingers start with their lower ends this far above the top edge, m."""
    grasp_opening_range: tuple[float, float] = (0.042, 0.05)
    """Finger opening for the grasp, m (per-seed)."""
    grasp_overlap_range: tuple[float, float] = (0.026, 0.032)
    """The pads' lower ends go this far below the top edge, m (per-seed)."""
    grasp_descend_speed: float = 0.03
    straddle_rise_N: float = 2.0
    """A finger landing on the edge: the upward force rises by this in one step, N (3.6 N per
    0.1 s at 3 cm/s; the sand's drag < 0.6 N) ..."""
    straddle_moment_Nm: float = 0.04
    """... or loads one finger and not the other: this moment about the fingers' centre line, Nm
    (1.5 N at 2.7 cm)."""
    entry_rise_N: float = 3.0
    """The same for the closed fingers entering the sand at `entry_speed` (6 N per step)."""
    open_wait_s: float = 0.3
    """Wait for the fingers to open, s."""
    close_wait_s: float = 0.9
    min_grip_opening_m: float = 0.006
    """A closed grip narrower than this holds nothing, m."""
    pull_height_m: float = 0.02
    """The grip is checked by pulling the plate up this far, m ..."""
    pull_speed: float = 0.03
    pull_tol_m: float = 0.02
    """Arrival tolerance of the pull: the sand holding the plate makes the TCP lag by ~1 cm, m."""
    min_pull_load_N: float = 1.5
    """... which must load the sensor with at least this (the plate's weight and the sand), N."""
    relocate_offset_m: float = 0.04
    """A missed grip re-finds the plate's face starting this far off its estimated plane, m."""
    max_grasp_retries: int = 2
    lift_speed_range: tuple[float, float] = (0.08, 0.11)
    lift_margin_m: float = 0.05
    """Lift the plate this much beyond the success clearance (for the tallest plate hanging
    straight), m: a plate gripped near one end hangs tilted, its far corner lower."""
    lift_settle_extra_s: float = 0.4
    """Hold the lifted plate this much longer than `hold_s`, s."""
    blocked_timeout_s: float = 1.0
    """A hybrid move whose target has arrived proceeds after this even if the tool has not, s."""
    open_loop_timeout_s: float = 0.5
    """Position-only moves (and blocked hybrid moves) proceed this long after their target
    arrived, s."""
    wall_margin_m: float = 0.02
    """Keep the fingers this far inside the walls, m."""

    @property
    def plate_height_nominal(self) -> float:
        return 0.5 * sum(self.plate_height_range)


CFG = RetrievePlateConfig()


def _rz(theta: float) -> np.ndarray:
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def tool_pose(p: np.ndarray, yaw: float) -> np.ndarray:
    """[p, q_WE]: the tool pointing down, turned by `yaw` about W z (yaw 0: TOOL_DOWN, fingers
    closing along W y)."""
    R = _rz(yaw) @ np.diag([-1.0, 1.0, -1.0])
    return np.concatenate([np.asarray(p, dtype=float), matrix_to_quat_wxyz(R)])


def grasp_yaw_for_normal(m: np.ndarray) -> float:
    """The tool yaw (rad, in (-pi/2, pi/2]) whose finger-closing axis (S y) is along the
    horizontal direction m (either sign: the gripper is symmetric)."""
    theta = math.atan2(-m[0], m[1])
    while theta > math.pi / 2:
        theta -= math.pi
    while theta <= -math.pi / 2:
        theta += math.pi
    return theta


class RetrievePlate(Task):
    """The task (see the module docstring): objects, the seeded draw, the sand, the monitor and
    the two demonstrators. Every number is in `RetrievePlateConfig`."""

    name = "retrieve_plate"
    prompt = "find the plate buried in the sand and lift it out"
    subtasks = (
        Subtask("approach", "move above the sand box with the gripper closed"),
        Subtask("probe", "sweep the closed gripper slowly through the sand until you feel the plate",
                contact=True, force_range_N=(0.0, 10.0)),
        Subtask("trace", "feel along the plate for its direction, then touch its top edge gently",
                contact=True, force_range_N=(0.0, 8.0)),
        Subtask("grasp", "turn the fingers across the plate, straddle its edge and grip it firmly",
                contact=True, force_range_N=(0.0, 15.0)),
        Subtask("lift", "lift the plate 5 cm clear of the sand and hold it for a second",
                contact=True, force_range_N=(0.0, 10.0), dwell_s=1.0),
    )
    perturbations = ()
    failure_classes = ("overload", "timeout", "invalid_command", FAILURE_NOT_FOUND, FAILURE_NOT_LIFTED,
                       FAILURE_PLATE_DROPPED)
    time_limit_s = CFG.time_limit_s
    gripper_opening = 0.0

    def __init__(self, config: RetrievePlateConfig = CFG):
        self.cfg = config

    # --- the trial ----------------------------------------------------------------------
    def draw(self, rng):
        c = self.cfg
        yaw_max = math.radians(c.plate_yaw_range_deg)
        return {
            # visible
            "box_x": float(rng.uniform(*c.box_x_range)),
            "box_y": float(rng.uniform(*c.box_y_range)),
            # hidden
            "plate_dx": float(rng.uniform(-c.plate_x_offset, c.plate_x_offset)),
            "plate_dy": float(rng.uniform(-c.plate_y_offset, c.plate_y_offset)),
            "plate_yaw": float(rng.uniform(-yaw_max, yaw_max)),
            "plate_height": float(rng.uniform(*c.plate_height_range)),
            "resistivity": float(c.resistivity_N_per_m3 * rng.uniform(*c.resistivity_factor_range)),
            # demonstrator variation
            "start_xy": (float(rng.uniform(*c.start_x_range)), float(rng.uniform(*c.start_y_range))),
            "approach_clearance": float(rng.uniform(*c.approach_clearance_range)),
            "first_lane": int(rng.integers(2)),
            "first_direction": int(rng.integers(2)),
            "lane_jitter": (float(rng.uniform(-c.lane_jitter, c.lane_jitter)),
                            float(rng.uniform(-c.lane_jitter, c.lane_jitter))),
            "sweep_speed": float(rng.uniform(*c.sweep_speed_range)),
            "probe_margin": float(rng.uniform(*c.probe_margin_range_N)),
            "grasp_opening": float(rng.uniform(*c.grasp_opening_range)),
            "grasp_overlap": float(rng.uniform(*c.grasp_overlap_range)),
            "lift_speed": float(rng.uniform(*c.lift_speed_range)),
        }

    def surface_z(self) -> float:
        return self.cfg.floor_thickness + self.cfg.sand_depth

    def footprint(self, params) -> tuple[float, float, float, float]:
        """The box's inside, (x_min, x_max, y_min, y_max) in W."""
        sx, sy = self.cfg.box_inner_size
        return (params["box_x"] - sx / 2, params["box_x"] + sx / 2, params["box_y"] - sy / 2, params["box_y"] + sy / 2)

    def plate_pose(self, params) -> RigidTransform:
        """X_WP: the plate's frame at its centre, x along its length, y across its thickness."""
        p = [params["box_x"] + params["plate_dx"], params["box_y"] + params["plate_dy"],
             self.cfg.floor_thickness + self.cfg.plate_floor_gap + params["plate_height"] / 2]
        return RigidTransform(RotationMatrix(_rz(params["plate_yaw"])), p)

    def plate_size(self, params) -> tuple[float, float, float]:
        return (self.cfg.plate_length, self.cfg.plate_thickness, params["plate_height"])

    def initial_tcp_pose(self, instance):
        x, y = instance.params["start_xy"]
        return np.concatenate([[x, y, self.cfg.start_z], TOOL_DOWN])

    def add_objects(self, plant, parser, instance):
        c, p = self.cfg, instance.params
        model = plant.AddModelInstance("sand_box")
        world = plant.world_body()
        sx, sy = c.box_inner_size
        w, ft = c.wall_thickness, c.floor_thickness
        wall_h = c.sand_depth + c.wall_above_sand
        friction = CoulombFriction(*c.box_friction)
        X_WBox = RigidTransform([p["box_x"], p["box_y"], 0.0])
        parts = {
            "sand_box_floor": ((sx + 2 * w, sy + 2 * w, ft), (0.0, 0.0, ft / 2)),
            "sand_box_wall_px": ((w, sy + 2 * w, wall_h), (sx / 2 + w / 2, 0.0, ft + wall_h / 2)),
            "sand_box_wall_nx": ((w, sy + 2 * w, wall_h), (-sx / 2 - w / 2, 0.0, ft + wall_h / 2)),
            "sand_box_wall_py": ((sx, w, wall_h), (0.0, sy / 2 + w / 2, ft + wall_h / 2)),
            "sand_box_wall_ny": ((sx, w, wall_h), (0.0, -sy / 2 - w / 2, ft + wall_h / 2)),
        }
        for name, (size, xyz) in parts.items():
            X = X_WBox @ RigidTransform(list(xyz))
            plant.RegisterCollisionGeometry(world, X, Box(*size), name, friction)
            plant.RegisterVisualGeometry(world, X, Box(*size), f"{name}_visual", list(c.box_rgba))
        # The sand: visual only (illustration and perception roles), no collision.
        X_sand = X_WBox @ RigidTransform([0.0, 0.0, ft + c.sand_depth / 2])
        plant.RegisterVisualGeometry(world, X_sand, Box(sx, sy, c.sand_depth), "sand_visual", list(c.sand_rgba))

        size = self.plate_size(p)
        mass = c.plate_density * size[0] * size[1] * size[2]
        plate = plant.AddRigidBody("plate", model, SpatialInertia.SolidBoxWithMass(mass, *size))
        friction = CoulombFriction(*c.plate_friction)
        plant.RegisterCollisionGeometry(plate, RigidTransform(), Box(*size), "plate", friction)
        # Feet, in case the plate is pushed down onto the floor: a box resting on a face has one
        # (wandering) point contact and rocks on the sand's springs; four small spheres at the
        # bottom corners give it a steady four-point stance.
        r = c.plate_foot_radius
        for i, (sx, sy) in enumerate(((1, 1), (1, -1), (-1, 1), (-1, -1))):
            X_PF = RigidTransform([sx * (size[0] / 2 - r), sy * (size[1] / 2 - r),
                                   -size[2] / 2 + r - c.plate_foot_protrusion])
            plant.RegisterCollisionGeometry(plate, X_PF, Sphere(r), f"plate_foot_{i}", friction)
        plant.RegisterVisualGeometry(plate, RigidTransform(), Box(*size), "plate_visual", list(c.plate_rgba))
        plant.SetDefaultFloatingBaseBodyPose(plate, self.plate_pose(p))
        instance.extras["plate_mass"] = mass

    def sand_bodies(self, params) -> list[SandBody]:
        c = self.cfg
        fx, fy, fz = FINGER_SIZE
        bx, by, bz = GRIPPER_BASE_SIZE
        return [
            SandBody("plate", self.plate_size(params), grid=c.plate_grid, model_instance="sand_box"),
            SandBody("left_finger", FINGER_SIZE, center=(0.0, fy / 2, fz / 2), grid=c.finger_grid),
            SandBody("right_finger", FINGER_SIZE, center=(0.0, -fy / 2, fz / 2), grid=c.finger_grid),
            SandBody("gripper_base", GRIPPER_BASE_SIZE, center=(0.0, 0.0, bz / 2), grid=c.palm_grid),
        ]

    def sand_bed(self, params) -> SandBed:
        c = self.cfg
        return SandBed(surface_z=self.surface_z(), footprint=self.footprint(params), resistivity=params["resistivity"],
                       yield_displacement=c.yield_displacement_m, damping_time=c.damping_time_s,
                       bearing_factor=c.bearing_factor)

    def add_systems(self, builder, parts, instance):
        plant = parts.plant
        sand = builder.AddNamedSystem("sand_drag", SandDrag(plant, self.sand_bodies(instance.params),
                                                            self.sand_bed(instance.params)))
        builder.Connect(plant.get_state_output_port(), sand.GetInputPort("plant_state"))
        builder.Connect(sand.GetOutputPort("applied_spatial_force"), plant.get_applied_spatial_force_input_port())
        parts.extras["sand_drag"] = sand

    # --- judging --------------------------------------------------------------------------
    def make_monitor(self, station, instance):
        return RetrievePlateMonitor(station.plant, self.cfg, self.surface_z(), self.plate_size(instance.params))

    # --- the demonstrator -----------------------------------------------------------------
    def make_expert(self, station, instance, mode="hybrid"):
        if mode not in ("hybrid", "position_only"):
            raise ValueError(f"unknown expert mode '{mode}'")
        plan = (PlateSearchPlan(self, instance.params) if mode == "hybrid"
                else NominalGraspPlan(self, instance.params)).steps()
        return ScriptedExpert(plan, self.subtasks, {}, self.initial_tcp_pose(instance), self.gripper_opening)


# ---------------------------------------------------------------------------------------------
# The demonstrator's primitives and plans
# ---------------------------------------------------------------------------------------------

class SandProbe(Primitive):
    """A guarded move through a resisting medium: moves the pose target along the world direction
    `direction` at `speed` and stops at a contact (a resistance the medium alone does not give) or
    when `max_travel` m is covered.

    The resistance is the contact force that opposes the motion, `along` = -f_W . u, plus the force
    across it, with f_W the F/T contact force (the environment's force on the tool) in W. Contact is
    declared by whichever of these criteria are enabled:
    - `margin` (N, lateral sweeps at constant depth): after `skip_s` of motion (acceleration
      transients), for `learn_s` the probe fits `along` as a linear function of the travel (the
      sand's drag) and averages the cross force; afterwards contact is `along` above the fit by
      `margin`, or (with `across`) the cross force off its mean by `margin`.
    - `rise` (N, vertical probes, whose drag grows with depth): `along` rose by more than this
      since the previous action step. The sand's drag grows by a fraction of that per step; a
      rigid plate loads the tool at the arm's stiffness times the speed.
    - `moment` (Nm, the open fingers straddling an edge): the sensed moment about the fingers'
      centre line at their lower ends, |tau_x + z_c f_y| in S, exceeds this: one finger is loaded
      and not the other (the sand's drag on the two is symmetric).
    - `limit` (N): `along` above this (while still learning, for `margin`; always otherwise).

    Once the target has covered `max_travel`, it finishes when the measured travel is within
    `settle_tol` of it or `settle_s` later (the medium's drag makes the tool lag its target).
    Finishes (done) either way; `found` tells which, `contact_pose` is the measured TCP pose at the
    contact and `contact_wrench` the sensed wrench (S) there; with `memory` it also writes them to
    `memory.notes[key]` with `excess`, the part of `along` due to the contact. On contact the
    target is set to the measured pose, which unloads the contact."""

    def __init__(self, direction, speed: float, max_travel: float, limit: float, skip_s: float = 0.0,
                 learn_s: float = 0.0, margin: float | None = None, rise: float | None = None,
                 moment: float | None = None, moment_arm: float = 0.0, across: bool = True,
                 pose: np.ndarray | None = None, key: str = "probe", memory: ExpertMemory | None = None,
                 settle_tol: float = 0.008, settle_s: float = 0.5):
        d = np.asarray(direction, dtype=float)
        self.u = d / np.linalg.norm(d)
        self.speed, self.max_travel, self.limit = speed, max_travel, limit
        self.skip_s, self.learn_s, self.margin, self.use_across = skip_s, learn_s, margin, across
        self.rise, self.moment, self.moment_arm = rise, moment, moment_arm
        self.settle_tol, self.settle_s = settle_tol, settle_s
        self.orientation = None if pose is None else np.asarray(pose, dtype=float)[3:]
        self.key, self.memory = key, memory
        self.found = False
        self.contact_pose: np.ndarray | None = None
        self.contact_wrench: np.ndarray | None = None
        self._start = None
        self._t0 = None
        self._samples: list[tuple[float, float, np.ndarray]] = []
        self._fit = None
        self._previous = None
        self._reached_at = None

    def start(self, obs, target):
        self._start = obs.p.copy()
        self._target0 = target[:3].copy()
        self.goal = np.concatenate([self._target0 + self.u * self.max_travel,
                                    target[3:] if self.orientation is None else self.orientation])

    def _record(self, found: bool, obs: Obs, along: float, excess: float) -> None:
        self.found = found
        self.contact_pose = obs.ee_pose.copy()
        self.contact_wrench = obs.wrench.copy()
        if self.memory is not None:
            self.memory.notes[self.key] = {"found": found, "pose": obs.ee_pose.copy(), "wrench": obs.wrench.copy(),
                                           "along": along, "excess": excess, "t": obs.t}

    def _learn(self, elapsed: float, travel: float, along: float, across: np.ndarray) -> None:
        if self._fit is not None or elapsed < self.skip_s:
            return
        self._samples.append((travel, along, across))
        if elapsed >= self.skip_s + self.learn_s and len(self._samples) >= 2:
            s = np.array([x for x, _, _ in self._samples])
            f = np.array([y for _, y, _ in self._samples])
            ds = s - s.mean()
            slope = float(ds @ (f - f.mean()) / (ds @ ds)) if ds @ ds > 1e-12 else 0.0
            self._fit = (float(f.mean() - slope * s.mean()), slope, np.mean([c for _, _, c in self._samples], axis=0))

    def _contact(self, obs: Obs, travel: float, along: float, across: np.ndarray) -> tuple[bool, float]:
        """(contact?, the contact's share of `along`)."""
        contact, excess = along > self.limit, along
        if self.margin is not None:
            if self._fit is None:
                contact |= self.use_across and float(np.linalg.norm(across)) > self.limit
            else:
                a0, slope, across0 = self._fit
                excess = along - (a0 + slope * travel)
                contact = excess > self.margin or (self.use_across
                                                   and float(np.linalg.norm(across - across0)) > self.margin)
        if self.rise is not None and self._previous is not None:
            excess = along - self._previous
            contact |= excess > self.rise
        if self.moment is not None:
            contact |= abs(float(obs.wrench[3] + self.moment_arm * obs.wrench[1])) > self.moment
        return contact, excess

    def step(self, obs, target, dt):
        if self._t0 is None:
            self._t0 = obs.t
        elapsed = obs.t - self._t0
        f_W = obs.R @ obs.wrench[:3]
        along = -float(f_W @ self.u)
        across = f_W + along * self.u
        travel = float((obs.p - self._start) @ self.u)
        if self.margin is not None:
            self._learn(elapsed, travel, along, across)
        contact, excess = self._contact(obs, travel, along, across)
        self._previous = along
        orientation = target[3:] if self.orientation is None else self.orientation
        if contact:
            self._record(True, obs, along, excess)
            return Command(np.concatenate([obs.p, orientation])), True
        pose = np.concatenate([target[:3], orientation])
        commanded = float((pose[:3] - self._target0) @ self.u)
        if commanded < self.max_travel - 1e-9:
            pose[:3] = pose[:3] + self.u * min(self.speed * dt, self.max_travel - commanded)
            return Command(pose), False
        if self._reached_at is None:
            self._reached_at = obs.t
        if travel >= self.max_travel - self.settle_tol or obs.t - self._reached_at >= self.settle_s:
            self._record(False, obs, along, excess)
            return Command(pose), True
        return Command(pose), False


class TimedMove(MoveTo):
    """MoveTo that also finishes `timeout_s` after its target has arrived, wherever the tool is:
    an operator moving by position alone proceeds when the motion is over, and a move blocked by
    something unseen (a buried plate, dense sand) must not stall the plan."""

    def __init__(self, goal, timeout_s: float, **kwargs):
        super().__init__(goal, **kwargs)
        self.timeout_s = timeout_s
        self._arrived_at = None

    def step(self, obs, target, dt):
        command, done = super().step(obs, target, dt)
        if self._arrived_at is None and np.linalg.norm(command.pose[:3] - self.goal[:3]) < 1e-9:
            self._arrived_at = obs.t
        late = self._arrived_at is not None and obs.t - self._arrived_at >= self.timeout_s
        return command, done or late


class Decide(Primitive):
    """A zero-length step that runs `fn(obs, memory)` (which may insert steps after the current
    one into the plan) and finishes at once, holding the pose target."""

    def __init__(self, fn: Callable[[Obs, ExpertMemory], None], memory: ExpertMemory):
        self.fn, self.memory = fn, memory

    def step(self, obs, target, dt):
        self.fn(obs, self.memory)
        return Command(target.copy()), True


def _insert(memory: ExpertMemory, steps: list[Step]) -> None:
    """Puts `steps` right after the step now running."""
    memory.plan[memory.index + 1:memory.index + 1] = steps


class _PlanBase:
    """Shared geometry and step builders of both demonstrators."""

    def __init__(self, task: RetrievePlate, params: dict[str, Any]):
        self.task, self.cfg, self.params = task, task.cfg, params
        self.surface = task.surface_z()
        self.box = np.array([params["box_x"], params["box_y"]])
        self.fp = task.footprint(params)

    def move(self, subtask: int, pose: np.ndarray, label: str, speed: float, tol: float, timeout_s: float,
             gripper: float | None = None, settle_s: float = 0.0) -> Step:
        """A TimedMove step (see TimedMove)."""
        return Step(subtask, lambda o, m: TimedMove(pose, timeout_s, speed=speed, tol=tol, gripper=gripper,
                                                    settle_s=settle_s), label)

    def approach(self, xy: np.ndarray, label: str) -> Step:
        c = self.cfg
        above = tool_pose([xy[0], xy[1], self.surface + self.params["approach_clearance"]], 0.0)
        return Step(0, lambda o, m: MoveTo(above, speed=c.approach_speed, tol=c.air_tol_m, gripper=0.0,
                                           settle_s=c.settle_s), label)

    def clamp_inside(self, xy: np.ndarray) -> np.ndarray:
        """Keeps the closed fingers' footprint inside the walls."""
        m = self.cfg.wall_margin_m + CLOSED_BLOCK_HALF[1]
        x0, x1, y0, y1 = self.fp
        return np.array([min(max(xy[0], x0 + m), x1 - m), min(max(xy[1], y0 + m), y1 - m)])

    def lift_pose(self, g: np.ndarray, yaw: float, tcp_grasp_z: float, z_top: float) -> np.ndarray:
        """Where to hold the plate: high enough that the tallest possible plate, grasped at
        tcp_grasp_z with its top edge at z_top, has its lowest point `lift_clearance +
        lift_margin` above the sand."""
        c = self.cfg
        below_tcp = c.plate_height_range[1] - (z_top - tcp_grasp_z)      # plate bottom below the TCP
        return tool_pose([g[0], g[1], self.surface + c.lift_clearance_m + c.lift_margin_m + below_tcp], yaw)

    def lift(self, pose: np.ndarray, timeout_s: float) -> Step:
        c = self.cfg
        hold = c.hold_s + c.lift_settle_extra_s
        return self.move(4, pose, "lift and hold", self.params["lift_speed"], c.lift_tol_m, hold + timeout_s,
                         settle_s=hold)

    def above_edge(self, g: np.ndarray, yaw: float, z_top: float) -> np.ndarray:
        """The grasp's start: over the edge at g, fingers across the plate, pads just above it."""
        return tool_pose([g[0], g[1], z_top + self.cfg.grasp_clearance_m + PAD_BELOW_TCP], yaw)

    def grasp_height(self, z_top: float) -> float:
        """TCP height of the grasp: the pads' lower ends `grasp_overlap` below the top edge."""
        return z_top - self.params["grasp_overlap"] + PAD_BELOW_TCP

    def open_over_edge(self, g: np.ndarray, yaw: float, z_top: float, timeout_s: float) -> list[Step]:
        """Move over the edge and open: the common start of both grasps."""
        c, w = self.cfg, self.params["grasp_opening"]
        return [self.move(3, self.above_edge(g, yaw, z_top), "over the edge, open", c.transfer_speed, c.fine_tol_m,
                          timeout_s, gripper=w),
                Step(3, lambda o, m: Gripper(w, wait_s=c.open_wait_s), "open")]


class NominalGraspPlan(_PlanBase):
    """Position-only: the same plan with the hidden quantities at their nominal values (plate at
    the box centre, yaw 0, nominal height), every step a position move, no force used, each move
    followed by the next once its motion is over (an operator without force feedback)."""

    def steps(self) -> list[Step]:
        c = self.cfg
        g, yaw = self.box.copy(), 0.0
        z_top = c.floor_thickness + c.plate_floor_gap + c.plate_height_nominal
        z_grasp = self.grasp_height(z_top)
        over = self.above_edge(g, yaw, z_top)
        down = tool_pose([g[0], g[1], z_grasp], yaw)
        pull = down.copy()
        pull[2] += c.pull_height_m
        t_out = c.open_loop_timeout_s
        return [
            self.approach(g, "above the box"),
            self.move(1, over, "to the nominal plate", c.entry_speed, c.sand_tol_m, t_out),
            self.move(2, over, "at the nominal edge", c.entry_speed, c.sand_tol_m, t_out, settle_s=c.pause_s),
            *self.open_over_edge(g, yaw, z_top, t_out),
            self.move(3, down, "straddle the edge", c.grasp_descend_speed, c.fine_tol_m, t_out),
            Step(3, lambda o, m: Gripper(0.0, wait_s=c.close_wait_s), "close"),
            self.move(3, pull, "pull", c.pull_speed, c.pull_tol_m, t_out, settle_s=c.pause_s),
            self.lift(self.lift_pose(g, yaw, z_grasp, z_top), t_out),
        ]


class PlateSearchPlan(_PlanBase):
    """The hybrid demonstrator: sweep lanes, two touches on the plate's face, a touch on its top
    edge, a force-checked grasp with retries, a lift. Steps are inserted as the search unfolds;
    everything it learns lives in the expert memory's notes."""

    def __init__(self, task, params):
        super().__init__(task, params)
        c, p = self.cfg, params
        self.depth_z = self.surface - c.sweep_pad_depth + PAD_BELOW_TCP      # TCP height of a sweep
        lanes = [self.box[0] - c.lane_x + p["lane_jitter"][0], self.box[0] + c.lane_x + p["lane_jitter"][1]]
        if p["first_lane"]:
            lanes.reverse()
        sign = 1.0 if p["first_direction"] else -1.0
        self.lanes = [(lanes[0], sign), (lanes[1], -sign)]       # boustrophedon
        self.t_out = c.blocked_timeout_s

    # --- building blocks ---------------------------------------------------------------------
    def probe(self, subtask: int, direction, speed: float, max_travel: float, key: str, label: str,
              pose: np.ndarray | None = None, **criteria) -> Step:
        c = self.cfg
        return Step(subtask, lambda o, m: SandProbe(direction, speed, max_travel, pose=pose, key=key, memory=m,
                                                    settle_tol=c.probe_settle_tol_m, settle_s=c.probe_settle_s,
                                                    **criteria), label)

    def lateral_probe(self, subtask: int, direction, speed: float, max_travel: float, key: str, label: str) -> Step:
        """Closed fingers swept at constant depth: contact beyond the learned sand drag."""
        c = self.cfg
        return self.probe(subtask, direction, speed, max_travel, key, label, limit=c.probe_limit_N,
                          skip_s=c.probe_skip_s, learn_s=c.probe_learn_s, margin=self.params["probe_margin"])

    def vertical_probe(self, subtask: int, speed: float, max_travel: float, rise: float, key: str, label: str,
                       pose: np.ndarray, moment: float | None = None) -> Step:
        """Downwards: contact when the resistance jumps (the sand's drag grows smoothly with depth)."""
        return self.probe(subtask, [0.0, 0.0, -1.0], speed, max_travel, key, label, pose=pose,
                          limit=self.cfg.vertical_probe_limit_N, rise=rise, moment=moment,
                          moment_arm=TCP_Z + PAD_BELOW_TCP, across=False)

    def decide(self, subtask: int, fn, label: str) -> Step:
        return Step(subtask, lambda o, m: Decide(fn, m), label)

    def in_sand(self, xy: np.ndarray) -> np.ndarray:
        """Closed fingers at sweep depth over xy, tool yaw 0."""
        return tool_pose([xy[0], xy[1], self.depth_z], 0.0)

    def lane_start(self, lane: int) -> np.ndarray:
        x, sign = self.lanes[lane]
        return np.array([x, self.box[1] - sign * self.cfg.lane_y_extent])

    def mid_plane_point(self, tcp: np.ndarray, m_dir: np.ndarray) -> np.ndarray:
        """A point of the plate's mid-plane from a lateral touch of the closed fingers (tool yaw 0)
        at TCP position `tcp`, the face's normal `m_dir` pointing from the plate to the fingers:
        the fingers' corner that met the face, moved half a thickness into the plate."""
        R = np.diag([-1.0, 1.0, -1.0])
        hx, hy = CLOSED_BLOCK_HALF
        corners = [R[:2, 0] * sx * hx + R[:2, 1] * sy * hy for sx in (-1, 1) for sy in (-1, 1)]
        support = np.asarray(tcp, dtype=float)[:2] + min(corners, key=lambda k: float(m_dir @ k))
        return support - m_dir * self.cfg.plate_thickness / 2

    def edge_offset(self, result: dict, yaw: float) -> np.ndarray:
        """Where (in W, horizontal) the open fingers met the top edge, relative to the TCP, from
        the sensed wrench: a vertical contact force F at y_c across the fingers (S y), at the pads'
        lower ends (z_c in S), reads tau_x = y_c f_z - z_c f_y; the sand's own drag is symmetric
        across the fingers and is removed with the probe's learned baseline."""
        w = result["wrench"]
        z_c = TCP_Z + PAD_BELOW_TCP
        excess = max(result["excess"], 1e-3)                 # the contact's share of the vertical force
        y_c = -(w[3] + z_c * w[1]) / excess
        limit = self.params["grasp_opening"] / 2 + CLOSED_BLOCK_HALF[1]
        y_c = float(np.clip(y_c, -limit, limit))
        R_WS = _rz(yaw) @ np.diag([-1.0, 1.0, -1.0])
        return R_WS[:2, 1] * y_c

    # --- the plan ------------------------------------------------------------------------------
    def steps(self) -> list[Step]:
        c = self.cfg
        xy = self.lane_start(0)
        return [self.approach(xy, "above the first lane"),
                self.move(1, self.in_sand(xy), "into the sand", c.entry_speed, c.sand_tol_m, self.t_out,
                          settle_s=c.settle_s),
                *self.sweep(0)]

    def sweep(self, lane: int) -> list[Step]:
        c, sign = self.cfg, self.lanes[lane][1]
        return [self.lateral_probe(1, [0.0, sign, 0.0], self.params["sweep_speed"], 2 * c.lane_y_extent, "sweep",
                                   f"sweep lane {lane}"),
                self.decide(1, lambda o, m: self.after_sweep(o, m, lane), "plate felt?")]

    def after_sweep(self, obs: Obs, mem: ExpertMemory, lane: int) -> None:
        c = self.cfg
        result = mem.notes["sweep"]
        if result["found"]:
            mem.notes["c1"] = result["pose"][:3].copy()
            mem.notes["u"] = np.array([0.0, self.lanes[lane][1], 0.0])
            _insert(mem, self.second_touch(mem, side=0))
        elif lane + 1 < len(self.lanes):
            nxt = self.in_sand(self.lane_start(lane + 1))
            _insert(mem, [self.move(1, nxt, "next lane", c.transfer_speed, c.sand_tol_m, self.t_out,
                                    settle_s=c.settle_s),
                          *self.sweep(lane + 1)])
        else:
            self.give_up(mem)

    def give_up(self, mem: ExpertMemory) -> None:
        """Nothing more to try: leave the sand (the plan then ends)."""
        c = self.cfg
        out = tool_pose([mem.target[0], mem.target[1], self.surface + self.params["approach_clearance"]], 0.0)
        _insert(mem, [self.move(mem.subtask, out, "give up", c.entry_speed, c.air_tol_m, self.t_out, gripper=0.0)])

    def second_touch(self, mem: ExpertMemory, side: int) -> list[Step]:
        """Back off, shift along the lane line (towards the box centre first), touch again."""
        c = self.cfg
        c1, u = mem.notes["c1"], mem.notes["u"]
        toward_centre = 1.0 if self.box[0] >= c1[0] else -1.0
        shift = toward_centre * c.second_touch_shift_m * (1.0 if side == 0 else -1.0)
        back = c1 - u * c.backoff_m
        shifted = self.clamp_inside(np.array([back[0] + shift, back[1]]))
        travel = (c.backoff_m + c.second_touch_shift_m * math.tan(math.radians(c.plate_yaw_range_deg))
                  + c.second_touch_extra_m)
        return [self.move(2, self.in_sand(back), "back off", c.transfer_speed, c.sand_tol_m, self.t_out),
                self.move(2, self.in_sand(shifted), "along the plate", c.transfer_speed, c.sand_tol_m, self.t_out,
                          settle_s=c.settle_s),
                self.lateral_probe(2, u, c.second_touch_speed, travel, "touch2", "second touch"),
                self.decide(2, lambda o, m: self.after_second_touch(o, m, side), "plate direction")]

    def after_second_touch(self, obs: Obs, mem: ExpertMemory, side: int) -> None:
        result = mem.notes["touch2"]
        c1, u = mem.notes["c1"], mem.notes["u"]
        if result["found"]:
            c2 = result["pose"][:3].copy()
            d = c2[:2] - c1[:2]
        elif side == 0:
            _insert(mem, self.second_touch(mem, side=1))
            return
        else:
            c2, d = c1.copy(), np.array([1.0, 0.0])            # one touch only: assume the plate along x
        d = d / np.linalg.norm(d)
        m_dir = np.array([-d[1], d[0]])
        if m_dir @ u[:2] > 0:                                  # m points from the plate to the fingers
            m_dir = -m_dir
        # grasp between the two touches: both lie on the plate, so their midpoint is at least half
        # their distance from either end of it
        g = 0.5 * (self.mid_plane_point(c1, m_dir) + self.mid_plane_point(c2, m_dir))
        mem.notes["plane"] = {"g": g, "m": m_dir, "yaw": grasp_yaw_for_normal(m_dir)}
        mem.notes["retries"] = 0
        _insert(mem, self.top_touch(mem))

    def top_touch(self, mem: ExpertMemory) -> list[Step]:
        """Rise above the sand, turn the fingers across the plate, touch its top edge from above."""
        c = self.cfg
        g, yaw = mem.notes["plane"]["g"], mem.notes["plane"]["yaw"]
        z0 = self.surface + c.top_probe_start_m + PAD_BELOW_TCP
        up = tool_pose([mem.target[0], mem.target[1], z0], 0.0)
        over = tool_pose([g[0], g[1], z0], yaw)
        return [self.move(2, up, "out of the sand", c.transfer_speed, c.air_tol_m, self.t_out),
                self.move(2, over, "over the edge", c.transfer_speed, c.fine_tol_m, self.t_out, settle_s=c.settle_s),
                self.vertical_probe(2, c.top_probe_speed, z0 - self.depth_z, c.top_probe_rise_N, "top",
                                    "touch the top edge", over),
                self.decide(2, self.after_top_touch, "top edge felt?")]

    def after_top_touch(self, obs: Obs, mem: ExpertMemory) -> None:
        result = mem.notes["top"]
        if result["found"]:
            mem.notes["z_top"] = float(result["pose"][2] - PAD_BELOW_TCP)
            _insert(mem, self.grasp(mem))
        else:                       # nothing under the fingers: the plane estimate is off
            self.retry(mem, subtask=2)

    def grasp(self, mem: ExpertMemory) -> list[Step]:
        c = self.cfg
        plane, z_top = mem.notes["plane"], mem.notes["z_top"]
        mem.notes["z_grasp"] = self.grasp_height(z_top)
        travel = c.grasp_clearance_m + self.params["grasp_overlap"]
        return [*self.open_over_edge(plane["g"], plane["yaw"], z_top, self.t_out),
                self.vertical_probe(3, c.grasp_descend_speed, travel, c.straddle_rise_N, "straddle",
                                    "straddle the edge", self.above_edge(plane["g"], plane["yaw"], z_top),
                                    moment=c.straddle_moment_Nm),
                self.decide(3, self.after_straddle, "fingers around the edge?")]

    def after_straddle(self, obs: Obs, mem: ExpertMemory) -> None:
        c = self.cfg
        result, plane = mem.notes["straddle"], mem.notes["plane"]
        if result["found"]:
            # a finger landed on the edge: where, across the fingers, from the sensed torque
            plane["g"] = plane["g"] + self.edge_offset(result, plane["yaw"])
            mem.notes["retries"] += 1
            if mem.notes["retries"] > c.max_grasp_retries:
                self.give_up(mem)
            else:
                _insert(mem, self.grasp(mem))
            return
        _insert(mem, [Step(3, lambda o, m: Gripper(0.0, wait_s=c.close_wait_s), "close"),
                      self.decide(3, self.after_close, "holding it?")])

    def after_close(self, obs: Obs, mem: ExpertMemory) -> None:
        c = self.cfg
        if obs.gripper < c.min_grip_opening_m:        # closed on nothing
            self.retry(mem, subtask=3)
            return
        plane = mem.notes["plane"]
        pull = tool_pose([plane["g"][0], plane["g"][1], mem.notes["z_grasp"] + c.pull_height_m], plane["yaw"])
        _insert(mem, [self.move(3, pull, "pull", c.pull_speed, c.pull_tol_m, self.t_out, settle_s=c.pause_s),
                      self.decide(3, self.after_pull, "does it come?")])

    def after_pull(self, obs: Obs, mem: ExpertMemory) -> None:
        c = self.cfg
        load = -float((obs.R @ obs.wrench[:3])[2])            # the plate pulls the fingers down
        if obs.gripper < c.min_grip_opening_m or load < c.min_pull_load_N:
            self.retry(mem, subtask=3)
            return
        plane = mem.notes["plane"]
        lift = self.lift_pose(plane["g"], plane["yaw"], mem.notes["z_grasp"], mem.notes["z_top"])
        _insert(mem, [self.lift(lift, self.t_out)])

    def retry(self, mem: ExpertMemory, subtask: int) -> None:
        """The plate is not where the fingers went: let go, rise above the edge, come down beside
        the estimated plane and find the face again with a short sweep across it, then touch the
        top edge or grasp again."""
        c = self.cfg
        mem.notes["retries"] = mem.notes.get("retries", 0) + 1
        if mem.notes["retries"] > c.max_grasp_retries:
            self.give_up(mem)
            return
        g, mdir = mem.notes["plane"]["g"], mem.notes["plane"]["m"]
        z_top = mem.notes.get("z_top", self.surface)
        start = self.clamp_inside(g + mdir * c.relocate_offset_m)
        z_up = max(z_top, self.surface) + c.grasp_clearance_m + PAD_BELOW_TCP
        up = tool_pose([mem.target[0], mem.target[1], z_up], 0.0)
        over = tool_pose([start[0], start[1], z_up], 0.0)
        travel = float(np.linalg.norm(start - g)) + c.relocate_offset_m
        u = np.array([-mdir[0], -mdir[1], 0.0])
        # a failed grip lets go first (the fingers may still hold the plate); after a missed
        # edge the fingers are closed already
        opening = self.params["grasp_opening"] if subtask == 3 else 0.0
        release = ([Step(subtask, lambda o, m: Gripper(opening, wait_s=c.open_wait_s), "release")]
                   if subtask == 3 else [])
        _insert(mem, [*release,
                      self.move(subtask, up, "rise", c.transfer_speed, c.sand_tol_m, self.t_out, gripper=opening),
                      self.move(subtask, over, "beside the plate", c.transfer_speed, c.air_tol_m, self.t_out,
                                gripper=0.0),
                      self.vertical_probe(subtask, c.entry_speed, z_up - self.depth_z, c.entry_rise_N,
                                          "relocate_down", "into the sand", over),
                      self.decide(subtask, lambda o, m: self.after_relocate_descent(o, m, subtask, u, travel),
                                  "clear below?")])

    def after_relocate_descent(self, obs: Obs, mem: ExpertMemory, subtask: int, u: np.ndarray, travel: float) -> None:
        result = mem.notes["relocate_down"]
        if result["found"]:         # the fingers came down on the plate's edge: it is right here
            mem.notes["plane"]["g"] = result["pose"][:2].copy()
            mem.notes["z_top"] = float(result["pose"][2] - PAD_BELOW_TCP)
            _insert(mem, self.grasp(mem))
            return
        _insert(mem, [self.lateral_probe(subtask, u, self.cfg.second_touch_speed, travel, "relocate",
                                         "find the face again"),
                      self.decide(subtask, lambda o, m: self.after_relocate(o, m, subtask), "face found?")])

    def after_relocate(self, obs: Obs, mem: ExpertMemory, subtask: int) -> None:
        result = mem.notes["relocate"]
        if not result["found"]:
            self.give_up(mem)
            return
        plane = mem.notes["plane"]
        plane["g"] = self.mid_plane_point(result["pose"][:3], plane["m"])
        _insert(mem, self.top_touch(mem) if subtask == 2 or "z_top" not in mem.notes else self.grasp(mem))


# ---------------------------------------------------------------------------------------------
# The monitor
# ---------------------------------------------------------------------------------------------

class RetrievePlateMonitor(TaskMonitor):
    """Success: the plate's lowest point >= `lift_clearance_m` above the sand, touching a finger,
    for `hold_s`. plate_dropped: once out of the sand, it fell `drop_distance_m` below its highest
    point. At the end of a trial left undecided: plate_not_found if no part of the gripper ever
    touched the plate, plate_not_lifted if the plate never left the sand, else timeout.

    Input ports (by the station's output names): body_poses, contact_results, controller_fault.
    """

    def __init__(self, plant, cfg: RetrievePlateConfig, surface_z: float, plate_size: tuple[float, float, float]):
        super().__init__(rate_hz=cfg.monitor_rate_hz)
        self._cfg = cfg
        self._surface = float(surface_z)
        self._half = np.asarray(plate_size, dtype=float) / 2
        self._plate = int(plant.GetBodyByName("plate", plant.GetModelInstanceByName("sand_box")).index())
        robot = plant.GetModelInstanceByName("rizon4s_ag95")
        self._fingers = {int(plant.GetBodyByName(n, robot).index()) for n in ("left_finger", "right_finger")}
        self._gripper = self._fingers | {int(plant.GetBodyByName("gripper_base", robot).index())}
        self._poses = self.DeclareAbstractInputPort("body_poses", AbstractValue.Make([RigidTransform()]))
        self._contacts = self.DeclareAbstractInputPort("contact_results", AbstractValue.Make(ContactResults()))
        # [held-above since (or -1), longest hold, touched (0/1), out of the sand (0/1),
        #  highest bottom since out, dropped (0/1), highest bottom overall]
        self._mem0 = (-1.0, 0.0, 0.0, 0.0, -1.0e3, 0.0, -1.0e3)
        self._mem = self.DeclareDiscreteState(np.array(self._mem0))
        self.DeclarePeriodicDiscreteUpdateEvent(1.0 / cfg.monitor_rate_hz, 0.0, self._track)

    def plate_bottom(self, X_WP: RigidTransform) -> float:
        """Height of the plate's lowest corner in W, m."""
        R = X_WP.rotation().matrix()
        return float(X_WP.translation()[2] - np.abs(R[2, :]) @ self._half)

    def touching(self, contacts: ContactResults) -> tuple[bool, bool]:
        """(plate touches the gripper, plate touches a finger)."""
        gripper = finger = False
        for i in range(contacts.num_point_pair_contacts()):
            info = contacts.point_pair_contact_info(i)
            a, b = int(info.bodyA_index()), int(info.bodyB_index())
            if self._plate in (a, b):
                other = b if a == self._plate else a
                gripper |= other in self._gripper
                finger |= other in self._fingers
        return gripper, finger

    def evaluate(self, mem: np.ndarray, t: float, bottom: float, touch: bool, finger: bool) -> np.ndarray:
        """One monitor tick on given privileged state: the plate's lowest point `bottom` (m, W),
        whether it touches the gripper and whether it touches a finger. Returns the new memory
        (also used by the tests on constructed states)."""
        c = self._cfg
        mem = mem.copy()
        if touch:
            mem[2] = 1.0
        mem[6] = max(mem[6], bottom)
        if bottom >= self._surface:
            mem[3] = 1.0
        if mem[3] > 0:
            mem[4] = max(mem[4], bottom)
            if mem[4] - bottom > c.drop_distance_m and not finger:
                mem[5] = 1.0
        held = finger and bottom >= self._surface + c.lift_clearance_m
        if held and mem[0] < 0:
            mem[0] = t
        elif not held:
            mem[0] = -1.0
        if mem[0] >= 0:
            mem[1] = max(mem[1], t - mem[0])
        return mem

    def initial_memory(self) -> np.ndarray:
        return np.array(self._mem0)

    def _track(self, context, state):
        mem = context.get_discrete_state(self._mem).get_value()
        bottom = self.plate_bottom(self._poses.Eval(context)[self._plate])
        touch, finger = self.touching(self._contacts.Eval(context))
        state.get_mutable_vector(self._mem).set_value(self.evaluate(mem, context.get_time(), bottom, touch, finger))

    def judge(self, mem: np.ndarray) -> tuple[bool, str | None]:
        if mem[5] > 0:
            return False, FAILURE_PLATE_DROPPED
        return bool(mem[1] >= self._cfg.hold_s), None

    def _check(self, context):
        return self.judge(context.get_discrete_state(self._mem).get_value())

    def outcome(self, context, timed_out: bool = False) -> Outcome:
        out = super().outcome(context, timed_out)
        mem = context.get_discrete_state(self._mem).get_value()
        if not self.decided(context):
            if mem[2] == 0:
                out = Outcome(False, FAILURE_NOT_FOUND, self.details(context))
            elif mem[3] == 0:
                out = Outcome(False, FAILURE_NOT_LIFTED, self.details(context))
        return out

    def details(self, context):
        mem = context.get_discrete_state(self._mem).get_value()
        return {"longest_hold_s": round(float(mem[1]), 3), "plate_touched": bool(mem[2] > 0),
                "highest_clearance_m": round(float(mem[6] - self._surface), 4)}
