"""retrieve_plate: the draw, the hidden plate, the success check on constructed states, the
demonstrator's force-guided pieces, and short demonstrator episodes."""

import math

import numpy as np
import pytest
from pydrake.math import RigidTransform
from pydrake.multibody.plant import ContactResults
from pydrake.systems.analysis import Simulator

from fvla_drake.config import HOME_Q, StationConfig
from fvla_drake.harness import StationHarness
from fvla_drake.robot_model import RizonModel, inverse_kinematics
from fvla_drake.station import build_station
from fvla_drake.systems.cameras import image_to_rgb
from fvla_drake.tasks import get_task
from fvla_drake.tasks.base import TOOL_DOWN
from fvla_drake.tasks.expert import Obs
from fvla_drake.tasks.retrieve_plate import (CFG, PlateSearchPlan, ProbeResult, SandProbe, grasp_yaw_for_normal,
                                             tool_pose)
from fvla_drake.tasks.runner import run_episode

SEED = 4


def _build(cameras):
    """The station of one trial, the robot at the trial's start pose (above the box)."""
    task = get_task("retrieve_plate")
    inst = task.sample(SEED)
    q0 = inverse_kinematics(RizonModel(), task.initial_tcp_pose(inst), np.asarray(HOME_Q))
    config = StationConfig(cameras=cameras, initial_q=tuple(q0), initial_gripper_opening=task.gripper_opening)
    station = build_station(config,
                            add_objects=lambda p, pr: task.add_objects(p, pr, inst),
                            add_systems=lambda b, parts: task.add_systems(b, parts, inst))
    return task, inst, station


@pytest.fixture(scope="module")
def built():
    return _build([])


def test_subtasks_prompts_and_failure_classes():
    task = get_task("retrieve_plate")
    assert 3 <= len(task.subtasks) <= 5
    assert [s.name for s in task.subtasks] == ["approach", "probe", "trace", "grasp", "lift"]
    assert all(s.force_prompt for s in task.subtasks) and "feel the plate" in task.subtasks[1].force_prompt
    assert {"overload", "timeout", "invalid_command", "plate_not_found", "plate_dropped"} <= set(task.failure_classes)
    assert task.time_limit_s <= 30.0
    assert task.prompt_table().count("\n") == len(task.subtasks) + 1


def test_the_draw_is_seeded_and_inside_its_ranges():
    task = get_task("retrieve_plate")
    assert task.sample(11).params == task.sample(11).params
    assert task.sample(11).params != task.sample(12).params
    draws = [task.sample(s).params for s in range(60)]
    c = task.cfg
    yaw = math.radians(c.plate_yaw_range_deg)
    for p in draws:
        assert abs(p["plate_dx"]) <= c.plate_x_offset and abs(p["plate_dy"]) <= c.plate_y_offset
        assert abs(p["plate_yaw"]) <= yaw
        assert c.plate_height_range[0] <= p["plate_height"] <= c.plate_height_range[1]
        lo, hi = c.resistivity_factor_range
        assert lo * c.resistivity_N_per_m3 <= p["resistivity"] <= hi * c.resistivity_N_per_m3
    # the hidden place spreads over most of its range (what defeats a nominal grasp)
    assert np.ptp([p["plate_dy"] for p in draws]) > 1.5 * c.plate_y_offset


def test_the_plate_lies_buried_on_the_box_floor_and_inside_the_walls(built):
    task, inst, station = built
    plant = station.plant
    ctx = plant.CreateDefaultContext()
    X_WP = plant.EvalBodyPoseInWorld(ctx, plant.GetBodyByName("plate"))
    assert X_WP.IsExactlyEqualTo(task.plate_pose(inst.params))
    top = X_WP.translation()[2] + inst.params["plate_height"] / 2
    assert task.surface_z() - 0.03 < top < task.surface_z() - 0.01        # 1-3 cm under the surface
    x0, x1, y0, y1 = task.footprint(inst.params)
    corners = [X_WP.multiply([sx * CFG.plate_length / 2, sy * CFG.plate_thickness / 2, 0.0])
               for sx in (-1, 1) for sy in (-1, 1)]
    assert all(x0 < c[0] < x1 and y0 < c[1] < y1 for c in corners)
    assert "sand_drag" in station.extras
    assert station.extras["sand_drag"].max_stiffness_ratio(CFG.sand_depth) < 1.0


