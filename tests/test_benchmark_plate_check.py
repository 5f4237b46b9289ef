"""benchmarks/plate_check.py: the grasp's geometry relative to the plate, and the demonstrator's grasp
straddling the buried plate's edge."""

from __future__ import annotations

import importlib.util
import json
import sys
import math
from pathlib import Path

import numpy as np
import pytest

BENCH = Path(__file__).resolve().parents[1] / "benchmarks"
sys.path.insert(0, str(BENCH))          # the script imports its neighbour `common`
_spec = importlib.util.spec_from_file_location("plate_check", BENCH / "plate_check.py")
pc = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(pc)

SIZE = (0.12, 0.012, 0.075)                     # length, thickness, height (m)
TOOL_DOWN = np.diag([-1.0, 1.0, -1.0])          # fingers closing along W y


def rz(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def test_grasp_geometry_in_the_plates_frame():
    R_WP = rz(math.radians(20))                 # the plate's normal (P y) turned 20 deg from W y
    p_WP = np.array([0.55, -0.05, 0.05])        # its top edge at z = 0.0875
    # across the plate, 5 mm off its mid-plane, 30 mm along it, the TCP 20 mm below the edge
    p_WE = p_WP + R_WP @ np.array([0.030, 0.005, SIZE[2] / 2 - 0.020])
    g = pc.grasp_geometry(p_WE, rz(math.radians(20)) @ TOOL_DOWN, p_WP, R_WP, SIZE, 0.046)
    assert g == {"normal_mm": 5.0, "along_mm": 30.0, "depth_mm": -20.0, "yaw_error_deg": 0.0,
                 "opening_mm": 46.0, "straddles": True}
    # the same place with the tool at yaw 0: 20 deg off the normal (either sign of the axis)
    g = pc.grasp_geometry(p_WE, TOOL_DOWN, p_WP, R_WP, SIZE, 0.046)
    assert g["yaw_error_deg"] == pytest.approx(20.0) and g["straddles"]
    g = pc.grasp_geometry(p_WE, rz(math.radians(200)) @ TOOL_DOWN, p_WP, R_WP, SIZE, 0.046)
    assert g["yaw_error_deg"] == pytest.approx(0.0)
    # above the edge, beside the plate's face, or past its end: no straddle
    for offset in ([0.030, 0.005, SIZE[2] / 2 + 0.010], [0.030, 0.018, SIZE[2] / 2 - 0.020],
                   [0.065, 0.005, SIZE[2] / 2 - 0.020]):
        g = pc.grasp_geometry(p_WP + R_WP @ np.array(offset), TOOL_DOWN, p_WP, R_WP, SIZE, 0.046)
        assert not g["straddles"], offset
    assert pc.grasp_geometry(p_WP + R_WP @ np.array([0.0, 0.0, SIZE[2] / 2 + 0.01]), TOOL_DOWN, p_WP, R_WP,
                             SIZE, 0.046)["depth_mm"] == 10.0


def test_the_grasp_subtask_is_the_tasks_grasp():
    from fvla_drake.tasks import get_task

    assert get_task("retrieve_plate").subtasks[pc.GRASP_SUBTASK].name == "grasp"


def test_demonstrator_straddles_the_plate_below_its_edge_and_lifts_it(capsys):
    assert pc.main(["expert", "--trials", "1", "--time-limit", "22"]) == 0
    lines = capsys.readouterr()
    row, out = json.loads(lines.err.strip().splitlines()[-1]), json.loads(lines.out.strip().splitlines()[-1])
    assert row["grasps"] == 1 and row["straddles"] and row["lifted"] and not row["z_force_controlled"]
    assert row["normal_mm"] < 2.0 and row["depth_mm"] < -15.0 and row["yaw_error_deg"] < 5.0
    # the fingers had opened as commanded, beside the plate's faces, and are closing at the close
    assert not row["finger_on_plate"] and abs(row["opening_mm"] - row["commanded_opening_mm"]) < 2.0
    assert row["opening_at_close_mm"] < row["opening_mm"]
    assert row["subtask"] == pc.GRASP_SUBTASK and row["closes_before_grasp_subtask"] == 0
    assert out["first_grasp_straddles"] == 1.0 and out["grasped"] == 1.0


def test_bad_arguments_are_named(capsys):
    with pytest.raises(SystemExit) as e:
        pc.main(["expert", "--time-limit", "0"])
    assert e.value.code == 2 and "--time-limit" in capsys.readouterr().err
