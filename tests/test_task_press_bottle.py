"""press_bottle: the success check on constructed states, and short demonstrator episodes."""

import json

import numpy as np
import pytest
from pydrake.systems.analysis import Simulator

from fvla_drake.config import StationConfig
from fvla_drake.scenarios.common import main as scenario_main
from fvla_drake.station import build_station
from fvla_drake.tasks import get_task
from fvla_drake.tasks.runner import run_episode


@pytest.fixture(scope="module")
def built():
    task = get_task("press_bottle")
    inst = task.sample(4)
    station = build_station(StationConfig(cameras=[]), add_objects=lambda p, pr: task.add_objects(p, pr, inst),
                            add_systems=lambda b, parts: task.add_systems(b, parts, inst))
    return task, inst, station


def _judge(built, compression_m, fault=0.0, duration=1.5):
    """Runs the monitor alone on a constant plant state with the cap compressed."""
    task, inst, station = built
    monitor = task.make_monitor(station, inst)
    ctx = monitor.CreateDefaultContext()
    plant = station.plant
    x = plant.GetPositionsAndVelocities(plant.CreateDefaultContext())
    x[plant.GetJointByName("bottle_cap_slide").position_start()] = -compression_m
    monitor.GetInputPort("plant_state").FixValue(ctx, x)
    monitor.GetInputPort("controller_fault").FixValue(ctx, [fault])
    sim = Simulator(monitor, ctx)
    sim.AdvanceTo(duration)
    return monitor.outcome(sim.get_context(), timed_out=True)


def test_force_in_the_window_for_a_second_is_success(built):
    k = built[1].params["stiffness"]
    out = _judge(built, 20.0 / k)
    assert out.success and out.failure == "none"
    assert out.details["longest_hold_s"] >= 1.0


@pytest.mark.parametrize("force", [10.0, 30.0])
def test_force_outside_the_window_fails(built, force):
    out = _judge(built, force / built[1].params["stiffness"])
    assert not out.success and out.failure == "force_out_of_window"


def test_too_short_a_hold_is_not_success(built):
    out = _judge(built, 20.0 / built[1].params["stiffness"], duration=0.8)
    assert not out.success


def test_an_overload_fault_fails_the_trial(built):
    out = _judge(built, 20.0 / built[1].params["stiffness"], fault=1.0)
    assert not out.success and out.failure == "overload"


def test_stiffness_is_hidden_and_drawn_over_an_8x_range():
    task = get_task("press_bottle")
    ks = [task.sample(s).params["stiffness"] for s in range(200)]
    lo, hi = task.cfg.stiffness_range_N_per_m
    assert hi / lo >= 8 and min(ks) >= lo and max(ks) <= hi
    assert max(ks) / min(ks) > 6
    assert task.sample(7).params == task.sample(7).params      # seeded
    with pytest.raises(ValueError, match="no perturbation 'shake'"):
        task.sample(0, "shake")


def test_hybrid_demonstrator_succeeds_and_position_only_misses_the_window():
    hybrid = run_episode("press_bottle", 0)
    assert hybrid.summary["success"], hybrid.summary
    assert hybrid.summary["subtasks_completed"] == hybrid.summary["subtasks_total"] == 4
    blind = run_episode("press_bottle", 0, policy="expert_position_only", time_limit_s=9.0)
    assert not blind.summary["success"] and blind.summary["failure"] == "force_out_of_window"


def test_base_drop_perturbation_drops_the_stand_and_the_demonstrator_still_succeeds():
    def check(t, d):
        check.dropped |= d["station"].extras["stand_driver"].dropped(
            d["station"].extras["stand_driver"].GetMyContextFromRoot(d["context"]))
    check.dropped = False
    r = run_episode("press_bottle", 1, perturb="base_drop", on_step=check)
    assert check.dropped
    assert r.summary["success"], r.summary


def test_scenario_command_prints_the_summary_as_its_last_line(capsys):
    assert scenario_main("press_bottle", ["--seed", "2", "--policy", "expert", "--no-html", "--quiet"]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert set(summary) == {"task", "seed", "policy", "perturb", "success", "failure", "sim_time_s", "wall_time_s",
                            "max_force_N", "subtasks_completed", "subtasks_total"}
    assert summary["task"] == "press_bottle" and summary["seed"] == 2 and summary["success"]


def test_scenario_progress_in_a_log_is_one_line_per_subtask(capsys):
    assert scenario_main("press_bottle", ["--seed", "2", "--policy", "expert", "--no-html"]) == 0
    lines = capsys.readouterr().err.splitlines()          # captured: not a terminal
    shown = [ln for ln in lines if " subtask " in ln]
    assert "\r" not in "".join(lines)
    names = [ln.split(" subtask ")[1].split()[1] for ln in shown]
    assert names == ["approach", "touch", "press", "release", "done"][:len(names)] and len(names) >= 4, names


def test_scenario_runs_the_position_only_demonstrator(capsys):
    assert scenario_main("press_bottle", ["--seed", "2", "--policy", "expert_position_only",
                                          "--no-html", "--quiet"]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["policy"] == "expert_position_only"


def test_scenario_default_is_the_shipped_forcevla2_when_present(tmp_path, monkeypatch):
    import fvla_drake.policy_runtime as runtime
    from fvla_drake.scenarios.common import SHIPPED_DEFAULT, build_parser

    monkeypatch.setattr(runtime, "CHECKPOINTS_DIR", tmp_path)
    assert build_parser("press_bottle").parse_args([]).policy == "expert"
    (tmp_path / SHIPPED_DEFAULT).mkdir()
    assert build_parser("press_bottle").parse_args([]).policy == SHIPPED_DEFAULT


def test_scenario_names_a_missing_checkpoint(capsys):
    with pytest.raises(SystemExit) as e:
        scenario_main("press_bottle", ["--policy", "no_such_checkpoint", "--no-html", "--quiet"])
    assert e.value.code == 2 and "no_such_checkpoint" in capsys.readouterr().err


@pytest.mark.parametrize("argv", [["--perturb", "nope"], ["--seed", "-3"], ["--bogus"]])
def test_scenario_command_rejects_bad_arguments_with_exit_code_2(argv):
    with pytest.raises(SystemExit) as e:
        scenario_main("press_bottle", argv + ["--no-html", "--quiet"])
    assert e.value.code == 2


def test_unknown_task_is_a_clear_error():
    with pytest.raises(ValueError, match="unknown task 'wash_dishes'"):
        get_task("wash_dishes")
    assert scenario_main("wash_dishes", []) == 2
