"""SandDrag: the sand's resistance, alone, on a free box in a tiny diagram (no robot)."""

import dataclasses

import numpy as np
import pytest
from pydrake.math import RigidTransform, RollPitchYaw
from pydrake.multibody.math import SpatialVelocity
from pydrake.multibody.plant import AddMultibodyPlant, MultibodyPlantConfig
from pydrake.multibody.tree import SpatialInertia
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder

from fvla_drake.systems.sand_drag import SandBed, SandBody, SandDrag

SIZE = (0.10, 0.02, 0.06)          # m: a plate-like box, 10 x 2 x 6 cm
MASS = 0.3
SURFACE = 0.10
BED = SandBed(surface_z=SURFACE, footprint=(-0.3, 0.3, -0.3, 0.3), resistivity=1.0e5,
              yield_displacement=0.002, damping_time=0.004, bearing_factor=1.0)
BODY = SandBody("box", SIZE, grid=(3, 1, 3))


def build(bed: SandBed = BED, gravity: bool = False):
    builder = DiagramBuilder()
    plant, _ = AddMultibodyPlant(MultibodyPlantConfig(time_step=1e-3), builder)
    box = plant.AddRigidBody("box", SpatialInertia.SolidBoxWithMass(MASS, *SIZE))
    if not gravity:
        plant.mutable_gravity_field().set_gravity_vector([0.0, 0.0, 0.0])
    plant.Finalize()
    sand = builder.AddSystem(SandDrag(plant, [BODY], bed))
    builder.Connect(plant.get_state_output_port(), sand.GetInputPort("plant_state"))
    builder.Connect(sand.GetOutputPort("applied_spatial_force"), plant.get_applied_spatial_force_input_port())
    diagram = builder.Build()
    return diagram, plant, box, sand


def kinematics(p, rpy=(0.0, 0.0, 0.0), v=(0.0, 0.0, 0.0), w=(0.0, 0.0, 0.0)):
    X = RigidTransform(RollPitchYaw(*rpy), list(p)).GetAsMatrix34()[None]
    V = np.concatenate([w, v])[None].astype(float)
    return X, V


STEPS, DT = 100, 1e-3
"""Kinematic slides: 100 steps of 1 ms, 4 mm at 4 cm/s, twice the yield displacement."""


def sliding_force(sand: SandDrag, center_z: float, velocity, steps: int = STEPS, dt: float = DT):
    """Wrench on the box moved kinematically at a constant velocity from rest (anchors carried
    over from step to step, as the system's state does), and its deepest point's depth."""
    p = np.array([0.0, 0.0, center_z])
    X, V = kinematics(p, v=velocity)
    wrench, anchors, _ = sand.compute(X, V, np.tile(p, (9, 1)) + sand._p_BQ)   # start unloaded
    for _ in range(steps):
        p = p + np.asarray(velocity) * dt
        X, V = kinematics(p, v=velocity)
        wrench, anchors, depth = sand.compute(X, V, anchors)
    return wrench[0], depth[0]


@pytest.fixture(scope="module")
def system():
    return build()


def test_no_force_above_the_surface(system):
    _, _, _, sand = system
    f, depth = sliding_force(sand, SURFACE + SIZE[2] / 2 + 0.01, [0.05, 0.0, -0.02])
    assert depth == 0.0
    np.testing.assert_array_equal(f, np.zeros(6))


