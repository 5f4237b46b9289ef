"""The whole loop connects: generate demonstrations, train a few steps, evaluate the checkpoint.

This checks that the pipeline connects, not that the tiny policy succeeds.
"""

import json
import subprocess
import sys


def _run(*args, timeout=600):
    p = subprocess.run([sys.executable, "-m", *args], capture_output=True, text=True, timeout=timeout)
    assert p.returncode == 0, p.stderr[-3000:]
    return p


def test_generate_train_evaluate(tmp_path):
    data, run, ev = tmp_path / "data", tmp_path / "run", tmp_path / "eval"
    _run("fvla_drake.data.generate", "--tasks", "press_bottle", "--episodes-per-task", "1", "--out", str(data),
         "--seed", "0", "--workers", "1", "--no-progress")
    info = json.loads((data / "meta" / "info.json").read_text())
    assert info["total_episodes"] == 1 and info["total_frames"] > 50
    _run("fvla_drake.train", "--config", "forcevla2", "--tiny", "--data", str(data), "--out", str(run),
         "--steps", "3", "--batch-size", "4", "--save-every", "3", "--log-every", "1", "--threads", "1",
         "--num-workers", "0", "--no-progress")
    assert (run / "final" / "config.json").is_file() and (run / "final" / "model.safetensors").is_file()
    # (the test calibrates on its own demonstrations; real calibrations use held-out ones)
    _run("fvla_drake.calibrate", str(run / "final"), "--data", str(data), "--write", "--threads", "1", "--no-progress")
    threshold = json.loads((run / "final" / "execution.json").read_text())["execution"]["transition_threshold"]
    _run("fvla_drake.eval", "--policy", str(run / "final"), "--tasks", "all", "--trials", "1", "--workers", "1",
         "--time-limit", "1.5", "--out", str(ev))
    summary = json.loads((ev / "summary.json").read_text())
    assert set(summary["per_task"]) == {"press_bottle", "clean_vase", "clean_board", "retrieve_plate", "assemble_gears"}
    for row in summary["per_task"].values():
        assert row["trials"] == 1
    assert summary["execution"]["transition_threshold"] == threshold     # the checkpoint's own
    assert summary["trials_run_now"] == 5 and summary["trial_wall_time_s_sum"] > 0
    episodes = [json.loads(line) for line in (ev / "episodes.jsonl").read_text().splitlines()]
    assert all(e["seed"] >= 1_000_000 for e in episodes)
    assert all("routing" in e["details"] for e in episodes)      # the MoE's gates were logged

    # Every setting stored in execution.json is the evaluation's default; a flag overrides it.
    doc = json.loads((run / "final" / "execution.json").read_text())
    doc["execution"].update({"temporal_ensemble": True, "replan_every": 3})
    (run / "final" / "execution.json").write_text(json.dumps(doc))
    cases = [([], {"temporal_ensemble": True, "replan_every": 3}),
             (["--no-temporal-ensemble", "--replan-every", "2"], {"temporal_ensemble": False, "replan_every": 2})]
    for flags, expected in cases:
        out = tmp_path / f"eval_{len(flags)}"
        _run("fvla_drake.eval", "--policy", str(run / "final"), "--tasks", "press_bottle", "--trials", "1",
             "--workers", "1", "--time-limit", "0.5", "--out", str(out), *flags)
        execution = json.loads((out / "summary.json").read_text())["execution"]
        assert {k: execution[k] for k in expected} == expected
        assert execution["transition_threshold"] == threshold
