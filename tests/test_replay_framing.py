"""Replays open framed on the task's work area (issue 24, item 5)."""

import numpy as np
import pytest

from fvla_drake.config import TASK_FRAMING
from fvla_drake.replay import REPLAY_VIEW_MIN_HEIGHT_M, replay_camera_pose


@pytest.mark.parametrize("task", list(TASK_FRAMING))
def test_the_replay_camera_looks_at_the_work_area_from_in_front_and_above(task):
    p_WC, p_WT = replay_camera_pose(task)
    center, field = np.array(TASK_FRAMING[task][0]), TASK_FRAMING[task][1]
    np.testing.assert_allclose(p_WT[:2], center[:2])
    assert p_WT[2] == max(center[2], REPLAY_VIEW_MIN_HEIGHT_M)
    assert np.linalg.norm(p_WC - p_WT) == pytest.approx(0.3 + 2.8 * field)
    assert p_WC[0] > p_WT[0] and p_WC[2] > p_WT[2] + 0.2      # in front of the table, above it


def test_small_work_areas_are_seen_closer():
    d = {t: np.linalg.norm(np.subtract(*replay_camera_pose(t))) for t in TASK_FRAMING}
    assert d["assemble_gears"] < d["press_bottle"] < d["retrieve_plate"]


def test_unknown_task_is_refused():
    with pytest.raises(ValueError, match="no replay framing"):
        replay_camera_pose("fold_laundry")


def test_a_task_replay_hides_the_grid_and_a_plain_one_keeps_it():
    from pydrake.geometry import Meshcat

    from fvla_drake.replay import Recorder
    framed, plain = Meshcat(), Meshcat()
    Recorder(framed, object(), task="assemble_gears")
    Recorder(plain, object())
    assert len(framed._GetPackedProperty("/Grid", "visible")) > 0      # Drake's test hook: the property was set
    assert len(plain._GetPackedProperty("/Grid", "visible")) == 0