def test_no_force_outside_the_footprint(system):
    _, _, _, sand = system
    p = np.array([0.5, 0.0, 0.0])                               # below the surface, beside the bed
    X, V = kinematics(p, v=[0.05, 0.0, 0.0])
    wrench, _, depth = sand.compute(X, V, np.tile(p, (9, 1)) + sand._p_BQ)
    assert depth[0] == 0.0 and not wrench.any()


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_steady_drag_opposes_the_motion_with_the_documented_yield_force(system, axis):
    """Sliding steadily below the surface: the force opposes the velocity, and equals
    zeta * sum(depth_i * a_axis / n) (the flowing yield force) plus the damping term."""
    _, _, _, sand = system
    center_z = SURFACE - 0.05
    speed = 0.04
    v = np.zeros(3)
    v[axis] = speed
    f, depth = sliding_force(sand, center_z, v)
    force = f[3:]
    assert depth > 0
    assert force[axis] < 0                                     # opposes the motion
    others = [k for k in range(3) if k != axis]
    assert np.allclose(force[others], 0.0, atol=1e-9)
    # points at depth = surface - z_Q (the body moved by speed * steps * dt along `axis`)
    p_BQ = sand._p_BQ.copy()
    z = center_z + p_BQ[:, 2] + v[2] * STEPS * DT
    d = np.maximum(SURFACE - z, 0.0)
    yield_force = sand.yield_force(0, d)[axis]
    assert yield_force == pytest.approx(BED.resistivity * d.mean() * BODY.areas()[axis], rel=1e-9)
    damping = yield_force / BED.yield_displacement * BED.damping_time * speed
    assert -force[axis] == pytest.approx(yield_force + damping, rel=1e-6)


def test_drag_scales_with_depth_and_resistivity(system):
    _, _, _, sand = system
    shallow, _ = sliding_force(sand, SURFACE - 0.04, [0.04, 0.0, 0.0])
    deep, _ = sliding_force(sand, SURFACE - 0.08, [0.04, 0.0, 0.0])
    # fully submerged: the mean point depth doubles from 4 to 8 cm
    assert deep[3] / shallow[3] == pytest.approx(2.0, rel=1e-6)
    _, _, _, dense = build(dataclasses.replace(BED, resistivity=2 * BED.resistivity))
    denser, _ = sliding_force(dense, SURFACE - 0.04, [0.04, 0.0, 0.0])
    assert denser[3] / shallow[3] == pytest.approx(2.0, rel=1e-6)


def test_partly_submerged_body_feels_only_its_submerged_points(system):
    _, _, _, sand = system
    full, _ = sliding_force(sand, SURFACE - SIZE[2], [0.04, 0.0, 0.0])
    half, _ = sliding_force(sand, SURFACE, [0.04, 0.0, 0.0])          # the lower half below
    assert 0 < -half[3] < -full[3]


def test_at_rest_the_sand_holds_elastically_below_the_yield(system):
    """A small push below the yield displacement meets a spring force, no flow: the anchors
    stay, so the body is pulled back."""
    _, _, _, sand = system
    p = np.array([0.0, 0.0, SURFACE - 0.05])
    X, V = kinematics(p)
    anchors0 = np.tile(p, (9, 1)) + sand._p_BQ
    X1, V1 = kinematics(p + [0.0, 0.001, 0.0])                         # 1 mm, half the yield range
    wrench, anchors, _ = sand.compute(X1, V1, anchors0)
    np.testing.assert_allclose(anchors, anchors0, atol=1e-12)
    k = sand.yield_force(0, SURFACE - (p[2] + sand._p_BQ[:, 2]))[1] / BED.yield_displacement
    assert wrench[0, 4] == pytest.approx(-k * 0.001, rel=1e-6)


def test_buried_box_released_at_speed_is_stopped_in_the_sand_and_free_above():
    """In a simulation: the same initial velocity dies out below the surface and is kept above."""
    diagram, plant, box, sand = build()
    for z, stopped in ((SURFACE - 0.05, True), (SURFACE + 0.10, False)):
        sim = Simulator(diagram)
        ctx = sim.get_mutable_context()
        pc = plant.GetMyMutableContextFromRoot(ctx)
        plant.SetFreeBodyPose(pc, box, RigidTransform([0.0, 0.0, z]))
        plant.SetFreeBodySpatialVelocity(pc, box, SpatialVelocity(np.zeros(3), np.array([0.3, 0.0, 0.0])))
        sim.Initialize()
        sim.AdvanceTo(0.3)
        v = plant.EvalBodySpatialVelocityInWorld(pc, box).translational()
        x = plant.EvalBodyPoseInWorld(pc, box).translation()[0]
        drag = sand.GetOutputPort("drag").Eval(sand.GetMyContextFromRoot(ctx))
        if stopped:
            assert np.linalg.norm(v) < 1e-3 and x < 0.05
        else:
            assert v[0] == pytest.approx(0.3, abs=1e-9) and x == pytest.approx(0.09, abs=1e-3)
            assert not drag.any()


