"""fvla_drake.dev_loss: the training loss of checkpoints on development demonstrations, paired."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from fvla_drake import dev_loss as D
from fvla_drake.data.lerobot_v3 import DatasetSpec, LeRobotV3Writer
from fvla_drake.data.reader import LeRobotV3Dataset, collate_samples
from fvla_drake.data.synthetic import make_synthetic_episode
from fvla_drake.policy.modeling import load_pretrained
from fvla_drake.policy.testing import save_tiny_checkpoint
from fvla_drake.training.rng import STREAM_NOISE, derive_seed

IMAGE = (32, 32)
EPISODES = (("press_bottle", 30), ("press_bottle", 20), ("clean_board", 25))


def _write(root, seed_start):
    writer = LeRobotV3Writer(root, DatasetSpec(image_shape=IMAGE))
    for i, (task, length) in enumerate(EPISODES):
        writer.write_episode(make_synthetic_episode(task, seed=seed_start + i, length=length, image_shape=IMAGE), i)
    writer.finalize(expected_episodes=len(EPISODES))
    return root


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    root = tmp_path_factory.mktemp("dev_loss")
    data = _write(root / "dev", 500_000)
    a = save_tiny_checkpoint(root / "a", seed=0)
    b = save_tiny_checkpoint(root / "b", seed=1)
    return data, a, b


def test_per_task_figures_are_the_documented_weighting(setup):
    """Per task: the flow loss over every valid step of its frames (noise and time of frame i from
    derive_seed(seed, STREAM_NOISE, i)), reproduced here by hand in one batch per task."""
    data, a, _ = setup
    torch.set_num_threads(1)
    got = D.dev_loss([a], data, seed=3, batch_size=7, progress=False)["checkpoints"][str(a)]
    policy = load_pretrained(a).eval()
    ds = LeRobotV3Dataset(data, chunk_size=policy.config.chunk_size, verify=False)
    (lo, n) = ds.episode_bounds
    frames = {"press_bottle": [], "clean_board": []}
    for ep, first, length in zip(ds.episodes, lo.tolist(), n.tolist()):
        frames[ep.task_name].extend(range(first, first + length))
    for task, idx in frames.items():
        samples = [ds[i] for i in idx]
        batch = collate_samples(samples, list(samples[0]))
        noise, times = [], []
        for i in idx:
            g = torch.Generator().manual_seed(derive_seed(3, STREAM_NOISE, i))
            noise.append(torch.randn((policy.config.chunk_size, policy.config.model_action_dim), generator=g))
            times.append(policy.sample_time(1, generator=g)[0])
        with torch.no_grad():
            _, info = policy(batch, noise=torch.stack(noise), time=torch.stack(times))
        assert got["per_task"][task]["frames"] == len(idx)
        assert got["per_task"][task]["flow_loss"] == pytest.approx(info["flow_loss"], rel=1e-5)
        assert got["per_task"][task]["transition_loss"] == pytest.approx(info["transition_loss"], rel=1e-5)
    assert got["per_task"]["press_bottle"]["episodes"] == 2
    means = [got["per_task"][t]["flow_loss"] for t in sorted(frames)]
    assert got["flow_loss"] == pytest.approx(np.mean(means))
    assert got["flow_loss_frame_weighted"] == pytest.approx(
        (means[1] * 50 + means[0] * 25) / 75)       # sorted: clean_board (25 frames), press_bottle (50)


def test_checkpoints_are_paired_and_a_second_seed_draws_anew(setup):
    data, a, b = setup
    torch.set_num_threads(1)
    one = D.dev_loss([a, b], data, seed=0, batch_size=64, progress=False)["checkpoints"]
    again = D.dev_loss([b], data, seed=0, batch_size=5, progress=False)["checkpoints"]
    assert one[str(b)]["flow_loss"] == pytest.approx(again[str(b)]["flow_loss"], rel=1e-5)   # batch-size free
    assert one[str(a)]["flow_loss"] != pytest.approx(one[str(b)]["flow_loss"], rel=1e-3)     # two models differ
    other = D.dev_loss([a], data, seed=1, batch_size=64, progress=False)["checkpoints"][str(a)]
    assert other["flow_loss"] != pytest.approx(one[str(a)]["flow_loss"], rel=1e-4)


def test_cli_writes_json_and_a_table(setup, tmp_path, capsys):
    data, a, b = setup
    out = tmp_path / "d" / "dev_loss.json"
    assert D.main([str(a), str(b), "--data", str(data), "--out", str(out), "--no-progress", "--threads", "1"]) == 0
    printed = capsys.readouterr().out
    assert "| checkpoint |" in printed and "flow (task mean)" in printed
    doc = json.loads(out.read_text())
    assert doc == json.loads(printed.strip().splitlines()[-1])
    assert doc["frames"] == 75 and doc["episode_seeds"] == [500_000, 500_002] and set(doc["checkpoints"]) == {str(a), str(b)}


def test_bad_inputs_are_named(setup, tmp_path, capsys):
    data, a, _ = setup
    evaluation = _write(tmp_path / "eval_scenes", 1_000_000)
    assert D.main([str(a), "--data", str(evaluation), "--no-progress"]) == 2
    assert "evaluation seeds" in capsys.readouterr().err
    assert D.main([str(tmp_path / "nothing"), "--data", str(data), "--no-progress"]) == 2
    assert "nothing" in capsys.readouterr().err
    assert D.main([str(a), "--data", str(tmp_path / "no_data"), "--no-progress"]) == 2
    assert "--data" in capsys.readouterr().err
    assert D.main([str(a), "--data", str(data), "--batch-size", "0", "--no-progress"]) == 2
    assert "--batch-size" in capsys.readouterr().err
