"""The station: Rizon 4s + F/T sensor + AG-95 gripper + cameras + controller, as one Drake diagram.

    cameras ------------------------------------------------> camera_{left,right,wrist}
    MultibodyPlant --reaction forces--> ForceTorqueSensor --> wrench, contact_wrench
         ^     |                                   |
         |     +--robot_state--> EndEffectorPoseSensor ----> ee_pose
         |     |                                   v
         +-- joint torques -- HybridForcePositionController <-- target_pose, target_wrench, selection
         +-- finger PD set-points -- GripperDriver <----------- gripper_command

`build_station(config, add_objects, add_systems, meshcat)` builds it for any task, from one typed
scenario (`StationConfig`, loadable from YAML with `fvla_drake.config.load_station_config`), as
Drake manipulation's `MakeHardwareStation(scenario, meshcat)` does: `add_objects(plant, parser)`
adds the task's models before the plant is finalised; `add_systems(builder, station)` adds
task-side systems (dirt markers, sand drag, ...) after. The returned `Station.diagram` exports its
ports under the stable names of `INPUTS` and `OUTPUTS_FIXED`, so scenarios and the policy wire to
them without reaching inside.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np
from pydrake.geometry import (Box, Meshcat, MeshcatVisualizer, MeshcatVisualizerParams, Role,
                              SceneGraph)
from pydrake.math import RigidTransform
from pydrake.multibody.meshcat import ContactVisualizer, ContactVisualizerParams
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import (AddMultibodyPlant, CoulombFriction, MultibodyPlant,
                                     MultibodyPlantConfig)
from pydrake.multibody.tree import PdControllerGains
from pydrake.systems.framework import Diagram, DiagramBuilder
from pydrake.systems.primitives import ConstantVectorSource, MatrixGain, Multiplexer

from fvla_drake.assets.make_rizon4s_urdf import URDF_PATH
from fvla_drake.config import GRIPPER_MAX_OPENING_M, StationConfig
from fvla_drake.robot_model import ARM_JOINTS, FINGER_JOINTS, NUM_ARM_JOINTS, RizonModel
from fvla_drake.systems.cameras import VISUAL_GAP_M, add_rgb_cameras
from fvla_drake.systems.ee_pose import EndEffectorPoseSensor
from fvla_drake.systems.ft_sensor import ForceTorqueSensor
from fvla_drake.systems.gripper import GripperDriver
from fvla_drake.systems.hybrid_controller import HybridForcePositionController

ROBOT_INSTANCE = "rizon4s_ag95"
FT_WELD = "ft_sensor_joint"
TABLE_FRICTION = CoulombFriction(static_friction=0.6, dynamic_friction=0.5)

INPUTS = ("target_pose", "target_wrench", "selection", "gripper_command")
"""Exported inputs: the hybrid command (7, 6, 6: see HybridForcePositionController) and the
gripper's target opening (1, m). `target_wrench` and `selection` may be left unconnected."""

OUTPUTS_FIXED = ("robot_state", "ee_pose", "wrench", "contact_wrench", "gripper_opening",
                 "controller_fault", "active_selection", "joint_torques", "body_poses",
                 "plant_state", "reaction_forces", "contact_results")
"""Exported outputs; cameras add `camera_<name>` (ImageRgba8U). `body_poses`, `plant_state` and
`reaction_forces`, `contact_results` are privileged simulator state: for the scripted demonstrator, success checks
and metrics only, never for a controller or a policy."""


@dataclass
class Station:
    """The station's parts: what `add_systems` wires task systems into, then the built diagram.

    `build_station` fills in every field before it calls `add_systems`, except `diagram`, which is
    None until the builder has built it (and `builder`, which is None after).
    """

    plant: MultibodyPlant
    scene_graph: SceneGraph
    config: StationConfig
    robot: object
    """The robot's ModelInstanceIndex."""
    model: RizonModel
    controller: HybridForcePositionController
    ft_sensor: ForceTorqueSensor
    camera_names: tuple[str, ...] = ()
    meshcat: Meshcat | None = None
    visualizer: MeshcatVisualizer | None = None
    extras: dict = field(default_factory=dict)
    """Whatever `add_systems` chose to keep (task systems, by name)."""
    builder: DiagramBuilder | None = None
    """The station's builder while `add_systems` runs; None once the diagram is built."""
    diagram: Diagram | None = None
    """The built station, exporting `INPUTS` and `OUTPUTS_FIXED` (+ cameras)."""

    def output_names(self) -> list[str]:
        return [self.diagram.get_output_port(i).get_name() for i in range(self.diagram.num_output_ports())]


