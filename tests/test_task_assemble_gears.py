"""assemble_gears: geometry of the keyed fit, the success check, one demonstrator episode."""

import math

import numpy as np
import pytest
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.systems.analysis import Simulator

from fvla_drake.config import StationConfig
from fvla_drake.station import build_station
from fvla_drake.tasks import get_task
from fvla_drake.tasks.runner import run_episode


@pytest.fixture(scope="module")
def built():
    task = get_task("assemble_gears")
    inst = task.sample(3)
    station = build_station(StationConfig(cameras=[]), add_objects=lambda p, pr: task.add_objects(p, pr, inst),
                            add_systems=lambda b, parts: task.add_systems(b, parts, inst))
    return task, inst, station


def _penetrations(built, yaw, z):
    task, inst, station = built
    ctx = station.diagram.CreateDefaultContext()
    plant = station.plant
    sx, sy = inst.params["shaft_xy"]
    plant.SetFreeBodyPose(plant.GetMyContextFromRoot(ctx), plant.GetBodyByName("gear"),
                          RigidTransform(RotationMatrix.MakeZRotation(yaw), [sx, sy, z]))
    q = station.scene_graph.get_query_output_port().Eval(station.scene_graph.GetMyContextFromRoot(ctx))
    names = [(q.inspector().GetName(p.id_A), q.inspector().GetName(p.id_B)) for p in q.ComputePointPairPenetration()]
    return [n for n in names if any("gear::" in s for s in n) and any(s.startswith("shaft") for s in n)]


def test_the_slot_admits_the_key_only_when_turned_into_line(built):
    task, inst, _ = built
    key = inst.params["key_angle"]
    mid_key = inst.extras["shaft_tip_z"] - task.cfg.key_start_below_tip - 0.01   # gear around the key
    assert _penetrations(built, key, mid_key) == []
    assert _penetrations(built, key + math.radians(2.0), mid_key) == []         # inside the tolerance
    assert _penetrations(built, key + math.radians(10.0), mid_key) != []         # blocked
    # Above the key, the bore turns freely on the shaft's tip (0.5 mm radial clearance).
    above_key = inst.extras["shaft_tip_z"] - task.cfg.key_start_below_tip + task.cfg.gear_thickness / 2 + 0.0005
    assert _penetrations(built, key + math.radians(45.0), above_key) == []


def _judge(built, gear_xyz, opening, fault=0.0, duration=1.0):
    task, inst, station = built
    monitor = task.make_monitor(station, inst)
    ctx = monitor.CreateDefaultContext()
    poses = [RigidTransform() for _ in range(station.plant.num_bodies())]
    poses[int(station.plant.GetBodyByName("gear").index())] = RigidTransform(gear_xyz)
    monitor.GetInputPort("body_poses").FixValue(ctx, poses)
    monitor.GetInputPort("gripper_opening").FixValue(ctx, [opening])
    monitor.GetInputPort("controller_fault").FixValue(ctx, [fault])
    sim = Simulator(monitor, ctx)
    sim.AdvanceTo(duration)
    return monitor.outcome(sim.get_context(), timed_out=True)


def test_seated_and_released_is_success(built):
    _, inst, _ = built
    sx, sy = inst.params["shaft_xy"]
    assert _judge(built, [sx + 0.001, sy, inst.extras["seated_z"] + 0.0005], 0.078).success


@pytest.mark.parametrize("case,failure", [("on_the_key", "not_seated"), ("off_axis", "not_seated"),
                                          ("still_held", "not_seated"), ("fault", "overload"),
                                          ("never_picked_up", "gear_not_lifted")])
def test_failures(built, case, failure):
    _, inst, _ = built
    sx, sy = inst.params["shaft_xy"]
    z = inst.extras["seated_z"]
    xyz, opening, fault = [sx, sy, z], 0.078, 0.0
    if case == "on_the_key":
        xyz[2] = z + 0.03
    elif case == "off_axis":
        xyz[0] += 0.004
    elif case == "still_held":
        opening = 0.057
    elif case == "never_picked_up":            # where it was drawn, lying on the table
        xyz = [*inst.params["gear_xy"], get_task("assemble_gears").cfg.gear_thickness / 2]
    else:
        fault = 1.0
    out = _judge(built, xyz, opening, fault)
    assert not out.success and out.failure == failure


def test_key_angle_is_hidden_and_seeded():
    task = get_task("assemble_gears")
    angles = np.degrees([task.sample(s).params["key_angle"] for s in range(100)])
    lo, hi = task.cfg.key_angle_range_deg
    assert angles.min() >= lo and angles.max() <= hi and angles.max() - angles.min() > 120


def test_demonstrator_assembles_the_gear():
    r = run_episode("assemble_gears", 1)
    assert r.summary["success"], r.summary
    assert r.summary["details"]["depth_error_mm"] <= 1.0 and r.summary["details"]["axis_error_mm"] <= 2.5
