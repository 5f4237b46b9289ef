"""GripperDriver and the finger drives: position tracking and the grip-force limit."""

import numpy as np
import pytest
from pydrake.geometry import Box
from pydrake.math import RigidTransform
from pydrake.multibody.plant import CoulombFriction

from fvla_drake.assets import make_rizon4s_urdf as gen
from fvla_drake.config import GRIPPER_MAX_OPENING_M, GripperConfig, StationConfig
from fvla_drake.harness import StationHarness
from fvla_drake.station import build_station
from fvla_drake.systems.gripper import GripperDriver


def test_opening_tracks_the_command_at_the_rated_speed():
    h = StationHarness(build_station(StationConfig(cameras=[], initial_gripper_opening=0.08)))
    h.command(gripper_command=[0.02])
    h.advance(0.2)
    assert h.output("gripper_opening")[0] > 0.045          # still closing: 0.136 m/s in all
    h.advance(1.0)
    assert h.output("gripper_opening")[0] == pytest.approx(0.02, abs=1e-3)
    h.command(gripper_command=[0.5])                       # beyond the stroke: clipped to it
    h.advance(1.5)
    assert h.output("gripper_opening")[0] == pytest.approx(GRIPPER_MAX_OPENING_M, abs=1e-3)


@pytest.mark.parametrize("limit", [45.0, 100.0])
def test_grip_force_saturates_at_the_configured_limit(limit):
    """Close on a 5 cm block welded at the TCP: each pad pushes with the limit, no more."""
    def add_block(plant, parser):
        X_WB = RigidTransform([0.687, -0.11, 0.059])      # the TCP at the home pose
        plant.RegisterCollisionGeometry(plant.world_body(), X_WB, Box(0.03, 0.05, 0.03), "block",
                                        CoulombFriction(0.5, 0.5))

    station = build_station(StationConfig(cameras=[], initial_gripper_opening=0.07,
                                          gripper=GripperConfig(grip_force_N=limit)), add_objects=add_block)
    h = StationHarness(station)
    h.command(gripper_command=[0.0])
    h.advance(1.5)
    plant = station.plant
    results = plant.get_contact_results_output_port().Eval(plant.GetMyContextFromRoot(h.context))
    normal = {}
    for i in range(results.num_point_pair_contacts()):
        info = results.point_pair_contact_info(i)
        names = {plant.get_body(info.bodyA_index()).name(), plant.get_body(info.bodyB_index()).name()}
        finger = next((n for n in names if n.endswith("finger")), None)
        if finger:
            normal[finger] = normal.get(finger, 0.0) + abs(info.contact_force()[1])
    assert set(normal) == {"left_finger", "right_finger"}
    for finger, f in normal.items():
        assert f == pytest.approx(limit, rel=0.05), finger
    # The pads touch through their rubber studs, which give a little under the grip force.
    opening = h.output("gripper_opening")[0]
    assert 0.05 < opening < 0.05 + 2 * gen.STUD_PROTRUSION
    assert 0.05 + 2 * gen.STUD_PROTRUSION - opening < 2 * limit / gen.PAD_STIFFNESS


@pytest.mark.parametrize("field,value", [("grip_force_N", 200.0), ("grip_force_N", 10.0), ("kp", -1.0),
                                         ("max_speed", float("nan"))])
def test_bad_gripper_config_is_rejected(field, value):
    with pytest.raises(ValueError, match=field):
        GripperDriver(GripperConfig(**{field: value}))
