"""clean_vase: the draw, the station it builds (vase on its rocker, markers on the curved side),
the rocker perturbation, the success check on constructed states, and demonstrator episodes:
the hybrid one succeeds with and without `vase_rotate`; position-only fails under it."""

import numpy as np
import pytest
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import ConstantVectorSource

from fvla_drake.config import StationConfig
from fvla_drake.robot_model import RizonModel
from fvla_drake.station import build_station
from fvla_drake.tasks import get_task
from fvla_drake.tasks.clean_board import FAILURE_EXCESS_FORCE, FAILURE_MARKERS_LEFT
from fvla_drake.tasks.clean_vase import CFG, VaseRocker
from fvla_drake.tasks.runner import initial_configuration, run_episode

TASK = get_task("clean_vase")
N = len(CFG.marker_rows) * CFG.markers_per_row
EPISODE_SEED = 0


def test_subtasks_perturbation_and_failure_classes():
    assert 3 <= len(TASK.subtasks) <= 5
    assert "surface normal" in TASK.subtasks[2].force_prompt and TASK.subtasks[2].contact
    assert TASK.perturbations == ("vase_rotate",)
    assert set(TASK.failure_classes) >= {"overload", "timeout", FAILURE_MARKERS_LEFT, FAILURE_EXCESS_FORCE}
    with pytest.raises(ValueError, match="no perturbation"):
        TASK.sample(0, "base_drop")


def test_the_draw_is_seeded_and_inside_its_ranges():
    assert TASK.sample(5).params == TASK.sample(5).params
    for seed in range(50):
        p = TASK.sample(seed).params
        assert abs(p["radius"] - CFG.radius_nominal) <= CFG.radius_spread
        assert np.all(np.abs(p["foot_offset"]) <= CFG.foot_offset_spread)
        assert 0.0 <= p["tilt"] <= CFG.tilt_max_rad and CFG.yaw_range_rad[0] <= p["yaw"] <= CFG.yaw_range_rad[1]
        assert p["rock_sign"] in (-1.0, 1.0)


def test_every_start_pose_is_reachable_from_home_in_the_horizontal_tool_family():
    """The runner IKs the start pose from the home posture: it must land, for every seed, in the
    configuration family that reaches the wiping poses (wrist joint 6 near 4 rad)."""
    model = RizonModel()
    for seed in range(50):
        inst = TASK.sample(seed)
        q = initial_configuration(TASK, inst)
        assert 3.0 < q[5] < model.upper[5] - 0.2
        tool_axis = model.frame_pose(q, "tcp").rotation[:, 2]
        np.testing.assert_allclose(tool_axis, [1.0, 0.0, 0.0], atol=1e-4)     # horizontal, along +x


def test_markers_sit_on_the_curved_side_facing_the_tool():
    inst = TASK.sample(EPISODE_SEED)
    p_VM, n_VM = TASK.marker_geometry(inst.params)
    assert p_VM.shape == (N, 3)
    radial = np.linalg.norm(p_VM[:, :2], axis=1)
    np.testing.assert_allclose(radial, inst.params["radius"], atol=1e-12)       # on the true surface
    np.testing.assert_allclose(n_VM[:, 2], 0.0, atol=1e-12)
    # The tool pose at a marker's azimuth points along minus its normal, from the right distance.
    X_WV = TASK.X_WV(inst.params)
    phi = inst.params["yaw"]
    pose = TASK.tool_pose(X_WV, phi, inst.params["band_height"], inst.params["radius"] + 0.04)
    from fvla_drake.robot_model import quat_wxyz_to_matrix
    z = quat_wxyz_to_matrix(pose[3:])[:, 2]
    n_W = X_WV.rotation().matrix() @ TASK.normal_V(phi)
    np.testing.assert_allclose(z, -n_W, atol=1e-12)


def _station(inst):
    return build_station(StationConfig(cameras=[]), add_objects=lambda pl, pa: TASK.add_objects(pl, pa, inst),
                         add_systems=lambda b, parts: TASK.add_systems(b, parts, inst))


