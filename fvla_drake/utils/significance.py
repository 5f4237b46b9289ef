"""How sure a success rate is, and whether two methods differ: Wilson intervals and paired tests.

A table of 20 trials per task cannot tell 70 % from 85 %; every rate the project reports carries
its 95 % interval so a reader can see that (issue 23), and a difference between two methods
evaluated on the same seeds is tested on the pairs, not on the two rates:

- `wilson_interval(k, n)`: the Wilson score interval of a binomial rate (Wilson 1927; the
  interval Brown, Cai & DasGupta 2001 recommend for small n): 18 of 20 is 69.9-97.2 %, and
  0 of 20 is 0-16.1 %, where the normal approximation would claim 0-0 %.
- `sign_test(gained, lost)`: the exact two-sided McNemar test on the discordant pairs (trials
  one method solved and the other did not, on the same task and seed): under "no difference"
  each discordant pair goes either way with probability 1/2. 14 gained and 5 lost give p = 0.064.
- `paired_comparison(a, b)`: pairs two evaluations' trials by (task, seed, perturbation) and
  returns the counts and p per task and over all of them.

Pure Python (math.comb), so the numbers are the same on every machine.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping

Z_95 = 1.959963984540054
"""The standard normal's 97.5 % quantile: a two-sided 95 % interval."""


def _check_counts(successes: int, trials: int) -> None:
    if isinstance(successes, bool) or isinstance(trials, bool) or int(successes) != successes \
            or int(trials) != trials:
        raise ValueError(f"successes and trials must be whole numbers, got {successes!r} of {trials!r}")
    if trials < 1:
        raise ValueError(f"an interval needs at least one trial, got trials={trials}")
    if not 0 <= successes <= trials:
        raise ValueError(f"successes must lie in [0, trials], got {successes} of {trials}")


def wilson_interval(successes: int, trials: int, z: float = Z_95) -> tuple[float, float]:
    """The Wilson score interval (lower, upper) of the rate `successes / trials`, both in [0, 1].

    Raises:
        ValueError: `trials` < 1, `successes` outside [0, trials] or not whole numbers.
    """
    _check_counts(successes, trials)
    n = float(trials)
    p = successes / n
    z2 = z * z
    denom = 1.0 + z2 / n
    centre = (p + z2 / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z2 / (4 * n * n)) / denom
    # the exact ends at 0 and n (rounding could leave them 1e-17 off)
    lower = 0.0 if successes == 0 else max(0.0, centre - half)
    upper = 1.0 if successes == trials else min(1.0, centre + half)
    return lower, upper


def interval_text(interval: Iterable[float] | None) -> str:
    """"70-97" (percent, rounded to whole points) for an interval of rates; "-" for None."""
    if interval is None:
        return "-"
    lo, hi = interval
    return f"{100 * lo:.0f}–{100 * hi:.0f}"


def sign_test(gained: int, lost: int) -> float:
    """The exact two-sided sign (McNemar) test's p for `gained` against `lost` discordant pairs.

    p = P(|X - n/2| >= |gained - n/2|) for X ~ Binomial(n = gained + lost, 1/2); 1.0 without
    discordant pairs (nothing tells the methods apart).
    """
    for name, v in (("gained", gained), ("lost", lost)):
        if isinstance(v, bool) or int(v) != v or v < 0:
            raise ValueError(f"{name} must be a whole number >= 0, got {v!r}")
    n = int(gained) + int(lost)
    if n == 0:
        return 1.0
    k = min(int(gained), int(lost))
    tail = sum(math.comb(n, i) for i in range(k + 1))
    return min(1.0, 2 * tail / 2 ** n)


def rate_intervals(summary: Mapping) -> dict:
    """The 95 % Wilson intervals of an evaluation summary (`fvla_drake.eval.summarize`'s shape):
    {"per_task": {task: [lower, upper] or None}, "average": [lower, upper] or None}.

    The average's interval is the pooled trials' (every task's trials together), which is the
    interval of the average rate when the tasks have equal trial counts; with unequal counts the
    average of the rates is not the pooled rate, and the average's interval is None.
    """
    per_task, counts = {}, []
    for task, row in summary["per_task"].items():
        n, k = int(row.get("trials", 0)), row.get("successes")
        if n < 1 or k is None:
            per_task[task] = None
            continue
        per_task[task] = [round(x, 4) for x in wilson_interval(int(k), n)]
        counts.append((int(k), n))
    average = None
    if counts and len({n for _, n in counts}) == 1:
        average = [round(x, 4) for x in wilson_interval(sum(k for k, _ in counts), sum(n for _, n in counts))]
    return {"per_task": per_task, "average": average}


def _outcomes(episodes: Iterable[Mapping]) -> dict[tuple, bool]:
    out: dict[tuple, bool] = {}
    for e in episodes:
        key = (e["task"], int(e["seed"]), e.get("perturb"))
        if key in out:
            raise ValueError(f"trial {key} appears twice in one evaluation; its episodes.jsonl is not one run")
        out[key] = bool(e["success"])
    return out


def paired_comparison(a: Iterable[Mapping], b: Iterable[Mapping], tasks: Iterable[str] | None = None) -> dict:
    """Method A against method B on the trials both ran (same task, seed and perturbation).

    `a` and `b` are trial summaries (episodes.jsonl lines: "task", "seed", "success",
    "perturb"). Returns {"per_task": {task: {...}}, "all": {...}}, each with "pairs", "both",
    "neither", "a_only" (A solved, B failed), "b_only" and "p" (the exact sign test on a_only
    against b_only). Tasks listed in `tasks` (default: the tasks both ran, in A's order).

    Raises:
        ValueError: the two evaluations share no trial (another seed range or perturbation:
            a paired test does not apply), or one lists a trial twice.
    """
    oa, ob = _outcomes(a), _outcomes(b)
    common = [k for k in oa if k in ob]
    if not common:
        raise ValueError("the two evaluations share no trial (task, seed, perturbation): a paired test needs "
                         "both methods run on the same seeds")
    order = list(dict.fromkeys(k[0] for k in common)) if tasks is None else list(tasks)

    def counts(keys: list[tuple]) -> dict:
        c = {"pairs": len(keys), "both": 0, "neither": 0, "a_only": 0, "b_only": 0}
        for k in keys:
            sa, sb = oa[k], ob[k]
            c["both" if sa and sb else "a_only" if sa else "b_only" if sb else "neither"] += 1
        c["p"] = round(sign_test(c["a_only"], c["b_only"]), 4)
        return c

    per_task = {t: counts([k for k in common if k[0] == t]) for t in order if any(k[0] == t for k in common)}
    return {"per_task": per_task, "all": counts([k for k in common if k[0] in per_task])}


def p_text(p: float) -> str:
    """A p-value as a table shows it: two significant digits, "< 0.001" below that."""
    return "< 0.001" if p < 0.001 else f"{p:.2g}" if p < 0.1 else f"{p:.2f}"
