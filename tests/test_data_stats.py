"""Appendix-B statistics: the skill rules on crafted signals, and the CLI's JSON and figures."""

from __future__ import annotations

import json

import numpy as np
import pytest

from fvla_drake.data.lerobot_v3 import DatasetSpec, LeRobotV3Writer
from fvla_drake.data.stats import SKILLS, SkillThresholds, main, segment_skills
from fvla_drake.data.synthetic import make_synthetic_episode

FPS = 10.0


def _constant(T: int, pos_fn, force: tuple[float, ...]) -> tuple[np.ndarray, np.ndarray]:
    t = np.arange(T) / FPS
    return pos_fn(t), np.tile(np.asarray(force, dtype=np.float64), (T, 1))


@pytest.mark.parametrize(
    "name, pos_fn, force",
    [
        # 10 cm/s along x with 12 N normal force: Wipe (z fixed, so not Push/Grasp)
        ("Wipe", lambda t: np.stack([0.1 * t, 0 * t, 0 * t + 0.1], 1), (0, 0, -12, 0, 0, 0)),
        # 4 cm/s down along z pressing 8 N: Push (2 s window -> 8 cm range, |f| < 10)
        ("Push", lambda t: np.stack([0 * t, 0 * t, 0.5 - 0.04 * t], 1), (0, 0, -8, 0, 0, 0)),
        # 8 cm/s up with a 6 N load: Grasp (z range 16 cm > 10 cm)
        ("Grasp", lambda t: np.stack([0 * t, 0 * t, 0.1 + 0.08 * t], 1), (0, 0, 6, 0, 0, 0)),
        # still, no force: Explore
        ("Explore", lambda t: np.stack([0 * t, 0 * t, 0 * t + 0.3], 1), (0.5, 0, 0, 0, 0, 0)),
    ],
)
def test_skill_rules(name, pos_fn, force):
    pos, f = _constant(40, pos_fn, force)
    seg = segment_skills(pos, f, FPS)
    assert np.all(seg[5:-5] == SKILLS.index(name)), [SKILLS[i] for i in seg]


def test_rotate_needs_all_three_axes():
    T = 40
    t = np.arange(T) / FPS
    pos = np.zeros((T, 3))
    f = np.zeros((T, 6))
    f[:, 0] = 2 * np.sin(3 * t)
    f[:, 1] = 2 * np.cos(3 * t)
    assert not np.any(segment_skills(pos, f, FPS) == SKILLS.index("Rotate"))
    f[:, 2] = 2 * np.sin(2 * t)
    seg = segment_skills(pos, f, FPS)
    assert np.mean(seg == SKILLS.index("Rotate")) > 0.8


def test_precedence_push_over_wipe():
    # pressing down along z with 15 N also satisfies Wipe's looser rule; Push is more specific
    pos, f = _constant(40, lambda t: np.stack([0 * t, 0 * t, 0.5 - 0.04 * t], 1), (0, 0, -15, 0, 0, 0))
    assert np.all(segment_skills(pos, f, FPS)[5:-5] == SKILLS.index("Push"))
    # a shorter window sees less motion: the same frames are no longer Push
    short = SkillThresholds(window_s=0.4)
    assert not np.any(segment_skills(pos, f, FPS, short) == SKILLS.index("Push"))


def test_cli_writes_json_and_figures(tmp_path, capsys):
    root = tmp_path / "ds"
    w = LeRobotV3Writer(root, DatasetSpec(image_shape=(16, 16)))
    tasks = ["press_bottle", "clean_board"]
    for i, t in enumerate(tasks):
        w.write_episode(make_synthetic_episode(t, seed=i, length=80, image_shape=(16, 16)), i)
    w.finalize()
    out = tmp_path / "stats"
    assert main([str(root), "--out", str(out), "--bins", "20"]) == 0
    stats = json.loads((out / "dataset_stats.json").read_text())
    assert set(stats["tasks"]) == set(tasks)
    for t in tasks:
        e = stats["tasks"][t]
        assert e["frames"] == 80
        assert sum(len(e["force_histograms"][a]["counts"]) for a in ("fx", "fy", "fz")) == 60
        assert sum(e["force_histograms"]["fz"]["counts"]) == 80
        assert sum(v["frames"] for v in e["skills"].values()) == 80
    fr = [v["fraction"] for v in stats["overall_skills"].values()]
    assert abs(sum(fr) - 1.0) < 1e-9 and len(fr) == 5
    assert sum(v > 0 for v in fr) >= 3  # the synthetic script exercises several skills
    for name in stats["figures"]:
        assert (out / name).stat().st_size > 1000
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["frames"] == 160
