"""Every number of the project, once, with its unit and source.

Modules import their numbers from here; the dataclasses are the typed configuration that the
CLIs and YAML files fill in (`load_config`, `load_station_config`: typed YAML, unknown keys refused). See docs/conventions.md for frames and the data contract.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

T = TypeVar("T")

# --- the data contract (docs/conventions.md) --------------------------------------------
CAMERA_NAMES: tuple[str, ...] = ("left", "right", "wrist")
"""Two static third-person views (RealSense D455 in the paper) and one wrist view (D435)."""

STATE_DIM = 8
"""observation.state = [p_WE (3), q_WE wxyz (4), gripper opening m (1)]."""

FORCE_DIM = 6
"""[fx, fy, fz, tx, ty, tz] in the sensor frame S, N and Nm."""

ACTION_DIM = 14
"""[dp (3 pos + 4 quat wxyz); target contact wrench (6); gripper opening target (1)]."""

CHUNK_SIZE = 30
"""Action horizon H: the paper's chunk size (appendix C: 'chunk size of 30')."""

FORCE_SCALE: tuple[float, ...] = (100.0, 100.0, 100.0, 15.0, 15.0, 15.0)
"""The paper's normalisation (appendix B): forces by 100 N, torques by 15 Nm."""

ORIENTATION_HEMISPHERE_REF: tuple[float, float, float, float] = (0.0, 0.0, 1.0, 0.0)
"""q and -q are one rotation. An absolute orientation (observation.state, ee_pose) is written
with q . REF >= 0, REF = the tool pointing straight down (docs/conventions.md). The usual w >= 0
rule would put every downward tool (w ~ 0) on the sign boundary, flipping the state's sign from
frame to frame; this one's boundary is 180 deg away from straight down, where the tasks never go.
Relative rotations (the action's dq, near identity) keep w >= 0."""

CONTACT_FORCE_N = 2.0
"""|contact force| (N, at the F/T sensor) above which the tool counts as touching: the routing
analysis' "in contact" and the action noise's release."""

GRIPPER_MAX_OPENING_M = 0.095
"""AG-95 stroke, 0-95 mm (DH Robotics data sheet; reference/rizon4s.md)."""


@dataclass(frozen=True)
class Rates:
    """Rates of every clocked part of the loop, in Hz."""

    plant_hz: float = 1000.0
    """Plant discrete step and the torque controller: Rizon arms take torques at 1 kHz (a 2 ms
    plant step is unstable with the controller's gains: PlantConfig)."""
    ft_sensor_hz: float = 300.0
    """The paper's F/T sensor rate (section 4, hardware set-up)."""
    frame_hz: float = 10.0
    """Camera, dataset-frame and action-step rate. H = 30 steps at 10 Hz span 3 s: one subtask
    phase, as the paper's chunk of 30 does in its ~500-frame real episodes."""

    @property
    def time_step(self) -> float:
        return 1.0 / self.plant_hz

    @property
    def force_samples_per_frame(self) -> int:
        return int(round(self.ft_sensor_hz / self.frame_hz))


RATES = Rates()


# --- the station (issue 2) --------------------------------------------------------------
HOME_Q: tuple[float, ...] = (0.0, -0.69813, 0.0, 1.570796, 0.0, 0.69813, 0.0)
"""Rizon 4s home pose of Flexiv's ROS 2 description (rad), reference/rizon4s.md."""

GRAVITY = 9.81
"""m/s^2, Drake's default gravity magnitude."""


@dataclass
class PlantConfig:
    """The MultibodyPlant's discretisation and contact model.

    Chosen by measurement (results/physics_convergence/table.md, benchmarks/sim_speed.py):
    discrete at the controller's 1 kHz so that every torque sample meets one plant step (half
    the step changes no task's success and the mean contact force by < 1 %). A 2 ms step is not
    as good: with the controller's gains the arm goes unstable in free space within 0.1-0.2 s
    (a torque loop one 2 ms sample late; the rotational task-space damping is what it cannot
    carry) and the overload latch trips, on every task and seed tried, with the controller at
    500 Hz or at 1 kHz (results/physics_convergence/step_2ms/); so 1 ms stays. Point contact
    with the `lagged` approximation (SAP gives impact spikes that lose clean_board: the
    convergence table and docs/performance.md), and hydroelastic contact would need compliant meshes on every object for no accuracy we need at
    this resolution (and is not replayed in Meshcat HTML).
    """

    time_step: float = RATES.time_step
    contact_model: str = "point"
    discrete_contact_approximation: str = "lagged"
    penetration_allowance: float = 1e-3
    """m; Drake's default (sets the point-contact stiffness from the bodies' masses)."""
    stiction_tolerance: float = 1e-4
    """m/s; the regularised-friction slip speed at which friction saturates."""


