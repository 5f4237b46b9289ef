"""`fvla_drake.eval`'s output folder: nothing lost, nothing mixed.

The trials themselves are replaced by a stub (`_run_trial`) that records which trials were run,
so these tests check the bookkeeping (resume, refusals, torn logs, the lock) in milliseconds;
test_policy_system.py and test_end_to_end.py run real trials.
"""

import json

import pytest

from fvla_drake.benchmark import BENCHMARK_VERSION
import fvla_drake.eval as ev
from fvla_drake.seeds import EVAL_SEED_START
from fvla_drake.systems.policy_system import PolicyExecutionConfig
from fvla_drake.utils.lock import FolderLock

BASE = ["--policy", "expert", "--tasks", "press_bottle", "--workers", "1"]


def _record(task, seed, success=True):
    return {"task": task, "seed": seed, "success": success, "failure": None if success else "timeout",
            "wall_time_s": 1.0, "policy": "expert", "details": {}}


@pytest.fixture
def trials(monkeypatch):
    """The trials run (task, seed), in order; each succeeds on even seeds."""
    ran = []

    def fake(job):
        task, seed = job[0], job[1]
        ran.append((task, seed))
        return _record(task, seed, success=seed % 2 == 0)

    monkeypatch.setattr(ev, "_run_trial", fake)
    monkeypatch.setattr(ev, "_init_worker", lambda *a: None)
    return ran


def _files(out):
    return {p.name: p.read_bytes() for p in out.iterdir() if p.is_file() and p.name != ".fvla.lock"}


def _refused(capsys, argv, message):
    with pytest.raises(SystemExit) as e:
        ev.main(argv)
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert message in err, err
    return err


def test_resume_continues_exactly_the_requested_trials(tmp_path, trials, capsys):
    out = tmp_path / "eval"
    assert ev.main(BASE + ["--trials", "2", "--out", str(out)]) == 0
    assert trials == [("press_bottle", EVAL_SEED_START), ("press_bottle", EVAL_SEED_START + 1)]
    finished = _files(out)
    # another seed start, trial count or task list would mix two runs in one table: refused, untouched
    for flags, what in ((["--trials", "2", "--seed-start", str(EVAL_SEED_START + 100)], "seed_start"),
                        (["--trials", "3"], "trials"),
                        (["--trials", "2", "--tasks", "press_bottle,clean_vase"], "tasks")):
        err = _refused(capsys, BASE + flags + ["--out", str(out), "--resume"], "other settings")
        assert what in err
        assert _files(out) == finished
    # the same arguments: nothing to run, the same summary
    assert ev.main(BASE + ["--trials", "2", "--out", str(out), "--resume"]) == 0
    assert len(trials) == 2
    summary = json.loads((out / "summary.json").read_text())
    assert summary["per_task"]["press_bottle"]["trials"] == 2 and summary["trials_run_now"] == 0
    assert summary["per_task"]["press_bottle"]["successes"] == 1


def test_resume_of_an_older_folder_checks_its_trials(tmp_path, trials, capsys):
    out = tmp_path / "eval"
    out.mkdir()
    # a run.json from before seeds and counts were recorded, and a log with trials at other seeds
    defaults = PolicyExecutionConfig()
    execution = {k: getattr(defaults, k) for k in ("replan_every", "temporal_ensemble", "transition_every_step",
                                                   "transition_threshold", "replan_on_prompt_change")}
    (out / "run.json").write_text(json.dumps({"policy": "expert", "perturb": None, "time_limit": None,
                                              "execution": execution, "benchmark_version": BENCHMARK_VERSION}))
    log = "".join(json.dumps(_record("press_bottle", s)) + "\n" for s in (EVAL_SEED_START + 5, EVAL_SEED_START + 6))
    (out / "episodes.jsonl").write_text(log)
    _refused(capsys, BASE + ["--trials", "2", "--out", str(out), "--resume"], "outside the requested")
    assert (out / "episodes.jsonl").read_text() == log and trials == []


def test_a_run_of_another_benchmark_version_is_not_resumed(tmp_path, trials, capsys):
    out = tmp_path / "eval"
    assert ev.main(BASE + ["--trials", "1", "--out", str(out)]) == 0
    settings = json.loads((out / "run.json").read_text())
    assert settings["benchmark_version"] == BENCHMARK_VERSION
    assert json.loads((out / "summary.json").read_text())["benchmark_version"] == BENCHMARK_VERSION
    assert (out / "table.md").read_text().startswith(f"Benchmark v{BENCHMARK_VERSION}.")
    del settings["benchmark_version"]                       # what a v1 evaluation wrote
    (out / "run.json").write_text(json.dumps(settings))
    err = _refused(capsys, BASE + ["--trials", "1", "--out", str(out), "--resume"], "other settings")
    assert "benchmark_version: 1 -> 2" in err and len(trials) == 1


