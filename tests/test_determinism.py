"""The same seed gives the same trial: in one process, twice, and in a worker process."""

import multiprocessing as mp

import numpy as np
import pytest

from fvla_drake.tasks.runner import run_episode

TRIALS = [("press_bottle", 5, None, 5.0), ("assemble_gears", 2, None, 3.0)]


def _fingerprint(task, seed, perturb, limit):
    r = run_episode(task, seed, perturb=perturb, time_limit_s=limit, record=True)
    s = dict(r.summary)
    s.pop("wall_time_s")
    frames = r.frames
    arrays = {k: np.stack([f[k] for f in frames]) for k in frames[0] if k not in ("force_prompt", "t")}
    return s, arrays, [f["force_prompt"] for f in frames], r.force_log[1]


def _fingerprint_remote(args):
    s, arrays, prompts, force = _fingerprint(*args)
    return s, {k: v.tobytes() for k, v in arrays.items()}, prompts, force.tobytes()


@pytest.mark.parametrize("task,seed,perturb,limit", TRIALS)
def test_same_seed_same_trial_twice_and_in_a_worker(task, seed, perturb, limit):
    a = _fingerprint(task, seed, perturb, limit)
    b = _fingerprint(task, seed, perturb, limit)
    assert a[0] == b[0]
    for k in a[1]:
        np.testing.assert_array_equal(a[1][k], b[1][k], err_msg=k)
    assert a[2] == b[2]
    np.testing.assert_array_equal(a[3], b[3])
    with mp.get_context("spawn").Pool(2) as pool:
        # the trial, in a worker process, while another worker runs a different trial
        remote, _ = pool.map(_fingerprint_remote, [(task, seed, perturb, limit), (task, seed + 1, perturb, 2.0)])
    assert remote[0] == a[0]
    assert {k: v.tobytes() for k, v in a[1].items()} == remote[1]
    assert remote[2] == a[2] and remote[3] == a[3].tobytes()
