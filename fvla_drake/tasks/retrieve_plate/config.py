"""retrieve_plate's numbers: every one of the task, once (SI units)."""

from __future__ import annotations

from dataclasses import dataclass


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
