"""The station builder: stable exported ports, build-time errors, HTML replays, the demo CLI."""

import base64
import json
import os
import re

import numpy as np
import pytest

from fvla_drake.config import PlantConfig, StationConfig
from fvla_drake.harness import StationHarness
from fvla_drake.replay import Recorder
from fvla_drake.scenarios import station_demo
from fvla_drake.station import INPUTS, OUTPUTS_FIXED, build_station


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
