"""Checkpoint directories: save -> load round trip, float16, atomic overwrite, clear errors."""

from __future__ import annotations

import hashlib
import json
import os
import stat
import subprocess
import sys
import warnings

import pytest
import torch
from safetensors import safe_open
from safetensors.torch import load as safetensors_load
from safetensors.torch import save as safetensors_bytes
from safetensors.torch import save_file

from fvla_drake.policy.checkpoint import (
    CONFIG_FILE,
    STATS_FILE,
    TOKENIZER_FILE,
    WEIGHTS_FILE,
    CheckpointError,
    canonical_safetensors,
)
from fvla_drake.policy.configuration import tiny_config
from fvla_drake.policy.modeling import ForceVLA2Policy, build_policy, load_pretrained
from fvla_drake.policy.normalize import compute_stats
from fvla_drake.policy.testing import SYNTHETIC_PROMPTS, synthetic_batch


@pytest.fixture(autouse=True)
def _one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="normalisation statistics have no")
        yield
    torch.set_num_threads(threads)


def _policy(variant: str = "forcevla2", with_stats: bool = True) -> tuple[ForceVLA2Policy, dict]:
    torch.manual_seed(0)
    cfg = tiny_config(variant)
    gen = torch.Generator().manual_seed(0)
    stats = None
    if with_stats:
        data = synthetic_batch(cfg, 16, gen)
        stats = compute_stats({k: v.numpy() for k, v in data.items() if isinstance(v, torch.Tensor)})
    policy = build_policy(cfg, list(SYNTHETIC_PROMPTS), stats=stats).eval()
    return policy, synthetic_batch(cfg, 2, gen)


def _predict(policy: ForceVLA2Policy, batch: dict) -> dict:
    return policy.predict_action_chunk(batch, generator=torch.Generator().manual_seed(7))


@pytest.fixture
def saved(tmp_path):
    policy, batch = _policy()
    path = policy.save_pretrained(tmp_path / "ckpt")
    return policy, batch, path


@pytest.mark.parametrize("variant", ["forcevla2", "pi05", "acp", "forcevla"])
def test_save_load_identical_outputs(tmp_path, variant):
    policy, batch = _policy(variant)
    path = policy.save_pretrained(tmp_path / variant)
    assert sorted(p.name for p in path.iterdir()) == sorted([CONFIG_FILE, WEIGHTS_FILE, STATS_FILE, TOKENIZER_FILE])
    loaded = load_pretrained(path, variant=variant)
    assert not loaded.training
    assert loaded.config == policy.config and loaded.tokenizer == policy.tokenizer and loaded.stats == policy.stats
    a, b = _predict(policy, batch), _predict(loaded, batch)
    assert torch.equal(a["action"], b["action"]) and torch.equal(a["transition"], b["transition"])
    if "acp" in a:
        assert torch.equal(a["acp"], b["acp"])
    la, _ = policy(batch, noise=torch.zeros(2, 30, policy.config.model_action_dim), time=torch.full((2,), 0.5))
    lb, _ = loaded(batch, noise=torch.zeros(2, 30, policy.config.model_action_dim), time=torch.full((2,), 0.5))
    assert torch.equal(la, lb)
    config_doc = json.loads((path / CONFIG_FILE).read_text())
    assert config_doc["variant"] == variant and config_doc["format_version"] == 1


def test_the_same_weights_give_the_same_bytes(tmp_path, saved):
    """Checkpoint files are reproducible: safetensors writes its metadata map in an arbitrary
    order, the saved header is canonical (sorted keys) so two saves are byte-identical."""
    policy, _, path = saved
    again = policy.save_pretrained(tmp_path / "again")
    for name in sorted(p.name for p in path.iterdir()):
        assert (path / name).read_bytes() == (again / name).read_bytes(), name
    canon = {hashlib.sha256(canonical_safetensors(safetensors_bytes({"w": torch.zeros(2)},
                                                                   metadata={k: k for k in "abcdefgh"}))).hexdigest()
             for _ in range(20)}
    assert len(canon) == 1
    assert safetensors_load(canonical_safetensors(safetensors_bytes({"w": torch.arange(3.0)})))["w"].tolist() == [0, 1, 2]


