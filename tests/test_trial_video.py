"""The scenario commands' --video: what the policy saw, the force over time, the subtask (issue 24, item 5)."""

import av
import numpy as np
import pytest

from fvla_drake.trial_video import MEASURED_BGR, VIEW_SCALE, compose_frames, write_trial_video

CAMS = ("left", "right", "wrist")


def _frames(n=12):
    rng = np.random.default_rng(0)
    frames = []
    for k in range(n):
        f = {f"image_{c}": rng.integers(0, 255, (96, 96, 3), dtype=np.uint8) for c in CAMS}
        f |= {"contact_wrench": np.array([0.0, 0.0, -2.0 * k, 0, 0, 0]), "action": np.r_[np.zeros(7), [0, 0, -20.0], np.zeros(4)],
              "subtask_index": np.array([min(k // 4, 3)]), "force_prompt": f"prompt {k // 4}", "t": k / 10}
        frames.append(f)
    return frames


def test_the_views_are_the_policys_pixels_and_the_force_is_drawn():
    frames = _frames()
    video = compose_frames(frames, CAMS, ["a", "b", "c"], fps=10.0)
    assert video.dtype == np.uint8 and video.shape[0] == 12 and video.shape[1] % 2 == 0 and video.shape[2] % 2 == 0
    h = 96 * VIEW_SCALE
    np.testing.assert_array_equal(video[5, :h:VIEW_SCALE, :h:VIEW_SCALE], frames[5]["image_left"])
    np.testing.assert_array_equal(video[5, :h:VIEW_SCALE, 2 * h:3 * h:VIEW_SCALE], frames[5]["image_wrist"])
    plot_last, plot_first = video[-1, h:h + 180], video[0, h:h + 180]
    fz = np.array(MEASURED_BGR["fz"][::-1])                               # RGB
    near = lambda img: np.count_nonzero(np.abs(img.astype(int) - fz).sum(axis=2) < 30)
    assert near(plot_last) > near(plot_first) + 50                     # the fz curve grows with the trial


def test_missing_fields_and_no_frames_are_refused():
    with pytest.raises(ValueError, match="no frames"):
        compose_frames([], CAMS, ["a"], 10.0)
    bad = _frames(2)
    for f in bad:
        del f["action"]
    with pytest.raises(ValueError, match="action"):
        compose_frames(bad, CAMS, ["a"], 10.0)


def test_the_video_file_plays_every_frame(tmp_path):
    path = write_trial_video(tmp_path / "sub" / "trial.mp4", _frames(), CAMS, ["a", "b", "c", "d"], fps=10.0)
    with av.open(str(path)) as c:
        decoded = [f.to_ndarray(format="rgb24") for f in c.decode(video=0)]
    assert len(decoded) == 12 and decoded[0].shape == (96 * VIEW_SCALE + 180 + 48, 3 * 96 * VIEW_SCALE, 3)


def test_a_learned_policys_trial_records_frames_without_demonstrator_labels():
    import torch
    from fvla_drake.policy.configuration import tiny_config
    from fvla_drake.policy.modeling import build_policy
    from fvla_drake.policy_runtime import LoadedPolicy
    from fvla_drake.tasks import get_task
    from fvla_drake.tasks.runner import run_episode
    torch.manual_seed(0)
    task = get_task("press_bottle")
    policy = build_policy(tiny_config("forcevla2"), prompts=[task.prompt, *task.force_prompts()]).eval()
    r = run_episode("press_bottle", 1_000_000, policy=LoadedPolicy("tiny", ".", policy), record=True, time_limit_s=0.3)
    assert len(r.frames) == 3 and "label" not in r.frames[0]
    video = compose_frames(r.frames, CAMS, [s.name for s in task.subtasks], 10.0)
    assert video.shape[0] == 3
