"""benchmarks/transition_probe.py runs end to end on a small dataset and reports each input set."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

from fvla_drake.data.lerobot_v3 import DatasetSpec, LeRobotV3Writer
from fvla_drake.data.synthetic import make_synthetic_episode

_spec = importlib.util.spec_from_file_location(
    "transition_probe", Path(__file__).resolve().parents[1] / "benchmarks" / "transition_probe.py")
tp = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(tp)


def test_probe_reports_every_input_set(tmp_path, capsys):
    writer = LeRobotV3Writer(tmp_path / "ds", DatasetSpec(image_shape=(16, 16)))
    for i in range(2):
        writer.write_episode(make_synthetic_episode("press_bottle", seed=i, length=40, image_shape=(16, 16)), i)
    writer.finalize(expected_episodes=2)
    assert tp.main(["--train", str(tmp_path / "ds"), "--dev", str(tmp_path / "ds"), "--steps", "5", "--threads", "1"]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert set(tp.INPUT_SETS) <= set(out) and "labels" in out
    for name in tp.INPUT_SETS:
        assert 0.0 <= out[name]["mean_on_time"] <= 1.0 and out[name]["mae"] >= 0.0
