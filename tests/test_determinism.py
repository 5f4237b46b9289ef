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


def test_a_built_trial_runs_once_to_the_result_of_run_episode():
    """make_episode_sim builds the trial at t = 0; simulate_episode runs it; run_episode is the two."""
    from fvla_drake.tasks.runner import make_episode_sim, simulate_episode

    sim = make_episode_sim("press_bottle", 5, time_limit_s=1.5)
    assert sim.context.get_time() == 0.0
    names = {sim.diagram.GetSubsystemByName(n).get_name() for n in ("station", "expert", "setpoints", "supervisor", "monitor")}
    assert len(names) == 5 and sim.is_expert and sim.time_limit_s == 1.5
    assert sim.config.ft_sensor.seed == 5 and sim.config.cameras == []
    built = simulate_episode(sim)
    direct = run_episode("press_bottle", 5, time_limit_s=1.5)
    a, b = dict(built.summary), dict(direct.summary)
    a.pop("wall_time_s"), b.pop("wall_time_s")
    assert a == b and a["sim_time_s"] == 1.5
    np.testing.assert_array_equal(built.force_log[1], direct.force_log[1])
    with pytest.raises(ValueError, match="already run"):
        simulate_episode(sim)


def test_an_unknown_policy_name_is_refused_before_anything_is_built(monkeypatch):
    import fvla_drake.tasks.runner as runner

    monkeypatch.setattr(runner, "build_station", lambda *a, **k: pytest.fail("built a station"))
    with pytest.raises(ValueError, match="unknown policy 'exprt'"):
        runner.make_episode_sim("press_bottle", 0, policy="exprt")
