"""The station builder: stable exported ports, build-time errors, HTML replays, the demo CLI,
the station scenario as typed YAML."""

import base64
import dataclasses
import json
import os
import re

import numpy as np
import pytest

from fvla_drake.config import (CameraConfig, ConfigError, ControllerConfig, PlantConfig, StationConfig,
                               dump_station_config, load_station_config)
from fvla_drake.harness import StationHarness
from fvla_drake.replay import Recorder
from fvla_drake.scenarios import station_demo
from fvla_drake.station import INPUTS, OUTPUTS_FIXED, Station, StationParts, build_station


def test_ports_are_exported_under_stable_names():
    station = build_station(StationConfig())
    d = station.diagram
    assert [d.get_input_port(i).get_name() for i in range(d.num_input_ports())] == list(INPUTS)
    outputs = station.output_names()
    assert outputs[:len(OUTPUTS_FIXED)] == list(OUTPUTS_FIXED)
    assert outputs[len(OUTPUTS_FIXED):] == ["camera_left", "camera_right", "camera_wrist"]
    sizes = {name: d.GetOutputPort(name).size() for name in
             ("robot_state", "ee_pose", "wrench", "contact_wrench", "gripper_opening", "controller_fault")}
    assert sizes == {"robot_state": 14, "ee_pose": 7, "wrench": 6, "contact_wrench": 6,
                     "gripper_opening": 1, "controller_fault": 1}


def test_the_robot_holds_its_initial_pose_with_no_command_change():
    h = StationHarness(build_station(StationConfig(cameras=[])))
    h.advance(1.0)
    assert np.linalg.norm(h.output("ee_pose")[:3] - h.home_pose[:3]) < 1e-3
    assert h.output("ee_pose")[3:] @ h.home_pose[3:] == pytest.approx(1.0, abs=1e-6)


@pytest.mark.parametrize("config,message", [
    (StationConfig(cameras=[], initial_q=(0.0,) * 6), "initial_q"),
    (StationConfig(cameras=[], initial_q=(0.0, float("nan"), 0, 0, 0, 0, 0)), "initial_q"),
    (StationConfig(cameras=[], plant=PlantConfig(contact_model="jelly")), "contact_model"),
    (StationConfig(cameras=[], plant=PlantConfig(time_step=-1e-3)), "time_step"),
])
def test_bad_station_config_is_a_value_error_at_build_time(config, message):
    with pytest.raises(ValueError, match=message):
        build_station(config)


def test_a_wrong_sized_command_is_rejected_when_connected():
    h = StationHarness(build_station(StationConfig(cameras=[])))
    with pytest.raises(ValueError, match="target_pose must have 7 values, got 6"):
        h.command(target_pose=np.zeros(6))


def _animation_paths(html: str) -> bytes:
    blobs = re.findall(r"data:application/octet-binary;base64,([A-Za-z0-9+/=]+)", html)
    return b"".join(base64.b64decode(b) for b in blobs)


def test_replay_is_a_self_contained_html_with_the_robot_and_contact_arrows(tmp_path):
    station = build_station(StationConfig(cameras=[], meshcat=True, initial_gripper_opening=0.0))
    h = StationHarness(station)
    rec = Recorder(station.meshcat, station.visualizer)
    rec.start()
    down = h.home_pose.copy()
    down[2] = 0.02
    h.move_to(down, 0.4)
    h.command(target_wrench=[0, 0, -8.0, 0, 0, 0])
    h.advance(1.0)
    path = rec.write_html(tmp_path / "replay.html")
    html = path.read_text()
    assert html.startswith("<!DOCTYPE html>")
    assert "http://" not in re.sub(r"http://www\.w3\.org[^\"']*", "", html).split("<script")[0]
    payload = _animation_paths(html)
    assert b"set_animation" in payload
    assert b"rizon4s_ag95" in payload
    assert b"/drake/contact_forces" in payload
    umask = os.umask(0)
    os.umask(umask)
    assert path.stat().st_mode & 0o777 == 0o666 & ~umask        # shareable like any new file


