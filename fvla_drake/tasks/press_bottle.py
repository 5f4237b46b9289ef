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
from pydrake.multibody.tree import FixedOffsetFrame, PdControllerGains, PrismaticJoint, PrismaticSpring, SpatialInertia, UnitInertia
from pydrake.geometry import CollisionFilterDeclaration, Cylinder, GeometrySet
from pydrake.systems.framework import LeafSystem

from fvla_drake.tasks.base import (FAILURE_TIMEOUT, TOOL_DOWN, Subtask, Task, TaskInstance, TaskMonitor,
                                   contact_properties)
from fvla_drake.tasks.expert import GuardedMove, MoveTo, PressHold, ScriptedExpert, Step

PAD_BELOW_TCP = 0.01          # m: the finger pads reach this far below the TCP (URDF)


@dataclass(frozen=True)
class PressBottleConfig:
    """Every number of the task, once."""

    stiffness_range_N_per_m: tuple[float, float] = (500.0, 4000.0)
    """Hidden: the bottle's spring stiffness, drawn log-uniformly over an 8x range. (A 4x range
    with a 15-25 N window let a position-only press at a nominal depth succeed on most seeds: the
    arm's own 1200 N/m impedance in series halves the spread of the resulting force.)"""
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
    x_range: tuple[float, float] = (0.50, 0.62)
    y_range: tuple[float, float] = (-0.14, 0.04)
    body_height_range: tuple[float, float] = (0.09, 0.11)
    body_radius: float = 0.04
    cap_radius: float = 0.035
    cap_height: float = 0.04
    cap_mass: float = 0.05
    cap_travel: float = 0.05
    """Compression range of the cap, m (it bottoms out beyond: rigid, a sure overload)."""
    spring_damping: float = 4.0
    """N s/m along the cap joint."""
    base_drop_m: float = 0.02
    """Perturbation base_drop: how far the stand drops."""
    base_drop_trigger_m: float = 0.015
    """...when the pads come this close above the cap."""
    stand_kp: float = 2.0e5
    stand_kd: float = 2.0e3


CFG = PressBottleConfig()


