"""The ForceVLA2 checkpoint committed in fvla_drake/checkpoints/forcevla2 (issue 7): it loads,
stays within the repository's size limit, carries its model card and calibrated threshold, and
is what a scenario runs by default. Skipped only while no checkpoint has shipped."""

from __future__ import annotations

import json

import pytest

from fvla_drake.policy_runtime import CHECKPOINTS_DIR, read_execution
from fvla_drake.scenarios.common import SHIPPED_DEFAULT, build_parser
from fvla_drake.ship import MAX_SHIPPED_MB, dir_mb

SHIPPED = CHECKPOINTS_DIR / SHIPPED_DEFAULT

pytestmark = pytest.mark.skipif(not SHIPPED.is_dir(), reason="no checkpoint shipped yet")


def test_shipped_checkpoint_loads_as_forcevla2_within_the_size_limit():
    from fvla_drake.policy import load_pretrained

    assert dir_mb(SHIPPED) <= MAX_SHIPPED_MB
    policy = load_pretrained(SHIPPED, variant="forcevla2")
    assert policy.config.variant == "forcevla2"
    card = (SHIPPED / "MODEL_CARD.md").read_text()
    assert "fvla_drake.train" in card and "forcevla2" in card
    threshold = read_execution(SHIPPED).get("transition_threshold")
    assert threshold is not None and 0.3 <= threshold <= 0.95


def test_a_scenario_runs_the_shipped_policy_by_default(capsys):
    from fvla_drake.scenarios.common import main

    assert build_parser("press_bottle").parse_args([]).policy == SHIPPED_DEFAULT
    assert main("press_bottle", ["--seed", "1", "--no-html", "--quiet"]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["policy"] == SHIPPED_DEFAULT and summary["task"] == "press_bottle"
    assert summary["sim_time_s"] > 0.5 and isinstance(summary["success"], bool)