StationParts = Station
"""The former name of a station under construction (`add_systems`' argument): one type now."""


def make_plant_config(config: StationConfig) -> MultibodyPlantConfig:
    pc = config.plant
    if not (pc.time_step > 0 and np.isfinite(pc.time_step)):
        raise ValueError(f"PlantConfig.time_step must be positive, got {pc.time_step}")
    if pc.contact_model not in ("point", "hydroelastic", "hydroelastic_with_fallback"):
        raise ValueError(f"PlantConfig.contact_model: unknown '{pc.contact_model}'")
    if pc.discrete_contact_approximation not in ("lagged", "sap", "similar", "tamsi"):
        raise ValueError(f"PlantConfig.discrete_contact_approximation: unknown '{pc.discrete_contact_approximation}'")
    return MultibodyPlantConfig(time_step=pc.time_step, contact_model=pc.contact_model,
                                discrete_contact_approximation=pc.discrete_contact_approximation,
                                penetration_allowance=pc.penetration_allowance,
                                stiction_tolerance=pc.stiction_tolerance)


def add_table(plant: MultibodyPlant, config: StationConfig) -> None:
    """A fixed table whose top face is the plane z = 0 of W."""
    sx, sy, sz = config.table_size
    X_WT = RigidTransform([config.table_center_xy[0], config.table_center_xy[1], -sz / 2])
    world = plant.world_body()
    plant.RegisterCollisionGeometry(world, X_WT, Box(sx, sy, sz), "table", TABLE_FRICTION)
    # The visual top is VISUAL_GAP_M below the collision top: no face of an object standing on
    # the table is coplanar with it in the images.
    X_WTv = RigidTransform([config.table_center_xy[0], config.table_center_xy[1], -sz / 2 - VISUAL_GAP_M])
    plant.RegisterVisualGeometry(world, X_WTv, Box(sx, sy, sz), "table_visual", [0.55, 0.42, 0.30, 1.0])


