"""benchmarks/grasp_check.py on the demonstrator: it grasps over the gear's centre and lifts it."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest

_spec = importlib.util.spec_from_file_location(
    "grasp_check", Path(__file__).resolve().parents[1] / "benchmarks" / "grasp_check.py")
gc = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(gc)


@pytest.mark.parametrize("noise", ["0", "0.01"])
def test_demonstrator_grasps_over_the_gear_and_lifts_it(noise, capsys):
    """Also under DART-style noise: the offset has decayed by the time the gripper closes."""
    assert gc.main(["expert", "--trials", "1", "--time-limit", "5.0", "--action-noise", noise]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["lifted"] == 1.0 and out["closed"] == 1.0 and out["overload"] == 0.0
    assert out["xy_error_mm"]["max"] < 2.0 and 5.0 < out["z_tcp_mm"]["median"] < 20.0


def test_bad_arguments_are_named(capsys):
    with pytest.raises(SystemExit) as e:
        gc.main(["expert", "--trials", "0"])
    assert e.value.code == 2 and "--trials" in capsys.readouterr().err
