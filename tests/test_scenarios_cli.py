"""The scenario command's output files: checked before the trial, the summary printed whatever
happens to them, the summary file written atomically.

The trial itself is replaced by a stub (these tests are about the files, not the physics); the
stub counts the trials it was asked to run, so that a refusal "before the trial" is checked.
"""

import errno
import importlib
import json
import os
from pathlib import Path

import pytest

import fvla_drake.tasks.runner as runner
import fvla_drake.utils.atomic as atomic
from fvla_drake.scenarios.common import main

SUMMARY = {"task": "press_bottle", "seed": 2, "policy": "expert", "perturb": None, "success": True,
           "failure": "none", "sim_time_s": 7.5, "wall_time_s": 1.0, "max_force_N": 20.0,
           "subtasks_completed": 4, "subtasks_total": 4, "details": {"decided_at_s": 5.0}}


class _Trials:
    """Stands in for the runner: `during` runs inside the trial (e.g. to break a path)."""

    def __init__(self):
        self.ran = 0
        self.during = None
        self.html_error = None

    def _run(self, html):
        self.ran += 1
        if self.during is not None:
            self.during()
        return runner.EpisodeResult(summary=json.loads(json.dumps(SUMMARY)))

    def make_episode_sim(self, task_name, seed, html=None, **kw):
        trials = self

        class Sim:
            def write_html(self):
                if trials.html_error is not None:
                    raise trials.html_error
                html.parent.mkdir(parents=True, exist_ok=True)
                html.write_text("<!DOCTYPE html>")
                return html
        sim = Sim()
        sim.html = html
        return sim

    def simulate_episode(self, sim, progress=None, on_step=None, write_html=True):
        return self._run(sim.html)

    def run_episode(self, task_name, seed, html=None, **kw):      # the runner before the split
        result = self._run(html)
        if html is not None:
            result.html = self.make_episode_sim(task_name, seed, html=html).write_html()
        return result


@pytest.fixture
def trials(monkeypatch):
    t = _Trials()
    monkeypatch.setattr(runner, "make_episode_sim", t.make_episode_sim, raising=False)
    monkeypatch.setattr(runner, "simulate_episode", t.simulate_episode, raising=False)
    monkeypatch.setattr(runner, "run_episode", t.run_episode)
    return t


def _run(argv, capsys):
    code = main("press_bottle", ["--policy", "expert", "--seed", "2", "--quiet", *argv])
    out, err = capsys.readouterr()
    return code, out, err


def test_a_summary_path_under_a_file_is_refused_before_the_trial(tmp_path, trials, capsys):
    blocker = tmp_path / "results"
    blocker.write_text("a file where a folder should be")
    target = blocker / "s.json"
    with pytest.raises(SystemExit) as e:
        main("press_bottle", ["--policy", "expert", "--no-html", "--quiet", "--summary", str(target)])
    err = capsys.readouterr().err
    assert e.value.code == 2
    assert f"--summary {target}" in err and "is not a directory" in err
    assert "Traceback" not in err
    assert trials.ran == 0


def test_an_html_path_that_is_a_folder_is_refused_before_the_trial(tmp_path, trials, capsys):
    with pytest.raises(SystemExit) as e:
        main("press_bottle", ["--policy", "expert", "--quiet", "--html", str(tmp_path)])
    err = capsys.readouterr().err
    assert e.value.code == 2
    assert f"--html {tmp_path}" in err and "is a directory" in err
    assert trials.ran == 0


def test_paths_in_missing_folders_are_accepted_and_written(tmp_path, trials, capsys):
    summary, html = tmp_path / "a" / "b" / "s.json", tmp_path / "c" / "r.html"
    code, out, err = _run(["--summary", str(summary), "--html", str(html)], capsys)
    assert code == 0 and trials.ran == 1
    assert json.loads(summary.read_text()) == SUMMARY                     # with its details
    assert json.loads(out.strip().splitlines()[-1]) == {k: v for k, v in SUMMARY.items() if k != "details"}
    assert html.read_text().startswith("<!DOCTYPE html>")


def test_a_summary_that_fails_to_write_after_the_trial_is_an_error_line_and_the_summary_is_printed(
        tmp_path, trials, capsys):
    target = tmp_path / "out" / "s.json"
    trials.during = lambda: (tmp_path / "out").write_text("appeared during the trial")
    code, out, err = _run(["--no-html", "--summary", str(target)], capsys)
    assert code == 1 and trials.ran == 1
    assert json.loads(out.strip().splitlines()[-1])["seed"] == 2            # the summary is not lost
    assert f"error: could not write the summary --summary {target}" in err
    assert "Traceback" not in err


def test_a_replay_that_fails_to_write_does_not_lose_the_summary(tmp_path, trials, capsys):
    trials.html_error = PermissionError(errno.EACCES, "Permission denied")
    summary = tmp_path / "s.json"
    code, out, err = _run(["--html", str(tmp_path / "r.html"), "--summary", str(summary)], capsys)
    assert code == 1
    assert "error: could not write the replay --html" in err and "Permission denied" in err
    assert json.loads(out.strip().splitlines()[-1])["task"] == "press_bottle"
    assert json.loads(summary.read_text())["seed"] == 2                   # the other file is still written