def build_station(config: StationConfig | None = None,
                  add_objects: Callable[[MultibodyPlant, Parser], None] | None = None,
                  add_systems: Callable[[DiagramBuilder, Station], None] | None = None,
                  meshcat: Meshcat | None = None) -> Station:
    """Builds the station diagram of a scenario.

    Args:
        config: the scenario (plant, sensors, controller, gripper, cameras, initial state, table);
            None: `StationConfig()`, the shipped station.
        add_objects: called as `add_objects(plant, parser)` before the plant is finalised, to add
            a task's models (welded or free bodies, their collision and visual geometry).
        add_systems: called as `add_systems(builder, station)` after the station's own systems
            are wired and before the diagram is built, to add task-side systems; it may keep
            them in `station.extras`.
        meshcat: the Meshcat to visualise on; None: a new one when `config.meshcat` is set,
            no visualisation otherwise.

    Returns:
        The `Station`: its built `diagram` (named "station") with the exported ports of `INPUTS`
        and `OUTPUTS_FIXED` followed by `camera_<name>` per camera, and the parts inside it.

    Raises:
        ValueError: an invalid config (initial_q, the plant's time step or contact model, the
            controller's, gripper's or cameras' settings), or a missing robot model file.
    """
    config = config or StationConfig()
    q0 = np.asarray(config.initial_q, dtype=float)
    if q0.shape != (NUM_ARM_JOINTS,) or not np.all(np.isfinite(q0)):
        raise ValueError(f"StationConfig.initial_q must be {NUM_ARM_JOINTS} finite joint angles, got {config.initial_q}")
    if not URDF_PATH.is_file():
        raise ValueError(f"robot model file not found: {URDF_PATH}")

    builder = DiagramBuilder()
    plant, scene_graph = AddMultibodyPlant(make_plant_config(config), builder)
    parser = Parser(plant)
    robot = parser.AddModels(str(URDF_PATH))[0]
    X_WB = RigidTransform(list(config.robot_base_xyz))
    plant.WeldFrames(plant.world_frame(), plant.GetFrameByName("base_link", robot), X_WB)
    add_table(plant, config)
    if add_objects is not None:
        add_objects(plant, parser)

    # Finger drives: plant-side PD with the grip-force limit (see GripperDriver).
    g = config.gripper
    for name in FINGER_JOINTS:
        actuator = plant.GetJointActuatorByName(f"{name}_motor", robot)
        actuator.set_controller_gains(PdControllerGains(p=g.kp, d=g.kd))
        actuator.set_effort_limit(g.grip_force_N)
    # The AG-95's fingers are linked: they move symmetrically, so a grasped part cannot slide
    # the pair sideways (two independent force-limited fingers would let it, at no cost).
    plant.AddCouplerConstraint(plant.GetJointByName(FINGER_JOINTS[0], robot), plant.GetJointByName(FINGER_JOINTS[1], robot),
                               gear_ratio=1.0, offset=0.0)
    plant.Finalize()
    finger_q = np.full(2, np.clip(config.initial_gripper_opening, 0.0, GRIPPER_MAX_OPENING_M) / 2)
    plant.SetDefaultPositions(robot, np.concatenate([q0, finger_q]))

    import pinocchio as pin
    model = RizonModel(X_WB=pin.SE3(np.eye(3), np.asarray(config.robot_base_xyz, dtype=float)))

    # Robot state selection: the instance state is [q(7 arm, 2 fingers), v(7, 2)].
    nq = plant.num_positions(robot)
    arm_q = [plant.GetJointByName(j, robot).position_start() - plant.GetJointByName(ARM_JOINTS[0], robot).position_start()
             for j in ARM_JOINTS]
    finger_q_idx = [plant.GetJointByName(j, robot).position_start() - plant.GetJointByName(ARM_JOINTS[0], robot).position_start()
                    for j in FINGER_JOINTS]
    S_arm = np.zeros((2 * NUM_ARM_JOINTS, 2 * nq))
    for i, k in enumerate(arm_q):
        S_arm[i, k] = 1.0
        S_arm[NUM_ARM_JOINTS + i, nq + k] = 1.0
    robot_state = builder.AddNamedSystem("robot_state", MatrixGain(S_arm))
    builder.Connect(plant.get_state_output_port(robot), robot_state.get_input_port())
    S_open = np.zeros((1, 2 * nq))
    S_open[0, finger_q_idx] = 1.0
    opening = builder.AddNamedSystem("gripper_opening", MatrixGain(S_open))
    builder.Connect(plant.get_state_output_port(robot), opening.get_input_port())

    ft = builder.AddNamedSystem("ft_sensor", ForceTorqueSensor(plant, plant.GetJointByName(FT_WELD, robot), config.ft_sensor))
    builder.Connect(plant.get_reaction_forces_output_port(), ft.get_input_port(0))
    builder.Connect(plant.get_body_poses_output_port(), ft.get_input_port(1))

    controller = builder.AddNamedSystem("hybrid_controller", HybridForcePositionController(model, config.controller, q0))
    builder.Connect(robot_state.get_output_port(), controller.GetInputPort("robot_state"))
    builder.Connect(ft.GetOutputPort("contact_wrench"), controller.GetInputPort("measured_wrench"))

    ee = builder.AddNamedSystem("ee_pose", EndEffectorPoseSensor(model))
    builder.Connect(robot_state.get_output_port(), ee.get_input_port())

    gripper = builder.AddNamedSystem("gripper_driver", GripperDriver(config.gripper, config.initial_gripper_opening))
    # The instance's desired-state port spans all its actuators, [q_d (9); v_d (9)] in actuator
    # order; only the PD-driven fingers read theirs.
    n_act = plant.num_actuators(robot)
    actuated = [int(i) for i in plant.GetJointActuatorIndices(robot)]
    finger_rows = [actuated.index(int(plant.GetJointActuatorByName(f"{j}_motor", robot).index())) for j in FINGER_JOINTS]
    S_des = np.zeros((2 * n_act, 4))
    for i, r in enumerate(finger_rows):
        S_des[r, i] = 1.0
        S_des[n_act + r, 2 + i] = 1.0
    desired = builder.AddNamedSystem("finger_desired_state", MatrixGain(S_des))
    builder.Connect(gripper.get_output_port(), desired.get_input_port())
    builder.Connect(desired.get_output_port(), plant.get_desired_state_input_port(robot))

    # Actuation: arm torques from the controller, no feed-forward on the PD-driven fingers.
    mux = builder.AddNamedSystem("actuation", Multiplexer([NUM_ARM_JOINTS, 2]))
    zero = builder.AddNamedSystem("finger_feedforward", ConstantVectorSource(np.zeros(2)))
    builder.Connect(controller.GetOutputPort("joint_torques"), mux.get_input_port(0))
    builder.Connect(zero.get_output_port(), mux.get_input_port(1))
    builder.Connect(mux.get_output_port(), plant.get_actuation_input_port(robot))

    visualizer = None
    if config.meshcat or meshcat is not None:
        meshcat = meshcat or Meshcat()
        params = MeshcatVisualizerParams(publish_period=config.visualizer_period, role=Role.kIllustration)
        visualizer = MeshcatVisualizer.AddToBuilder(builder, scene_graph, meshcat, params)
        cparams = ContactVisualizerParams()
        cparams.publish_period = config.visualizer_period
        cparams.newtons_per_meter = 200.0
        ContactVisualizer.AddToBuilder(builder, plant, meshcat, cparams)

    station = Station(plant=plant, scene_graph=scene_graph, config=config, robot=robot, model=model,
                      controller=controller, ft_sensor=ft, camera_names=tuple(c.name for c in config.cameras), meshcat=meshcat,
                      visualizer=visualizer, builder=builder)
    if add_systems is not None:
        add_systems(builder, station)
    # After the task's systems: the cameras' SceneGraph copies every perception geometry
    # registered by now (the dirt markers included).
    cameras = add_rgb_cameras(builder, scene_graph, plant, list(config.cameras))

    builder.ExportInput(controller.GetInputPort("target_pose"), "target_pose")
    builder.ExportInput(controller.GetInputPort("target_wrench"), "target_wrench")
    builder.ExportInput(controller.GetInputPort("selection"), "selection")
    builder.ExportInput(gripper.get_input_port(), "gripper_command")
    builder.ExportOutput(robot_state.get_output_port(), "robot_state")
    builder.ExportOutput(ee.get_output_port(), "ee_pose")
    builder.ExportOutput(ft.GetOutputPort("wrench"), "wrench")
    builder.ExportOutput(ft.GetOutputPort("contact_wrench"), "contact_wrench")
    builder.ExportOutput(opening.get_output_port(), "gripper_opening")
    builder.ExportOutput(controller.GetOutputPort("fault"), "controller_fault")
    builder.ExportOutput(controller.GetOutputPort("active_selection"), "active_selection")
    builder.ExportOutput(controller.GetOutputPort("joint_torques"), "joint_torques")
    builder.ExportOutput(plant.get_body_poses_output_port(), "body_poses")
    builder.ExportOutput(plant.get_state_output_port(), "plant_state")
    builder.ExportOutput(plant.get_reaction_forces_output_port(), "reaction_forces")
    builder.ExportOutput(plant.get_contact_results_output_port(), "contact_results")
    for name, port in cameras.items():
        builder.ExportOutput(port, f"camera_{name}")
    station.diagram = builder.Build()
    station.diagram.set_name("station")
    station.builder = None
    return station

