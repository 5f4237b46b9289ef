"""DirtMarkers alone, in a tiny diagram: a board, a sponge-like wiper resting on it, a camera.

The wiper is a free box whose weight is its pressing force (m g), so the force window is tested
exactly: too light and too heavy wipers leave the markers, a wiper inside the window removes the
ones under it, and only those; removed markers vanish from the camera image and from SceneGraph's
poses (moved far below the table).
"""

import math

import numpy as np
import pytest
from pydrake.geometry import Box, Sphere
from pydrake.math import RigidTransform, RollPitchYaw
from pydrake.multibody.plant import AddMultibodyPlant, CoulombFriction, MultibodyPlantConfig
from pydrake.multibody.math import SpatialVelocity
from pydrake.multibody.tree import SpatialInertia, UnitInertia
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder

from fvla_drake.config import CameraConfig
from fvla_drake.systems.cameras import add_rgb_cameras, image_to_rgb
from fvla_drake.systems.dirt_markers import DirtMarkerConfig, DirtMarkers

BOARD_TOP = 0.05
WIPER_HALF = (0.035, 0.0225, 0.02)     # half-extents of the wiper box, m
SPHERE_R = 0.005
CFG = DirtMarkerConfig(force_window_N=(6.0, 20.0))
# Markers: four under the wiper's face (resting at the origin), two well outside it.
P_WM = np.array([[0.02, 0.01, BOARD_TOP], [-0.02, -0.01, BOARD_TOP], [0.02, -0.015, BOARD_TOP],
                 [-0.025, 0.015, BOARD_TOP], [0.12, 0.0, BOARD_TOP], [-0.10, 0.06, BOARD_TOP]])
UNDER = np.array([True, True, True, True, False, False])


def _world(mass: float, camera: bool = False):
    builder = DiagramBuilder()
    plant, scene_graph = AddMultibodyPlant(MultibodyPlantConfig(
        time_step=1e-3, contact_model="point", discrete_contact_approximation="lagged"), builder)
    world = plant.world_body()
    X_board = RigidTransform([0.0, 0.0, BOARD_TOP - 0.01])
    plant.RegisterCollisionGeometry(world, X_board, Box(0.4, 0.3, 0.02), "board", CoulombFriction(0.6, 0.5))
    plant.RegisterVisualGeometry(world, X_board, Box(0.4, 0.3, 0.02), "board_visual", [0.95, 0.95, 0.92, 1.0])
    hx, hy, hz = WIPER_HALF
    wiper = plant.AddRigidBody("wiper", SpatialInertia(mass, np.zeros(3), UnitInertia.SolidBox(2 * hx, 2 * hy, 2 * hz)))
    plant.RegisterVisualGeometry(wiper, RigidTransform(), Box(2 * hx, 2 * hy, 2 * hz), "wiper_visual", [0.9, 0.8, 0.1, 1.0])
    for i, x in enumerate(np.linspace(-hx + SPHERE_R, hx - SPHERE_R, 4)):
        for j, y in enumerate(np.linspace(-hy + SPHERE_R, hy - SPHERE_R, 3)):
            plant.RegisterCollisionGeometry(wiper, RigidTransform([x, y, -hz + SPHERE_R]), Sphere(SPHERE_R),
                                            f"wiper_{i}{j}", CoulombFriction(0.6, 0.5))
    plant.Finalize()
    X_PF = RigidTransform(RollPitchYaw(math.pi, 0.0, 0.0), [0.0, 0.0, -hz])   # face z points down
    markers = builder.AddSystem(DirtMarkers(plant, scene_graph, world, P_WM, np.tile([0.0, 0.0, 1.0], (len(P_WM), 1)),
                                            wiper, X_PF, (hx, hy), CFG))
    markers.connect(builder, plant, scene_graph)
    cam_port = None
    if camera:
        cams = add_rgb_cameras(builder, scene_graph, plant, [CameraConfig(
            name="top", width=96, height=96, fov_y_deg=50.0, X_PC_xyz=(0.0, -0.05, 0.45), look_at=(0.0, 0.0, BOARD_TOP),
            up=(0.0, 1.0, 0.0), rate_hz=10.0)])
        cam_port = builder.ExportOutput(cams["top"], "camera")
    diagram = builder.Build()
    sim = Simulator(diagram)
    ctx = sim.get_mutable_context()
    plant_ctx = plant.GetMyMutableContextFromRoot(ctx)
    plant.SetFreeBodyPose(plant_ctx, wiper, RigidTransform([0.0, 0.0, BOARD_TOP + hz + 1e-4]))
    return sim, diagram, plant, scene_graph, markers, cam_port


def _dirt_pixels(rgb: np.ndarray) -> int:
    target = np.array(CFG.rgba[:3]) * 255
    return int(np.sum(np.linalg.norm(rgb.astype(float) - target, axis=2) < 40))


