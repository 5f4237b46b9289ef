"""fvla_drake.traces: the same trial run by several policies, its force and routing traces."""

from __future__ import annotations

import json

import numpy as np
import pytest

from fvla_drake.traces import main


def test_traces_of_two_demonstrators_on_one_seed(tmp_path, capsys):
    out = tmp_path / "traces"
    assert main(["--policy", "hybrid=expert", "--policy", "position=expert_position_only",
                 "--tasks", "press_bottle", "--seed", "3", "--out", str(out)]) == 0
    data = json.loads((out / "traces.json").read_text())
    hybrid, position = (data["tasks"]["press_bottle"][k] for k in ("hybrid", "position"))
    assert hybrid["summary"]["seed"] == position["summary"]["seed"] == 3
    assert hybrid["summary"]["success"] and not position["summary"]["success"]
    t, f, f_cmd = (np.asarray(hybrid[k]) for k in ("t_s", "force_N", "force_command_N"))
    assert np.all(np.diff(t) > 0) and len(t) == len(f) == len(f_cmd) == len(hybrid["subtask_index"])
    # the hybrid demonstrator commands the press force (20.2 N measured) and the measured force
    # follows it: overshoot 13 %, then within 0.1 N over the second half of the press
    assert f_cmd.max() > 15.0
    press = np.flatnonzero(f_cmd >= 0.99 * f_cmd.max())
    assert len(press) >= 10
    settled = press[len(press) // 2:]
    assert np.abs(f[settled] - f_cmd[settled]).max() < 0.5
    assert f[press].max() < 1.3 * f_cmd.max()
    assert np.max(np.asarray(position["force_command_N"])) == 0.0   # position-only: never a force
    assert np.all(np.diff(hybrid["subtask_index"]) >= 0) and hybrid["subtask_index"][-1] >= 3
    assert (out / "force_traces.png").stat().st_size > 1000
    assert not (out / "routing_episode.png").exists()          # no policy logs MoE gates
    # a second call keeps the finished task instead of rerunning it
    capsys.readouterr()
    assert main(["--policy", "hybrid=expert", "--policy", "position=expert_position_only",
                 "--tasks", "press_bottle", "--seed", "3", "--out", str(out)]) == 0
    assert "kept" in capsys.readouterr().out


@pytest.mark.parametrize("argv, message", [
    (["--policy", "a=expert", "--tasks", "fold_laundry"], "unknown task"),
    (["--policy", "a=expert", "--policy", "a=expert_position_only"], "names must differ"),
    (["--policy", "=expert"], "NAME=PATH"),
    (["--policy", "x=/no/such/checkpoint"], "no checkpoint directory"),
])
def test_bad_arguments_exit_2(tmp_path, capsys, argv, message):
    assert main(argv + ["--out", str(tmp_path)]) == 2
    assert message in capsys.readouterr().err


def test_routing_by_subtask_averages_each_subtasks_frames():
    from fvla_drake.traces import routing_by_subtask, routing_subtasks_markdown

    groups = {g: {e: [0.0] * 4 for e in ("visual", "state", "force")} for g in ("visual", "text", "state", "force")}
    groups["state"]["force"] = [0.0, 0.0, 0.4, 0.2]           # the force expert takes state tokens in subtask 1
    groups["force"]["force"] = [0.7, 0.7, 0.7, None]           # a frame without the token: left out of the mean
    tr = {"t_s": [0.1, 0.2, 0.3, 0.4], "subtask_index": [0, 0, 1, 1],
          "routing": {"t_s": [0.1, 0.2, 0.3, 0.4], "groups": groups}}
    r = routing_by_subtask(tr)
    assert set(r) == {0, 1}
    assert r[0]["state"]["force"] == 0.0 and r[1]["state"]["force"] == 0.3
    assert r[1]["force"]["force"] == 0.7
    assert routing_by_subtask({"t_s": [0.1], "subtask_index": [0]}) is None
    md = routing_subtasks_markdown({"seed": 7, "tasks": {"press_bottle": {"P": tr}}})
    assert "| press_bottle | approach |" in md and "| press_bottle | touch |" in md and "0.00 / 0.00 / 0.30" in md
