"""Episode validation: every breach of the data contract is a ValueError naming the field."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from fvla_drake.data.episode import Episode
from fvla_drake.data.quaternion import quat_canonical, quat_conj, quat_mul, quat_normalize
from fvla_drake.data.synthetic import make_synthetic_episode


@pytest.fixture(scope="module")
def episode() -> Episode:
    return make_synthetic_episode("unit_task", seed=3, length=12, image_shape=(16, 16))


def _with(ep: Episode, **changes) -> Episode:
    return dataclasses.replace(ep, **changes)


def test_synthetic_episode_is_valid(episode):
    episode.validate()
    assert episode.length == 12


@pytest.mark.parametrize(
    "field_name, make, match",
    [
        ("state", lambda e: e.state.astype(np.float64), r"^state: dtype float64"),
        ("force", lambda e: e.force[:, :5], r"^force: shape \[12, 5\]"),
        ("force_history", lambda e: e.force_history[:, :10], r"^force_history: shape"),
        ("action", lambda e: np.where(np.arange(14) == 8, np.nan, e.action).astype(np.float32),
         r"^action: non-finite value at frame 0"),
        ("transition", lambda e: (e.transition + 2).astype(np.float32), r"^transition: value"),
        ("subtask_index", lambda e: e.subtask_index.astype(np.int32), r"^subtask_index: dtype"),
        ("timestamp", lambda e: (e.timestamp * 2).astype(np.float32), r"^timestamp: frame 1"),
        ("force_prompt", lambda e: e.force_prompt[:-1], r"^force_prompt: expected a list of 12"),
        ("task", lambda e: "", r"^task: expected a non-empty string"),
        ("seed", lambda e: 1.5, r"^seed: expected an int"),
        ("metadata", lambda e: {"bad": [1, 2]}, r"^metadata\['bad'\]"),
    ],
)
def test_validation_names_the_field(episode, field_name, make, match):
    bad = _with(episode, **{field_name: make(episode)})
    with pytest.raises(ValueError, match=match):
        bad.validate()


def test_quaternion_checks(episode):
    state = episode.state.copy()
    state[4, 3:7] *= 1.1
    with pytest.raises(ValueError, match=r"^state \(q_WE.*frame 4 has norm"):
        _with(episode, state=state).validate()
    state = episode.state.copy()
    state[2, 3:7] = -state[2, 3:7]
    with pytest.raises(ValueError, match=r"^state \(q_WE.*frame 2 is not in the reference hemisphere"):
        _with(episode, state=state).validate()
    action = episode.action.copy()
    action[0, 3:7] = [0.0, 0.0, 0.0, 0.0]
    with pytest.raises(ValueError, match=r"^action \(dq"):
        _with(episode, action=action).validate()


def test_image_checks(episode):
    imgs = dict(episode.images)
    imgs.pop("wrist")
    with pytest.raises(ValueError, match=r"^images: cameras"):
        _with(episode, images=imgs).validate()
    imgs = dict(episode.images, left=episode.images["left"].astype(np.float32))
    with pytest.raises(ValueError, match=r"^images\[left\]: dtype float32"):
        _with(episode, images=imgs).validate()
    with pytest.raises(ValueError, match=r"^images\[right\]: frames are \(16, 16\)"):
        episode.validate(image_shapes={"left": (16, 16), "right": (32, 32), "wrist": (16, 16)})


def test_gripper_range(episode):
    state = episode.state.copy()
    state[1, 7] = 0.2
    with pytest.raises(ValueError, match=r"^state \(gripper opening"):
        _with(episode, state=state).validate()


def test_quaternion_helpers():
    rng = np.random.default_rng(0)
    a = quat_normalize(rng.normal(size=(5, 4)))
    b = quat_normalize(rng.normal(size=(5, 4)))
    # (a b) conj(b) = a ; canonical form has w >= 0 and is the same rotation
    np.testing.assert_allclose(quat_mul(quat_mul(a, b), quat_conj(b)), a, atol=1e-12)
    c = quat_canonical(-a)
    assert np.all(c[:, 0] >= 0)
    np.testing.assert_allclose(np.abs(np.sum(c * a, axis=1)), 1.0, atol=1e-12)


def test_prompt_time_restarts_with_each_subtask_and_episode():
    from fvla_drake.data.episode import prompt_time

    sub = np.array([0, 0, 0, 1, 1, 2, 0, 0, 1])
    t = np.array([0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.0, 0.1, 0.2])
    start = np.zeros(9, bool)
    start[6] = True                                       # a second episode, again in subtask 0
    np.testing.assert_allclose(prompt_time(sub, t, start), [0, 0.1, 0.2, 0, 0.1, 0, 0, 0.1, 0], atol=1e-6)
    # without the episode boundary, 2 -> 0 is still a change of subtask
    np.testing.assert_allclose(prompt_time(sub, t)[6:], [0, 0.1, 0], atol=1e-6)
    # same subtask across an episode boundary: only the boundary restarts the clock
    np.testing.assert_allclose(prompt_time(np.zeros(4, int), np.array([0, .1, 0, .1]), np.array([1, 0, 1, 0], bool)),
                               [0, 0.1, 0, 0.1], atol=1e-6)
    assert prompt_time(np.zeros(0, int), np.zeros(0)).shape == (0,)
    with pytest.raises(ValueError, match="equal 1-D"):
        prompt_time(sub, t[:-1])
