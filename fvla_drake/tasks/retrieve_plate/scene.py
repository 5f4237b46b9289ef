"""retrieve_plate's task: the seeded draw, the box, the sand and the plate, and what it builds."""

from __future__ import annotations

import math

import numpy as np
from pydrake.geometry import Box, Sphere
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.multibody.plant import CoulombFriction
from pydrake.multibody.tree import SpatialInertia

from fvla_drake.systems.environment_state import pose_names, pose_values
from fvla_drake.assets.make_rizon4s_urdf import FINGER_SIZE, GRIPPER_BASE_SIZE
from fvla_drake.systems.cameras import VISUAL_GAP_M
from fvla_drake.systems.sand_drag import SandBed, SandBody, SandDrag
from fvla_drake.tasks.base import COMMON_FAILURES, TOOL_DOWN, Subtask, Task
from fvla_drake.tasks.expert import ScriptedExpert, rz
from fvla_drake.tasks.retrieve_plate.config import CFG, RetrievePlateConfig
from fvla_drake.tasks.retrieve_plate.expert import NominalGraspPlan, PlateSearchPlan, SearchRecord
from fvla_drake.tasks.retrieve_plate.monitor import (FAILURE_NOT_FOUND, FAILURE_NOT_LIFTED, FAILURE_PLATE_DROPPED,
                                                     RetrievePlateMonitor)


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
    failure_classes = COMMON_FAILURES + (FAILURE_NOT_FOUND, FAILURE_NOT_LIFTED, FAILURE_PLATE_DROPPED)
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
        return RigidTransform(RotationMatrix(rz(params["plate_yaw"])), p)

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
        # The images see the box with VISUAL_GAP_M between faces that touch (walls on the floor,
        # the y walls' ends on the x walls, the sand on the floor and against the walls).
        g = VISUAL_GAP_M
        visual = {
            "sand_box_floor": ((sx + 2 * w, sy + 2 * w, ft - g), (0.0, 0.0, g + (ft - g) / 2)),
            "sand_box_wall_px": ((w, sy + 2 * w, wall_h - g), (sx / 2 + w / 2, 0.0, ft + g + (wall_h - g) / 2)),
            "sand_box_wall_nx": ((w, sy + 2 * w, wall_h - g), (-sx / 2 - w / 2, 0.0, ft + g + (wall_h - g) / 2)),
            "sand_box_wall_py": ((sx - 2 * g, w, wall_h - g), (0.0, sy / 2 + w / 2, ft + g + (wall_h - g) / 2)),
            "sand_box_wall_ny": ((sx - 2 * g, w, wall_h - g), (0.0, -sy / 2 - w / 2, ft + g + (wall_h - g) / 2)),
        }
        for name, (size, xyz) in parts.items():
            X = X_WBox @ RigidTransform(list(xyz))
            plant.RegisterCollisionGeometry(world, X, Box(*size), name, friction)
            vsize, vxyz = visual[name]
            plant.RegisterVisualGeometry(world, X_WBox @ RigidTransform(list(vxyz)), Box(*vsize), f"{name}_visual", list(c.box_rgba))
        # The sand: visual only (illustration and perception roles), no collision.
        X_sand = X_WBox @ RigidTransform([0.0, 0.0, ft + g + (c.sand_depth - g) / 2])
        plant.RegisterVisualGeometry(world, X_sand, Box(sx - 2 * g, sy - 2 * g, c.sand_depth - g), "sand_visual", list(c.sand_rgba))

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

    # --- privileged labels ------------------------------------------------------------------
    environment_state_names = pose_names("plate") + ("plate.height", "box.x", "box.y", "sand.z")
    """The buried plate's centre pose and hidden height (m), the box's centre and the sand's surface."""

    def environment_state_reader(self, plant, instance):
        plate = int(plant.GetBodyByName("plate").index())
        p = instance.params
        rest = [p["plate_height"], p["box_x"], p["box_y"], self.surface_z()]
        return {}, lambda poses, inputs: pose_values(poses[plate]) + rest

    # --- the demonstrator -----------------------------------------------------------------
    def make_expert(self, station, instance, mode="hybrid"):
        if mode not in ("hybrid", "position_only"):
            raise ValueError(f"unknown expert mode '{mode}'")
        if mode == "hybrid":
            plan, found = PlateSearchPlan(self, instance.params), SearchRecord()
        else:
            plan, found = NominalGraspPlan(self, instance.params), None
        return ScriptedExpert(plan.first_phase(), self.subtasks, {}, self.initial_tcp_pose(instance), self.gripper_opening,
                              found=found)