def test_every_demonstrator_pose_is_reachable():
    """The sweep lanes' ends, the deepest grasp turned by the largest yaw, the lift."""
    task = get_task("retrieve_plate")
    model = RizonModel()
    c = task.cfg
    for seed in range(6):
        p = task.sample(seed).params
        for dx in (-c.lane_x - c.lane_jitter, c.lane_x + c.lane_jitter):
            for dy in (-c.lane_y_extent, c.lane_y_extent):
                for yaw in (-math.radians(c.plate_yaw_range_deg), 0.0, math.radians(c.plate_yaw_range_deg)):
                    for z in (task.surface_z() - 0.04, task.surface_z() + 0.17):
                        inverse_kinematics(model, tool_pose([p["box_x"] + dx, p["box_y"] + dy, z], yaw),
                                           np.asarray(HOME_Q))


def test_the_buried_plate_is_invisible_to_every_camera():
    """Moving the buried plate changes no pixel of any camera; lifted out of the sand it shows."""
    task, inst, station = _build(None)
    plant, diagram = station.plant, station.diagram
    ctx = diagram.CreateDefaultContext()
    pctx = plant.GetMyMutableContextFromRoot(ctx)
    plate = plant.GetBodyByName("plate")

    def render():
        out = {}
        for name in station.camera_names:
            sensor = diagram.GetSubsystemByName(f"camera_{name}")
            out[name] = image_to_rgb(sensor.color_image_output_port().Eval(sensor.GetMyContextFromRoot(ctx)))
        return out

    X0 = task.plate_pose(inst.params)
    buried = render()
    plant.SetFreeBodyPose(pctx, plate, RigidTransform(X0.rotation(), X0.translation() + [0.04, -0.03, -0.005]))
    moved = render()
    plant.SetFreeBodyPose(pctx, plate, RigidTransform(X0.rotation(), X0.translation() + [0.0, 0.0, 0.15]))
    lifted = render()
    for name in station.camera_names:
        np.testing.assert_array_equal(buried[name], moved[name], err_msg=name)
        assert buried[name].std() > 5.0
    assert any(np.abs(lifted[n].astype(int) - buried[n].astype(int)).sum() > 0 for n in ("left", "right"))


# --- the success check on constructed states ---------------------------------------------------

@pytest.fixture(scope="module")
def states(built):
    """Body poses with the plate buried, or held at a height, and contact results with the
    plate touching a finger (from the plant: the plate put into the left pad) or touching nothing."""
    task, inst, station = built
    plant = station.plant
    poses = list(plant.get_body_poses_output_port().Eval(plant.CreateDefaultContext()))
    # the plant reports the contacts of its last step: put the plate into the left pad, step once
    h = StationHarness(station)
    ctx = plant.GetMyMutableContextFromRoot(h.context)
    finger = plant.EvalBodyPoseInWorld(ctx, plant.GetBodyByName("left_finger"))
    plate = plant.GetBodyByName("plate")
    plant.SetFreeBodyPose(ctx, plate, RigidTransform(finger.rotation(), finger.multiply([0.0, 0.006, 0.025])))
    h.advance(1e-3)
    touching = h.st.GetOutputPort("contact_results").Eval(h.st.GetMyContextFromRoot(h.context))
    index = int(plate.index())

    def at_bottom(z):
        out = list(poses)
        X0 = task.plate_pose(inst.params)
        out[index] = RigidTransform(X0.rotation(), [X0.translation()[0], X0.translation()[1],
                                                    z + inst.params["plate_height"] / 2])
        return out

    return {"touching": touching, "none": ContactResults(), "at_bottom": at_bottom}


