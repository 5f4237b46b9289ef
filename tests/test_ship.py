"""fvla_drake.ship: a trained run becomes the package's checkpoint, with its model card."""

from __future__ import annotations

import json
import shutil
import stat

import pytest
import torch

from fvla_drake.policy import load_pretrained
from fvla_drake.policy.configuration import tiny_config
from fvla_drake.policy.modeling import build_policy
from fvla_drake.policy.normalize import compute_stats
from fvla_drake.policy.testing import SYNTHETIC_PROMPTS, synthetic_batch
from fvla_drake.ship import main


@pytest.fixture
def run(tmp_path):
    torch.manual_seed(0)
    cfg = tiny_config("forcevla2")
    data = synthetic_batch(cfg, 16, torch.Generator().manual_seed(0))
    stats = compute_stats({k: v.numpy() for k, v in data.items() if isinstance(v, torch.Tensor)})
    policy = build_policy(cfg, list(SYNTHETIC_PROMPTS), stats=stats).eval()
    policy.save_pretrained(tmp_path / "runs/forcevla2-300/final")
    (tmp_path / "runs/forcevla2-300/config.json").write_text(json.dumps({
        "command": ["python", "-m", "fvla_drake.train", "--config", "forcevla2", "--steps", "300"],
        "train": {"steps": 300, "batch_size": 32, "seed": 42, "augment": True},
        "dataset": {"episodes": 10, "frames": 900, "fingerprint": "abc123"}, "device": "cpu"}))
    return tmp_path / "runs/forcevla2-300", policy


def _same_outputs(a, b, atol):
    gen = torch.Generator().manual_seed(1)
    batch = synthetic_batch(a.config, 2, gen)
    pa = a.predict_action_chunk(batch, generator=torch.Generator().manual_seed(7))
    pb = b.predict_action_chunk(batch, generator=torch.Generator().manual_seed(7))
    return all(torch.allclose(pa[k], pb[k], atol=atol) for k in pa if isinstance(pa[k], torch.Tensor))


@pytest.mark.parametrize("dtype, atol", [("float32", 0.0), ("float16", 5e-2)])
def test_ship_writes_a_loadable_checkpoint_and_its_card(tmp_path, run, dtype, atol, capsys):
    path, policy = run
    to = tmp_path / "pkg/checkpoints/forcevla2"
    ev = tmp_path / "results/eval"
    ev.mkdir(parents=True)
    (ev / "summary.json").write_text(json.dumps({"trials_per_task": 20, "per_task": {
        "press_bottle": {"trials": 20, "successes": 19, "success_rate": 0.95, "failures": {"overload": 1}}},
        "average_success_rate": 0.95}))
    (ev / "table.md").write_text("| Method | Press bottle | Avg. |\n|---|---|---|\n| ForceVLA2 | 95.0 | 95.0 |\n")
    assert main(["--run", str(path), "--to", str(to), "--dtype", dtype, "--eval", str(ev)]) == 0
    shipped = load_pretrained(to, variant="forcevla2")
    assert _same_outputs(policy, shipped, atol)
    card = (to / "MODEL_CARD.md").read_text()
    assert "--steps 300" in card and "abc123" in card and "| ForceVLA2 | 95.0 |" in card and "overload 1" in card
    assert f"weights stored as {dtype}" in card
    assert "shipped" in capsys.readouterr().out


def test_float16_halves_the_weights(tmp_path, run):
    path, _ = run
    assert main(["--run", str(path), "--to", str(tmp_path / "a")]) == 0
    assert main(["--run", str(path), "--to", str(tmp_path / "b"), "--dtype", "float16"]) == 0
    a, b = ((tmp_path / d / "model.safetensors").stat().st_size for d in "ab")
    assert b < 0.6 * a


def test_unfinished_or_malformed_runs_are_refused(tmp_path, run, capsys):
    path, _ = run
    assert main(["--run", str(tmp_path / "runs/pi0-300"), "--to", str(tmp_path / "x")]) == 2
    assert "no final/ checkpoint" in capsys.readouterr().err
    assert main(["--run", str(path), "--to", str(tmp_path / "x"), "--dtype", "bfloat16"]) == 2
    assert "--dtype" in capsys.readouterr().err
    assert main(["--run", str(path), "--to", str(tmp_path / "x"), "--eval", str(tmp_path / "none")]) == 2
    assert "no summary.json" in capsys.readouterr().err
    (path / "final/config.json").write_text("{not json")
    assert main(["--run", str(path), "--to", str(tmp_path / "x")]) == 2
    assert "config.json" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


def test_the_calibrated_threshold_travels_with_the_weights(tmp_path, run, capsys):
    from fvla_drake.policy_runtime import EXECUTION_FILE, read_execution

    path, _ = run
    (path / "final" / EXECUTION_FILE).write_text(json.dumps({"execution": {"transition_threshold": 0.55},
                                                             "calibration": {"data": "dev"}}))
    assert main(["--run", str(path), "--to", str(tmp_path / "x")]) == 0
    assert read_execution(tmp_path / "x") == {"transition_threshold": 0.55}
    assert '"transition_threshold": 0.55' in (tmp_path / "x" / "MODEL_CARD.md").read_text()
    (path / "final" / EXECUTION_FILE).write_text('{"execution": {"bogus": 1}}')
    assert main(["--run", str(path), "--to", str(tmp_path / "y")]) == 2
    assert "unknown execution settings" in capsys.readouterr().err and not (tmp_path / "y").exists()


