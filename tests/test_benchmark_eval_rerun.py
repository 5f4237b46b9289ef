"""benchmarks/eval_rerun.py: a committed evaluation rerun with its own arguments and compared trial
by trial (what reproduces across CPU kinds, issue 25 item 10)."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[1] / "benchmarks"
sys.path.insert(0, str(BENCH))          # the script imports its neighbour `common`
_spec = importlib.util.spec_from_file_location("eval_rerun", BENCH / "eval_rerun.py")
er = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(er)


def _trial(task, seed, force, wall, success=True):
    return {"task": task, "seed": seed, "policy": "expert", "success": success,
            "failure": "none" if success else "timeout", "wall_time_s": wall, "max_force_N": force,
            "details": {"decided_at_s": 3.2}}


def test_compare_ignores_wall_time_and_names_what_differs():
    ref = {("a", 1): _trial("a", 1, 10.0, 5.0), ("a", 2): _trial("a", 2, 12.0, 5.0),
           ("b", 1): _trial("b", 1, 20.0, 5.0)}
    new = {("a", 1): _trial("a", 1, 10.0, 9.9),            # only the wall time differs
           ("a", 2): _trial("a", 2, 12.5, 5.0),             # a force differs
           ("b", 1): _trial("b", 1, 20.0, 5.0, success=False),
           ("c", 1): _trial("c", 1, 1.0, 1.0)}
    new[("b", 1)]["details"] = {"decided_at_s": 3.3}
    r = er.compare(ref, new)
    assert (r["compared"], r["identical"], r["differing"], r["same_outcome"]) == (3, 1, 2, 2)
    assert r["extra_in_rerun"] == [["c", 1]] and r["missing_in_rerun"] == []
    assert r["max_abs_difference"]["max_force_N"] == pytest.approx(0.5)
    assert r["max_abs_difference"]["details.decided_at_s"] == pytest.approx(0.1)
    by_seed = {(d["task"], d["seed"]): d for d in r["differing_trials"]}
    assert by_seed[("a", 2)] == {"task": "a", "seed": 2, "fields": ["max_force_N"], "same_outcome": True}
    assert by_seed[("b", 1)]["same_outcome"] is False and "success" in by_seed[("b", 1)]["fields"]


def test_the_command_repeats_the_committed_run(tmp_path):
    run = {"policy": "expert", "perturb": "base_drop", "tasks": ["press_bottle"], "trials": 20,
           "seed_start": 1_000_000, "time_limit": None,
           "execution": {"replan_every": 5, "temporal_ensemble": True, "transition_every_step": False,
                         "transition_threshold": 0.7, "replan_on_prompt_change": False}}
    cmd = er.eval_command(run, tmp_path, tmp_path / "out", 2)
    text = " ".join(cmd[1:])
    assert text.startswith("-m fvla_drake.eval --policy expert --tasks press_bottle --trials 20 --seed-start 1000000")
    for flag in ("--perturb base_drop", "--replan-every 5", "--temporal-ensemble", "--transition-at-replan-only",
                 "--transition-threshold 0.7", "--no-replan-on-prompt-change", "--workers 2"):
        assert flag in text
    assert "--time-limit" not in text


def test_bad_arguments_are_named(tmp_path, capsys):
    with pytest.raises(SystemExit):
        er.main([str(tmp_path), "--out", str(tmp_path / "o")])
    assert "no run.json" in capsys.readouterr().err
    (tmp_path / "run.json").write_text(json.dumps({"policy": "expert", "tasks": ["press_bottle"], "trials": 1,
                                                   "seed_start": 1_000_000}))
    (tmp_path / "episodes.jsonl").write_text("")
    with pytest.raises(SystemExit):
        er.main([str(tmp_path), "--out", str(tmp_path / "o"), "--tasks", "clean_vase"])
    assert "clean_vase not in the reference's tasks" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        er.main([str(tmp_path), "--out", str(tmp_path / "o"), "--code", str(tmp_path)])
    assert "no fvla_drake/eval.py" in capsys.readouterr().err


def test_only_shared_fields_are_compared_and_the_digest_counts_bit_identity():
    old = {("a", 1): _trial("a", 1, 10.0, 5.0), ("a", 2): _trial("a", 2, 11.0, 5.0)}
    new = {k: {**v, "force_log_sha256": f"d{k[1]}"} for k, v in old.items()}
    r = er.compare(old, new)                      # a reference from before the digest
    assert r["identical"] == 2 and r["fields_in_one_only"] == ["force_log_sha256"]
    assert r["force_log_compared"] == 0
    again = {("a", 1): {**new[("a", 1)]}, ("a", 2): {**new[("a", 2)], "force_log_sha256": "other"}}
    r = er.compare(new, again)
    assert (r["force_log_compared"], r["force_log_identical"], r["identical"]) == (2, 1, 1)
    assert r["differing_trials"] == [{"task": "a", "seed": 2, "fields": ["force_log_sha256"], "same_outcome": True}]


def test_the_reference_cpu_is_its_own_rerun_record_or_its_commands(tmp_path):
    ref = tmp_path / "results" / "a"
    ref.mkdir(parents=True)
    assert er.committed_cpu(ref) is None
    (tmp_path / "results" / "commands.sh").write_text("# made on Intel(R) Xeon(R) Processor @ 2.00GHz, 2 cores\n")
    assert er.committed_cpu(ref) == "Intel(R) Xeon(R) Processor @ 2.00GHz"
    (ref / "comparison.json").write_text(json.dumps({"cpu": "AMD EPYC"}))      # the folder is itself a rerun
    assert er.committed_cpu(ref) == "AMD EPYC"
