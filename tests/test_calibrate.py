"""fvla_drake.calibrate: the supervisor threshold of a checkpoint, chosen on held-out demonstrations."""

from __future__ import annotations

import json

import numpy as np
import pytest

from fvla_drake import calibrate as C
from fvla_drake.data.lerobot_v3 import DatasetSpec, LeRobotV3Writer
from fvla_drake.data.synthetic import make_synthetic_episode
from fvla_drake.policy.testing import save_tiny_checkpoint
from fvla_drake.policy_runtime import EXECUTION_FILE, load_policy_for_scenarios, read_execution

IMAGE = (32, 32)


def test_segments_skip_each_episodes_last_subtask():
    sub = np.array([0, 0, 1, 1, 1, 2, 0, 1, 1])
    segs = C.segments(sub, np.array([0, 6]), np.array([6, 3]))
    assert segs == [(0, 0, 0, 2), (0, 1, 2, 5), (1, 0, 6, 7)]


def test_classify_first_crossing():
    s = np.array([0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.95])
    assert C.classify(s, 0.9, on_time_frames=5) == "on_time"
    assert C.classify(s, 0.35, on_time_frames=5) == "on_time"     # first hit at index 3 = len - 5
    assert C.classify(s, 0.25, on_time_frames=5) == "early"       # first hit at index 2
    assert C.classify(s, 0.99, on_time_frames=5) == "missed"
    # a spike early and a later peak: the supervisor acts on the first crossing
    assert C.classify(np.array([0.0, 0.8, 0, 0, 0, 0, 0, 0.9]), 0.7, on_time_frames=2) == "early"


def test_sweep_and_choice_prefer_on_time_and_break_ties_high():
    # two tasks; a head whose s_t rises to 0.6 over each segment's last 3 frames
    s = np.zeros(20, np.float32)
    segs = [(0, 0, 0, 10), (1, 0, 10, 20)]
    s[7:10] = [0.4, 0.5, 0.6]
    s[17:20] = [0.4, 0.5, 0.6]
    table = C.sweep(s, segs, ["a", "b"], grid=(0.3, 0.45, 0.55, 0.7), on_time_frames=3)
    assert table["0.30"]["a"] == {"on_time": 1.0, "early": 0.0, "missed": 0.0, "segments": 1}
    assert table["0.70"]["b"]["missed"] == 1.0
    th, score = C.choose(table)
    assert th == 0.55 and score == 1.0                     # 0.30, 0.45, 0.55 all on time: highest wins
    s[2] = 0.5                                             # a spike early in task a's segment
    table = C.sweep(s, segs, ["a", "b"], grid=(0.3, 0.45, 0.55, 0.7), on_time_frames=3)
    assert table["0.30"]["a"]["early"] == 1.0 and table["0.45"]["a"]["early"] == 1.0
    assert table["0.30"]["b"]["on_time"] == 1.0
    th, score = C.choose(table)
    assert th == 0.55 and score == 1.0
    with pytest.raises(C.CalibrationError, match="no subtask ends to calibrate on"):
        C.choose({})


@pytest.fixture(scope="module")
def checkpoint_and_data(tmp_path_factory):
    root = tmp_path_factory.mktemp("calib")
    writer = LeRobotV3Writer(root / "ds", DatasetSpec(image_shape=IMAGE))
    for i in range(2):
        writer.write_episode(make_synthetic_episode("press_bottle", seed=500_000 + i, length=30, image_shape=IMAGE), i)
    writer.finalize(expected_episodes=2)
    save_tiny_checkpoint(root / "ckpt")
    return root / "ckpt", root / "ds"


def test_calibrate_writes_a_threshold_that_the_runtime_uses(checkpoint_and_data, tmp_path, capsys):
    ckpt, data = checkpoint_and_data
    assert C.main([str(ckpt), "--data", str(data), "--write", "--out", str(tmp_path / "c.json"),
                   "--no-progress", "--threads", "1"]) == 0
    printed = capsys.readouterr().out
    assert "chosen transition_threshold" in printed and "| threshold |" in printed
    result = json.loads((tmp_path / "c.json").read_text())
    assert result["transition_threshold"] in C.GRID and result["frames"] == 60
    assert set(result["sweep"]) == {f"{t:.2f}" for t in C.GRID}
    stored = read_execution(ckpt)
    assert stored == {"transition_threshold": result["transition_threshold"]}
    assert load_policy_for_scenarios(str(ckpt), threads=None).execution.transition_threshold == result["transition_threshold"]


def test_calibration_refuses_evaluation_seeds(checkpoint_and_data, tmp_path, capsys):
    ckpt, _ = checkpoint_and_data
    writer = LeRobotV3Writer(tmp_path / "ds", DatasetSpec(image_shape=IMAGE))
    writer.write_episode(make_synthetic_episode("press_bottle", seed=1_000_003, length=30, image_shape=IMAGE), 0)
    writer.finalize(expected_episodes=1)
    assert C.main([str(ckpt), "--data", str(tmp_path / "ds"), "--no-progress"]) == 2
    assert "evaluation seeds" in capsys.readouterr().err


@pytest.mark.parametrize("content,message", [
    ("{not json", "malformed"),
    ('{"execution": {"transition_treshold": 0.5}}', "unknown execution settings"),
    ('{"execution": {"transition_threshold": 1.5}}', "transition_threshold"),
])
def test_bad_execution_file_is_named(tmp_path, content, message):
    (tmp_path / EXECUTION_FILE).write_text(content)
    with pytest.raises(ValueError, match=message) as e:
        read_execution(tmp_path)
    assert EXECUTION_FILE in str(e.value)
