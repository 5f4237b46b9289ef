"""fvla_drake.gym: every task as a Gymnasium environment (issue 24, item 1)."""

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env

import fvla_drake.gym as fgym
from fvla_drake.policy.configuration import tiny_config
from fvla_drake.policy.modeling import build_policy
from fvla_drake.policy_runtime import LoadedPolicy
from fvla_drake.systems.policy_system import PolicyExecutionConfig
from fvla_drake.tasks import get_task
from fvla_drake.tasks.runner import run_episode

SEED = 1_000_000


def _hold(opening: float = 0.0, dz: float = 0.0) -> dict:
    a = np.zeros(14, np.float32)
    a[3] = 1.0
    a[2] = dz
    a[13] = opening
    return {"action": a, "transition": np.zeros(1, np.float32)}


@pytest.mark.parametrize("task", list(fgym.ENV_IDS))
def test_every_task_is_registered_and_passes_gymnasiums_checker(task):
    env = gym.make(fgym.ENV_IDS[task])
    try:
        check_env(env.unwrapped)
        obs, info = env.reset(seed=SEED)
        assert env.observation_space.contains(obs)
        assert obs["task"] == get_task(task).prompt and obs["force_prompt"] == get_task(task).subtasks[0].force_prompt
        assert info["failure"] is None and info["subtask_index"] == 0
        frame = env.render()
        assert frame.dtype == np.uint8 and frame.shape == (96, 3 * 96, 3)
    finally:
        env.close()


def test_reset_seed_draws_the_scenarios_scene_and_the_same_bytes():
    env = gym.make("fvla_drake/AssembleGears-v0")
    task = get_task("assemble_gears")
    a, _ = env.reset(seed=SEED)
    drawn = env.unwrapped._sim.instance
    assert (drawn.seed, drawn.params) == (SEED, task.sample(SEED).params)
    b, _ = env.reset(seed=SEED)
    c, _ = env.reset(seed=SEED + 1)
    for key in a:
        assert np.array_equal(np.asarray(a[key]), np.asarray(b[key])), key
    assert not np.array_equal(a["observation.images.left"], c["observation.images.left"])
    env.close()


def test_a_policy_runs_through_the_env_as_in_the_closed_loop():
    """EnvPolicy on the env's observations gives the closed loop's commands: the model sees the
    same inputs (bytes) at its inferences, and the executed targets agree to the relative action's
    round trip."""
    torch.manual_seed(0)
    task = get_task("press_bottle")
    policy = build_policy(tiny_config("forcevla2"), prompts=[task.prompt, *task.force_prompts()]).eval()
    loaded = LoadedPolicy("tiny", ".", policy, PolicyExecutionConfig(replan_every=3))
    batches = {"loop": [], "env": []}
    which = ["loop"]
    predict = policy.predict_action_chunk

    def recording(batch, generator=None):
        batches[which[0]].append({k: (v.numpy().copy() if hasattr(v, "numpy") else list(v)) for k, v in batch.items()})
        return predict(batch, generator=generator)

    policy.predict_action_chunk = recording
    loop = []

    def on_step(t, parts):
        agent = parts["agent"]
        loop.append(np.asarray(agent.GetOutputPort("action").Eval(agent.GetMyContextFromRoot(parts["context"]))).copy())

    run_episode("press_bottle", SEED, policy=loaded, time_limit_s=0.6, on_step=on_step)
    which[0] = "env"
    env = gym.make(fgym.ENV_IDS["press_bottle"], cameras=loaded.cameras("press_bottle"), time_limit_s=0.6)
    agent = fgym.EnvPolicy(loaded)
    obs, _ = env.reset(seed=SEED)
    executed = []
    for _ in range(6):
        obs, reward, terminated, truncated, info = env.step(agent(obs))
        sim = env.unwrapped._sim
        executed.append(np.asarray(sim.agent.GetOutputPort("action").Eval(sim.agent.GetMyContextFromRoot(sim.context))).copy())
    assert truncated and not terminated and "summary" in info
    env.close()
    assert len(batches["loop"]) == len(batches["env"]) == 2
    for loop_batch, env_batch in zip(batches["loop"], batches["env"]):
        assert loop_batch.keys() == env_batch.keys()
        for key in loop_batch:
            assert np.array_equal(np.asarray(loop_batch[key]), np.asarray(env_batch[key])), key
    np.testing.assert_allclose(np.array(executed), np.array(loop), rtol=0, atol=1e-12)


def test_truncation_at_the_time_limit_and_a_failure_terminates():
    env = gym.make("fvla_drake/PressBottle-v0", time_limit_s=0.5)
    env.reset(seed=SEED)
    rewards = []
    for k in range(5):
        obs, reward, terminated, truncated, info = env.step(_hold())
        rewards.append(reward)
        assert not terminated
        assert truncated == (k == 4)
    assert rewards == [0.0] * 5
    assert info["summary"]["failure"] == "timeout" and info["summary"]["seed"] == SEED
    with pytest.raises(RuntimeError, match="reset"):
        env.step(_hold())
    env.close()
    # force control at 60 N along the tool's z, beside the bottle onto the table: the overload latch
    env = gym.make("fvla_drake/PressBottle-v0")
    env.reset(seed=SEED)
    push = _hold()
    push["action"][9] = -60.0
    for _ in range(40):
        obs, reward, terminated, truncated, info = env.step(push)
        if terminated or truncated:
            break
    assert terminated and info["failure"] is not None and info["summary"]["success"] is False
    env.close()


def test_bad_actions_get_clear_errors():
    env = gym.make("fvla_drake/CleanVase-v0")
    with pytest.raises(RuntimeError, match="reset"):
        env.unwrapped.step(_hold())
    env.reset(seed=SEED)
    with pytest.raises(ValueError, match="14 entries"):
        env.unwrapped.step({"action": np.zeros(7), "transition": np.zeros(1)})
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        env.unwrapped.step({"action": _hold()["action"], "transition": np.array([1.5])})
    with pytest.raises(ValueError, match="lacks"):
        env.unwrapped.step({"action": _hold()["action"]})
    bad = _hold()
    bad["action"][0] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        env.unwrapped.step(bad)
    obs, *_ = env.unwrapped.step(_hold()["action"])        # a bare 14-vector: s_t = 0
    assert obs["force_prompt"] == get_task("clean_vase").subtasks[0].force_prompt
    with pytest.raises(ValueError, match="unknown task"):
        fgym.FvlaDrakeEnv("fold_laundry")
    env.close()