def test_markers_are_a_scene_graph_source_with_illustration_and_perception_roles():
    sim, diagram, plant, scene_graph, markers, _ = _world(1.0)
    inspector = scene_graph.model_inspector()
    assert inspector.SourceIsRegistered(markers.source_id)
    assert inspector.NumFramesForSource(markers.source_id) == len(P_WM) == markers.num_markers
    for gid in markers.geometry_ids:
        assert inspector.GetIllustrationProperties(gid) is not None
        props = inspector.GetPerceptionProperties(gid)
        assert props is not None and int(props.GetProperty("label", "id")) == CFG.render_label
        assert inspector.GetProximityProperties(gid) is None          # they never touch anything
    # The pose port places each patch on the surface, its axis along the normal.
    poses = markers.GetOutputPort("geometry_pose").Eval(markers.GetMyContextFromRoot(sim.get_context()))
    for i, fid in enumerate(markers.frame_ids):
        X = poses.value(fid)
        np.testing.assert_allclose(X.translation(), P_WM[i] + [0, 0, CFG.lift_m + i * CFG.lift_step_m], atol=1e-12)
        np.testing.assert_allclose(X.rotation().matrix()[:, 2], [0, 0, 1], atol=1e-12)


@pytest.mark.parametrize("mass,expect_wiped", [
    (0.25, False),     # 2.5 N: a touch, below the window
    (1.2, True),       # 11.8 N: inside
    (2.8, False),      # 27.5 N: too hard
])
def test_only_markers_under_the_wiper_are_wiped_and_only_inside_the_force_window(mass, expect_wiped):
    sim, diagram, plant, scene_graph, markers, _ = _world(mass)
    sim.AdvanceTo(0.3)
    ctx = markers.GetMyContextFromRoot(sim.get_context())
    force = float(markers.GetOutputPort("wipe_force").Eval(ctx)[0])
    assert force == pytest.approx(mass * 9.81, rel=0.03)
    wiped = markers.wiped(ctx)
    np.testing.assert_array_equal(wiped, UNDER if expect_wiped else np.zeros(len(P_WM), bool))
    np.testing.assert_array_equal(markers.GetOutputPort("wiped").Eval(ctx) > 0.5, wiped)
    assert markers.wiped_fraction(ctx) == pytest.approx(wiped.mean())


def test_wiped_markers_vanish_from_the_camera_and_the_scene_graph_poses():
    sim, diagram, plant, scene_graph, markers, _ = _world(1.2, camera=True)
    cam = diagram.GetOutputPort("camera")
    wiper = plant.GetBodyByName("wiper")
    plant_ctx = plant.GetMyMutableContextFromRoot(sim.get_mutable_context())
    rest = plant.GetFreeBodyPose(plant_ctx, wiper)
    away = RigidTransform([0.0, 0.0, 2.0])                   # above (behind) the camera
    plant.SetFreeBodyPose(plant_ctx, wiper, away)
    sim.AdvanceTo(0.001)                                     # the camera's t = 0 sample
    before = _dirt_pixels(image_to_rgb(cam.Eval(sim.get_context())))
    plant.SetFreeBodyPose(plant_ctx, wiper, rest)
    sim.AdvanceTo(0.25)                                      # wiped at the first 50 Hz samples
    ctx = markers.GetMyContextFromRoot(sim.get_context())
    np.testing.assert_array_equal(markers.wiped(ctx), UNDER)
    poses = markers.GetOutputPort("geometry_pose").Eval(ctx)
    for i, fid in enumerate(markers.frame_ids):
        z = poses.value(fid).translation()[2]
        assert (z < -5.0) if UNDER[i] else z == pytest.approx(BOARD_TOP + CFG.lift_m + i * CFG.lift_step_m)
    plant.SetFreeBodyPose(plant_ctx, wiper, away)
    plant.SetFreeBodySpatialVelocity(plant_ctx, wiper, SpatialVelocity(np.zeros(6)))
    sim.AdvanceTo(0.31)                                      # camera sample at 0.3 s
    after = _dirt_pixels(image_to_rgb(cam.Eval(sim.get_context())))
    markers.set_wiped(markers.GetMyMutableContextFromRoot(sim.get_mutable_context()), np.zeros(len(P_WM)))
    sim.AdvanceTo(0.41)
    restored = _dirt_pixels(image_to_rgb(cam.Eval(sim.get_context())))
    # Each patch covers a few pixels at 96 x 96: the wiped ones are gone, the others remain.
    assert before >= 2 * len(P_WM)
    assert 2 * (~UNDER).sum() <= after <= before - 2 * UNDER.sum()
    assert restored == pytest.approx(before, abs=1)


def test_bad_marker_arguments_are_rejected():
    builder = DiagramBuilder()
    plant, scene_graph = AddMultibodyPlant(MultibodyPlantConfig(time_step=1e-3), builder)
    body = plant.AddRigidBody("b", SpatialInertia(1.0, np.zeros(3), UnitInertia.SolidSphere(0.1)))
    plant.Finalize()
    with pytest.raises(ValueError, match="N x 3"):
        DirtMarkers(plant, scene_graph, plant.world_body(), np.zeros((3, 2)), np.zeros((3, 2)), body,
                    RigidTransform(), (0.01, 0.01))
    with pytest.raises(ValueError, match="force_window_N"):
        DirtMarkers(plant, scene_graph, plant.world_body(), np.zeros((1, 3)), [[0, 0, 1.0]], body,
                    RigidTransform(), (0.01, 0.01), DirtMarkerConfig(force_window_N=(5.0, 5.0)))