def _judge(built, states, phases, fault=0.0):
    """Runs the monitor alone through phases of (duration s, plate bottom above the sand m,
    contact 'touching' or 'none') and returns its outcome at the end (as at a timeout)."""
    task, inst, station = built
    monitor = task.make_monitor(station, inst)
    ctx = monitor.CreateDefaultContext()
    monitor.GetInputPort("controller_fault").FixValue(ctx, [fault])
    sim = Simulator(monitor, ctx)
    t = 0.0
    for duration, clearance, contact in phases:
        monitor.GetInputPort("body_poses").FixValue(ctx, states["at_bottom"](task.surface_z() + clearance))
        monitor.GetInputPort("contact_results").FixValue(ctx, states[contact])
        t += duration
        sim.AdvanceTo(t)
    return monitor.outcome(sim.get_context(), timed_out=True)


def test_the_contact_check_sees_the_plate_in_the_fingers(built, states):
    task, inst, station = built
    monitor = task.make_monitor(station, inst)
    assert monitor.touching(states["touching"]) == (True, True)
    assert monitor.touching(states["none"]) == (False, False)


BURIED = -0.09


@pytest.mark.parametrize("phases,success,failure", [
    ([(0.5, BURIED, "touching"), (1.5, 0.07, "touching")], True, "none"),
    ([(0.5, BURIED, "touching"), (0.8, 0.07, "touching")], False, "timeout"),           # held too briefly
    ([(0.5, BURIED, "touching"), (1.5, 0.03, "touching")], False, "timeout"),           # not high enough
    ([(0.5, BURIED, "touching"), (1.5, 0.07, "none")], False, "timeout"),               # not in the fingers
    ([(0.5, 0.07, "touching"), (0.3, 0.01, "none")], False, "plate_dropped"),
    ([(1.0, BURIED, "none")], False, "plate_not_found"),
    ([(1.0, BURIED, "touching")], False, "plate_not_lifted"),
])
def test_success_check_on_constructed_states(built, states, phases, success, failure):
    out = _judge(built, states, phases)
    assert out.success == success and out.failure == failure, out


@pytest.mark.parametrize("fault,failure", [(1.0, "overload"), (2.0, "invalid_command")])
def test_a_controller_fault_fails_the_trial(built, states, fault, failure):
    out = _judge(built, states, [(1.5, 0.07, "touching")], fault=fault)
    assert not out.success and out.failure == failure


# --- the demonstrator's force-guided pieces -----------------------------------------------------

def _obs(t, p, f_W):
    R = np.diag([-1.0, 1.0, -1.0])                     # tool down: f_S = R^T f_W
    wrench = np.concatenate([R.T @ np.asarray(f_W, dtype=float), np.zeros(3)])
    return Obs(t=t, ee_pose=np.concatenate([p, TOOL_DOWN]), wrench=wrench, gripper=0.0, poses={})


def _run_probe(forces, speed=0.05, max_travel=0.2):
    """Feeds a SandProbe moving along +y with the given resistance per step; returns it and the
    step at which it finished."""
    probe = SandProbe([0.0, 1.0, 0.0], speed, max_travel, margin=3.0, limit=8.0, skip_s=0.3, learn_s=0.5)
    target = np.concatenate([[0.5, 0.0, 0.1], TOOL_DOWN])
    p = target[:3].copy()
    probe.start(_obs(0.0, p, [0, 0, 0]), target)
    for k, f in enumerate(forces):
        cmd, done = probe.step(_obs(0.1 * k, p, [0.0, -f, 0.0]), target, 0.1)
        target = cmd.pose
        p = target[:3].copy()
        if done:
            return probe, k
    return probe, None


def test_a_probe_learns_the_sand_drag_and_feels_the_plate_beyond_it():
    drag = 4.5                                        # more than the margin: learned, not a contact
    forces = [drag + 0.05 * math.sin(k) for k in range(20)] + [drag + 1.0, drag + 4.0, drag + 9.0]
    probe, k = _run_probe(forces)
    assert probe.found and k == 21                    # 4 N above the learned drag, margin 3 N
    assert probe.contact_pose[1] == pytest.approx(21 * 0.05 * 0.1)


def test_a_probe_that_meets_nothing_reports_its_travel_exhausted():
    probe, k = _run_probe([3.0] * 60, max_travel=0.1)
    assert not probe.found and k is not None and k < 30


def test_while_learning_a_probe_takes_a_hard_push_for_contact():
    probe, k = _run_probe([0.5, 2.0, 9.0, 9.0])
    assert probe.found and k == 2


