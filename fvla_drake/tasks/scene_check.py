"""Initial penetration: does a task instance start with an object inside another?

`InitialPenetrationCheck(task)` holds one MultibodyPlant + SceneGraph per task, built as the
station builds it: the robot, the table and the task's objects from `task.add_objects`, with the
task's collision filters (`task.apply_collision_filters`). `penetrations(instance)` poses that
scene as the instance's own `add_objects` would build it and asks SceneGraph for every unfiltered
pair of collision geometries closer than `-tolerance_m` (signed distance), among:

- the task's objects with each other, with the table and with the world fixtures (every
  geometry `add_objects` registers);
- the task's objects with the robot at the instance's start (the TCP at `task.initial_tcp_pose`,
  the fingers at `task.gripper_opening`), so that no trial starts with the hand inside an object.

Robot-robot and robot-table pairs are not the task's and are not checked. Pairs the station never
lets touch are filtered exactly as in the station: geometries of one body or of bodies welded
together, a body and its joint parent (MultibodyPlant's defaults), and the task's own exclusions
(the gear's outer disc against the shaft, the bottle's stand and the vase against the table,
the sponge against the hand).

How the instance is posed without rebuilding the plant (a build costs ~0.2-0.5 s, a check must
cost milliseconds): `add_objects(instance)` runs on a `_GeometryRecorder`, a plant without
SceneGraph that records each collision geometry (its body, pose in the body, shape) and builds the
bodies, frames and joints for real; that plant's default kinematics give each body's pose in W.
Each geometry of the held scene then gets the recorded shape and pose (SceneGraph.ChangeShape in
the context, only where they differ) and each free body its default pose: the geometry is the
instance's own, from the task's own `add_objects`, and the distances are SceneGraph's.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import numpy as np
from pydrake.geometry import Box, Capsule, Cylinder, Ellipsoid, Role, Sphere
from pydrake.math import RigidTransform
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import AddMultibodyPlant, MultibodyPlant, MultibodyPlantConfig
from pydrake.systems.framework import DiagramBuilder

PENETRATION_TOLERANCE_M = 1.0e-4
"""A pair counts as penetrating below this signed distance, m (0.1 mm). Objects resting on the
table or on each other by design touch at distance 0, which floating point puts within ~1e-15 m
of it either way; 0.1 mm is far above that noise and far below any penetration that matters
(the contact model's stiffness turns 0.1 mm into well under a newton on a 60 g gear, and the
defect this check exists for, the gear started inside its base plate, is millimetres deep)."""


@dataclass(frozen=True)
class Penetration:
    """One penetrating pair: the geometries' names and the signed distance (m, < 0)."""

    a: str
    b: str
    distance_m: float

    def __str__(self) -> str:
        return f"{self.a} / {self.b} {self.distance_m * 1e3:.2f} mm"


class _GeometryRecorder:
    """Stands in for the plant in `add_objects`: builds bodies, frames and joints on a plant
    without SceneGraph, records collision geometry, drops visual geometry. A frame the robot owns
    in the station (the sponge's `gripper_base`) becomes a placeholder body welded to W."""

    def __init__(self):
        self.plant = MultibodyPlant(0.0)
        self.collision: list[tuple[object, RigidTransform, object, str]] = []
        self.placeholders: set[str] = set()

    def __getattr__(self, name):
        return getattr(self.plant, name)

    def RegisterCollisionGeometry(self, body, X_BG, shape, name, properties):
        self.collision.append((body, RigidTransform(X_BG), shape, name))
        return len(self.collision)

    def RegisterVisualGeometry(self, *args, **kwargs):
        return None

    def GetFrameByName(self, name, *model):
        if self.plant.HasFrameNamed(name, *model):
            return self.plant.GetFrameByName(name, *model)
        body = self.plant.AddRigidBody(name, self.plant.AddModelInstance(f"placeholder_{name}"))
        self.placeholders.add(name)
        return body.body_frame()


def _shape_key(shape) -> tuple | None:
    """A comparable description of a primitive shape (None: unknown, always re-set)."""
    if isinstance(shape, Box):
        return ("box", *np.round(shape.size(), 12))
    if isinstance(shape, Cylinder):
        return ("cylinder", round(shape.radius(), 12), round(shape.length(), 12))
    if isinstance(shape, Sphere):
        return ("sphere", round(shape.radius(), 12))
    if isinstance(shape, Capsule):
        return ("capsule", round(shape.radius(), 12), round(shape.length(), 12))
    if isinstance(shape, Ellipsoid):
        return ("ellipsoid", round(shape.a(), 12), round(shape.b(), 12), round(shape.c(), 12))
    return None


