"""clean_board: the draw, the station it builds, its success check on constructed states, and
short demonstrator episodes (hybrid succeeds; position-only at the nominal height does not)."""

import numpy as np
import pytest
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import ConstantVectorSource

from fvla_drake.config import StationConfig
from fvla_drake.robot_model import RizonModel
from fvla_drake.station import build_station
from fvla_drake.tasks import get_task
from fvla_drake.tasks.clean_board import CFG, FAILURE_EXCESS_FORCE, FAILURE_MARKERS_LEFT, SPONGE
from fvla_drake.tasks.runner import initial_configuration, run_episode

TASK = get_task("clean_board")
N = int(np.prod(CFG.marker_grid))
EPISODE_SEED = 0
"""Its board is 6.5 mm below nominal: the hybrid demonstrator wipes all 40 markers; at the
nominal height the position-only one presses with ~4 N, below the window."""


def test_subtasks_prompts_and_failure_classes():
    assert 3 <= len(TASK.subtasks) <= 5
    assert "12 N" in TASK.subtasks[2].force_prompt and TASK.subtasks[2].contact
    assert set(TASK.failure_classes) >= {"overload", "timeout", FAILURE_MARKERS_LEFT, FAILURE_EXCESS_FORCE}
    assert TASK.time_limit_s <= 30.0
    assert "| 2 | wipe |" in TASK.prompt_table()


def test_the_draw_is_seeded_and_inside_its_ranges():
    a, b = TASK.sample(7).params, TASK.sample(7).params
    assert a == b
    assert TASK.sample(8).params != a
    heights, tilts = [], []
    for seed in range(50):
        p = TASK.sample(seed).params
        assert CFG.x_range[0] <= p["x"] <= CFG.x_range[1] and CFG.y_range[0] <= p["y"] <= CFG.y_range[1]
        assert abs(p["top_height"] - CFG.top_height_nominal) <= CFG.top_height_spread
        assert max(abs(p["roll"]), abs(p["pitch"])) <= CFG.tilt_range_rad
        lo, hi = CFG.markers.force_window_N
        assert lo < p["press_force"] < hi
        heights.append(p["top_height"])
        tilts.append(p["pitch"])
    # The hidden height really spreads over most of its +-2 cm.
    assert np.ptp(heights) > 1.5 * CFG.top_height_spread


def test_every_start_pose_is_reachable_from_home():
    model = RizonModel()
    for seed in range(50):
        inst = TASK.sample(seed)
        q = initial_configuration(TASK, inst)
        np.testing.assert_allclose(model.ee_pose(q)[:3], TASK.initial_tcp_pose(inst)[:3], atol=1e-4)


def test_the_station_has_the_board_the_sponge_and_the_markers_on_the_board():
    inst = TASK.sample(3)
    station = build_station(StationConfig(cameras=[]), add_objects=lambda pl, pa: TASK.add_objects(pl, pa, inst),
                            add_systems=lambda b, parts: TASK.add_systems(b, parts, inst))
    assert {"dirt_wiped", "dirt_wipe_force"} <= set(station.output_names())
    markers = station.extras["dirt_markers"]
    assert markers.num_markers == N
    ctx = station.diagram.CreateDefaultContext()
    plant_ctx = station.plant.GetMyContextFromRoot(ctx)
    X_WB = station.plant.EvalBodyPoseInWorld(plant_ctx, station.plant.GetBodyByName("board"))
    np.testing.assert_allclose(X_WB.translation()[2], inst.params["top_height"], atol=1e-12)
    p_WM = markers.marker_positions_in_world(X_WB)
    assert np.all(np.abs(p_WM[:, 2] - inst.params["top_height"]) < 0.005)    # on the (tilted) top
    # The sponge is welded below the finger tips, its face 4 cm beyond the TCP.
    X_WG = station.plant.EvalBodyPoseInWorld(plant_ctx, station.plant.GetBodyByName("gripper_base"))
    X_WP = station.plant.EvalBodyPoseInWorld(plant_ctx, station.plant.GetBodyByName("sponge"))
    np.testing.assert_allclose((X_WG.inverse() @ X_WP).translation(), [0, 0, SPONGE.center_in_sensor], atol=1e-12)
    assert SPONGE.center_in_sensor + SPONGE.size[2] / 2 == pytest.approx(SPONGE.tcp_in_sensor + SPONGE.face_beyond_tcp)
    # No wipe without contact.
    assert not markers.wiped(markers.GetMyContextFromRoot(ctx)).any()


def _judge(wiped: int, force: float, fault: int = 0, duration: float = 0.5):
    """The monitor alone, fed constant inputs for `duration`; returns the outcome at the end."""
    builder = DiagramBuilder()
    monitor = builder.AddSystem(TASK.make_monitor(None, None))
    flags = np.zeros(N)
    flags[:wiped] = 1.0
    for name, value in (("controller_fault", [float(fault)]), ("dirt_wiped", flags), ("dirt_wipe_force", [force])):
        src = builder.AddSystem(ConstantVectorSource(np.asarray(value, dtype=float)))
        builder.Connect(src.get_output_port(), monitor.GetInputPort(name))
    diagram = builder.Build()
    sim = Simulator(diagram)
    sim.AdvanceTo(duration)
    return monitor.outcome(monitor.GetMyContextFromRoot(sim.get_context()), timed_out=True)


@pytest.mark.parametrize("wiped,force,fault,success,failure", [
    (N, 12.0, 0, True, "none"),
    (int(np.ceil(0.9 * N)), 12.0, 0, True, "none"),          # exactly 90 %
    (int(np.ceil(0.9 * N)) - 1, 12.0, 0, False, FAILURE_MARKERS_LEFT),
    (0, 0.0, 0, False, "timeout"),                             # never touched the board
    (N // 2, 40.0, 0, False, FAILURE_EXCESS_FORCE),            # scrubbed above 35 N for > 0.3 s
    (N, 12.0, 1, False, "overload"),                           # the controller's latched fault
    (N, 12.0, 2, False, "invalid_command"),
])
def test_success_check_on_constructed_states(wiped, force, fault, success, failure):
    out = _judge(wiped, force, fault)
    assert (out.success, out.failure) == (success, failure)
    if failure not in ("overload", "invalid_command"):
        assert out.details["markers_wiped"] == wiped


def test_a_short_press_above_the_limit_is_not_excess_force():
    assert _judge(N // 2, 40.0, duration=0.2).failure == FAILURE_MARKERS_LEFT


def test_hybrid_demonstrator_wipes_the_board():
    s = run_episode("clean_board", EPISODE_SEED).summary
    assert s["success"], s
    assert s["details"]["wiped_fraction"] >= 0.9
    lo, hi = CFG.markers.force_window_N
    assert lo < s["details"]["peak_wipe_force_N"] < CFG.excess_force_N
    assert s["sim_time_s"] <= TASK.time_limit_s and s["subtasks_completed"] == 4


def test_position_only_demonstrator_fails_where_the_board_is_off_nominal():
    p = TASK.sample(EPISODE_SEED).params
    assert abs(p["top_height"] - CFG.top_height_nominal) > 0.005
    s = run_episode("clean_board", EPISODE_SEED, policy="expert_position_only").summary
    assert not s["success"] and s["failure"] in (FAILURE_MARKERS_LEFT, FAILURE_EXCESS_FORCE, "timeout"), s