def test_a_finished_folder_is_never_deleted_by_a_bad_or_missing_flag(tmp_path, trials, capsys):
    out = tmp_path / "eval"
    assert ev.main(BASE + ["--trials", "1", "--out", str(out)]) == 0
    finished = _files(out)
    assert set(finished) == {"episodes.jsonl", "summary.json", "table.md", "run.json"}
    _refused(capsys, BASE + ["--trials", "1", "--out", str(out)], "not empty; pass --resume")
    _refused(capsys, BASE + ["--trials", "1", "--time-limit", "0", "--out", str(out)], "--time-limit must be > 0")
    _refused(capsys, BASE + ["--trials", "1", "--time-limit", "0", "--out", str(out), "--resume"], "--time-limit")
    _refused(capsys, BASE + ["--trials", "1", "--out", str(out), "--resume", "--overwrite"], "pass one")
    _refused(capsys, BASE + ["--trials", "0", "--out", str(out), "--overwrite"], ">= 1")
    assert _files(out) == finished and len(trials) == 1
    # --overwrite replaces the results
    assert ev.main(BASE + ["--trials", "2", "--seed-start", str(EVAL_SEED_START + 10), "--out", str(out),
                           "--overwrite"]) == 0
    lines = (out / "episodes.jsonl").read_text().splitlines()
    assert [json.loads(x)["seed"] for x in lines] == [EVAL_SEED_START + 10, EVAL_SEED_START + 11]
    assert json.loads((out / "run.json").read_text())["seed_start"] == EVAL_SEED_START + 10
    assert not [p for p in out.iterdir() if p.name.endswith(".tmp")]


def test_a_torn_last_line_is_dropped_with_a_warning_and_rerun(tmp_path, trials, capsys):
    out = tmp_path / "eval"
    assert ev.main(BASE + ["--trials", "3", "--out", str(out)]) == 0
    log = out / "episodes.jsonl"
    lines = log.read_text().splitlines()
    log.write_text(lines[0] + "\n" + lines[1] + "\n" + lines[2][:25])       # killed while appending
    trials.clear()
    assert ev.main(BASE + ["--trials", "3", "--out", str(out), "--resume"]) == 0
    assert "torn last line" in capsys.readouterr().err
    assert trials == [("press_bottle", EVAL_SEED_START + 2)]
    assert [json.loads(x) for x in log.read_text().splitlines()] == [json.loads(x) for x in lines]
    assert json.loads((out / "summary.json").read_text())["per_task"]["press_bottle"]["trials"] == 3


def test_a_damaged_log_is_refused_not_guessed(tmp_path, trials, capsys):
    out = tmp_path / "eval"
    assert ev.main(BASE + ["--trials", "2", "--out", str(out)]) == 0
    log = out / "episodes.jsonl"
    lines = log.read_text().splitlines()
    log.write_text(lines[0][:20] + "\n" + lines[1] + "\n")
    _refused(capsys, BASE + ["--trials", "2", "--out", str(out), "--resume"], "line 1 is malformed")


def test_a_folder_in_use_is_refused(tmp_path, trials, capsys):
    out = tmp_path / "eval"
    with FolderLock(out, "another eval"):
        _refused(capsys, BASE + ["--trials", "1", "--out", str(out)], "in use by pid")
    assert trials == []
    assert ev.main(BASE + ["--trials", "1", "--out", str(out)]) == 0       # released: free again


def test_ray_address_without_the_ray_backend_is_refused(tmp_path, capsys):
    out = tmp_path / "eval"
    _refused(capsys, BASE + ["--ray-address", "auto", "--out", str(out)], "--ray-address needs --backend ray")
    assert not out.exists()


def test_each_trial_carries_the_digest_of_its_force_log():
    """A rerun of a trial gives the same digest; any other sensed wrench, another one."""
    import numpy as np
    ev._init_worker("expert", {})
    job = ("press_bottle", ev.EVAL_SEED_START, None, None, 1.0)      # the first second of a trial
    a, b = ev._run_trial(job), ev._run_trial(job)
    assert len(a["force_log_sha256"]) == 16 and a["force_log_sha256"] == b["force_log_sha256"]
    times, wrench = np.arange(4) / 300.0, np.zeros((6, 4))
    digest = ev.force_log_digest((times, wrench))
    wrench[2, 3] = np.nextafter(0.0, 1.0)                                # one sample, one ulp
    assert ev.force_log_digest((times, wrench)) != digest
