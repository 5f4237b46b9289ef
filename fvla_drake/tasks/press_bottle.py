"""press_bottle: press a spring-loaded bottle down with a regulated force and hold it.

Objects (written here, primitives only): a bottle body on a stand that can drop (prismatic
joint, held by a stiff drive), and a cap on a prismatic joint with a linear spring: pressing
the cap compresses the bottle. The spring's stiffness is drawn per seed over an 8x range and is
invisible to the cameras, so the press depth that gives the right force differs from trial to
trial: a position-only press at a nominal depth lands outside the force window for most seeds.

Success: the pressing force (the spring's force, privileged) held inside the window for at
least `hold_s` with the bottle compressed. Perturbation `base_drop`: when the gripper is about
to press, the bottle's stand drops by 2 cm (the paper's "abruptly lower the base").
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform
from pydrake.multibody.plant import CoulombFriction
from pydrake.multibody.tree import FixedOffsetFrame, PdControllerGains, PrismaticJoint, PrismaticSpring, SpatialInertia
from pydrake.geometry import CollisionFilterDeclaration, Cylinder, GeometrySet
from pydrake.systems.framework import LeafSystem

from fvla_drake.systems.environment_state import pose_names, pose_values
from fvla_drake.assets.make_rizon4s_urdf import FINGER_SIZE
from fvla_drake.systems.cameras import VISUAL_GAP_M
from fvla_drake.tasks.base import COMMON_FAILURES, FAILURE_TIMEOUT, TOOL_DOWN, Subtask, Task, TaskInstance, contact_properties
from fvla_drake.tasks.expert import PAD_BELOW_TCP_ROUNDED as PAD_BELOW_TCP
from fvla_drake.tasks.expert import (GuardedMove, MoveTo, PressHold, ScriptedExpert, Step, arm_stiffness, raised,
                                     position_press_depth)
from fvla_drake.tasks.monitor import HoldTimer, TaskMonitor

FAILURE_FORCE_OUT_OF_WINDOW = "force_out_of_window"
"""The bottle was pressed (compressed by `min_compression_m`), but never held inside the window."""


@dataclass(frozen=True)
class PressBottleConfig:
    """Every number of the task, once."""

    stiffness_range_N_per_m: tuple[float, float] = (500.0, 4000.0)
    """Hidden: the bottle's spring stiffness, drawn log-uniformly over an 8x range (see
    docs/tasks.md for why not 4x)."""
    force_window_N: tuple[float, float] = (17.0, 23.0)
    """Success window of the pressing force: 20 N +- 15 %."""
    target_force_N: float = 20.0
    """The press force the demonstrator aims at (the force prompt's "about 20 N")."""
    target_jitter_N: float = 0.5
    """The demonstrator's aim varies per seed uniformly within target +- this (a teleoperator
    is not exact either)."""
    hold_s: float = 1.0
    """The force must stay in the window this long (issue: >= 1 s)."""
    min_compression_m: float = 0.003
    """The bottle counts as pressed (for the hold, and for force_out_of_window) from this, m."""
    # --- the bottle (visible: where it stands, how tall it is) -----------------------------
    x_range: tuple[float, float] = (0.50, 0.62)
    y_range: tuple[float, float] = (-0.14, 0.04)
    body_height_range: tuple[float, float] = (0.09, 0.11)
    body_radius: float = 0.04
    body_mass: float = 0.3
    friction: tuple[float, float] = (0.8, 0.7)
    """Static, dynamic: a plastic bottle."""
    contact_stiffness_N_per_m: float = 2.0e5
    body_rgba: tuple[float, float, float, float] = (0.2, 0.55, 0.85, 0.9)
    cap_rgba: tuple[float, float, float, float] = (0.9, 0.9, 0.95, 1.0)
    cap_radius: float = 0.035
    cap_height: float = 0.04
    cap_mass: float = 0.05
    cap_travel: float = 0.05
    """Compression range of the cap, m (it bottoms out beyond: rigid, a sure overload)."""
    cap_overtravel: float = 0.002
    """The cap may rise this far above its rest, m (the joint's upper limit)."""
    spring_damping: float = 4.0
    """N s/m along the cap joint."""
    base_drop_m: float = 0.02
    """Perturbation base_drop: how far the stand drops."""
    base_drop_trigger_m: float = 0.015
    """...when the pads come this close above the cap."""
    stand_drop_margin_m: float = 0.01
    """The stand's joint reaches this far below the dropped height, m (its lower limit)."""
    stand_kp: float = 2.0e5
    stand_kd: float = 2.0e3
    stand_effort_limit_N: float = 1e4
    stand_driver_period_s: float = 0.01
    # --- the demonstrator (per-seed variation and its moves) -------------------------------
    start_x_range: tuple[float, float] = (0.45, 0.55)
    start_y_range: tuple[float, float] = (-0.08, 0.08)
    start_z: float = 0.30
    approach_clearance_range: tuple[float, float] = (0.05, 0.09)
    """The pads' height above the cap before the descent, m."""
    descend_speed_range: tuple[float, float] = (0.02, 0.035)
    approach_speed: float = 0.15
    approach_tol: float = 0.004
    approach_settle_s: float = 0.2
    guard_threshold_N: float = 1.5
    guard_extra_travel: float = 0.03
    """The guarded descent may go this far beyond the cap dropped by `base_drop_m`, m."""
    press_tolerance_N: float = 1.5
    press_hold_extra_s: float = 0.5
    """The demonstrator holds this much longer than `hold_s`, s."""
    position_press_speed: float = 0.02
    position_tol: float = 0.002
    lift_height: float = 0.05
    lift_speed: float = 0.1
    lift_tol: float = 0.01
    touch_force_range_N: tuple[float, float] = (0.0, 2.0)
    """[n, m] of the touch subtask's force term."""
    press_dwell_s: float = 1.2
    """The press subtask's dwell (its label's goal must be held this long)."""


CFG = PressBottleConfig()


class PressBottle(Task):
    name = "press_bottle"
    prompt = "press the bottle down and hold it"
    subtasks = (
        Subtask("approach", "move above the bottle cap"),
        Subtask("touch", "lower the gripper until it touches the cap", contact=True, force_range_N=CFG.touch_force_range_N),
        Subtask("press", f"press the bottle down with about {CFG.target_force_N:.0f} N and hold it",
                contact=True, force_range_N=(0.0, CFG.target_force_N), dwell_s=CFG.press_dwell_s),
        Subtask("release", "release the bottle and lift the gripper"),
    )
    perturbations = ("base_drop",)
    failure_classes = COMMON_FAILURES + (FAILURE_FORCE_OUT_OF_WINDOW,)
    time_limit_s = 25.0
    gripper_opening = 0.0

    def __init__(self, config: PressBottleConfig = CFG):
        self.cfg = config

    def draw(self, rng):
        c = self.cfg
        lo, hi = np.log(c.stiffness_range_N_per_m)
        return {
            "x": float(rng.uniform(*c.x_range)),
            "y": float(rng.uniform(*c.y_range)),
            "body_height": float(rng.uniform(*c.body_height_range)),
            "stiffness": float(np.exp(rng.uniform(lo, hi))),
            # demonstrator variation: approach height and speed, the pressing force it aims for
            "approach_clearance": float(rng.uniform(*c.approach_clearance_range)),
            "descend_speed": float(rng.uniform(*c.descend_speed_range)),
            "press_force": float(rng.uniform(c.target_force_N - c.target_jitter_N, c.target_force_N + c.target_jitter_N)),
            "start_xy": (float(rng.uniform(*c.start_x_range)), float(rng.uniform(*c.start_y_range))),
        }

    def cap_top_z(self, params) -> float:
        return params["body_height"] + self.cfg.cap_height

    def initial_tcp_pose(self, instance):
        x, y = instance.params["start_xy"]
        return np.concatenate([[x, y, self.cfg.start_z], TOOL_DOWN])

    def add_objects(self, plant, parser, instance):
        c, p = self.cfg, instance.params
        model = plant.AddModelInstance("bottle")
        stand = plant.AddRigidBody("bottle_body", model, SpatialInertia.SolidCylinderWithMass(
            c.body_mass, c.body_radius, p["body_height"], [0, 0, 1]))
        cap = plant.AddRigidBody("bottle_cap", model, SpatialInertia.SolidCylinderWithMass(
            c.cap_mass, c.cap_radius, c.cap_height, [0, 0, 1]))
        friction = contact_properties(CoulombFriction(*c.friction), stiffness=c.contact_stiffness_N_per_m)
        h = p["body_height"]
        X_body = RigidTransform([0, 0, h / 2])
        plant.RegisterCollisionGeometry(stand, X_body, Cylinder(c.body_radius, h), "bottle_body", friction)
        plant.RegisterVisualGeometry(stand, X_body, Cylinder(c.body_radius, h), "bottle_body_visual", list(c.body_rgba))
        X_cap = RigidTransform([0, 0, -c.cap_height / 2])      # cap frame at its top face
        plant.RegisterCollisionGeometry(cap, X_cap, Cylinder(c.cap_radius, c.cap_height), "bottle_cap", friction)
        # Visual only: the cap's bottom face stands VISUAL_GAP_M off the body's top face.
        plant.RegisterVisualGeometry(cap, RigidTransform([0, 0, -(c.cap_height - VISUAL_GAP_M) / 2]),
                                     Cylinder(c.cap_radius, c.cap_height - VISUAL_GAP_M), "bottle_cap_visual", list(c.cap_rgba))
        site = plant.AddFrame(FixedOffsetFrame("bottle_site", plant.world_frame(),
                                               RigidTransform([p["x"], p["y"], 0.0]), model))
        stand_joint = plant.AddJoint(PrismaticJoint("bottle_stand", site, stand.body_frame(), [0, 0, 1],
                                                    pos_lower_limit=-c.base_drop_m - c.stand_drop_margin_m, pos_upper_limit=0.0))
        cap_site = plant.AddFrame(FixedOffsetFrame("bottle_cap_site", stand.body_frame(),
                                                   RigidTransform([0, 0, h + c.cap_height]), model))
        cap_joint = plant.AddJoint(PrismaticJoint("bottle_cap_slide", cap_site, cap.body_frame(), [0, 0, 1],
                                                  pos_lower_limit=-c.cap_travel, pos_upper_limit=c.cap_overtravel,
                                                  damping=c.spring_damping))
        plant.AddForceElement(PrismaticSpring(cap_joint, 0.0, p["stiffness"]))
        actuator = plant.AddJointActuator("bottle_stand_drive", stand_joint, effort_limit=c.stand_effort_limit_N)
        actuator.set_controller_gains(PdControllerGains(p=c.stand_kp, d=c.stand_kd))
        instance.extras["cap_top_rest"] = h + c.cap_height

    def add_systems(self, builder, parts, instance):
        plant = parts.plant
        model = plant.GetModelInstanceByName("bottle")
        self.apply_collision_filters(plant, parts.scene_graph, parts.robot, instance)
        driver = builder.AddNamedSystem("bottle_stand_driver", StandDriver(plant, self.cfg, instance))
        builder.Connect(plant.get_body_poses_output_port(), driver.get_input_port())
        builder.Connect(driver.get_output_port(), plant.get_desired_state_input_port(model))
        parts.extras["stand_driver"] = driver

    def apply_collision_filters(self, plant, scene_graph, robot, instance):
        """The stand is held (and dropped) by its drive, through the table top: no table contact."""
        stand = GeometrySet(plant.GetCollisionGeometriesForBody(plant.GetBodyByName("bottle_body")))
        world = GeometrySet(plant.GetCollisionGeometriesForBody(plant.world_body()))
        scene_graph.collision_filter_manager().Apply(CollisionFilterDeclaration().ExcludeBetween(stand, world))

    def make_monitor(self, station, instance):
        return PressBottleMonitor(station.plant, self.cfg, instance)

    # --- privileged labels ------------------------------------------------------------------
    environment_state_names = ("bottle.x", "bottle.y", "bottle.z", "bottle.base_z", "bottle.compression",
                               "bottle.stiffness")
    """The cap's top centre (m), the stand's base height (m; drops with `base_drop`), the cap's
    compression (m) and the spring's hidden stiffness (N/m)."""

    def environment_state_reader(self, plant, instance):
        cap = int(plant.GetBodyByName("bottle_cap").index())
        stand = int(plant.GetBodyByName("bottle_body").index())
        rest = instance.params["body_height"] + self.cfg.cap_height     # cap top above the stand's base
        k = instance.params["stiffness"]

        def values(poses, inputs):
            p_cap, z_base = poses[cap].translation(), poses[stand].translation()[2]
            return [*p_cap.tolist(), z_base, max(0.0, z_base + rest - p_cap[2]), k]
        return {}, values

    def nominal_stiffness(self) -> float:
        """What a position-only operator assumes: the geometric mean of the stiffness range."""
        return float(np.sqrt(np.prod(self.cfg.stiffness_range_N_per_m)))

    def make_expert(self, station, instance, mode="hybrid"):
        p, c = instance.params, self.cfg
        top = instance.extras["cap_top_rest"]
        above = np.concatenate([[p["x"], p["y"], top + PAD_BELOW_TCP + p["approach_clearance"]], TOOL_DOWN])
        lift = raised(above, c.lift_height)
        hold = c.hold_s + c.press_hold_extra_s
        approach = Step(0, lambda o, m: MoveTo(above, speed=c.approach_speed, tol=c.approach_tol, gripper=0.0,
                                               settle_s=c.approach_settle_s), "above the cap")
        release = Step(3, lambda o, m: MoveTo(lift, speed=c.lift_speed, tol=c.lift_tol), "lift")
        if mode == "position_only":
            # Sees the cap (its rest height), not the spring: presses to the depth that would
            # give the target force on a bottle of nominal stiffness, under position control.
            touch = above.copy()
            touch[2] = top + PAD_BELOW_TCP
            pressed = raised(touch, -position_press_depth(p["press_force"], arm_stiffness(station),
                                                          self.nominal_stiffness()))
            plan = [approach,
                    Step(1, lambda o, m: MoveTo(touch, speed=p["descend_speed"], tol=c.position_tol), "to the cap"),
                    Step(2, lambda o, m: MoveTo(pressed, speed=c.position_press_speed, tol=c.position_tol,
                                                settle_s=hold), "press"),
                    release]
        else:
            plan = [
                approach,
                Step(1, lambda o, m: GuardedMove([0, 0, -1], speed=p["descend_speed"], threshold=c.guard_threshold_N,
                                                 max_travel=p["approach_clearance"] + c.base_drop_m + c.guard_extra_travel),
                     "find the cap"),
                Step(2, lambda o, m: PressHold(p["press_force"], hold_s=hold, tolerance=c.press_tolerance_N),
                     "press and hold"),
                release,
            ]
        bodies = {"bottle_cap": int(station.plant.GetBodyByName("bottle_cap").index())}
        return ScriptedExpert(plan, self.subtasks, bodies, self.initial_tcp_pose(instance), self.gripper_opening)


class StandDriver(LeafSystem):
    """Holds the bottle's stand up, and drops it for the `base_drop` perturbation.

    @system
    name: StandDriver
    input_ports:
    - body_poses (abstract: privileged, to see when the gripper is about to press)
    output_ports:
    - desired_state (2: [stand q, stand v] for the stand's PD drive)
    @endsystem

    Rate: 1 / `stand_driver_period_s` (100 Hz). State: [stand target m, dropped at s (0 before)].
    This is the environment acting, not a controller: it may read anything.
    """

    def __init__(self, plant, cfg: PressBottleConfig, instance: TaskInstance):
        super().__init__()
        self._drop = instance.perturbation == "base_drop"
        self._cfg = cfg
        self._cap = int(plant.GetBodyByName("bottle_cap").index())
        self._pads = [int(plant.GetBodyByName(n).index()) for n in ("left_finger", "right_finger")]
        self.DeclareAbstractInputPort("body_poses", AbstractValue.Make([RigidTransform()]))
        self._state = self.DeclareDiscreteState(np.array([0.0, 0.0]))   # [stand target, dropped at]
        self.DeclareVectorOutputPort("desired_state", 2, self._calc, {self.discrete_state_ticket(self._state)})
        self.DeclarePeriodicDiscreteUpdateEvent(cfg.stand_driver_period_s, 0.0, self._update)

    def dropped(self, context) -> bool:
        return context.get_discrete_state(self._state).get_value()[1] > 0

    def _update(self, context, state):
        x = context.get_discrete_state(self._state).get_value().copy()
        if self._drop and x[1] == 0:
            poses = self.get_input_port().Eval(context)
            cap_z = poses[self._cap].translation()[2]
            pad_bottom = min(poses[i].translation()[2] for i in self._pads)   # finger frame at pad top
            pad_bottom -= FINGER_SIZE[2]
            if pad_bottom - cap_z < self._cfg.base_drop_trigger_m:
                x = np.array([-self._cfg.base_drop_m, context.get_time()])
        state.get_mutable_vector(self._state).set_value(x)

    def _calc(self, context, output):
        output.SetFromVector([context.get_discrete_state(self._state).get_value()[0], 0.0])


class PressBottleMonitor(TaskMonitor):
    """Success: the spring's force inside `force_window_N`, the bottle compressed by at least
    `min_compression_m`, for `hold_s` without a break. A trial that ends undecided after the
    bottle was pressed is force_out_of_window, else timeout.

    @system
    name: PressBottleMonitor
    input_ports:
    - controller_fault (1)
    - plant_state      (the plant's [q, v]: the cap's compression, privileged)
    @endsystem

    Memory: inside_since (s, -1 outside the window), longest_hold (s), peak_force (N).
    """

    memory_fields = {"inside_since": -1.0, "longest_hold": 0.0, "peak_force": 0.0}

    def __init__(self, plant, cfg: PressBottleConfig, instance: TaskInstance):
        super().__init__()
        self._cfg = cfg
        self._k = instance.params["stiffness"]
        model = plant.GetModelInstanceByName("bottle")
        self._plant_state = self.DeclareVectorInputPort("plant_state", plant.num_multibody_states())
        self._cap_q = plant.GetJointByName("bottle_cap_slide", model).position_start()
        self._hold = HoldTimer("inside_since", "longest_hold")

    def pressing_force(self, x) -> tuple[float, float]:
        """(the spring's force N, the cap's compression m) in plant state x."""
        compression = max(0.0, -float(x[self._cap_q]))
        return self._k * compression, compression

    def track(self, context, mem, t):
        f, comp = self.pressing_force(self._plant_state.Eval(context))
        lo, hi = self._cfg.force_window_N
        self._hold.update(mem, t, lo <= f <= hi and comp >= self._cfg.min_compression_m)
        mem.peak_force = max(mem.peak_force, f)

    def check(self, context, mem):
        return bool(mem.longest_hold >= self._cfg.hold_s), None

    def outcome(self, context, timed_out=False):
        out = super().outcome(context, timed_out)
        if not out.success and out.failure == FAILURE_TIMEOUT:
            if self.memory(context).peak_force > self._cfg.min_compression_m * self._k:
                out.failure = FAILURE_FORCE_OUT_OF_WINDOW
        return out

    def details(self, context):
        mem = self.memory(context)
        return {"longest_hold_s": round(float(mem.longest_hold), 3), "peak_press_force_N": round(float(mem.peak_force), 3),
                "stiffness_N_per_m": round(self._k, 1)}
