"""The benchmark's seed ranges: the one place they are defined.

Every random draw of a scene comes from a seed. The ranges are disjoint so that no evaluation trial
repeats a training scene and no setting is chosen on the seeds a table reports:

| range                                  | used for                                                    |
|----------------------------------------|-------------------------------------------------------------|
| 0 .. DEV_DATA_SEED_START - 1            | training demonstrations (`fvla_drake.data.generate --seed`) |
| DEV_DATA_SEED_START .. EVAL_SEED_START-1| development demonstrations (calibration of a checkpoint)    |
| EVAL_SEED_START .. DEV_SEED_START - 1   | reported evaluations (`fvla_drake.eval`)                     |
| DEV_SEED_START ..                       | development closed-loop checks (settings under test)        |

`fvla_drake.data.generate` refuses to reach EVAL_SEED_START; `fvla_drake.eval` refuses seeds below it
for a learned policy; `fvla_drake.calibrate` refuses development data drawn from the evaluation range.
"""

from __future__ import annotations

DEV_DATA_SEED_START = 500_000
"""First seed of the development demonstrations (`--seed 500000` in the README's commands)."""
EVAL_SEED_START = 1_000_000
"""First evaluation seed. Dataset seeds are below it (fvla_drake.data.generate refuses them)."""
DEV_SEED_START = 2_000_000
"""First seed of development checks (a checkpoint's progress, a closed-loop setting under test):
disjoint from the training seeds and from the reported evaluation's EVAL_SEED_START + trials,
so nothing is ever chosen by looking at the seeds a table reports."""
SCENARIO_DEFAULT_SEED = EVAL_SEED_START
"""The scenario commands' default scene (`python -m fvla_drake.scenarios.<task>` without `--seed`):
the first evaluation scene, so a newcomer's first trial is never one the shipped checkpoint trained
on, and its outcome is the committed evaluation's trial of that seed (for the shipped v2 checkpoint:
results/v2_main/main_table/eval/forcevla2)."""


def evaluation_seed_episodes(episodes) -> list[int]:
    """The seeds of the `episodes` (objects with a `.seed`, None where unknown) drawn from the
    reported-evaluation range (EVAL_SEED_START .. DEV_SEED_START - 1): a dataset that a setting is
    chosen on (calibration, development losses) must hold none of them."""
    return [int(ep.seed) for ep in episodes
            if ep.seed is not None and EVAL_SEED_START <= int(ep.seed) < DEV_SEED_START]
