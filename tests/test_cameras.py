"""Cameras: three RGB views rendered headless with VTK, sampled at the camera rate."""

import math

import numpy as np
import pytest

from fvla_drake.config import CameraConfig, StationConfig, default_cameras
from fvla_drake.harness import StationHarness
from fvla_drake.station import build_station
from fvla_drake.systems.cameras import camera_info, image_to_rgb, look_at


@pytest.fixture(scope="module")
def moving_station():
    h = StationHarness(build_station(StationConfig()))
    target = h.home_pose.copy()
    target[:3] += [0.0, 0.15, 0.2]
    h.command(target_pose=target)
    return h


def test_three_cameras_render_images_of_the_configured_size(moving_station):
    h = moving_station
    h.advance(0.05)
    assert h.station.camera_names == ("left", "right", "wrist")
    for name in h.station.camera_names:
        rgb = image_to_rgb(h.output(f"camera_{name}"))
        assert rgb.shape == (96, 96, 3) and rgb.dtype == np.uint8
        assert rgb.std() > 5.0, f"{name} image is flat"


def test_images_are_held_between_samples_and_change_at_the_next(moving_station):
    h = moving_station
    h.advance(0.12 - h.time)                      # inside the sample period that began at 0.1 s
    a = image_to_rgb(h.output("camera_left"))
    h.advance(0.07)                               # 0.19 s: the arm moved, the image is held
    b = image_to_rgb(h.output("camera_left"))
    h.advance(0.02)                               # 0.21 s: the 0.2 s sample has been taken
    c = image_to_rgb(h.output("camera_left"))
    np.testing.assert_array_equal(a, b)
    assert np.abs(c.astype(int) - a.astype(int)).sum() > 0


def test_renderer_is_behind_a_zero_order_hold_at_the_camera_rate():
    """Only the hold reads the sensor's colour port, so VTK renders once per camera sample."""
    station = build_station(StationConfig())
    diagram = station.diagram
    for name in station.camera_names:
        hold = diagram.GetSubsystemByName(f"camera_{name}_sampler")
        assert hold.period() == pytest.approx(0.1)
        sensor = diagram.GetSubsystemByName(f"camera_{name}")
        # connection_map: {(system, input port): (system, output port)}
        consumers = [dst for dst, src in diagram.connection_map().items() if src[0] is sensor]
        assert len(consumers) == 1 and consumers[0][0] is hold


def test_intrinsics_follow_the_field_of_view():
    cfg = CameraConfig(name="x", width=96, height=96, fov_y_deg=65.0)
    info = camera_info(cfg)
    assert info.focal_y() == pytest.approx(48 / math.tan(math.radians(32.5)))
    assert info.width() == 96 and info.height() == 96


def test_look_at_points_the_optical_axis_at_the_target():
    p, target = np.array([0.5, 0.7, 0.6]), np.array([0.5, 0.0, 0.05])
    X = look_at(p, target, np.array([0, 0, 1.0]))
    z = X.rotation().matrix()[:, 2]
    np.testing.assert_allclose(z, (target - p) / np.linalg.norm(target - p), atol=1e-12)
    y = X.rotation().matrix()[:, 1]
    assert y[2] < 0                               # image "down" points down in the world


@pytest.mark.parametrize("change,message", [
    (dict(parent="no_such_body"), "unknown parent body"),
    (dict(fov_y_deg=0.0), "fov_y_deg"),
    (dict(width=0), "resolution"),
])
def test_bad_camera_config_is_rejected_when_built(change, message):
    cams = default_cameras()
    for k, v in change.items():
        setattr(cams[2], k, v)
    with pytest.raises(ValueError, match=message):
        build_station(StationConfig(cameras=cams))


def test_duplicate_camera_names_are_rejected():
    cams = default_cameras()
    cams[1].name = "left"
    with pytest.raises(ValueError, match="unique"):
        build_station(StationConfig(cameras=cams))


# --- benchmark v2's cameras and the record a dataset and a checkpoint keep of them ----------

def test_every_task_has_its_own_framing_at_the_dataset_resolution():
    from fvla_drake.config import task_cameras, v1_cameras
    from fvla_drake.tasks import TASK_NAMES
    v1 = v1_cameras()
    for task in TASK_NAMES:
        cams = task_cameras(task)
        assert [c.name for c in cams] == [c.name for c in v1]
        assert {(c.width, c.height) for c in cams} == {(96, 96)}
        assert cams[0] != v1[0] and cams[1] != v1[1], task
    with pytest.raises(ValueError, match="no camera framing for task"):
        task_cameras("no_such_task")


def test_the_camera_record_round_trips_through_json():
    import json

    from fvla_drake.config import camera_record, cameras_from_dicts, task_cameras
    record = json.loads(json.dumps(camera_record()))
    assert cameras_from_dicts(record["assemble_gears"], "test") == task_cameras("assemble_gears")
    with pytest.raises(ValueError, match="a camera record must be"):
        cameras_from_dicts([{"name": "left", "zoom": 2}], "test")


def test_a_loaded_policy_runs_with_the_cameras_it_was_trained_with(tmp_path):
    import types

    from fvla_drake.config import camera_record, task_cameras, v1_cameras
    from fvla_drake.policy_runtime import LoadedPolicy

    def loaded(record):
        return LoadedPolicy(name="x", path=tmp_path, policy=types.SimpleNamespace(config=types.SimpleNamespace(cameras=record)))

    assert loaded(None).cameras("press_bottle") == v1_cameras()            # a v1 checkpoint
    assert loaded(camera_record()).cameras("press_bottle") == task_cameras("press_bottle")
    with pytest.raises(ValueError, match="has no task 'press_bottle'"):
        loaded({"clean_vase": camera_record()["clean_vase"]}).cameras("press_bottle")


def test_the_cameras_render_from_their_own_scene_graph():
    """The plant's SceneGraph has no renderer (its poses move at every physics step); the
    cameras' SceneGraph is posed only through RenderPoses."""
    from fvla_drake.systems.cameras import RENDER_SCENE_GRAPH, RENDERER_NAME
    station = build_station(StationConfig())
    assert not station.scene_graph.HasRenderer(RENDERER_NAME)
    render = station.diagram.GetSubsystemByName(RENDER_SCENE_GRAPH)
    assert render.HasRenderer(RENDERER_NAME)
    for name in station.camera_names:
        sensor = station.diagram.GetSubsystemByName(f"camera_{name}")
        src = station.diagram.connection_map()[(sensor, sensor.query_object_input_port().get_index())]
        assert src[0] is render
