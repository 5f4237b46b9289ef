"""fvla_drake.utils.ray_backend on a local Ray (2 CPUs): results handed over as they finish, the
first failure named and the rest cancelled, a task whose worker died retried, and one that kills
every worker reported. The dataset written through it: tests/test_data_generate.py."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

ray = pytest.importorskip("ray")

from fvla_drake.utils.ray_backend import RAY_MAX_RETRIES, run_on_ray  # noqa: E402


@pytest.fixture(scope="module", autouse=True)
def local_ray():
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield
    ray.shutdown()


def _named(job, exc):
    return RuntimeError(f"job {job}: {type(exc).__name__}: {exc}")


def test_every_result_is_handed_over_once():
    def square(x, offset):
        return {"x": x, "y": x * x + offset}

    seen = []
    results, error = run_on_ray(square, list(range(6)), args=(10,), workers=2, address=None, max_calls=2,
                                on_result=seen.append, on_error=_named)
    assert error is None
    assert sorted(r["x"] for r in results) == list(range(6)) and seen == results
    assert all(r["y"] == r["x"] ** 2 + 10 for r in results)


def test_a_raising_job_is_the_error_and_is_not_retried(tmp_path):
    tries = tmp_path / "tries"

    def job(x, folder):
        if x == 0:
            with open(Path(folder) / "tries", "a") as f:
                f.write("x")
            raise ValueError("the demonstrator failed on every seed")
        return {"x": x}

    results, error = run_on_ray(job, [0], args=(str(tmp_path),), workers=2, address=None, max_calls=5,
                                on_result=None, on_error=_named)
    assert results == []
    assert isinstance(error, RuntimeError) and "job 0: ValueError: the demonstrator failed on every seed" in str(error)
    assert tries.read_text() == "x"


def test_a_dead_worker_is_retried_and_one_that_always_dies_is_reported(tmp_path):
    def dies_once(x, folder):
        marker = Path(folder) / f"died_{x}"
        if not marker.exists():
            marker.write_text("1")
            os._exit(1)  # the worker process dies mid-task, as when killed or out of memory
        return {"x": x}

    results, error = run_on_ray(dies_once, [7], args=(str(tmp_path),), workers=2, address=None, max_calls=5,
                                on_result=None, on_error=_named)
    assert error is None and results == [{"x": 7}]

    def always_dies(x):
        os._exit(1)

    results, error = run_on_ray(always_dies, [3], workers=2, address=None, max_calls=5,
                                on_result=None, on_error=_named)
    assert results == []
    assert f"a Ray worker died running it {RAY_MAX_RETRIES + 1} times" in str(error) and "job 3" in str(error)


def _trials(out: Path) -> list[dict]:
    """episodes.jsonl without the trials' wall times (the only field that may differ)."""
    rows = [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]
    for r in rows:
        r.pop("wall_time_s", None)
    return sorted(rows, key=lambda r: (r["task"], r["seed"]))


@pytest.mark.parametrize("policy, limit", [("expert", "3"), ("forcevla2", "1.5")])
def test_eval_on_ray_runs_the_trials_the_process_pool_runs(tmp_path, policy, limit):
    """The scripted demonstrator and the shipped checkpoint (its files sent to the workers) on two
    evaluation seeds, shortened: the same trial summaries on Ray as in-process."""
    import fvla_drake.eval as ev

    base = ["--policy", policy, "--tasks", "press_bottle", "--trials", "2", "--time-limit", limit]
    assert ev.main(base + ["--workers", "1", "--out", str(tmp_path / "local")]) == 0
    assert ev.main(base + ["--workers", "2", "--backend", "ray", "--out", str(tmp_path / "ray")]) == 0
    assert _trials(tmp_path / "ray") == _trials(tmp_path / "local")
    assert len(_trials(tmp_path / "ray")) == 2