def _run_vertical_probe(forces, moments=None, rise=1.4, moment=None):
    """A SandProbe moving down against the given upward forces (and moments tau_x in S) per step."""
    probe = SandProbe([0.0, 0.0, -1.0], 0.02, 0.05, limit=10.0, rise=rise, moment=moment, moment_arm=0.16,
                      across=False)
    target = np.concatenate([[0.5, 0.0, 0.15], TOOL_DOWN])
    probe.start(_obs(0.0, target[:3], [0, 0, 0]), target)
    for k, f in enumerate(forces):
        obs = _obs(0.1 * k, target[:3], [0.0, 0.0, f])
        if moments is not None:
            obs.wrench[3] = moments[k]
        cmd, done = probe.step(obs, target, 0.1)
        target = cmd.pose
        if done:
            return probe, k
    return probe, None


def test_a_vertical_probe_ignores_the_growing_drag_and_feels_a_rigid_edge():
    drag = [0.3 * k for k in range(12)]               # the sand's drag grows with depth: 0.3 N a step
    probe, k = _run_vertical_probe(drag + [drag[-1] + 2.4])
    assert probe.found and k == 12
    probe, k = _run_vertical_probe([0.3 * k for k in range(40)])
    assert not probe.found                            # travel exhausted: 5 cm at 2 cm/s


def test_a_straddling_probe_feels_one_finger_on_the_edge_by_the_moment():
    forces = [0.2 * k for k in range(8)]
    moments = [0.0] * 7 + [0.06]                      # 2 N on one finger, 3 cm off the centre line
    probe, k = _run_vertical_probe(forces, moments, rise=2.0, moment=0.04)
    assert probe.found and k == 7
    probe, k = _run_vertical_probe(forces, [0.01] * 8, rise=2.0, moment=0.04)
    assert k is None                                  # symmetric drag: no contact yet


def test_plate_geometry_from_touches():
    task = get_task("retrieve_plate")
    plan = PlateSearchPlan(task, task.sample(0).params)
    # fingers swept along +y and met a face whose normal (towards the fingers) is -y
    g = plan.mid_plane_point(np.array([0.5, 0.1, 0.1]), np.array([0.0, -1.0]))
    assert g[1] == pytest.approx(0.1 + 0.012 + CFG.plate_thickness / 2)
    assert grasp_yaw_for_normal(np.array([0.0, 1.0])) == pytest.approx(0.0)
    assert grasp_yaw_for_normal(np.array([1.0, 0.0])) == pytest.approx(math.pi / 2)
    assert abs(grasp_yaw_for_normal(np.array([math.sin(0.3), -math.cos(0.3)]))) == pytest.approx(0.3)
    # the open fingers landed on the edge 3 cm along +S y: 5 N up at the pads' ends reads tau_x < 0
    z_c = 0.16
    f_S = np.array([0.0, 0.0, -5.0])
    tau = np.cross([0.0, 0.03, z_c], f_S)
    result = ProbeResult(True, np.zeros(7), np.concatenate([f_S, tau]), along=5.0, excess=5.0, t=0.0)
    offset = plan.edge_offset(result, yaw=0.0)
    np.testing.assert_allclose(offset, [0.0, 0.03], atol=1e-9)


# --- episodes -----------------------------------------------------------------------------------

def test_hybrid_demonstrator_finds_grasps_and_lifts_the_plate():
    r = run_episode("retrieve_plate", 2)
    s = r.summary
    assert s["success"] and s["failure"] == "none", s
    assert s["subtasks_completed"] == s["subtasks_total"] == 5
    assert s["details"]["plate_touched"] and s["details"]["longest_hold_s"] >= 1.0
    assert s["max_force_N"] < 0.5 * 60.0                # felt, never forced
    assert s["sim_time_s"] < get_task("retrieve_plate").time_limit_s


def test_position_only_demonstrator_misses_a_plate_away_from_the_nominal_place():
    r = run_episode("retrieve_plate", 1, policy="expert_position_only")
    assert not r.summary["success"]
    assert r.summary["failure"] in ("plate_not_found", "plate_not_lifted")