def _same_pose(a: RigidTransform, b: RigidTransform) -> bool:
    return bool(np.array_equal(a.GetAsMatrix4(), b.GetAsMatrix4()))


class InitialPenetrationCheck:
    """The penetration query of one task (see the module docstring). Build once, query often."""

    def __init__(self, task, reference_instance, tolerance_m: float = PENETRATION_TOLERANCE_M):
        from fvla_drake.assets.make_rizon4s_urdf import URDF_PATH
        from fvla_drake.config import GRIPPER_MAX_OPENING_M, HOME_Q, StationConfig
        from fvla_drake.robot_model import RizonModel
        from fvla_drake.station import add_table, make_plant_config

        self.task = task
        self.tolerance_m = float(tolerance_m)
        self._home_q = np.asarray(HOME_Q, dtype=float)
        self._model = RizonModel()
        config = StationConfig()
        builder = DiagramBuilder()
        plant, scene_graph = AddMultibodyPlant(make_plant_config(config), builder)
        parser = Parser(plant)
        robot = parser.AddModels(str(URDF_PATH))[0]
        plant.WeldFrames(plant.world_frame(), plant.GetFrameByName("base_link", robot),
                         RigidTransform(list(config.robot_base_xyz)))
        add_table(plant, config)
        inspector = scene_graph.model_inspector()
        before = set(inspector.GetAllGeometryIds(Role.kProximity))
        instance = _fresh(reference_instance)
        task.add_objects(plant, parser, instance)
        plant.Finalize()
        task.apply_collision_filters(plant, scene_graph, robot, instance)
        self._diagram = builder.Build()
        self._context = self._diagram.CreateDefaultContext()
        self.plant, self.scene_graph, self.robot = plant, scene_graph, robot
        self._plant_context = plant.GetMyMutableContextFromRoot(self._context)
        self._sg_context = scene_graph.GetMyMutableContextFromRoot(self._context)
        self._source = plant.get_source_id()
        inspector = scene_graph.model_inspector()
        self._task_geometries = set(inspector.GetAllGeometryIds(Role.kProximity)) - before
        # the held scene's geometry, by (body name, geometry name): id, body, current X_FG and shape
        self._geometry = {}
        for g in self._task_geometries:
            body = plant.GetBodyFromFrameId(inspector.GetFrameId(g))
            name = inspector.GetName(g).split("::")[-1]
            self._geometry[(body.name(), name)] = [g, body, inspector.GetPoseInFrame(g), _shape_key(inspector.GetShape(g))]
        # The station's filters, read once from the model: SceneGraph.ChangeShape in a context
        # re-adds a geometry to the proximity engine without them, so the query's pairs are
        # filtered here against the model's.
        checked = sorted(self._task_geometries, key=lambda g: g.get_value())
        others = sorted(set(inspector.GetAllGeometryIds(Role.kProximity)), key=lambda g: g.get_value())
        self._filtered = {frozenset((a, b)) for a in checked for b in others
                          if a != b and inspector.CollisionFiltered(a, b)}
        self._finger_q = np.full(2, np.clip(task.gripper_opening, 0.0, GRIPPER_MAX_OPENING_M) / 2)   # as build_station
        self._arm_q = [plant.GetJointByName(j, robot).position_start() for j in _arm_joints()]
        self._finger_q_idx = [plant.GetJointByName(j, robot).position_start() for j in _finger_joints()]

    # --- posing -------------------------------------------------------------------------------
    def pose(self, instance) -> None:
        """Puts the held scene in `instance`'s initial state (its objects, the robot's start)."""
        from fvla_drake.robot_model import inverse_kinematics
        recorder = _GeometryRecorder()
        self.task.add_objects(recorder, None, _fresh(instance))
        recorder.plant.Finalize()
        rc = recorder.plant.CreateDefaultContext()
        recorded = {(body.name(), name): (body, X_BG, shape) for body, X_BG, shape, name in recorder.collision}
        if set(recorded) != set(self._geometry):
            raise RuntimeError(f"task '{self.task.name}': add_objects registers other collision geometry for this "
                               f"instance than for the reference one ({sorted(set(recorded) ^ set(self._geometry))}); "
                               "the penetration check needs one geometry set per task")
        q = self.plant.GetPositions(self._plant_context)
        q[self._arm_q] = inverse_kinematics(self._model, self.task.initial_tcp_pose(instance), self._home_q)
        q[self._finger_q_idx] = self._finger_q
        self.plant.SetPositions(self._plant_context, q)
        placed = set()
        for key, entry in self._geometry.items():
            gid, body, X_FG, shape_key = entry
            rbody, X_BG, shape = recorded[key]
            X_WB_new = recorder.plant.EvalBodyPoseInWorld(rc, rbody)
            if _welded_to_placeholder(recorder, rbody):
                X_FG_new = X_BG                  # on the hand: the robot's start places it
            elif body.is_floating_base_body():
                if body.name() not in placed:
                    self.plant.SetFreeBodyPose(self._plant_context, body, X_WB_new)
                    placed.add(body.name())
                X_FG_new = X_BG
            elif body.index() == self.plant.world_body().index():
                X_FG_new = X_WB_new @ X_BG
            else:
                X_WB = self.plant.EvalBodyPoseInWorld(self._plant_context, body)
                X_FG_new = X_WB.inverse() @ X_WB_new @ X_BG
            new_key = _shape_key(shape)
            if new_key is None or new_key != shape_key or not _same_pose(X_FG_new, X_FG):
                self.scene_graph.ChangeShape(self._sg_context, self._source, gid, shape, X_FG_new)
                entry[2], entry[3] = X_FG_new, new_key

    def penetrations(self, instance) -> list[Penetration]:
        """Every checked pair of `instance`'s initial state closer than -tolerance_m, deepest first."""
        self.pose(instance)
        return self.query()

    def query(self) -> list[Penetration]:
        """The penetrating pairs of the scene as it is posed now."""
        inspector = self.scene_graph.model_inspector()
        query = self.plant.get_geometry_query_input_port().Eval(self._plant_context)
        out = []
        for pair in query.ComputeSignedDistancePairwiseClosestPoints(-self.tolerance_m):
            a, b = pair.id_A, pair.id_B
            if a not in self._task_geometries and b not in self._task_geometries:
                continue                     # robot-robot, robot-table: not the task's
            if frozenset((a, b)) in self._filtered:
                continue
            if pair.distance < -self.tolerance_m:
                out.append(Penetration(inspector.GetName(a), inspector.GetName(b), float(pair.distance)))
        return sorted(out, key=lambda p: p.distance_m)

    def min_distances(self, instance, max_distance_m: float = 0.05) -> dict[tuple[str, str], float]:
        """Signed distance of every checked pair within `max_distance_m` (for tests and reports)."""
        self.pose(instance)
        inspector = self.scene_graph.model_inspector()
        query = self.plant.get_geometry_query_input_port().Eval(self._plant_context)
        out = {}
        for pair in query.ComputeSignedDistancePairwiseClosestPoints(max_distance_m):
            if frozenset((pair.id_A, pair.id_B)) in self._filtered:
                continue
            if pair.id_A in self._task_geometries or pair.id_B in self._task_geometries:
                out[tuple(sorted((inspector.GetName(pair.id_A), inspector.GetName(pair.id_B))))] = float(pair.distance)
        return out


