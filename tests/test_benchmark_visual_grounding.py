"""benchmarks/visual_grounding.py runs end to end on a small dataset and reports each lead."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest

from fvla_drake.data.lerobot_v3 import DatasetSpec, LeRobotV3Writer
from fvla_drake.data.synthetic import make_synthetic_episode
from fvla_drake.policy.testing import save_tiny_checkpoint

_spec = importlib.util.spec_from_file_location(
    "visual_grounding", Path(__file__).resolve().parents[1] / "benchmarks" / "visual_grounding.py")
vg = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(vg)
IMAGE = (32, 32)


@pytest.fixture(scope="module")
def checkpoint_and_data(tmp_path_factory):
    root = tmp_path_factory.mktemp("grounding")
    writer = LeRobotV3Writer(root / "ds", DatasetSpec(image_shape=IMAGE))
    for i in range(10):        # synthetic episodes close the gripper once, at 62 % of the episode
        writer.write_episode(make_synthetic_episode("assemble_gears", seed=500_000 + i, length=40, image_shape=IMAGE), i)
    writer.finalize(expected_episodes=10)
    save_tiny_checkpoint(root / "ckpt")
    return root / "ckpt", root / "ds"


def test_probe_reports_each_lead(checkpoint_and_data, capsys):
    ckpt, data = checkpoint_and_data
    assert vg.main([str(ckpt), "--data", str(data), "--leads", "4,2", "--probe-data", str(data)]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert set(out["per_lead"]) == {"4", "2"}
    probe = out["feature_probe"]
    assert set(probe) == {"predict_the_mean_mm", "cnn_all_views_mm", "cnn_static_views_mm", "cnn_wrist_view_mm",
                          "vlm_visual_mm"}
    assert all(v >= 0 for v in probe.values())
    for row in out["per_lead"].values():
        assert row["episodes"] == 10 and row["error_mm"] >= 0 and row["swap_error_mm"] >= 0
        assert row["travel_mm"] >= 0 and isinstance(row["swap_slope"], float)
        assert isinstance(row["state_swap_slope"], float)


def test_the_feature_probe_can_be_tested_on_held_out_scenes(checkpoint_and_data, capsys):
    import numpy as np

    from fvla_drake.data.reader import LeRobotV3Dataset
    from fvla_drake.policy import load_pretrained
    ckpt, data = checkpoint_and_data
    assert vg.main([str(ckpt), "--data", str(data), "--leads", "2", "--probe-data", str(data),
                    "--probe-test", str(data)]) == 0
    probe = json.loads(capsys.readouterr().out.strip().splitlines()[-1])["feature_probe"]
    assert {"cnn_all_views_test_mm", "vlm_visual_test_mm", "predict_the_mean_test_mm"} <= set(probe)
    # the held-out figure is the ridge's error on those scenes: here the training scenes, so at most the CV's
    assert probe["cnn_all_views_test_mm"] <= probe["cnn_all_views_mm"] + 1e-9
    ds = LeRobotV3Dataset(data, verify=False)
    feats = vg.first_frame_features(load_pretrained(ckpt).eval(), ds, vg.target_events(ds, "assemble_gears"))
    assert feats["cnn_all_views"].shape[0] == 10 and np.isfinite(feats["cnn_all_views"]).all()


def test_contact_tasks_probe_the_first_touch(tmp_path, capsys):
    writer = LeRobotV3Writer(tmp_path / "ds", DatasetSpec(image_shape=IMAGE))
    for i in range(2):         # synthetic episodes press with 12-20 N in their middle phase
        writer.write_episode(make_synthetic_episode("press_bottle", seed=500_000 + i, length=40, image_shape=IMAGE), i)
    writer.finalize(expected_episodes=2)
    save_tiny_checkpoint(tmp_path / "ckpt")
    assert vg.main([str(tmp_path / "ckpt"), "--task", "press_bottle", "--data", str(tmp_path / "ds"), "--leads", "3"]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["event"] == "contact" and out["per_lead"]["3"]["episodes"] == 2


def test_probe_names_bad_arguments(checkpoint_and_data, capsys):
    ckpt, data = checkpoint_and_data
    with pytest.raises(SystemExit) as e:
        vg.main([str(ckpt), "--data", str(data), "--leads", "99"])
    assert e.value.code == 2 and "chunk size" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        vg.main([str(ckpt), "--data", str(data), "--leads", "a,b"])
    assert e.value.code == 2 and "comma-separated" in capsys.readouterr().err


def test_a_pretrained_front_end_is_probed_alone(checkpoint_and_data, tmp_path, capsys):
    from fvla_drake.policy.configuration import make_config
    from fvla_drake.policy.testing import save_front_end
    _, data = checkpoint_and_data
    fe = save_front_end(tmp_path / "fe", make_config("forcevla2"), seed=7)
    assert vg.main(["--front-end", str(fe), "--data", str(data), "--probe-data", str(data), "--probe-test", str(data)]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["checkpoint"] == str(fe) and out["per_lead"] == {}
    assert {"cnn_all_views_mm", "cnn_static_views_test_mm"} <= set(out["feature_probe"])
    # a keypoint front end is probed in the read-out it was pretrained with
    kfe = save_front_end(tmp_path / "kfe", make_config("forcevla2", vision_readout="keypoints", vision_keypoints=4))
    assert vg.main(["--front-end", str(kfe), "--data", str(data), "--probe-data", str(data)]) == 0
    assert "cnn_all_views_mm" in json.loads(capsys.readouterr().out.strip().splitlines()[-1])["feature_probe"]
    with pytest.raises(SystemExit) as e:
        vg.main(["--front-end", str(fe), "--data", str(data)])
    assert e.value.code == 2 and "--probe-data" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        vg.main(["--front-end", str(tmp_path), "--data", str(data), "--probe-data", str(data)])
    assert e.value.code == 2 and "--front-end" in capsys.readouterr().err
