"""fvla_drake.policy.pretrain: the front end learns object positions, and a policy starts from it."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from fvla_drake.data.environment_state import scatter
from fvla_drake.data.lerobot_v3 import DatasetSpec, LeRobotV3Writer
from fvla_drake.data.synthetic import make_synthetic_episode
from fvla_drake.policy.pretrain import (FRONT_END_DOC, FRONT_END_WEIGHTS, PretrainConfig, PretrainError,
                                        load_front_end, main, position_targets, pretrain)

IMAGE = (32, 32)
NAMES = ("gear.x", "gear.y", "gear.qw", "bottle.z", "bottle.stiffness")
PER_TASK = (("press_bottle", ("bottle.z", "bottle.stiffness")), ("assemble_gears", ("gear.x", "gear.y", "gear.qw")))


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("pre") / "ds"
    w = LeRobotV3Writer(root, DatasetSpec(image_shape=IMAGE, environment_state_names=NAMES,
                                          environment_state_tasks=PER_TASK))
    for i, task in enumerate(("press_bottle", "assemble_gears", "assemble_gears")):
        ep = make_synthetic_episode(task, seed=i, length=10, image_shape=IMAGE)
        fields = dict(PER_TASK)[task]
        ep.environment_state = scatter(np.random.default_rng(i).normal(size=(ep.length, len(fields))), fields, NAMES)
        w.write_episode(ep, i)
    w.finalize()
    return root


def test_targets_are_the_position_fields_of_each_frames_task(dataset):
    from fvla_drake.data.reader import LeRobotV3Dataset
    ds = LeRobotV3Dataset(dataset, verify=False)
    names, targets, applies = position_targets(ds)
    assert names == ["gear.x", "gear.y", "bottle.z"]          # positions only: no quaternion, no stiffness
    assert targets.shape == applies.shape == (30, 3)
    assert applies[:10].tolist() == [[False, False, True]] * 10      # press_bottle's frames: its bottle
    assert applies[10:].tolist() == [[True, True, False]] * 20


def test_pretraining_writes_a_front_end_a_policy_starts_from(dataset, tmp_path):
    torch.set_num_threads(1)
    out = tmp_path / "fe"
    doc = pretrain(PretrainConfig(data=dataset, out=out, steps=12, batch_size=6, lr=3e-3, log_every=4))
    assert (out / FRONT_END_WEIGHTS).is_file() and json.loads((out / FRONT_END_DOC).read_text())["fields"] == doc["fields"]
    rows = (out / "loss.csv").read_text().splitlines()
    assert len(rows) == 4 and float(rows[-1].split(",")[1]) < float(rows[1].split(",")[1])   # the loss falls
    again = pretrain(PretrainConfig(data=dataset, out=tmp_path / "fe2", steps=12, batch_size=6, lr=3e-3, log_every=4))
    assert (out / FRONT_END_WEIGHTS).read_bytes() == (tmp_path / "fe2" / FRONT_END_WEIGHTS).read_bytes()  # seeded

    from fvla_drake.policy.configuration import make_config
    from fvla_drake.policy.modeling import build_policy
    from fvla_drake.policy.testing import SYNTHETIC_PROMPTS
    policy = build_policy(make_config("forcevla2", vision_frozen=True), list(SYNTHETIC_PROMPTS))
    load_front_end(policy, out)
    from safetensors.torch import load_file
    want = load_file(str(out / FRONT_END_WEIGHTS))
    for k, v in policy.model.vision.state_dict().items():
        assert torch.equal(v, want[f"vision.{k}"])
    assert not any(p.requires_grad for p in policy.model.vision.parameters())
    assert all(p.requires_grad for n, p in policy.model.named_parameters() if not n.startswith("vision."))
    with pytest.raises(PretrainError, match="does not fit"):
        load_front_end(build_policy(make_config("forcevla2", vlm_width=64), list(SYNTHETIC_PROMPTS)), out)
    with pytest.raises(PretrainError, match="no front_end"):
        load_front_end(policy, tmp_path)
    # a keypoint read-out takes the conv stack; its heat maps and projection stay trainable
    kp = build_policy(make_config("forcevla2", vision_readout="keypoints", vision_keypoints=8, vision_frozen=True),
                      list(SYNTHETIC_PROMPTS))
    heat = kp.model.vision.heat.weight.detach().clone()
    load_front_end(kp, out)
    for k, v in kp.model.vision.features.state_dict().items():
        assert torch.equal(v, want[f"vision.features.{k}"])
    assert torch.equal(kp.model.vision.heat.weight, heat)
    assert not any(p.requires_grad for p in kp.model.vision.features.parameters())
    assert kp.model.vision.heat.weight.requires_grad and kp.model.vision.proj.weight.requires_grad
    with pytest.raises(PretrainError, match="does not fit"):
        load_front_end(build_policy(make_config("forcevla2", vision_readout="keypoints", vision_channels=(32, 64)),
                                    list(SYNTHETIC_PROMPTS)), out)
    with pytest.raises(PretrainError, match="already holds"):
        pretrain(PretrainConfig(data=dataset, out=out, steps=1))


def test_a_keypoint_front_end_is_pretrained_whole_and_fits_its_read_out_only(dataset, tmp_path):
    torch.set_num_threads(1)
    out = tmp_path / "kp"
    doc = pretrain(PretrainConfig(data=dataset, out=out, steps=8, batch_size=6, lr=3e-3, log_every=4, keypoints=4))
    assert doc["vision_readout"] == "keypoints" and doc["vision_keypoints"] == 4
    from safetensors.torch import load_file

    from fvla_drake.policy.configuration import make_config
    from fvla_drake.policy.modeling import build_policy
    from fvla_drake.policy.testing import SYNTHETIC_PROMPTS
    want = load_file(str(out / FRONT_END_WEIGHTS))
    assert any(k.startswith("vision.heat.") for k in want) and "vision.log_temperature" in want
    kp = build_policy(make_config("forcevla2", vision_readout="keypoints", vision_keypoints=4, vision_frozen=True),
                      list(SYNTHETIC_PROMPTS))
    load_front_end(kp, out)
    for k, v in kp.model.vision.state_dict().items():            # all of it: stack, heat maps, projection
        assert torch.equal(v, want[f"vision.{k}"]), k
    for other in ({}, {"vision_readout": "keypoints", "vision_keypoints": 8}):
        with pytest.raises(PretrainError, match="4 keypoints a view fits"):
            load_front_end(build_policy(make_config("forcevla2", **other), list(SYNTHETIC_PROMPTS)), out)
    with pytest.raises(PretrainError, match="--keypoints must be"):
        PretrainConfig(data=dataset, out=tmp_path / "x", keypoints=-1)


def test_bad_input_is_named(tmp_path, capsys):
    assert main(["--data", str(tmp_path / "none"), "--out", str(tmp_path / "o"), "--steps", "1"]) == 2
    assert "--data" in capsys.readouterr().err
    with pytest.raises(PretrainError, match="--steps"):
        PretrainConfig(data=tmp_path, out=tmp_path / "o", steps=0)