class PressBottle(Task):
    name = "press_bottle"
    prompt = "press the bottle down and hold it"
    subtasks = (
        Subtask("approach", "move above the bottle cap"),
        Subtask("touch", "lower the gripper until it touches the cap", contact=True, force_range_N=(0.0, 2.0)),
        Subtask("press", f"press the bottle down with about {CFG.target_force_N:.0f} N and hold it",
                contact=True, force_range_N=(0.0, CFG.target_force_N), dwell_s=1.2),
        Subtask("release", "release the bottle and lift the gripper"),
    )
    perturbations = ("base_drop",)
    failure_classes = ("overload", "timeout", "invalid_command", "force_out_of_window")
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
            "approach_clearance": float(rng.uniform(0.05, 0.09)),
            "descend_speed": float(rng.uniform(0.02, 0.035)),
            "press_force": float(rng.uniform(CFG.target_force_N - CFG.target_jitter_N,
                                              CFG.target_force_N + CFG.target_jitter_N)),
            "start_xy": (float(rng.uniform(0.45, 0.55)), float(rng.uniform(-0.08, 0.08))),
        }

    def cap_top_z(self, params) -> float:
        return params["body_height"] + self.cfg.cap_height

    def initial_tcp_pose(self, instance):
        x, y = instance.params["start_xy"]
        return np.concatenate([[x, y, 0.30], TOOL_DOWN])

    def add_objects(self, plant, parser, instance):
        c, p = self.cfg, instance.params
        model = plant.AddModelInstance("bottle")
        stand = plant.AddRigidBody("bottle_body", model, SpatialInertia.SolidCylinderWithMass(
            0.3, c.body_radius, p["body_height"], [0, 0, 1]))
        cap = plant.AddRigidBody("bottle_cap", model, SpatialInertia.SolidCylinderWithMass(
            c.cap_mass, c.cap_radius, c.cap_height, [0, 0, 1]))
        friction = contact_properties(CoulombFriction(0.8, 0.7), stiffness=2.0e5)   # a plastic bottle
        h = p["body_height"]
        X_body = RigidTransform([0, 0, h / 2])
        plant.RegisterCollisionGeometry(stand, X_body, Cylinder(c.body_radius, h), "bottle_body", friction)
        plant.RegisterVisualGeometry(stand, X_body, Cylinder(c.body_radius, h), "bottle_body_visual", [0.2, 0.55, 0.85, 0.9])
        X_cap = RigidTransform([0, 0, -c.cap_height / 2])      # cap frame at its top face
        plant.RegisterCollisionGeometry(cap, X_cap, Cylinder(c.cap_radius, c.cap_height), "bottle_cap", friction)
        plant.RegisterVisualGeometry(cap, X_cap, Cylinder(c.cap_radius, c.cap_height), "bottle_cap_visual", [0.9, 0.9, 0.95, 1.0])
        site = plant.AddFrame(FixedOffsetFrame("bottle_site", plant.world_frame(),
                                               RigidTransform([p["x"], p["y"], 0.0]), model))
        stand_joint = plant.AddJoint(PrismaticJoint("bottle_stand", site, stand.body_frame(), [0, 0, 1],
                                                    pos_lower_limit=-c.base_drop_m - 0.01, pos_upper_limit=0.0))
        cap_site = plant.AddFrame(FixedOffsetFrame("bottle_cap_site", stand.body_frame(),
                                                   RigidTransform([0, 0, h + c.cap_height]), model))
        cap_joint = plant.AddJoint(PrismaticJoint("bottle_cap_slide", cap_site, cap.body_frame(), [0, 0, 1],
                                                  pos_lower_limit=-c.cap_travel, pos_upper_limit=0.002, damping=c.spring_damping))
        plant.AddForceElement(PrismaticSpring(cap_joint, 0.0, p["stiffness"]))
        actuator = plant.AddJointActuator("bottle_stand_drive", stand_joint, effort_limit=1e4)
        actuator.set_controller_gains(PdControllerGains(p=c.stand_kp, d=c.stand_kd))
        instance.extras["cap_top_rest"] = h + c.cap_height

    def add_systems(self, builder, parts, instance):
        plant = parts.plant
        model = plant.GetModelInstanceByName("bottle")
        # The stand is held (and dropped) by its drive, through the table top: no table contact.
        stand = GeometrySet(plant.GetCollisionGeometriesForBody(plant.GetBodyByName("bottle_body")))
        world = GeometrySet(plant.GetCollisionGeometriesForBody(plant.world_body()))
        parts.scene_graph.collision_filter_manager().Apply(CollisionFilterDeclaration().ExcludeBetween(stand, world))
        driver = builder.AddNamedSystem("bottle_stand_driver", StandDriver(plant, self.cfg, instance))
        builder.Connect(plant.get_body_poses_output_port(), driver.get_input_port())
        builder.Connect(driver.get_output_port(), plant.get_desired_state_input_port(model))
        parts.extras["stand_driver"] = driver

    def make_monitor(self, station, instance):
        return PressBottleMonitor(station.plant, self.cfg, instance)

    def nominal_stiffness(self) -> float:
        """What a position-only operator assumes: the geometric mean of the stiffness range."""
        return float(np.sqrt(np.prod(self.cfg.stiffness_range_N_per_m)))

    def make_expert(self, station, instance, mode="hybrid"):
        p, c = instance.params, self.cfg
        top = instance.extras["cap_top_rest"]
        above = np.concatenate([[p["x"], p["y"], top + PAD_BELOW_TCP + p["approach_clearance"]], TOOL_DOWN])
        lift = above.copy()
        lift[2] += 0.05
        approach = Step(0, lambda o, m: MoveTo(above, speed=0.15, tol=0.004, gripper=0.0, settle_s=0.2), "above the cap")
        release = Step(3, lambda o, m: MoveTo(lift, speed=0.1, tol=0.01), "lift")
        if mode == "position_only":
            # Sees the cap (its rest height), not the spring: presses to the depth that would
            # give the target force on a bottle of nominal stiffness, under position control.
            touch = above.copy()
            touch[2] = top + PAD_BELOW_TCP
            depth = p["press_force"] / self.nominal_stiffness()
            pressed = touch.copy()
            pressed[2] -= depth + p["press_force"] / station.config.controller.kp_pose[2]
            plan = [approach,
                    Step(1, lambda o, m: MoveTo(touch, speed=p["descend_speed"], tol=0.002), "to the cap"),
                    Step(2, lambda o, m: MoveTo(pressed, speed=0.02, tol=0.002, settle_s=c.hold_s + 0.5), "press"),
                    release]
        else:
            plan = [
                approach,
                Step(1, lambda o, m: GuardedMove([0, 0, -1], speed=p["descend_speed"], threshold=1.5,
                                                 max_travel=p["approach_clearance"] + c.base_drop_m + 0.03), "find the cap"),
                Step(2, lambda o, m: PressHold(p["press_force"], hold_s=c.hold_s + 0.5, tolerance=1.5), "press and hold"),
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

    Rate: 100 Hz. This is the environment acting, not a controller: it may read anything.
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
        self.DeclarePeriodicDiscreteUpdateEvent(0.01, 0.0, self._update)

    def dropped(self, context) -> bool:
        return context.get_discrete_state(self._state).get_value()[1] > 0

    def _update(self, context, state):
        x = context.get_discrete_state(self._state).get_value().copy()
        if self._drop and x[1] == 0:
            poses = self.get_input_port().Eval(context)
            cap_z = poses[self._cap].translation()[2]
            pad_bottom = min(poses[i].translation()[2] for i in self._pads)   # finger frame at pad top
            pad_bottom -= 0.05
            if pad_bottom - cap_z < self._cfg.base_drop_trigger_m:
                x = np.array([-self._cfg.base_drop_m, context.get_time()])
        state.get_mutable_vector(self._state).set_value(x)

    def _calc(self, context, output):
        output.SetFromVector([context.get_discrete_state(self._state).get_value()[0], 0.0])


class PressBottleMonitor(TaskMonitor):
    """Success: the spring's force inside the window, bottle compressed, for hold_s."""

    def __init__(self, plant, cfg: PressBottleConfig, instance: TaskInstance):
        super().__init__()
        self._cfg = cfg
        self._k = instance.params["stiffness"]
        model = plant.GetModelInstanceByName("bottle")
        self._plant_state = self.DeclareVectorInputPort("plant_state", plant.num_multibody_states())
        self._cap_q = plant.GetJointByName("bottle_cap_slide", model).position_start()
        # [inside-window since (or -1), longest hold, peak force]
        self._mem = self.DeclareDiscreteState(np.array([-1.0, 0.0, 0.0]))
        self.DeclarePeriodicDiscreteUpdateEvent(1.0 / 50.0, 0.0, self._track)

    def pressing_force(self, x) -> tuple[float, float]:
        compression = max(0.0, -float(x[self._cap_q]))
        return self._k * compression, compression

    def _track(self, context, state):
        mem = context.get_discrete_state(self._mem).get_value().copy()
        f, comp = self.pressing_force(self._plant_state.Eval(context))
        lo, hi = self._cfg.force_window_N
        t = context.get_time()
        inside = lo <= f <= hi and comp >= self._cfg.min_compression_m
        if inside and mem[0] < 0:
            mem[0] = t
        elif not inside:
            mem[0] = -1.0
        if mem[0] >= 0:
            mem[1] = max(mem[1], t - mem[0])
        mem[2] = max(mem[2], f)
        state.get_mutable_vector(self._mem).set_value(mem)

    def _check(self, context):
        mem = context.get_discrete_state(self._mem).get_value()
        return bool(mem[1] >= self._cfg.hold_s), None

    def outcome(self, context, timed_out=False):
        out = super().outcome(context, timed_out)
        if not out.success and out.failure == "timeout":
            peak = context.get_discrete_state(self._mem).get_value()[2]
            if peak > self._cfg.min_compression_m * self._k:
                out.failure = "force_out_of_window"     # pressed, but never held inside the window
        return out

    def details(self, context):
        mem = context.get_discrete_state(self._mem).get_value()
        return {"longest_hold_s": round(float(mem[1]), 3), "peak_press_force_N": round(float(mem[2]), 3),
                "stiffness_N_per_m": round(self._k, 1)}
