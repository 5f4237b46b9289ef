"""benchmarks/physics_convergence.py's statistics (the trials themselves are the benchmark's job)."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

_spec = importlib.util.spec_from_file_location(
    "physics_convergence", Path(__file__).resolve().parents[1] / "benchmarks" / "physics_convergence.py")
pc = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(pc)


@pytest.mark.parametrize("b, c, p", [(0, 0, 1.0), (1, 0, 1.0), (5, 0, 0.0625), (3, 3, 1.0), (6, 1, 0.125)])
def test_exact_mcnemar(b, c, p):
    assert pc.mcnemar_p(b, c) == pytest.approx(p)


def _row(seed, setting, success, peak=10.0, mean=5.0):
    return {"task": "t", "seed": seed, "setting": setting, "success": success, "failure": "none" if success else "x",
            "peak_force_N": peak, "mean_contact_force_N": mean, "max_force_jump_N": 1.0,
            "samples_over_overload": 0, "max_penetration_mm": 1.0, "wall_time_s": 1.0, "sim_time_s": 1.0}


def test_paired_changes_and_the_success_test():
    rows = [_row(s, pc.REFERENCE, True) for s in range(10)]
    rows += [_row(s, "lagged_0.5ms", s != 0, peak=11.0) for s in range(10)]    # one seed lost: noise
    rows += [_row(s, "sap_1ms", s < 2, mean=5.1) for s in range(10)]           # eight lost: not noise
    summary, table = pc.summarise(rows, list(pc.SETTINGS), 60.0)
    by = {r["setting"]: r for r in summary}
    half, sap = by["lagged_0.5ms"], by["sap_1ms"]
    assert half["peak_force_change"] == pytest.approx(0.1) and half["discordant"] == [1, 0]
    assert half["success_within_noise"] and not sap["success_within_noise"]
    assert sap["mcnemar_p"] == pytest.approx(2 / 2 ** 8)
    assert sap["mean_contact_force_change"] == pytest.approx(0.02) and sap["forces_within_tolerance"]
    assert "McNemar p" in table and "| ref |" in table
