"""The ForceVLA2 checkpoint committed in fvla_drake/checkpoints/forcevla2 (issue 7): it is there
(a missing checkpoint fails these tests, it does not skip them), loads, stays within the
repository's size limit, carries its model card and calibrated threshold, is what a scenario runs
by default, and reproduces its known closed-loop outcomes on development seeds."""

from __future__ import annotations

import json

import pytest

from fvla_drake.policy.modeling import load_pretrained
from fvla_drake.policy_runtime import CHECKPOINTS_DIR, load_policy_for_scenarios, read_execution
from fvla_drake.scenarios.common import SHIPPED_DEFAULT, build_parser, main
from fvla_drake.ship import MAX_SHIPPED_MB, dir_mb
from fvla_drake.tasks.runner import run_episode

SHIPPED = CHECKPOINTS_DIR / SHIPPED_DEFAULT


# Development-seed trials with the checkpoint's own execution settings (execution.json: the
# temporal ensemble, threshold 0.9), measured with this code: the trials of
# results/v2_main/execution_dev/forcevla2-feaadad330-30000/ensemble, from which these weights were
# shipped (the v2 ForceVLA2, results/v2_main/ship_choice): success, subtasks completed, peak
# contact force (N), the trial's end (s). Not here: assemble_gears 2,000,006, the development scene
# where it seats the gear, since a long contact-rich trial is the one whose trajectory differs
# between Intel and AMD machines (docs/reproducibility.md).
KNOWN_OUTCOMES = [
    ("press_bottle", 2_000_000, True, 3, 36.731, 7.5),
    ("clean_vase", 2_000_002, True, 3, 14.495, 10.5),
]
PEAK_FORCE_TOLERANCE_N = 1.0
"""Peak forces differ across machines by ~0.2 N (docs/performance.md); an overload (60 N) or a
chunk executed at the wrong step is far outside this."""
SIM_TIME_TOLERANCE_S = 0.5


def test_the_checkpoint_is_shipped():
    assert SHIPPED.is_dir(), (f"{SHIPPED} is missing: the package's checkpoint is part of the repository "
                              "(git checkout it, or `python -m fvla_drake.ship --run RUN` a trained run)")


def test_shipped_checkpoint_loads_as_forcevla2_within_the_size_limit():
    assert dir_mb(SHIPPED) <= MAX_SHIPPED_MB
    policy = load_pretrained(SHIPPED, variant="forcevla2")
    assert policy.config.variant == "forcevla2"
    card = (SHIPPED / "MODEL_CARD.md").read_text()
    assert "fvla_drake.train" in card and "forcevla2" in card
    threshold = read_execution(SHIPPED).get("transition_threshold")
    assert threshold is not None and 0.3 <= threshold <= 0.95


def test_a_scenario_runs_the_shipped_policy_by_default(capsys):
    assert build_parser("press_bottle").parse_args([]).policy == SHIPPED_DEFAULT
    assert main("press_bottle", ["--seed", "1", "--no-html", "--quiet"]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["policy"] == SHIPPED_DEFAULT and summary["task"] == "press_bottle"
    assert summary["sim_time_s"] > 0.5 and isinstance(summary["success"], bool)


@pytest.fixture(scope="module")
def shipped_policy():
    return load_policy_for_scenarios(SHIPPED_DEFAULT)


@pytest.mark.parametrize("task, seed, success, subtasks, peak_force_N, sim_time_s", KNOWN_OUTCOMES)
def test_closed_loop_outcome_on_development_seeds(shipped_policy, task, seed, success, subtasks,
                                                   peak_force_N, sim_time_s):
    assert shipped_policy.execution.temporal_ensemble and shipped_policy.execution.transition_threshold == 0.9
    s = run_episode(task, seed, policy=shipped_policy).summary
    got = {k: s[k] for k in ("success", "failure", "subtasks_completed", "max_force_N", "sim_time_s")}
    assert s["success"] is success and s["subtasks_completed"] == subtasks, got
    assert abs(s["max_force_N"] - peak_force_N) < PEAK_FORCE_TOLERANCE_N, got
    assert abs(s["sim_time_s"] - sim_time_s) < SIM_TIME_TOLERANCE_S, got