def _fresh(instance):
    """A copy of `instance` as `sample` gives it (no extras): add_objects writes its own."""
    from fvla_drake.tasks.base import TaskInstance
    return TaskInstance(seed=instance.seed, params=copy.deepcopy(instance.params), perturbation=instance.perturbation)


def _welded_to_placeholder(recorder: _GeometryRecorder, body) -> bool:
    """Whether `body` is welded (transitively) to a placeholder frame (the robot's, in the station)."""
    return any(other.name() in recorder.placeholders for other in recorder.plant.GetBodiesWeldedTo(body))


def _arm_joints():
    from fvla_drake.robot_model import ARM_JOINTS
    return ARM_JOINTS


def _finger_joints():
    from fvla_drake.robot_model import FINGER_JOINTS
    return FINGER_JOINTS


_CHECKS: dict[tuple, InitialPenetrationCheck] = {}


def penetration_check(task) -> InitialPenetrationCheck:
    """The task's check, built once per process (per task class and config)."""
    key = (type(task), repr(getattr(task, "cfg", None)), repr(getattr(task, "sponge", None)))
    check = _CHECKS.get(key)
    if check is None:
        rng = np.random.default_rng(0)
        from fvla_drake.tasks.base import TaskInstance
        check = _CHECKS[key] = InitialPenetrationCheck(task, TaskInstance(seed=0, params=task.draw(rng)))
    return check
