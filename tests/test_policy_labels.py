"""Labels, statistics, tokenizer and the variant table of fvla_drake.policy (no torch needed)."""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from fvla_drake.config import FORCE_SCALE
from fvla_drake.data.quaternion import quat_mul
from fvla_drake.policy.configuration import VARIANTS, make_config, variant_table_markdown
from fvla_drake.policy.labels import (
    acp_command,
    acp_labels_from_batch,
    acp_stiffness_label,
    acp_targets_from_actions,
    chunk_to_absolute,
    orientation_alignment,
    transition_label,
    transition_label_from_poses,
)
from fvla_drake.policy.normalize import affine_params, compute_stats, load_stats, save_stats
from fvla_drake.policy.tokenizer import WordTokenizer, state_bin_token

REPO = Path(__file__).resolve().parents[1]
IDENTITY = np.array([1.0, 0.0, 0.0, 0.0])
TOOL_DOWN = np.array([0.0, 1.0, 0.0, 0.0])
"""180 deg about x: the tool's z axis points down in W."""


# --- the transition label (paper section 3.2.2) ------------------------------------------
@pytest.mark.parametrize(
    "theta, l, f, n, m, expected",
    [
        (1.0, 0.0, 20.0, 0.0, 20.0, 1.0),  # aligned, arrived, full force
        (0.5, 0.5, 15.0, 5.0, 25.0, 0.25 * math.exp(-1.0) * 0.5),  # = 0.0459849...
        (0.8, 0.1, 10.0, 0.0, 20.0, 0.64 * math.exp(-0.2) * 0.5),  # = 0.2619938...
        (0.9, 0.0, 2.0, 5.0, 25.0, 0.0),  # below n: clipped to n
        (0.9, 0.0, 99.0, 5.0, 25.0, 0.81),  # above m: clipped to m
        (0.0, 0.0, 25.0, 5.0, 25.0, 0.0),  # opposite orientation
    ],
)
def test_transition_label_hand_computed(theta, l, f, n, m, expected):  # noqa: E741
    assert transition_label(theta, l, f, n, m) == pytest.approx(expected, abs=1e-12)


def test_transition_label_literal_numbers():
    # 0.25 * e^-1 * 0.5 and 0.64 * e^-0.2 * 0.5, written out.
    assert transition_label(0.5, 0.5, 15.0, 5.0, 25.0) == pytest.approx(0.04598493014643029, rel=1e-12)
    assert transition_label(0.8, 0.1, 10.0, 0.0, 20.0) == pytest.approx(0.2619938409849542, rel=1e-12)


def test_transition_label_alpha_lambda_and_broadcast():
    got = transition_label(np.array([0.5, 1.0]), np.array([[0.0], [1.0]]), 10.0, 0.0, 10.0, alpha=1.0, lam=3.0)
    expected = np.array([[0.5, 1.0], [0.5 * math.exp(-3.0), math.exp(-3.0)]])
    np.testing.assert_allclose(got, expected, rtol=1e-12)
    assert got.shape == (2, 2)


def test_transition_label_rejects_bad_limits():
    with pytest.raises(ValueError, match="m > n"):
        transition_label(1.0, 0.0, 1.0, n=5.0, m=5.0)


def test_orientation_alignment():
    c = math.cos(math.pi / 4)
    q_z90 = np.array([c, 0.0, 0.0, c])
    assert orientation_alignment(IDENTITY, IDENTITY) == pytest.approx(1.0)
    # 90 deg about z: cos-sim = cos 45 deg -> (0.7071 + 1) / 2
    assert orientation_alignment(IDENTITY, q_z90) == pytest.approx(0.5 * (c + 1.0))
    # 180 deg apart: the quaternions are orthogonal -> 0.5
    assert orientation_alignment(IDENTITY, TOOL_DOWN) == pytest.approx(0.5)
    # q and -q are the same rotation
    assert orientation_alignment(TOOL_DOWN, -TOOL_DOWN) == pytest.approx(1.0)
    assert orientation_alignment(TOOL_DOWN, -TOOL_DOWN, align_hemisphere=False) == pytest.approx(0.0)
    # not unit: cosine similarity normalises
    assert orientation_alignment(2.0 * IDENTITY, 3.0 * q_z90) == pytest.approx(0.5 * (c + 1.0))


def test_transition_label_from_poses():
    p = np.array([0.4, 0.0, 0.1])
    target = p + np.array([0.3, 0.4, 0.0])  # 0.5 m away
    wrench = np.array([0.0, 0.0, -15.0, 0.1, 0.2, 0.3])  # |f| = 15 N
    got = transition_label_from_poses(p, TOOL_DOWN, target, -TOOL_DOWN, wrench, n=5.0, m=25.0)
    assert got == pytest.approx(1.0 * math.exp(-1.0) * 0.5)