def test_a_failed_summary_write_leaves_the_previous_file_whole(tmp_path, trials, capsys, monkeypatch):
    target = tmp_path / "s.json"
    target.write_text('{"previous": true}\n')

    def half_then_full_disk(path, data):
        with open(path, "wb") as f:
            f.write(data[: len(data) // 2])
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(atomic, "write_file_synced", half_then_full_disk)
    code, out, err = _run(["--no-html", "--summary", str(target)], capsys)
    assert code == 1 and "No space left on device" in err
    assert target.read_text() == '{"previous": true}\n'
    assert os.listdir(tmp_path) == ["s.json"]                              # no staging file left
    assert json.loads(out.strip().splitlines()[-1])["seed"] == 2


def test_the_same_file_for_html_and_summary_is_refused(tmp_path, trials, capsys):
    path = tmp_path / "x"
    with pytest.raises(SystemExit) as e:
        main("press_bottle", ["--policy", "expert", "--quiet", "--html", str(path), "--summary", str(path)])
    assert e.value.code == 2 and "same file" in capsys.readouterr().err and trials.ran == 0


def test_unwritable_reason(tmp_path):
    from fvla_drake.scenarios.common import unwritable_reason

    (tmp_path / "f").write_text("")
    assert unwritable_reason(tmp_path / "new" / "deeper" / "x.json") is None
    assert unwritable_reason(tmp_path / "f") is None                       # replaced
    assert unwritable_reason(tmp_path / "f" / "x.json") == f"{tmp_path / 'f'} is not a directory"
    assert unwritable_reason(tmp_path) == "it is a directory"
    if os.geteuid() != 0:                                                  # root writes anywhere
        ro = tmp_path / "ro"
        ro.mkdir(mode=0o500)
        assert unwritable_reason(ro / "x.json") == f"the folder {ro} is not writable"


def test_a_station_config_with_an_unknown_key_is_refused_before_the_trial(tmp_path, trials, capsys):
    yaml_file = tmp_path / "station.yaml"
    yaml_file.write_text("controller:\n  kp_nul: 5.0\n")
    with pytest.raises(SystemExit) as e:
        main("press_bottle", ["--policy", "expert", "--no-html", "--quiet", "--station-config", str(yaml_file)])
    err = capsys.readouterr().err
    assert e.value.code == 2 and "unknown key 'kp_nul'" in err and str(yaml_file) in err
    assert trials.ran == 0


def test_console_entry_points_are_declared_and_the_scenario_one_dispatches(capsys, monkeypatch):
    import tomllib
    from fvla_drake.scenarios import common
    scripts = tomllib.loads((Path(__file__).resolve().parents[1] / "pyproject.toml").read_text())["project"]["scripts"]
    assert scripts == {"fvla-generate": "fvla_drake.data.generate:main", "fvla-train": "fvla_drake.cli:train",
                       "fvla-eval": "fvla_drake.eval:main", "fvla-scenario": "fvla_drake.scenarios.common:scenario_cli"}
    for target in scripts.values():
        module, func = target.split(":")
        assert callable(getattr(importlib.import_module(module), func))
    seen = []
    monkeypatch.setattr(common, "main", lambda task, argv: seen.append((task, argv)) or 0)
    assert common.scenario_cli(["press_bottle", "--seed", "4"]) == 0 and seen == [("press_bottle", ["--seed", "4"])]
    assert common.scenario_cli([]) == 2 and "fvla-scenario TASK" in capsys.readouterr().out



def test_the_same_file_for_video_and_html_is_refused(tmp_path, trials, capsys):
    path = tmp_path / "x"
    with pytest.raises(SystemExit) as e:
        main("press_bottle", ["--policy", "expert", "--quiet", "--html", str(path), "--video", str(path)])
    err = capsys.readouterr().err
    assert e.value.code == 2 and "--html and --video name the same file" in err and trials.ran == 0


def test_a_video_path_under_a_file_is_refused_before_the_trial(tmp_path, trials, capsys):
    (tmp_path / "f").write_text("x")
    with pytest.raises(SystemExit) as e:
        main("press_bottle", ["--policy", "expert", "--quiet", "--video", str(tmp_path / "f" / "v.mp4")])
    assert e.value.code == 2 and "--video" in capsys.readouterr().err and trials.ran == 0


def test_the_default_scene_is_an_evaluation_scene_not_a_training_one(tmp_path, trials, monkeypatch, capsys):
    from fvla_drake.seeds import DEV_DATA_SEED_START, DEV_SEED_START, EVAL_SEED_START
    seen = []
    make = trials.make_episode_sim
    monkeypatch.setattr(runner, "make_episode_sim",
                        lambda task_name, seed, html=None, **kw: seen.append((seed, html)) or make(task_name, seed, html),
                        raising=False)
    monkeypatch.chdir(tmp_path)
    assert main("press_bottle", ["--policy", "expert", "--quiet"]) == 0
    (seed, html), = seen
    assert EVAL_SEED_START <= seed < DEV_SEED_START and not seed < DEV_DATA_SEED_START
    assert html == Path("out") / f"press_bottle_seed{seed}.html"