@dataclass
class FTSensorConfig:
    """The 6-axis F/T sensor between flange and gripper (paper: 300 Hz)."""

    rate_hz: float = RATES.ft_sensor_hz
    noise_std: tuple[float, ...] = (0.05, 0.05, 0.05, 0.002, 0.002, 0.002)
    """Gaussian noise per axis, N and Nm: the order of an Axia80-class sensor's resolution."""
    bias: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    """Constant offset added to every reading, N and Nm (a real sensor drifts; tare = 0)."""
    cutoff_hz: float = 60.0
    """First-order low-pass cut-off applied to the sampled signal; <= 0 disables the filter."""
    seed: int = 0


@dataclass
class CameraConfig:
    """One RGB camera. FOVs: D455 colour 90 x 65 deg, D435 colour 69 x 42 deg (rizon4s.md)."""

    name: str
    width: int = 96
    height: int = 96
    fov_y_deg: float = 65.0
    """Vertical FOV. The policy's square 96 x 96 crop keeps the vertical FOV of the sensor."""
    X_PC_xyz: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Camera position in its parent frame (world or the `gripper_base` body), m."""
    look_at: tuple[float, float, float] = (0.55, 0.0, 0.05)
    """The point, in the parent frame, that the camera's optical axis (+z) passes through, m."""
    up: tuple[float, float, float] = (0.0, 0.0, 1.0)
    """A direction in the parent frame that appears upwards in the image."""
    parent: str = "world"
    """`world` or a body name of the robot model."""
    rate_hz: float = RATES.frame_hz
    clipping_near: float = 0.02
    clipping_far: float = 5.0


def v1_cameras() -> list[CameraConfig]:
    """Benchmark v1's cameras (every task): two static third-person D455 views and one wrist
    D435 view, 96 x 96. A checkpoint that does not record its cameras was trained on these."""
    return [
        # Third-person views on either side of the workspace (x 0.45-0.75 m, y -0.25-0.15 m).
        CameraConfig(name="left", fov_y_deg=65.0, X_PC_xyz=(0.62, 0.45, 0.42), look_at=(0.58, -0.05, 0.06)),
        CameraConfig(name="right", fov_y_deg=65.0, X_PC_xyz=(1.02, -0.38, 0.42), look_at=(0.58, -0.05, 0.06)),
        # On the gripper's +x side of S, looking along the tool axis past the finger tips.
        CameraConfig(name="wrist", fov_y_deg=42.0, parent="gripper_base",
                     X_PC_xyz=(0.075, 0.0, 0.03), look_at=(0.0, 0.0, 0.30), up=(1.0, 0.0, 0.0)),
    ]


V1_CAMERAS = tuple(v1_cameras())
"""v1_cameras(), frozen (copy with `dataclasses.replace` before changing one)."""

LEFT_BEARING = (0.04, 0.50, 0.36)
"""Where the left camera stands, seen from the point it looks at (v1's direction)."""
RIGHT_BEARING = (0.44, -0.33, 0.36)
"""The same for the right camera."""

TASK_FRAMING: dict[str, tuple] = {
    "press_bottle": ((0.56, -0.05, 0.08), 0.26, 0.45),
    # The dirt band faces the robot: both cameras on the robot's side of the vase.
    "clean_vase": ((0.695, -0.01, 0.19), 0.24, 0.50, ((-0.25, 0.5, 0.3), (-0.25, -0.5, 0.3))),
    "clean_board": ((0.56, -0.05, 0.06), 0.34, 0.50),
    "retrieve_plate": ((0.56, -0.05, 0.06), 0.40, 0.50),
    "assemble_gears": ((0.53, -0.09, 0.02), 0.17, 0.38),
}
"""Benchmark v2's framing per task: (the point both static cameras look at, m; the width of
the field they see there, m; their distance from it, m[; the left and right cameras' bearings,
default LEFT_BEARING, RIGHT_BEARING]). Each covers the task's randomisation
range of its targets (docs/tasks.md, "Cameras"), as a real setup points its cameras at the
task's work area."""