def test_an_existing_checkpoint_is_replaced_only_with_force(tmp_path, run, capsys):
    path, _ = run
    to = tmp_path / "pkg/forcevla2"
    assert main(["--run", str(path), "--to", str(to)]) == 0
    before = {p.name: p.read_bytes() for p in to.iterdir()}
    assert main(["--run", str(path), "--to", str(to), "--dtype", "float16"]) == 2
    assert "already holds a checkpoint; pass --force" in capsys.readouterr().err
    assert {p.name: p.read_bytes() for p in to.iterdir()} == before
    assert main(["--run", str(path), "--to", str(to), "--dtype", "float16", "--force"]) == 0
    assert "weights stored as float16" in (to / "MODEL_CARD.md").read_text()
    assert sorted(p.name for p in to.parent.iterdir()) == ["forcevla2"], "no staging directory left"


def test_shipped_files_keep_the_repository_mode(tmp_path, run):
    path, _ = run
    to = tmp_path / "pkg/forcevla2"
    assert main(["--run", str(path), "--to", str(to)]) == 0
    assert {p.name: stat.S_IMODE(p.stat().st_mode) for p in to.iterdir()} == {
        n: 0o644 for n in ("config.json", "model.safetensors", "normalization.json", "tokenizer.json", "MODEL_CARD.md")}
    (to / "tokenizer.json").chmod(0o664)                 # a mode chosen for the old file is kept
    assert main(["--run", str(path), "--to", str(to), "--force"]) == 0
    assert stat.S_IMODE((to / "tokenizer.json").stat().st_mode) == 0o664
    assert stat.S_IMODE((to / "model.safetensors").stat().st_mode) == 0o644


def test_execution_settings_come_from_the_input_not_a_hand_edit(tmp_path, run, capsys):
    from fvla_drake.policy_runtime import CHECKPOINTS_DIR, EXECUTION_FILE, read_execution

    path, _ = run
    shipped = (CHECKPOINTS_DIR / "forcevla2" / EXECUTION_FILE).read_bytes()
    doc = json.loads(shipped)
    # the run as calibrate left it (the threshold and how it was chosen) ...
    (path / "final" / EXECUTION_FILE).write_text(json.dumps(
        {"execution": {"transition_threshold": doc["execution"]["transition_threshold"]},
         "calibration": doc["calibration"]}, indent=1) + "\n")
    # ... and the setting chosen on development seeds afterwards, with how it was chosen
    chosen = tmp_path / "chosen.json"
    chosen.write_text(json.dumps({"execution": {k: v for k, v in doc["execution"].items() if k != "transition_threshold"},
                                  "execution_choice": doc["execution_choice"]}))
    to = tmp_path / "pkg/forcevla2"
    assert main(["--run", str(path), "--to", str(to), "--execution", str(chosen)]) == 0
    assert (to / EXECUTION_FILE).read_bytes() == shipped           # today's execution.json, regenerated
    card = (to / "MODEL_CARD.md").read_text()
    assert f"`{json.dumps(doc['execution'])}`" in card
    assert "development seeds 2,000,000-2,000,009" in card and "data/forcevla2_dev" in card
    # the package's own file as the input reproduces it too (a run without execution.json)
    (path / "final" / EXECUTION_FILE).unlink()
    assert main(["--run", str(path), "--to", str(to), "--force",
                 "--execution", str(CHECKPOINTS_DIR / "forcevla2" / EXECUTION_FILE)]) == 0
    assert (to / EXECUTION_FILE).read_bytes() == shipped
    # a bare object of settings is accepted; the run's settings stay where not overridden
    (path / "final" / EXECUTION_FILE).write_text('{"execution": {"transition_threshold": 0.55, "replan_every": 5}}')
    chosen.write_text('{"replan_every": 3}')
    assert main(["--run", str(path), "--to", str(to), "--force", "--execution", str(chosen)]) == 0
    assert read_execution(to) == {"transition_threshold": 0.55, "replan_every": 3}


@pytest.mark.parametrize("text, message", [
    ('{"temporal_ensembel": true}', r"unknown execution settings \['temporal_ensembel'\]"),
    ('{"temporal_ensemble": "yes"}', "'temporal_ensemble' must be bool"),
    ('{"replan_every": 0}', "replan_every must be >= 1"),
    ('{"transition_threshold": 1.5}', r"transition_threshold must be in \(0, 1\]"),
    ('{"execution": {}, "execution_choice": {"bogus": "x"}}', "'execution_choice' must map"),
    ("[1, 2]", "expected a JSON object"),
    ("{not json", "malformed JSON"),
])
def test_bad_execution_input_is_refused_before_anything_is_written(tmp_path, run, capsys, text, message):
    import re

    path, _ = run
    bad = tmp_path / "bad.json"
    bad.write_text(text)
    assert main(["--run", str(path), "--to", str(tmp_path / "x"), "--execution", str(bad)]) == 2
    err = capsys.readouterr().err
    assert re.search(message, err), err
    assert not (tmp_path / "x").exists()
