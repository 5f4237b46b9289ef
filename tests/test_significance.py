"""Wilson intervals and the paired sign test (fvla_drake.utils.significance) against values
computed by hand and from their definitions, and their clear errors on bad counts."""

from __future__ import annotations

import math

import pytest

from fvla_drake.utils.significance import (interval_text, p_text, paired_comparison, rate_intervals,
                                           sign_test, wilson_interval)


def test_wilson_interval_matches_the_issue_and_the_formula():
    lo, hi = wilson_interval(18, 20)
    assert interval_text((lo, hi)) == "70–97"                     # the issue's example
    assert lo == pytest.approx(0.69897, abs=1e-5) and hi == pytest.approx(0.97213, abs=1e-5)
    # the ends: 0 of n is [0, u] with u = z^2 / (n + z^2), never [0, 0]
    z2 = 1.959963984540054 ** 2
    assert wilson_interval(0, 20) == (0.0, pytest.approx(z2 / (20 + z2)))
    assert wilson_interval(20, 20) == (pytest.approx(20 / (20 + z2)), 1.0)
    # symmetric in successes and failures, and narrower with more trials at the same rate
    a, b = wilson_interval(3, 20), wilson_interval(17, 20)
    assert a[0] == pytest.approx(1 - b[1]) and a[1] == pytest.approx(1 - b[0])
    assert wilson_interval(30, 200)[1] - wilson_interval(30, 200)[0] < a[1] - a[0]


@pytest.mark.parametrize("k,n", [(-1, 20), (21, 20), (0, 0), (1.5, 20), (True, 20)])
def test_wilson_interval_refuses_counts_that_are_not_a_rate(k, n):
    with pytest.raises(ValueError, match="successes|trial"):
        wilson_interval(k, n)


def test_sign_test_is_the_exact_binomial_tail():
    # 14 gained, 5 lost: results/execution_eval's figure, p = 0.06
    assert sign_test(14, 5) == pytest.approx(2 * sum(math.comb(19, i) for i in range(6)) / 2 ** 19)
    assert round(sign_test(14, 5), 3) == 0.064
    assert sign_test(5, 14) == sign_test(14, 5)
    assert sign_test(0, 0) == 1.0 and sign_test(3, 3) == 1.0
    assert sign_test(18, 0) == pytest.approx(2 / 2 ** 18)
    with pytest.raises(ValueError, match="gained"):
        sign_test(-1, 2)
    assert p_text(0.0004) == "< 0.001" and p_text(0.0636) == "0.064" and p_text(0.29) == "0.29"


def trial(task, seed, ok, perturb=None):
    return {"task": task, "seed": seed, "success": ok, "perturb": perturb}


def test_paired_comparison_pairs_by_task_seed_and_perturbation():
    a = [trial("press_bottle", s, True) for s in range(10)] + [trial("clean_vase", s, s < 2) for s in range(10)]
    b = [trial("press_bottle", s, s < 3) for s in range(10)] + [trial("clean_vase", s, s in (1, 5)) for s in range(10)]
    b.append(trial("press_bottle", 99, True))                       # only B ran it: not a pair
    c = paired_comparison(a, b)
    assert c["per_task"]["press_bottle"] == {"pairs": 10, "both": 3, "neither": 0, "a_only": 7, "b_only": 0,
                                             "p": round(sign_test(7, 0), 4)}
    assert c["per_task"]["clean_vase"]["a_only"] == 1 and c["per_task"]["clean_vase"]["b_only"] == 1
    assert c["all"]["pairs"] == 20 and c["all"]["a_only"] == 8 and c["all"]["b_only"] == 1
    with pytest.raises(ValueError, match="share no trial"):
        paired_comparison(a, [trial("press_bottle", s, True, "base_drop") for s in range(10)])
    with pytest.raises(ValueError, match="twice"):
        paired_comparison(a + a[:1], b)


def test_rate_intervals_of_a_summary_pool_the_average_only_for_equal_trials():
    s = {"per_task": {"press_bottle": {"trials": 20, "successes": 18}, "clean_vase": {"trials": 20, "successes": 0},
                      "clean_board": {"trials": 0, "successes": 0}}}
    r = rate_intervals(s)
    assert r["per_task"]["clean_board"] is None
    assert r["per_task"]["press_bottle"] == [round(x, 4) for x in wilson_interval(18, 20)]
    assert r["average"] == [round(x, 4) for x in wilson_interval(18, 40)]
    s["per_task"]["clean_vase"]["trials"] = 10
    assert rate_intervals(s)["average"] is None