def test_float16_weights(tmp_path, saved):
    policy, batch, full = saved
    half = policy.save_pretrained(tmp_path / "half", dtype=torch.float16)
    assert (half / WEIGHTS_FILE).stat().st_size < 0.6 * (full / WEIGHTS_FILE).stat().st_size
    loaded = load_pretrained(half)
    assert all(p.dtype == torch.float32 for p in loaded.parameters())
    for (name, p), q in zip(policy.named_parameters(), loaded.parameters()):
        torch.testing.assert_close(q, p.half().float(), msg=name)
    torch.testing.assert_close(_predict(loaded, batch)["action"], _predict(policy, batch)["action"], atol=5e-2, rtol=5e-2)


def test_overwrite_is_atomic_and_clean(saved):
    policy, batch, path = saved
    with torch.no_grad():
        next(policy.parameters()).add_(1.0)
    policy.save_pretrained(path)
    assert sorted(p.name for p in path.parent.iterdir()) == ["ckpt"], "no temporary directories left"
    assert torch.equal(_predict(load_pretrained(path), batch)["action"], _predict(policy, batch)["action"])


def test_saved_files_have_the_default_mode(saved):
    """Not safetensors' 0600: a shipped checkpoint is readable like the repository's other files."""
    _, _, path = saved
    umask = os.umask(0o022)
    os.umask(umask)
    for name in (CONFIG_FILE, WEIGHTS_FILE, STATS_FILE, TOKENIZER_FILE):
        assert stat.S_IMODE((path / name).stat().st_mode) == 0o666 & ~umask, name


def test_checkpoint_format_and_model_do_not_import_each_other():
    """modeling imports checkpoint (the format); checkpoint knows no model class and no torch model
    module, so neither needs an import inside a function to dodge a cycle."""
    import ast
    import inspect

    import fvla_drake.policy.checkpoint as checkpoint
    import fvla_drake.policy.modeling as modeling

    def imported(module):
        tree = ast.parse(inspect.getsource(module))
        names = set()
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom) and node.module:
                names.add(node.module)
            elif isinstance(node, ast.Import):
                names.update(a.name for a in node.names)
        return names

    assert "fvla_drake.policy.modeling" not in imported(checkpoint)
    assert "fvla_drake.policy.checkpoint" in imported(modeling)
    code = ("import sys, fvla_drake.policy.checkpoint as c; "
            "assert 'fvla_drake.policy.modeling' not in sys.modules, 'checkpoint imported modeling'")
    subprocess.run([sys.executable, "-c", code], check=True)
    assert issubclass(ForceVLA2Policy, checkpoint.PretrainedPolicy)


def _edit_weights(path, value):
    """One value of one weight tensor set to NaN or inf (the file otherwise intact)."""
    with safe_open(str(path / WEIGHTS_FILE), framework="pt") as f:
        metadata = f.metadata()
        tensors = {k: f.get_tensor(k) for k in f.keys()}
    name = sorted(k for k, t in tensors.items() if t.is_floating_point())[0]
    tensors[name].view(-1)[0] = float(value)
    save_file(tensors, str(path / WEIGHTS_FILE), metadata=metadata)


def _edit_config(path, fn):
    doc = json.loads((path / CONFIG_FILE).read_text())
    fn(doc)
    (path / CONFIG_FILE).write_text(json.dumps(doc))