# --- ACP ----------------------------------------------------------------------------------
def test_acp_stiffness_label():
    f = np.array([0.0, 0.5, 2.75, 5.0, 10.0])
    np.testing.assert_allclose(acp_stiffness_label(f, 200.0, 5000.0, 0.5, 5.0), [5000, 5000, 2600, 200, 200])


def test_acp_targets_and_command():
    cfg = make_config("acp")
    action = np.zeros((2, 14))
    action[:, 3] = 1.0
    action[0, 0:3] = [0.01, 0.0, 0.0]
    action[0, 7:10] = [0.0, 0.0, -10.0]  # pressing down with 10 N, tool down: f_z < 0 in S
    action[1, 13] = 0.05
    targets = acp_targets_from_actions(action, cfg.acp_k_min, cfg.acp_k_max, cfg.acp_f_low, cfg.acp_f_high)
    assert targets.shape == (2, 12)
    np.testing.assert_allclose(targets[0, 7:11], [0.0, 0.0, 10.0 / 200.0, 200.0])  # offset +z_S, k_min
    np.testing.assert_allclose(targets[1, 7:11], [0.0, 0.0, 0.0, 5000.0])  # free space: k_max, no offset
    assert targets[1, 11] == pytest.approx(0.05)

    # ACP learns from the measured wrench: the same numbers when it equals the command ...
    np.testing.assert_array_equal(acp_labels_from_batch({"action": action[None], "measured_force_chunk":
                                                         action[None, :, 7:13]}, cfg)[0], targets)
    # ... and the measured one when they differ (the command asked 10 N, the sensor read 4 N)
    measured = action[:, 7:13].copy()
    measured[0, 2] = -4.0
    got = acp_labels_from_batch({"action": action[None], "measured_force_chunk": measured[None]}, cfg)[0]
    k = acp_stiffness_label(4.0, cfg.acp_k_min, cfg.acp_k_max, cfg.acp_f_low, cfg.acp_f_high)
    np.testing.assert_allclose(got[0, 7:11], [0.0, 0.0, 4.0 / k, k])
    with pytest.raises(KeyError, match="measured_force_chunk"):
        acp_labels_from_batch({"action": action[None]}, cfg)
    with pytest.raises(ValueError, match="measured_force"):
        acp_targets_from_actions(action, cfg.acp_k_min, cfg.acp_k_max, cfg.acp_f_low, cfg.acp_f_high,
                                 measured_force=np.zeros((3, 6)))

    state = np.concatenate([[0.4, 0.0, 0.2], TOOL_DOWN, [0.08]])
    cmd = acp_command(targets, state)
    np.testing.assert_allclose(cmd["p_WE_ref"][0], [0.41, 0.0, 0.2], atol=1e-12)
    # +z of S is -z of W for a downward tool: the virtual target lies 5 cm below the reference.
    np.testing.assert_allclose(cmd["p_WE_virtual"][0], [0.41, 0.0, 0.15], atol=1e-12)
    np.testing.assert_allclose(cmd["stiffness"], [200.0, 5000.0])
    np.testing.assert_allclose(cmd["gripper"], [0.0, 0.05])


def test_chunk_to_absolute():
    c = math.cos(math.pi / 4)
    dq = np.array([c, 0.0, 0.0, c])  # 90 deg about z, in W
    action = np.zeros((1, 14))
    action[0, 0:3] = [0.1, -0.2, 0.05]
    action[0, 3:7] = dq
    action[0, 7:13] = [1, 2, 3, 4, 5, 6]
    action[0, 13] = 0.03
    state = np.concatenate([[0.5, 0.1, 0.3], TOOL_DOWN, [0.09]])
    out = chunk_to_absolute(action, state)
    np.testing.assert_allclose(out["p_WE"][0], [0.6, -0.1, 0.35])
    # (c, 0, 0, c) * (0, 1, 0, 0) = (0, c, c, 0): the downward tool turned 90 deg about z of W.
    np.testing.assert_allclose(out["q_WE"][0], [0.0, c, c, 0.0], atol=1e-12)
    np.testing.assert_allclose(quat_mul(dq, TOOL_DOWN), [0.0, c, c, 0.0], atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(out["q_WE"], axis=-1), 1.0)
    assert out["gripper"][0] == pytest.approx(0.03)
    np.testing.assert_allclose(out["wrench_S"][0], [1, 2, 3, 4, 5, 6])


# --- statistics -----------------------------------------------------------------------------
def _dataset(n=64, seed=0):
    rng = np.random.default_rng(seed)
    action = rng.normal(size=(n, 30, 14))
    action[..., 3] = 1.0  # constant feature
    pad = np.zeros((n, 30), dtype=bool)
    pad[:, -5:] = True
    action[pad] = 1e6  # padded steps must not count
    return {
        "observation.state": rng.normal(size=(n, 8)),
        "observation.force": 10.0 * rng.normal(size=(n, 6)),
        "action": action,
        "action_is_pad": pad,
    }


