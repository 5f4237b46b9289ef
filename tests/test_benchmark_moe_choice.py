"""benchmarks/moe_choice.py: each arm is ForceVLA2 with one MoE setting changed, trained, calibrated
and evaluated on development seeds; the report tabulates success and the routing claim."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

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
    assert "--set" not in trains["base"]
    assert "--set moe_aux_loss_weight=0.0" in trains["no_balance"]
    assert "--set moe_phase_gate=true" in trains["phase_gate"]
    assert "--set 'moe_gating=\"softmax\"'" in trains["dense"]
    evals = [l for l in lines if "fvla_drake.eval" in l]
    assert len(evals) == 4 and all(f"--seed-start {DEV_SEED_START}" in l for l in evals)
    assert sum("fvla_drake.calibrate" in l for l in lines) == 4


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
    s = mc.report(ns, ["base", "dense"])
    assert s["arms"]["base"]["final_loss"] == 1.25 and s["arms"]["dense"]["final_loss"] is None
    c = s["arms"]["base"]["claim"]
    assert c["force_expert_on_force_tokens_contact_minus_free"] == 0.2
    assert c["visual_expert_dominates_visual_tokens_in_free_space"] is True
    table = (tmp_path / "out" / "table.md").read_text()
    assert "| base | - | 50 [9–91] | 50 [9–91] | 1.2500 |" in table
    assert "| dense | force | 0.300 / 0.200 | 0.300 / 0.200 | 0.400 / 0.600 |" in table


def test_bad_arguments_exit_2(tmp_path, capsys):
    assert mc.main(_args(tmp_path, "--arms", "nope")) == 2
    assert "unknown nope" in capsys.readouterr().err
    assert mc.main(["--data", str(tmp_path / "none"), "--dev-data", str(tmp_path / "none"), "--plan"]) == 2
    assert "not a dataset" in capsys.readouterr().err
