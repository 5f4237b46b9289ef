"""benchmarks/moe_choice.py: each arm is ForceVLA2 with one MoE setting changed (all given explicitly), trained, calibrated
and evaluated on development seeds; the report tabulates success and the routing claim."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest

from fvla_drake.seeds import DEV_SEED_START

_spec = importlib.util.spec_from_file_location(
    "moe_choice", Path(__file__).resolve().parents[1] / "benchmarks" / "moe_choice.py")
mc = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(mc)


def _datasets(tmp_path: Path) -> tuple[Path, Path]:
    for name in ("train", "dev"):
        (tmp_path / name / "meta").mkdir(parents=True)
        (tmp_path / name / "meta" / "info.json").write_text("{}")
    return tmp_path / "train", tmp_path / "dev"


def _args(tmp_path, *extra):
    train, dev = _datasets(tmp_path)
    return ["--data", str(train), "--dev-data", str(dev), "--runs", str(tmp_path / "runs"),
            "--out", str(tmp_path / "out"), "--steps", "10", "--trials", "2", *extra]


def test_the_plan_changes_one_moe_setting_per_arm_and_evaluates_on_development_seeds(tmp_path, capsys):
    assert mc.main(_args(tmp_path, "--plan")) == 0
    lines = capsys.readouterr().out.splitlines()
    trains = {l.split("]")[0][1:]: l for l in lines if "fvla_drake.train" in l}
    assert set(trains) == set(mc.ARMS)
    assert "--set moe_aux_loss_weight=0.01" in trains["base"] and "--set moe_phase_gate=false" in trains["base"]
    assert "--set moe_aux_loss_weight=0.0" in trains["no_balance"]
    assert "--set moe_phase_gate=true" in trains["phase_gate"]
    assert "--set 'moe_gating=\"softmax\"'" in trains["dense"]
    assert "moe_aux_loss_weight=0.0" in trains["dense_no_balance"] and "softmax" in trains["dense_no_balance"]
    assert all("--threads" not in t for t in trains.values())        # one training at a time: torch's default
    evals = [l for l in lines if "fvla_drake.eval" in l]
    n = len(mc.ARMS)
    assert len(evals) == n and all(f"--seed-start {DEV_SEED_START}" in l for l in evals)
    assert sum("fvla_drake.calibrate" in l for l in lines) == n
    dev = [l for l in lines if "fvla_drake.dev_loss" in l]
    assert len(dev) == n and all("dev_loss/" in l and str(tmp_path / "dev") in l for l in dev)


def test_parallel_trainings_share_the_cores(tmp_path, capsys):
    assert mc.main(_args(tmp_path, "--plan", "--parallel-trainings", "2")) == 0
    trains = [l for l in capsys.readouterr().out.splitlines() if "fvla_drake.train" in l]
    assert trains and all("--threads 1" in t for t in trains)
    assert mc.main(_args(tmp_path / "zero", "--plan", "--parallel-trainings", "0")) == 2
    assert "--parallel-trainings" in capsys.readouterr().err


def test_the_report_gives_success_and_the_routing_claim(tmp_path, capsys):
    args = _args(tmp_path, "--arms", "base,dense")
    ns = mc.argparse.Namespace(data=Path(args[1]), steps=10, trials=2, runs=tmp_path / "runs", out=tmp_path / "out",
                               front_end=None)
    groups = {"free": {"visual": (0.6, 0.2, 0.2), "force": (0.3, 0.3, 0.4)},
              "contact": {"visual": (0.5, 0.3, 0.2), "force": (0.2, 0.2, 0.6)}}
    for arm in ("base", "dense"):
        out = tmp_path / "out" / "eval" / arm
        out.mkdir(parents=True)
        (out / "summary.json").write_text(json.dumps({
            "per_task": {"press_bottle": {"trials": 2, "successes": 1, "success_rate": 0.5}},
            "average_success_rate": 0.5, "trials_per_task": 2}))
        routing = {"frames_free": 10, "frames_in_contact": 10, "groups": {
            grp: {f"{e}_{w}": groups[w][grp][i] for w in ("free", "contact") for i, e in enumerate(("visual", "state", "force"))}
            for grp in ("visual", "force")}}
        (out / "episodes.jsonl").write_text(json.dumps({"task": "press_bottle", "details": {"routing": routing}}) + "\n")
    (tmp_path / "runs" / "base-10").mkdir(parents=True)
    (tmp_path / "runs" / "base-10" / "loss.csv").write_text("step,loss\n5,1.5\n10,1.25\n")
    (tmp_path / "out" / "dev_loss").mkdir()
    for arm, flow in (("base", 0.15), ("dense", 0.125)):
        (tmp_path / "out" / "dev_loss" / f"{arm}.json").write_text(json.dumps(
            {"checkpoints": {f"runs/{arm}-10/final": {"flow_loss": flow, "transition_loss": 0.05}}}))
    s = mc.report(ns, ["base", "dense"])
    assert s["arms"]["base"]["final_loss"] == 1.25 and s["arms"]["dense"]["final_loss"] is None
    assert s["arms"]["dense"]["dev_flow_loss"] == 0.125 and s["chosen"] == "dense"      # the lower dev loss
    c = s["arms"]["base"]["claim"]
    assert c["force_expert_on_force_tokens_contact_minus_free"] == 0.2
    assert c["visual_expert_dominates_visual_tokens_in_free_space"] is True
    table = (tmp_path / "out" / "table.md").read_text()
    assert "| base | - | 0.1500 | 0.0500 | 50 [9–91] | 50 [9–91] | 1.2500 |" in table
    assert "| **dense** (chosen) | moe_gating=softmax | 0.1250 | 0.0500 |" in table
    assert "Chosen by the rule (lowest development flow loss" in table
    assert "| dense | force | 0.300 / 0.200 | 0.300 / 0.200 | 0.400 / 0.600 |" in table


def test_bad_arguments_exit_2(tmp_path, capsys):
    assert mc.main(_args(tmp_path, "--arms", "nope")) == 2
    assert "unknown nope" in capsys.readouterr().err
    assert mc.main(["--data", str(tmp_path / "none"), "--dev-data", str(tmp_path / "none"), "--plan"]) == 2
    assert "not a dataset" in capsys.readouterr().err


def test_parallel_trainings_run_each_arm_and_name_a_failure(tmp_path, monkeypatch):
    import sys
    args = mc.argparse.Namespace(parallel_trainings=2, out=tmp_path / "out")

    def fake(arm, _args, _fe):
        code = "import sys; sys.exit(3)" if arm == "dense" else f"open({str(tmp_path / arm)!r}, 'w').write('ok')"
        return [sys.executable, "-c", code]
    monkeypatch.setattr(mc, "train_command", fake)
    mc.run_trainings(["base", "no_balance"], args, ())
    assert (tmp_path / "base").read_text() == "ok" and (tmp_path / "no_balance").read_text() == "ok"
    assert (tmp_path / "out" / "commands.sh").read_text().count("exit 0") == 2
    with pytest.raises(mc.ExperimentError, match=r"\[dense\] exit 3.*rerun to resume"):
        mc.run_trainings(["dense", "phase_gate"], args, ())
    assert (tmp_path / "phase_gate").read_text() == "ok"       # the other arm still ran