def test_compute_stats_dict_and_iterable_agree(tmp_path):
    data = _dataset()
    from_dict = compute_stats(data)
    samples = [{k: v[i] for k, v in data.items()} for i in range(len(data["action"]))]
    from_iter = compute_stats(samples)
    assert set(from_dict) == {"observation.state", "observation.force", "action", "acp_target"}
    for key in from_dict:
        for name in ("mean", "std", "q01", "q99", "min", "max"):
            np.testing.assert_allclose(from_dict[key][name], from_iter[key][name], rtol=1e-10)
    assert from_dict["action"]["count"] == 64 * 25
    assert max(from_dict["action"]["max"]) < 1e3  # padding excluded
    np.testing.assert_allclose(from_dict["observation.state"]["mean"], data["observation.state"].mean(0))
    np.testing.assert_allclose(from_dict["observation.state"]["q99"], np.quantile(data["observation.state"], 0.99, axis=0))
    save_stats(from_dict, tmp_path / "n.json")
    assert load_stats(tmp_path / "n.json") == from_dict
    assert compute_stats(samples, max_items=10)["observation.state"]["count"] == 10


def test_affine_params_modes():
    stats = compute_stats(_dataset())
    center, scale = affine_params(stats["action"], "zscore", 14, 1e-4)
    assert scale[3] == 1.0 and center[3] == pytest.approx(1.0)  # constant: shift only
    lo, hi = np.array(stats["action"]["q01"]), np.array(stats["action"]["q99"])
    center, scale = affine_params(stats["action"], "quantile", 14, 1e-4)
    np.testing.assert_allclose(((hi - center) / scale)[0], 1.0)
    np.testing.assert_allclose(((lo - center) / scale)[0], -1.0)
    _, scale = affine_params(None, "scale", 6, 1e-4)
    np.testing.assert_allclose(scale, FORCE_SCALE)
    with pytest.raises(ValueError, match="needs statistics"):
        affine_params(None, "zscore", 8, 1e-4)
    with pytest.raises(ValueError, match="features"):
        affine_params(stats["observation.state"], "zscore", 6, 1e-4)


# --- tokenizer ------------------------------------------------------------------------------
def test_tokenizer_closed_vocabulary(tmp_path):
    tok = WordTokenizer.build(["Press the bottle with 12.5 N.", "wipe the board"], state_bins=4)
    assert tok.vocab[:3] == ["[PAD]", "[UNK]", "[SEP]"]
    assert tok.words("Press the bottle with 12.5 N.") == ["press", "the", "bottle", "with", "12.5", "n", "."]
    ids = tok.encode("wipe the vase")
    assert ids[0] == tok.token_id("wipe") and ids[2] == tok.unk_id
    assert tok.token_id(state_bin_token(3)) == tok.vocab_size - 1
    tok.save(tmp_path / "tokenizer.json")
    assert WordTokenizer.load(tmp_path / "tokenizer.json") == tok


# --- the variant table ---------------------------------------------------------------------
def test_variant_table_complete_and_documented():
    required = {
        "forcevla2", "pi0", "pi05", "pi0_f", "forcevla", "acp", "fp", "fp_me", "fp_me_cm",
        "moe_vm", "moe_vm_fm", "inject_vlm", "inject_me", "inject_state_fusion",
    }  # fmt: skip
    assert required <= set(VARIANTS)
    for name in VARIANTS:
        assert make_config(name).variant == name
    doc = (REPO / "docs" / "policy.md").read_text()
    assert variant_table_markdown() in doc, "docs/policy.md must embed variant_table_markdown() verbatim"


def test_variant_semantics():
    assert not make_config("pi0").uses_force and not make_config("pi05").uses_force
    assert not make_config("fp").uses_force and make_config("fp").use_force_prompt
    assert make_config("pi0_f").force_in_state_vector
    assert make_config("acp").uses_force_history and not make_config("acp").uses_force_signal
    full = make_config("forcevla2")
    assert full.pathway() == make_config("fp_me_cm").pathway() == make_config("moe_vm_fm").pathway()
    assert full.pathway() == make_config("inject_state_fusion").pathway()
    with pytest.raises(ValueError, match="unknown variant"):
        make_config("pi1")
    with pytest.raises(ValueError, match="unknown PolicyConfig fields"):
        make_config("pi0", width=3)
    with pytest.raises(ValueError, match="limoe"):
        make_config("forcevla", cross_moe=True)


def test_numpy_modules_do_not_import_torch_or_drake():
    code = (
        "import sys; import fvla_drake.policy.labels, fvla_drake.policy.normalize, fvla_drake.policy.tokenizer; "
        "import fvla_drake.policy as p; p.make_config('pi0'); "
        "assert 'torch' not in sys.modules, 'torch imported'; "
        "import fvla_drake.policy.checkpoint; assert 'pydrake' not in sys.modules, 'pydrake imported'"
    )
    subprocess.run([sys.executable, "-c", code], check=True, cwd=REPO)