WRIST_FOV_DEG = 36.0
"""Benchmark v2's wrist view (v1: 42 deg): at the start pose, the gear and the shaft's plate
fill about a quarter of it."""


def framed_cameras(center, field_m: float, distance_m: float, bearings=(LEFT_BEARING, RIGHT_BEARING),
                   size_px: int = 96) -> list[CameraConfig]:
    """Static left/right cameras looking at `center` from `bearings` (default v1's directions) at
    `distance_m`, with the vertical field of view that spans `field_m` there, and the wrist camera
    (v1's, WRIST_FOV_DEG)."""
    if not (field_m > 0 and distance_m > 0):
        raise ValueError(f"framing: field and distance must be positive, got {field_m}, {distance_m}")
    fov = math.degrees(2 * math.atan(field_m / 2 / distance_m))
    c = np.asarray(center, dtype=float)
    cams = []
    for name, bearing in zip(("left", "right"), bearings):
        d = np.asarray(bearing) / np.linalg.norm(bearing)
        p = tuple(float(round(x, 4)) for x in c + distance_m * d)
        cams.append(CameraConfig(name=name, width=size_px, height=size_px, fov_y_deg=round(fov, 2), X_PC_xyz=p,
                                 look_at=tuple(float(x) for x in c)))
    wrist = dataclasses.replace(V1_CAMERAS[2], width=size_px, height=size_px, fov_y_deg=WRIST_FOV_DEG)
    return cams + [wrist]


def task_cameras(task: str) -> list[CameraConfig]:
    """Benchmark v2's cameras for `task` (TASK_FRAMING)."""
    if task not in TASK_FRAMING:
        raise ValueError(f"no camera framing for task '{task}'; known: {', '.join(TASK_FRAMING)}")
    return framed_cameras(*TASK_FRAMING[task])


def default_cameras() -> list[CameraConfig]:
    """The station's cameras when no task chooses: benchmark v1's (`v1_cameras`). An episode of
    a task gets `task_cameras(task)` (the runner)."""
    return v1_cameras()


def camera_record() -> dict[str, list[dict]]:
    """What a dataset records as `fvla_cameras` (info.json): per task, the `dataclasses.asdict` of
    each of its cameras (`task_cameras`), as the generator renders them."""
    return {task: [dataclasses.asdict(c) for c in task_cameras(task)] for task in TASK_FRAMING}


def cameras_from_dicts(records, source: str) -> list[CameraConfig]:
    """CameraConfigs from `dataclasses.asdict` records (a dataset's or checkpoint's `fvla_cameras`).

    Raises:
        ValueError: naming `source`, for a record that is not a CameraConfig.
    """
    fields = {f.name for f in dataclasses.fields(CameraConfig)}
    out = []
    for r in records:
        if not isinstance(r, dict) or "name" not in r or set(r) - fields:
            raise ValueError(f"{source}: a camera record must be a CameraConfig's fields "
                             f"({sorted(fields)}), got {r!r}")
        r = {k: (tuple(v) if isinstance(v, list) else v) for k, v in r.items()}
        out.append(CameraConfig(**r))
    return out


