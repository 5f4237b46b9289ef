"""The seed ranges: one definition (fvla_drake.seeds), and the boundary each command enforces.

No evaluation trial may repeat a training scene: the dataset generator refuses a run whose seeds
reach EVAL_SEED_START, and the evaluation refuses a learned policy's seeds below it.
"""

from __future__ import annotations

import re

import pytest

import fvla_drake.eval as ev
from fvla_drake import seeds
from fvla_drake.data import generate
from fvla_drake.policy.testing import save_tiny_checkpoint


def test_every_command_reads_the_ranges_from_fvla_drake_seeds():
    import fvla_drake.calibrate as calibrate
    import fvla_drake.experiments as experiments
    import fvla_drake.traces as traces

    assert seeds.EVAL_SEED_START == 1_000_000
    assert 0 < seeds.DEV_DATA_SEED_START < seeds.EVAL_SEED_START < seeds.DEV_SEED_START
    for module in (ev, calibrate, experiments, traces):
        assert module.EVAL_SEED_START is seeds.EVAL_SEED_START, module.__name__
    assert generate.EVALUATION_SEED_START is seeds.EVAL_SEED_START
    assert ev.DEV_SEED_START is seeds.DEV_SEED_START and calibrate.DEV_SEED_START is seeds.DEV_SEED_START
    # no module defines a seed range of its own
    for module in (ev, calibrate, experiments, traces, generate):
        source = open(module.__file__).read()
        assert not re.search(r"SEED_START\s*(:\s*int\s*)?=\s*[\d(]", source), module.__name__


def test_generate_accepts_999_999_as_its_top_seed_and_refuses_the_first_evaluation_seed():
    top = seeds.EVAL_SEED_START - 1
    generate.check_seed_range(top, 1, max_tries=1)                          # seed 999,999: fine
    assert generate.largest_seed(top - 4, 1, max_tries=5) == top
    generate.check_seed_range(top - 4, 1, max_tries=5)
    with pytest.raises(generate.GenerationUsageError, match="reaches seed 1000000, but seeds >= 1000000 are evaluation"):
        generate.check_seed_range(seeds.EVAL_SEED_START, 1, max_tries=1)
    with pytest.raises(generate.GenerationUsageError, match="reaches seed 1000000"):
        generate.check_seed_range(top - 3, 1, max_tries=5)                  # the 5th try would reach it


def test_eval_refuses_a_learned_policy_below_the_evaluation_seeds_and_accepts_the_first(tmp_path, monkeypatch, capsys):
    ckpt = save_tiny_checkpoint(tmp_path / "ckpt")
    ran = []
    monkeypatch.setattr(ev, "_init_worker", lambda *a: None)
    monkeypatch.setattr(ev, "_run_trial", lambda job: ran.append(job[1]) or {
        "task": job[0], "seed": job[1], "success": True, "failure": None, "details": {}})
    argv = ["--policy", str(ckpt), "--tasks", "press_bottle", "--trials", "1", "--workers", "1"]
    with pytest.raises(SystemExit) as e:
        ev.main(argv + ["--seed-start", str(seeds.EVAL_SEED_START - 1), "--out", str(tmp_path / "a")])
    assert e.value.code == 2 and "overlaps the dataset's seeds (< 1000000)" in capsys.readouterr().err
    assert not (tmp_path / "a").exists() and ran == []
    assert ev.main(argv + ["--seed-start", str(seeds.EVAL_SEED_START), "--out", str(tmp_path / "b")]) == 0
    assert ran == [seeds.EVAL_SEED_START]
    # the scripted demonstrators are no learned policy: any seed
    assert ev.main(["--policy", "expert", "--tasks", "press_bottle", "--trials", "1", "--workers", "1",
                    "--seed-start", "3", "--out", str(tmp_path / "c")]) == 0