def test_station_demo_presses_and_prints_its_figures(capsys):
    assert station_demo.main(["--no-html", "--hold", "1.5"]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["fault"] == 0
    assert summary["mean_force_N"] == pytest.approx(10.0, abs=0.3)
    assert summary["peak_force_N"] < 20.0


def test_station_demo_rejects_a_force_beyond_the_overload_limit():
    with pytest.raises(SystemExit) as e:
        station_demo.main(["--force", "90", "--no-html"])
    assert e.value.code == 2


def test_station_config_defaults_are_set_by_their_fields():
    """Every field has a real default (no None filled in later), and no two configs share one."""
    for f in dataclasses.fields(StationConfig):
        default = f.default_factory() if f.default_factory is not dataclasses.MISSING else f.default
        assert default is not None and default is not dataclasses.MISSING, f.name
    a, b = StationConfig(), StationConfig()
    assert a.controller is not b.controller and a.cameras is not b.cameras
    assert [c.name for c in a.cameras] == ["left", "right", "wrist"]


def test_station_config_defaults_round_trip_through_yaml(tmp_path):
    text = dump_station_config(StationConfig())
    assert load_station_config(data=text) == StationConfig()
    path = tmp_path / "station.yaml"
    path.write_text(text)
    loaded = load_station_config(path)
    assert loaded == StationConfig()
    assert isinstance(loaded.initial_q, tuple) and isinstance(loaded.cameras[0], CameraConfig)
    assert load_station_config(data="") == StationConfig()                # an empty file: the defaults


def test_station_config_yaml_sets_only_the_keys_it_names():
    config = load_station_config(data="controller:\n  kp_null: 5\n  kp_pose: [1, 2, 3, 4, 5, 6]\n"
                                      "cameras:\n  - {name: top, width: 32}\n")
    assert config.controller.kp_null == 5.0 and isinstance(config.controller.kp_null, float)
    assert config.controller.kp_pose == (1.0, 2.0, 3.0, 4.0, 5.0, 6.0)
    assert config.controller.kd_null == ControllerConfig().kd_null
    assert config.plant == PlantConfig()
    assert config.cameras == [CameraConfig(name="top", width=32)]        # a list replaces the default


@pytest.mark.parametrize("text,message", [
    ("controler: {}", "unknown key 'controler' for StationConfig; its keys are: plant, "),
    ("controller: {kp_nul: 1.0}", "controller: unknown key 'kp_nul' for ControllerConfig"),
    ("cameras: [{name: a, fov: 60}]", r"cameras\[0\]: unknown key 'fov' for CameraConfig"),
    ("cameras: [{width: 32}]", r"cameras\[0\]: CameraConfig needs the key 'name'"),
    ("initial_q: [0, 0, zero, 0, 0, 0, 0]", r"initial_q\[2\]: expected a number, got str 'zero'"),
    ("table_size: [1.0, 1.0]", "table_size: expected a list of 3 values, got 2"),
    ("meshcat: 1", "meshcat: expected true or false"),
    ("plant: 0.001", "plant: expected a mapping of PlantConfig's fields"),
    ("- 1", "expected a mapping of StationConfig's fields"),
    ("plant: {time_step: [", "not valid YAML"),
])
def test_station_config_yaml_that_does_not_fit_is_refused_by_name(text, message):
    with pytest.raises(ConfigError, match=message):
        load_station_config(data=text)


def test_a_missing_station_config_file_is_a_clear_error(tmp_path):
    with pytest.raises(ConfigError, match="station.yaml: cannot read it"):
        load_station_config(tmp_path / "station.yaml")


def test_add_systems_gets_the_station_that_build_station_returns():
    seen = {}

    def add_systems(builder, station):
        seen.update(station=station, builder=station.builder, diagram=station.diagram, arg=builder)
        station.extras["mine"] = 1

    station = build_station(StationConfig(cameras=[]), add_systems=add_systems)
    assert StationParts is Station
    assert seen["station"] is station and seen["builder"] is seen["arg"] and seen["diagram"] is None
    assert station.diagram is not None and station.builder is None and station.extras == {"mine": 1}
    assert station.diagram.get_name() == "station"