@pytest.mark.parametrize(
    "corrupt, message",
    [
        (lambda p: (p / TOKENIZER_FILE).unlink(), r"missing file\(s\) tokenizer\.json"),
        (lambda p: (p / CONFIG_FILE).write_text("{not json"), r"config\.json: malformed JSON"),
        (lambda p: (p / STATS_FILE).write_text("[1, 2"), r"normalization\.json: malformed JSON"),
        (lambda p: _edit_config(p, lambda d: d.update(format_version=99)), r"config\.json: format_version 99"),
        (lambda p: _edit_config(p, lambda d: d.update(variant="pi9")), r"config\.json: unknown variant 'pi9'"),
        (
            lambda p: _edit_config(p, lambda d: d["config"].update(vlm_width=48)),
            r"model\.safetensors: weights do not match.*shape mismatch",
        ),
        (
            lambda p: _edit_config(p, lambda d: d["config"].update(cross_moe=False)),
            r"contradicts the variant table for 'forcevla2': cross_moe=False",
        ),
        (
            lambda p: _edit_config(p, lambda d: (d.update(variant="fp_me"), d["config"].update(variant="fp_me", cross_moe=False))),
            r"model\.safetensors: weights are of variant 'forcevla2'",
        ),
        (lambda p: _edit_config(p, lambda d: d["config"].update(widht=3)), r"invalid config: unknown config fields \['widht'\]"),
        (lambda p: _edit_config(p, lambda d: d.update(chunk_size=10)), r"config\.json: unknown top-level key\(s\) \['chunk_size'\]"),
        (lambda p: _edit_config(p, lambda d: d.update(library="lerobot")), r"config\.json: library 'lerobot'"),
        (lambda p: _edit_weights(p, "nan"), r"model\.safetensors: 1 tensor\(s\) hold non-finite weights, e\.g\. '[^']+' \(1 NaN, 0 inf"),
        (lambda p: _edit_weights(p, "inf"), r"model\.safetensors: 1 tensor\(s\) hold non-finite weights, e\.g\. '[^']+' \(0 NaN, 1 inf"),
        (lambda p: _edit_config(p, lambda d: d["config"].update(vocab_size=5)), r"tokenizer\.json: \d+ tokens but"),
        (
            lambda p: (p / WEIGHTS_FILE).write_bytes((p / WEIGHTS_FILE).read_bytes()[:300]),
            r"model\.safetensors: cannot read the weights",
        ),
        (lambda p: (p / TOKENIZER_FILE).write_text('{"format_version": 1, "type": "bpe"}'), r"tokenizer\.json: tokenizer must be"),
        (
            lambda p: (p / STATS_FILE).write_text('{"format_version": 1, "features": {"action": {"mean": [1]}}}'),
            r"normalization\.json: statistics entry 'action' lacks 'std'",
        ),
    ],
)
def test_bad_checkpoints_fail_clearly(saved, corrupt, message):
    _, _, path = saved
    corrupt(path)
    with pytest.raises(CheckpointError, match=message):
        load_pretrained(path)


def test_wrong_variant_and_not_a_directory(saved, tmp_path):
    _, _, path = saved
    with pytest.raises(CheckpointError, match="checkpoint is variant 'forcevla2', expected 'pi0'"):
        load_pretrained(path, variant="pi0")
    with pytest.raises(CheckpointError, match="not a checkpoint directory"):
        load_pretrained(tmp_path / "nowhere")
    assert issubclass(CheckpointError, ValueError)


def test_weights_of_another_variant_fail_clearly(tmp_path):
    pi0, _ = _policy("pi0")
    full, _ = _policy("forcevla2")
    a = pi0.save_pretrained(tmp_path / "pi0")
    b = full.save_pretrained(tmp_path / "full")
    (a / WEIGHTS_FILE).write_bytes((b / WEIGHTS_FILE).read_bytes())
    with pytest.raises(CheckpointError, match=r"weights are of variant 'forcevla2' but config\.json says 'pi0'"):
        load_pretrained(a)


@pytest.mark.parametrize("variant", ["pi0_f", "forcevla"])
def test_a_checkpoint_with_the_former_zscored_wrench_loads_as_trained(tmp_path, variant):
    """pi0_f and forcevla z-scored the wrench before every variant shared FORCE_SCALE."""
    from fvla_drake.policy.configuration import make_config, variant_pathway

    assert variant_pathway(variant)["force_norm"] == "scale" == variant_pathway("forcevla2")["force_norm"]
    policy, _ = _policy(variant)
    path = policy.save_pretrained(tmp_path / "old")
    doc = json.loads((path / "config.json").read_text())
    doc["config"]["force_norm"] = "zscore"
    (path / "config.json").write_text(json.dumps(doc))
    assert load_pretrained(path).config.force_norm == "zscore"
    doc["config"]["force_norm"] = "quantile"                  # never in the table: refused
    (path / "config.json").write_text(json.dumps(doc))
    with pytest.raises(CheckpointError, match="force_norm='quantile'"):
        load_pretrained(path)
    assert make_config(variant).force_norm == "scale"
