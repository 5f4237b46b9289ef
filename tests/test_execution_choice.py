"""The execution choice on development seeds (fvla_drake.execution_choice) and its place in the
sweep: the candidates evaluated on development seeds only, the best written into the run's
execution.json with the calibrated threshold kept, and the evaluation after it."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from fvla_drake.execution_choice import (EXECUTION_CANDIDATES, ExecutionChoiceError, candidate_flags, choose,
                                         is_chosen, main, write_choice)
from fvla_drake.experiments import Sweep
from fvla_drake.seeds import DEV_SEED_START, EVAL_SEED_START

TASKS = ["press_bottle", "clean_vase"]


def fake_candidate(folder: Path, name: str, solved: dict[str, list[bool]], seed_start: int = DEV_SEED_START,
                   policy: str = "runs/x/final") -> None:
    """An fvla_drake.eval output of candidate `name`: per task, the outcome of each seed."""
    folder.mkdir(parents=True, exist_ok=True)
    trials = len(next(iter(solved.values())))
    per_task = {t: {"trials": len(v), "successes": sum(v), "success_rate": sum(v) / len(v), "failures": {}}
                for t, v in solved.items()}
    execution = {"replan_every": 5, "temporal_ensemble": False, "transition_threshold": 0.85,
                 **EXECUTION_CANDIDATES[name]}
    (folder / "summary.json").write_text(json.dumps({
        "per_task": per_task, "trials_per_task": trials, "seed_start": seed_start, "perturb": None,
        "policy": policy, "execution": execution,
        "average_success_rate": sum(v["success_rate"] for v in per_task.values()) / len(per_task)}))
    (folder / "episodes.jsonl").write_text("".join(
        json.dumps({"task": t, "seed": seed_start + i, "success": ok}) + "\n"
        for t, v in solved.items() for i, ok in enumerate(v)))


def checkpoint(tmp_path: Path) -> Path:
    ck = tmp_path / "ck"
    ck.mkdir()
    (ck / "config.json").write_text("{}")
    (ck / "execution.json").write_text(json.dumps({"execution": {"transition_threshold": 0.85},
                                                    "calibration": {"data": "data/dev"}}))
    return ck


def test_the_candidates_flags_set_every_field_explicitly():
    assert candidate_flags("replan5") == ["--replan-every", "5", "--no-temporal-ensemble"]
    assert candidate_flags("ensemble") == ["--replan-every", "5", "--temporal-ensemble"]
    assert list(EXECUTION_CANDIDATES)[0] == "replan5"         # the default first: it wins ties
    with pytest.raises(ExecutionChoiceError, match="unknown execution candidate"):
        candidate_flags("replan3")


def test_the_best_candidate_is_chosen_and_merged_into_execution_json(tmp_path):
    evals = tmp_path / "evals"
    fake_candidate(evals / "replan5", "replan5", {"press_bottle": [True, False, False, False], "clean_vase": [False] * 4})
    fake_candidate(evals / "ensemble", "ensemble", {"press_bottle": [True, True, True, False], "clean_vase": [True, False, False, False]})
    r = choose(evals, trials=4)
    assert r["chosen"] == "ensemble" and r["execution"] == {"replan_every": 5, "temporal_ensemble": True}
    assert r["paired"]["replan5"]["a_only"] == 3 and r["paired"]["replan5"]["b_only"] == 0
    assert "2,000,000-2,000,003" in r["text"] and "ensemble 50 %" in r["text"]
    ck = checkpoint(tmp_path)
    assert not is_chosen(ck)
    write_choice(ck, r)
    doc = json.loads((ck / "execution.json").read_text())
    assert doc["execution"] == {"transition_threshold": 0.85, "replan_every": 5, "temporal_ensemble": True}
    assert doc["calibration"] == {"data": "data/dev"} and set(doc["execution_choice"]) == {"temporal_ensemble"}
    assert is_chosen(ck)


def test_a_tie_keeps_the_default(tmp_path):
    evals = tmp_path / "evals"
    same = {"press_bottle": [True, False], "clean_vase": [False, True]}
    fake_candidate(evals / "replan5", "replan5", same)
    fake_candidate(evals / "ensemble", "ensemble", {"press_bottle": [False, True], "clean_vase": [True, False]})
    assert choose(evals, trials=2)["chosen"] == "replan5"


def test_evaluation_seeds_unfinished_runs_and_wrong_settings_are_refused(tmp_path):
    ok = {"press_bottle": [True, False], "clean_vase": [False, False]}
    evals = tmp_path / "evals"
    fake_candidate(evals / "replan5", "replan5", ok)
    with pytest.raises(ExecutionChoiceError, match="no finished evaluation of candidate 'ensemble'.*--seed-start 2000000"):
        choose(evals, trials=2)
    fake_candidate(evals / "ensemble", "ensemble", ok, seed_start=EVAL_SEED_START)
    with pytest.raises(ExecutionChoiceError, match="never chosen on evaluation seeds"):
        choose(evals, trials=2)
    fake_candidate(evals / "ensemble", "replan5", ok)          # ran the other candidate's settings
    with pytest.raises(ExecutionChoiceError, match="not candidate 'ensemble'"):
        choose(evals, trials=2)
    fake_candidate(evals / "ensemble", "ensemble", ok)
    with pytest.raises(ExecutionChoiceError, match="3 asked"):
        choose(evals, trials=3)
    fake_candidate(evals / "ensemble", "ensemble", ok, policy="runs/other/final")
    with pytest.raises(ExecutionChoiceError, match="different checkpoints"):
        choose(evals, trials=2)
    fake_candidate(evals / "ensemble", "ensemble", ok)
    (evals / "ensemble" / "run.json").write_text(json.dumps({"time_limit": 4.0}))
    with pytest.raises(ExecutionChoiceError, match="smoke test"):
        choose(evals, trials=2)


def test_the_cli_writes_the_choice_and_names_problems(tmp_path, capsys):
    evals = tmp_path / "evals"
    ck = checkpoint(tmp_path)
    assert main([str(ck), "--evals", str(evals), "--trials", "2", "--write"]) == 2
    assert "no finished evaluation" in capsys.readouterr().err
    assert not is_chosen(ck)
    for name in EXECUTION_CANDIDATES:
        fake_candidate(evals / name, name, {"press_bottle": [name == "ensemble", False], "clean_vase": [False, False]})
    assert main([str(ck), "--evals", str(evals), "--trials", "2", "--write"]) == 0
    last = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert last["chosen"] == "ensemble" and is_chosen(ck)
    assert json.loads((evals / "choice.json").read_text())["chosen"] == "ensemble"


def test_the_sweep_chooses_the_execution_of_main_runs_before_their_evaluation(tmp_path):
    s = Sweep(data=tmp_path / "ds", runs=tmp_path / "runs", results=tmp_path / "results", python="python",
              main_steps=300, ablation_steps=100, execution_trials=3)
    plan = [c for _, c in s.plan(["main_table"])]
    final = str(tmp_path / "runs/pi0-300/final")
    dev = [c for c in plan if "fvla_drake.eval" in c and c[c.index("--policy") + 1] == final
           and c[c.index("--seed-start") + 1] == str(DEV_SEED_START)]
    assert [Path(c[c.index("--out") + 1]).name for c in dev] == list(EXECUTION_CANDIDATES)
    assert all(c[c.index("--trials") + 1] == "3" for c in dev)
    choice = next(i for i, c in enumerate(plan) if "fvla_drake.execution_choice" in c and c[3] == final)
    table = next(i for i, c in enumerate(plan) if "fvla_drake.eval" in c and c[c.index("--out") + 1].endswith("eval/pi0"))
    assert plan.index(dev[-1]) < choice < table
    # ablation runs keep the defaults unless asked; "none" skips the choice
    assert not any("fvla_drake.execution_choice" in c for _, c in s.plan(["fp_me_cm"]))
    s.choose_execution = "all"
    assert any("fvla_drake.execution_choice" in c for _, c in s.plan(["fp_me_cm"]))
    s.choose_execution = "none"
    assert not any("fvla_drake.execution_choice" in c for _, c in s.plan(["main_table"]))
    # a run whose execution.json records the choice is not chosen again
    s.choose_execution = "main"
    Path(final).mkdir(parents=True)
    write_choice(Path(final), {"execution": {"replan_every": 5, "temporal_ensemble": False}, "text": "t"})
    assert not any("execution_choice" in " ".join(c) or "execution_dev" in " ".join(c)
                   for _, c in s.plan(["main_table"]) if final in " ".join(c))


def test_the_report_says_how_each_row_was_executed(tmp_path):
    s = Sweep(data=tmp_path / "ds", runs=tmp_path / "runs", results=tmp_path / "results", python="python")
    for row, execution in (("forcevla2", {"replan_every": 5, "temporal_ensemble": True, "transition_threshold": 0.85}),
                           ("pi0", {"replan_every": 5, "temporal_ensemble": False})):
        out = tmp_path / "results/main_table/eval" / row
        out.mkdir(parents=True)
        (out / "summary.json").write_text(json.dumps({
            "per_task": {"press_bottle": {"trials": 20, "successes": 10, "success_rate": 0.5, "failures": {}}},
            "average_success_rate": 0.5, "trials_per_task": 20, "overload_failures": 0, "execution": execution}))
    s.report(["main_table"])
    table = (tmp_path / "results/main_table/table.md").read_text()
    assert "| ForceVLA2 | ACT temporal ensemble (a chunk every step), s_t threshold 0.85 |" in table
    assert "| π0 | a chunk every 5 steps |" in table
