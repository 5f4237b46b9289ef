"""The front ends shipped in the package load into the policies they are for, and change them."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from fvla_drake.policy.configuration import make_config
from fvla_drake.policy.modeling import build_policy
from fvla_drake.policy.pretrain import FRONT_END_DOC, FRONT_END_WEIGHTS, PretrainError, load_front_end
from fvla_drake.policy.testing import SYNTHETIC_PROMPTS

FRONT_ENDS = Path(__file__).resolve().parents[1] / "fvla_drake" / "front_ends"
SHIPPED = sorted(p for p in FRONT_ENDS.iterdir() if (p / FRONT_END_WEIGHTS).is_file())


def test_the_package_ships_its_front_ends():
    assert {p.name for p in SHIPPED} >= {"v2_grid", "v2_kp8"}


def _policy_for(doc: dict, **extra):
    kw = {}
    if doc.get("vision_readout") == "keypoints":
        kw = {"vision_readout": "keypoints", "vision_keypoints": doc["vision_keypoints"]}
    return build_policy(make_config("forcevla2", **kw, **extra), list(SYNTHETIC_PROMPTS))


@pytest.mark.parametrize("folder", SHIPPED, ids=lambda p: p.name)
def test_a_shipped_front_end_loads_into_its_read_out(folder):
    doc = json.loads((folder / FRONT_END_DOC).read_text())
    assert (doc["episodes"], doc["frames"]) == (1000, 165_218), "made from the whole v2 training set"
    torch.manual_seed(0)
    policy = _policy_for(doc)
    before = {k: v.clone() for k, v in policy.model.vision.state_dict().items()}
    load_front_end(policy, folder)
    after = policy.model.vision.state_dict()
    changed = [k for k in after if not torch.equal(before[k], after[k])]
    assert changed, "loading the front end changed no weight of the encoder"
    with pytest.raises(PretrainError, match="vision_channels"):
        load_front_end(_policy_for(doc, vision_channels=(32, 64)), folder)