@dataclass
class ControllerConfig:
    """Torque-level hybrid force-position controller (1 kHz). Gains in the task frame T.

    Position axes: task-space impedance F = K e - D v (the Franka cartesian-impedance form).
    Force axes: F = f_d + Kp_f (f_d - f) + Ki_f int(f_d - f) - D_f v, with f the applied wrench.
    """

    rate_hz: float = RATES.plant_hz
    kp_pose: tuple[float, ...] = (1200.0, 1200.0, 1200.0, 60.0, 60.0, 60.0)
    """Task-space stiffness, N/m and Nm/rad (between IndustReal's 300/50 and a stiff Rizon)."""
    kd_pose: tuple[float, ...] = (110.0, 110.0, 110.0, 3.5, 3.5, 3.5)
    """Task-space damping, N s/m and Nm s/rad: about critical for the ~2.5 kg / 0.05 kg m^2 that the
    TCP feels near the home pose, so that a position step does not overshoot into a surface."""
    kp_force: tuple[float, ...] = (0.3, 0.3, 0.3, 0.3, 0.3, 0.3)
    """Proportional gain on the force error (dimensionless)."""
    ki_force: tuple[float, ...] = (2.5, 2.5, 2.5, 2.5, 2.5, 2.5)
    """Integral gain on the force error, 1/s: the feed-forward carries the target; the integrator
    only trims model error, so it is slow enough not to wind up during a ramp on a soft object."""
    kd_force: tuple[float, ...] = (400.0, 400.0, 400.0, 3.0, 3.0, 3.0)
    """Velocity damping on force-controlled axes, N s/m and Nm s/rad: bounds the approach speed
    in free space to |f_d| / kd (10 N -> 2.5 cm/s) so that first contact stays gentle."""
    integrate_above_N: float = 1.0
    """The force integrator runs only while the measured force on its axis exceeds this (N):
    in free space it would wind up and slam the tool into the surface on contact."""
    integrate_above_Nm: float = 0.05
    """The same for torque axes, Nm."""
    force_integral_limit: tuple[float, ...] = (40.0, 40.0, 40.0, 4.0, 4.0, 4.0)
    """Anti-windup bound of the integrator's contribution, N and Nm."""
    force_slew_rate: tuple[float, ...] = (100.0, 100.0, 100.0, 10.0, 10.0, 10.0)
    """Maximum rate of change of the force set-point, N/s and Nm/s: bumpless axis switching."""
    force_axis_threshold_N: float = 2.0
    """Paper's rule: a force axis whose |target| exceeds this is force-controlled."""
    force_axis_threshold_Nm: float = 0.3
    """The same rule for torque axes."""
    kp_null: float = 10.0
    """Null-space posture stiffness, Nm/rad (Isaac Lab Factory's 10)."""
    kd_null: float = 2.0
    """Null-space joint damping, Nm s/rad."""
    overload_force_N: float = 60.0
    """Contact force magnitude that latches the fault (robosuite Wipe's 60 N limit)."""
    overload_torque_Nm: float = 8.0
    """Contact torque magnitude that latches the fault."""
    fault_gain_scale: float = 0.3
    """After a fault the arm holds its pose with the position gains scaled by this."""
    max_position_error_m: float = 0.05
    """Position error clamp: a far target moves the arm at bounded force, not a jump."""
    max_rotation_error_rad: float = 0.3
    """Rotation error clamp."""
    nominal_posture: tuple[float, ...] = HOME_Q


@dataclass(frozen=True)
class ActionNoiseConfig:
    """DART-style noise on the demonstrator's executed free-space motion (Laskey et al. 2017,
    "DART: Noise Injection for Robust Imitation Learning"): the dataset records the clean
    command and the perturbed state, so the demonstrations show the correction back from a
    slightly wrong place, the states a learned policy reaches by its own errors. Off (sigma 0)
    in the reference dataset; `ActionNoise` (fvla_drake/systems/action_noise.py) applies it.

    Two time structures (`mode`):
    - "held" (default): a constant horizontal offset, drawn when a free-space transfer starts
      (and again at `hold_rate_hz` while one runs without an offset), held for a drawn duration,
      then released at once: the arm, `sigma_m`-ish off its target for most of a second, is
      brought back by the demonstrator's own command. A fast descent holds one for at most
      `descent_hold_max_s`. Released too, immediately, when the move ends (a stop, a slow
      guarded move, a gripper command or any force axis), so contacts and grasps run on the
      clean command. Frames during a hold read "the arm is 12 mm off, the
      action says where it should be".
    - "ou": an Ornstein-Uhlenbeck offset of stationary std `sigma_m` and correlation time
      `tau_s` during transfers, decaying with `decay_tau_s` otherwise (v1's noise).
    """

    sigma_m: float = 0.0
    """Scale of the horizontal offset, m (0: off). "ou": the stationary standard deviation per
    axis; "held": the offset's norm is drawn uniformly in `hold_norm_range` times this."""
    mode: str = "held"
    """"held" or "ou" (see the class docstring)."""
    tau_s: float = 0.6
    """"ou": correlation time of the offset while it is active, s."""
    decay_tau_s: float = 0.15
    """"ou": time constant with which the offset decays while inactive, s: the demonstrator's
    holds, grasps and contacts run on the clean command within a few tenths of a second."""
    min_speed_m_s: float = 0.05
    """The offset is active only while the commanded position moves horizontally at least this
    fast: transfers between places. Vertical descents onto an object, the guarded approaches
    (0.02 m/s) and holds run without it ("held": released; "ou": decaying), so grasps and
    contacts stay clean."""
    max_offset_m: float = 0.03
    """Bound on the offset's norm, m."""
    hold_norm_range: tuple[float, float] = (0.5, 1.5)
    """"held": the offset's norm, uniform in this times `sigma_m` (12 mm: 6-18 mm), its
    direction uniform."""
    hold_duration_range_s: tuple[float, float] = (0.4, 1.2)
    """"held": how long an offset is held, uniform, s (a transfer lasts 1-3 s)."""
    descent_hold_max_s: float = 0.4
    """"held": a fast vertical free-space move (a descent onto a grasp, a lift; 3-D speed at least
    `min_speed_m_s`) holds an offset too, for at most this long, s: the arm starts the descent
    off its target and is brought back with the rest of the descent to go (assemble_gears:
    0.6 s of a 1 s descent) before the fingers reach the rim."""
    hold_rate_hz: float = 0.5
    """"held": while a transfer runs with no offset (after a release), a new hold starts with
    this rate (per second); every transfer starts with one."""
    release_force_N: float = CONTACT_FORCE_N
    """While the F/T sensor reads a contact force above this (N), no move counts as free space
    and the offset is released ("ou": decays): a position-controlled move through a medium (the
    sand sweeps of retrieve_plate) is contact, not a transfer."""
    seed: int = 0
    """Seeds the noise: step k draws from Generator([seed, k])."""