def test_the_sand_bears_more_than_it_drags_and_lets_go_upwards_easily():
    """With a bearing factor beta, a body driven down meets beta times the resistance of one
    driven up (its vertical body axis is W's z); sideways it is unchanged."""
    _, _, _, sand = build(dataclasses.replace(BED, bearing_factor=3.0))
    _, _, _, plain = build()
    down, _ = sliding_force(sand, SURFACE - 0.05, [0.0, 0.0, -0.04])
    up, _ = sliding_force(sand, SURFACE - 0.05, [0.0, 0.0, 0.04])
    side, _ = sliding_force(sand, SURFACE - 0.05, [0.04, 0.0, 0.0])
    plain_down, _ = sliding_force(plain, SURFACE - 0.05, [0.0, 0.0, -0.04])
    plain_side, _ = sliding_force(plain, SURFACE - 0.05, [0.04, 0.0, 0.0])
    assert down[5] > 0 > up[5]
    assert down[5] == pytest.approx(3.0 * plain_down[5], rel=1e-6)
    assert side[3] == pytest.approx(plain_side[3], rel=1e-9)
    # beyond beta, the two differ by their mean depths: each slid 4 mm, one down, one up
    travel = 0.04 * STEPS * DT
    assert down[5] / -up[5] == pytest.approx(3.0 * (0.05 + travel) / (0.05 - travel), rel=1e-6)


def test_buried_box_under_gravity_is_held_in_place():
    diagram, plant, box, sand = build(gravity=True)
    sim = Simulator(diagram)
    ctx = sim.get_mutable_context()
    pc = plant.GetMyMutableContextFromRoot(ctx)
    plant.SetFreeBodyPose(pc, box, RigidTransform([0.0, 0.0, SURFACE - 0.06]))
    sim.Initialize()
    sim.AdvanceTo(1.0)
    z = plant.EvalBodyPoseInWorld(pc, box).translation()[2]
    assert abs(z - (SURFACE - 0.06)) < BED.yield_displacement          # sags elastically, does not sink
    assert sand.max_stiffness_ratio(0.1) < 1.0                        # explicit update stable


def test_rejects_bad_configuration():
    builder = DiagramBuilder()
    plant, _ = AddMultibodyPlant(MultibodyPlantConfig(time_step=1e-3), builder)
    plant.AddRigidBody("box", SpatialInertia.SolidBoxWithMass(MASS, *SIZE))
    plant.Finalize()
    with pytest.raises(ValueError, match=r"at least one body"):
        SandDrag(plant, [], BED)
    with pytest.raises(ValueError, match=r"size must be 3 positive extents"):
        SandDrag(plant, [SandBody("box", (0.1, 0.0, 0.1))], BED)
    with pytest.raises(ValueError, match=r"footprint must be \(x_min < x_max"):
        SandDrag(plant, [BODY], dataclasses.replace(BED, footprint=(0.3, -0.3, -0.3, 0.3)))
    with pytest.raises(ValueError, match=r"resistivity must be positive"):
        SandDrag(plant, [BODY], dataclasses.replace(BED, resistivity=-1.0))
    with pytest.raises(ValueError, match=r"bearing_factor must be >= 1"):
        SandDrag(plant, [BODY], dataclasses.replace(BED, bearing_factor=0.5))
