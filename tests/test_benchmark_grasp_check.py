"""benchmarks/grasp_check.py on the demonstrator: it grasps over the gear's centre, lifts it and releases
it on the shaft."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[1] / "benchmarks"
sys.path.insert(0, str(BENCH))          # the script imports its neighbour `common`
_spec = importlib.util.spec_from_file_location("grasp_check", BENCH / "grasp_check.py")
gc = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(gc)


@pytest.mark.parametrize("noise", ["0", "0.01"])
def test_demonstrator_grasps_over_the_gear_and_lifts_it(noise, capsys):
    """Also under DART-style noise: the offset has decayed by the time the gripper closes."""
    assert gc.main(["expert", "--trials", "1", "--time-limit", "5.0", "--action-noise", noise]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["lifted"] == 1.0 and out["closed"] == 1.0 and out["overload"] == 0.0
    assert out["xy_error_mm"]["max"] < 2.0 and 5.0 < out["z_tcp_mm"]["median"] < 20.0


def test_demonstrator_releases_the_gear_on_the_shaft(capsys):
    assert gc.main(["expert", "--trials", "1", "--time-limit", "30"]) == 0
    lines = capsys.readouterr()
    row, out = json.loads(lines.err.strip().splitlines()[-1]), json.loads(lines.out.strip().splitlines()[-1])
    assert row["released"] and row["failure"] == "none" and row["release_t_s"] > row["close_t_s"]
    assert row["release_error_mm"] < 2.5 and out["closest_to_shaft_mm"]["median"] < 2.5   # the seat's 2.5 mm
    assert out["place_slope"] is None                       # one trial cannot tell a slope


def _row(shaft, release):
    return {"p_WS_xy": list(shaft), "p_WG_release_xy": None if release is None else list(release)}


def test_place_slope_tells_a_policy_that_follows_the_shaft_from_one_that_does_not():
    shafts = [(0.56, -0.06), (0.64, 0.02), (0.60, -0.02), (0.58, 0.00)]
    assert gc.place_slope([_row(s, s) for s in shafts]) == pytest.approx(1.0)
    assert gc.place_slope([_row(s, (0.5, 0.1)) for s in shafts]) == pytest.approx(0.0)
    half = [_row(s, (0.60 + (s[0] - 0.60) / 2, -0.02 + (s[1] + 0.02) / 2)) for s in shafts]
    assert gc.place_slope(half) == pytest.approx(0.5)
    # trials that never lifted the gear carry no place; fewer than 3 placed give none
    assert gc.place_slope([_row(s, None) for s in shafts] + [_row(shafts[0], shafts[0])]) is None


def test_bad_arguments_are_named(capsys):
    with pytest.raises(SystemExit) as e:
        gc.main(["expert", "--trials", "0"])
    assert e.value.code == 2 and "--trials" in capsys.readouterr().err