@dataclass
class GripperConfig:
    """AG-95-like parallel gripper: a position target with a grip-force limit."""

    grip_force_N: float = 80.0
    """Force limit of each finger's drive, N; the AG-95 range is 45-160 N."""
    kp: float = 10000.0
    """Finger position gain, N/m (plant-side PD: implicit in SAP/lagged, unconditionally stable).
    Stiff enough that 1.6 cm of squeeze reaches the AG-95's maximum 160 N."""
    kd: float = 100.0
    """Finger velocity gain, N s/m."""
    max_speed: float = 0.068
    """Finger target slew rate, m/s per finger (AG-95: full 95 mm stroke in about 0.7 s)."""
    rate_hz: float = 100.0
    """Command update rate (the real gripper's Modbus loop is slower than the arm's)."""


GRIP_FORCE_RANGE_N = (45.0, 160.0)
"""AG-95 grip-force range (DH Robotics)."""


@dataclass
class StationConfig:
    """The station as a scenario: everything `fvla_drake.station.build_station` builds from.

    Every field has its default (the shipped station); a YAML file or string fills in any subset
    (`load_station_config`), and `dump_station_config` writes one back.
    """

    plant: PlantConfig = field(default_factory=PlantConfig)
    ft_sensor: FTSensorConfig = field(default_factory=FTSensorConfig)
    controller: ControllerConfig = field(default_factory=ControllerConfig)
    gripper: GripperConfig = field(default_factory=GripperConfig)
    cameras: list[CameraConfig] = field(default_factory=default_cameras)
    """The default three cameras; []: no cameras (fast, for tests and benchmarks)."""
    initial_q: tuple[float, ...] = HOME_Q
    initial_gripper_opening: float = 0.06
    robot_base_xyz: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """The robot's base on the table top, m."""
    table_size: tuple[float, float, float] = (1.4, 1.2, 0.05)
    table_center_xy: tuple[float, float] = (0.45, 0.0)
    meshcat: bool = False
    """Add a MeshcatVisualizer and contact-force arrows (for HTML replays)."""
    visualizer_period: float = 1.0 / 30.0

    def __post_init__(self) -> None:
        if self.cameras is None:
            # Accepted from code written when None meant the defaults (leave the field out instead).
            self.cameras = default_cameras()


# --- typed YAML ---------------------------------------------------------------------------
# pydrake.common.yaml.yaml_load_typed reads neither postponed annotations (this module's
# `from __future__ import annotations`) nor tuple fields, so this is its equivalent for these
# dataclasses, with the same conventions: a key left out keeps its default, a nested dataclass
# merges into its default, a list replaces the default list, and an unknown key is an error.

class ConfigError(ValueError):
    """A YAML document that does not fit its config's schema (names the key and the fix)."""


def _describe(value: Any) -> str:
    return f"{type(value).__name__} {value!r}"