def test_the_vase_stands_on_its_rocker_with_the_markers_and_the_rocker_turns_only_when_perturbed():
    for perturbation in (None, "vase_rotate"):
        inst = TASK.sample(EPISODE_SEED, perturbation)
        station = _station(inst)
        assert {"dirt_wiped", "dirt_wipe_force"} <= set(station.output_names())
        assert station.extras["dirt_markers"].num_markers == N
        # The rocker's driver alone: pressing for longer than the trigger delay starts the turn.
        builder = DiagramBuilder()
        rocker = builder.AddSystem(VaseRocker(CFG, inst))
        force = builder.AddSystem(ConstantVectorSource([10.0]))
        builder.Connect(force.get_output_port(), rocker.get_input_port())
        sim = Simulator(builder.Build())
        t_end = CFG.rock_trigger_after_s + CFG.rock_ramp_s + 0.2
        sim.AdvanceTo(t_end)
        ctx = rocker.GetMyContextFromRoot(sim.get_context())
        q, v = rocker.get_output_port().Eval(ctx)
        if perturbation is None:
            assert rocker.turn_started_at(ctx) is None and q == 0.0 and v == 0.0
        else:
            assert rocker.turn_started_at(ctx) == pytest.approx(CFG.rock_trigger_after_s, abs=0.02)
            assert q == pytest.approx(CFG.rock_angle_rad * inst.params["rock_sign"]) and v == 0.0
    X_WV = station.plant.EvalBodyPoseInWorld(station.plant.GetMyContextFromRoot(station.diagram.CreateDefaultContext()),
                                             station.plant.GetBodyByName("vase"))
    np.testing.assert_allclose(X_WV.GetAsMatrix4(), TASK.X_WV(inst.params).GetAsMatrix4(), atol=1e-12)


def _judge(wiped: int, force: float, fault: int = 0, duration: float = 0.5):
    builder = DiagramBuilder()
    monitor = builder.AddSystem(TASK.make_monitor(None, None))
    flags = np.zeros(N)
    flags[:wiped] = 1.0
    for name, value in (("controller_fault", [float(fault)]), ("dirt_wiped", flags), ("dirt_wipe_force", [force])):
        builder.Connect(builder.AddSystem(ConstantVectorSource(np.asarray(value, dtype=float))).get_output_port(),
                        monitor.GetInputPort(name))
    sim = Simulator(builder.Build())
    sim.AdvanceTo(duration)
    return monitor.outcome(monitor.GetMyContextFromRoot(sim.get_context()), timed_out=True)


@pytest.mark.parametrize("wiped,force,fault,success,failure", [
    (N, 12.0, 0, True, "none"),
    (int(np.ceil(0.9 * N)), 12.0, 0, True, "none"),
    (int(np.ceil(0.9 * N)) - 1, 12.0, 0, False, FAILURE_MARKERS_LEFT),
    (0, 0.0, 0, False, "timeout"),
    (N // 2, 45.0, 0, False, FAILURE_EXCESS_FORCE),
    (N, 12.0, 1, False, "overload"),
])
def test_success_check_on_constructed_states(wiped, force, fault, success, failure):
    out = _judge(wiped, force, fault)
    assert (out.success, out.failure) == (success, failure)


def test_hybrid_demonstrator_wipes_the_vase():
    s = run_episode("clean_vase", EPISODE_SEED).summary
    assert s["success"], s
    assert s["sim_time_s"] <= TASK.time_limit_s


def test_hybrid_demonstrator_keeps_wiping_while_the_vase_turns_and_position_only_does_not():
    angles = []

    def on_step(t, d):
        plant = d["station"].plant
        angles.append(plant.GetJointByName("vase_rocker").get_angle(plant.GetMyContextFromRoot(d["context"])))

    s = run_episode("clean_vase", EPISODE_SEED, perturb="vase_rotate", on_step=on_step).summary
    assert s["success"], s
    sign = TASK.sample(EPISODE_SEED).params["rock_sign"]
    assert sign * max(angles, key=abs) > 0.8 * CFG.rock_angle_rad                 # it really turned
    p = run_episode("clean_vase", EPISODE_SEED, policy="expert_position_only", perturb="vase_rotate").summary
    assert not p["success"] and p["failure"] in (FAILURE_MARKERS_LEFT, FAILURE_EXCESS_FORCE, "overload"), p