def _convert(schema: Any, value: Any, where: str, default: Any = None) -> Any:
    origin, args = typing.get_origin(schema), typing.get_args(schema)
    if dataclasses.is_dataclass(schema):
        return _merge_dataclass(schema, value, where, default)
    if origin is typing.Union or origin is types.UnionType:
        if value is None and type(None) in args:
            return None
        inner = [a for a in args if a is not type(None)]
        if len(inner) == 1:
            return _convert(inner[0], value, where, default)
        raise ConfigError(f"{where}: unsupported field type {schema}")
    if origin in (list, tuple):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: expected a list, got {_describe(value)}")
        if origin is list:
            return [_convert(args[0], v, f"{where}[{i}]") for i, v in enumerate(value)]
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(args[0], v, f"{where}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            raise ConfigError(f"{where}: expected a list of {len(args)} values, got {len(value)}")
        return tuple(_convert(a, v, f"{where}[{i}]") for i, (a, v) in enumerate(zip(args, value)))
    if schema is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true or false, got {_describe(value)}")
        return value
    if schema is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}: expected a number, got {_describe(value)}")
        return float(value)
    if schema is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: expected an integer, got {_describe(value)}")
        return value
    if schema is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {_describe(value)}")
        return value
    raise ConfigError(f"{where}: unsupported field type {schema}")


def _merge_dataclass(schema: type, value: Any, where: str, default: Any = None) -> Any:
    if not isinstance(value, dict):
        raise ConfigError(f"{where}: expected a mapping of {schema.__name__}'s fields, got {_describe(value)}")
    fields = {f.name: f for f in dataclasses.fields(schema)}
    unknown = [k for k in value if k not in fields]
    if unknown:
        raise ConfigError(f"{where}: unknown key '{unknown[0]}' for {schema.__name__}; "
                          f"its keys are: {', '.join(fields)}")
    hints = typing.get_type_hints(schema)
    kwargs = {}
    for name, item in value.items():
        old = getattr(default, name) if default is not None else None
        kwargs[name] = _convert(hints[name], item, f"{where}.{name}" if where else name, old)
    if default is not None:
        return dataclasses.replace(default, **kwargs)
    missing = [n for n, f in fields.items() if n not in kwargs and f.default is dataclasses.MISSING
               and f.default_factory is dataclasses.MISSING]
    if missing:
        raise ConfigError(f"{where}: {schema.__name__} needs the key '{missing[0]}'")
    return schema(**kwargs)


def load_config(schema: type[T], filename: str | Path | None = None, *, data: str | None = None,
                defaults: T | None = None) -> T:
    """Reads a typed config from a YAML file or string (as pydrake's `yaml_load_typed`).

    Args:
        schema: the dataclass to fill in (e.g. `StationConfig`).
        filename: a YAML file; exactly one of `filename` and `data`.
        data: a YAML document as a string.
        defaults: the values of the keys the document leaves out (default: `schema()`).

    Returns:
        A new `schema` instance; `defaults` is not modified.

    Raises:
        ConfigError: an unknown key, a value of the wrong type, or a file that is not YAML.
    """
    import yaml

    if (filename is None) == (data is None):
        raise ValueError("load_config takes exactly one of filename and data")
    source = str(filename) if filename is not None else "<string>"
    try:
        text = Path(filename).read_text() if filename is not None else data
        document = yaml.safe_load(text)
    except OSError as e:
        raise ConfigError(f"{source}: cannot read it ({e.strerror or e})") from None
    except yaml.YAMLError as e:
        raise ConfigError(f"{source}: not valid YAML ({e})") from None
    if document is None:
        document = {}
    defaults = copy.deepcopy(defaults) if defaults is not None else schema()
    try:
        return _merge_dataclass(schema, document, "", defaults)
    except ConfigError as e:
        message = str(e)
        raise ConfigError(f"{source}: {message[2:] if message.startswith(': ') else message}") from None


def _to_yaml_data(value: Any) -> Any:
    if dataclasses.is_dataclass(value):
        return {f.name: _to_yaml_data(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, (list, tuple)):
        return [_to_yaml_data(v) for v in value]
    return value


def dump_config(config: Any) -> str:
    """A YAML document of every field of a config dataclass, that `load_config` reads back equal."""
    import yaml

    return yaml.safe_dump(_to_yaml_data(config), sort_keys=False, default_flow_style=None)


def load_station_config(filename: str | Path | None = None, *, data: str | None = None) -> StationConfig:
    """`load_config(StationConfig, ...)`: the station scenario from a YAML file or string."""
    return load_config(StationConfig, filename, data=data)


def dump_station_config(config: StationConfig) -> str:
    """`dump_config` of a `StationConfig`."""
    return dump_config(config)
