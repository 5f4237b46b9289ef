"""Meshcat recordings exported as self-contained HTML replays."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
from pydrake.geometry import Meshcat

from fvla_drake.utils.atomic import atomic_write_bytes

REPLAY_VIEW_DIRECTION = (0.55, -0.75, 0.6)
"""From the task's work area towards the replay's camera, in W (unnormalised): in front of the
table, to the robot's right, above it: the arm, the objects and the force arrow in one view."""
REPLAY_VIEW_MIN_HEIGHT_M = 0.08
"""The replay camera's target is at least this high above the table top (z = 0 in W), m."""


def replay_camera_pose(task: str) -> tuple[np.ndarray, np.ndarray]:
    """(p_WC, p_WT): where a task's replay opens, camera and target in W, m. The target is the
    centre of the task's work area (`config.TASK_FRAMING`, the static cameras' aim point), the
    distance 0.3 m + 2.8 x the width of that area, so small work areas (the gears) are seen up
    close and large ones (the sand box) whole."""
    from fvla_drake.config import TASK_FRAMING
    if task not in TASK_FRAMING:
        raise ValueError(f"no replay framing for task '{task}'; known: {', '.join(TASK_FRAMING)}")
    center, field = TASK_FRAMING[task][0], TASK_FRAMING[task][1]
    p_WT = np.array(center, dtype=float)
    p_WT[2] = max(p_WT[2], REPLAY_VIEW_MIN_HEIGHT_M)
    direction = np.array(REPLAY_VIEW_DIRECTION, dtype=float)
    direction /= np.linalg.norm(direction)
    return p_WT + (0.3 + 2.8 * float(field)) * direction, p_WT


class Recorder:
    """Records everything the station's Meshcat shows during a simulation, then writes HTML.

    `MeshcatVisualizer.StartRecording` records the scene graph's poses as an animation; the
    contact-force arrows and any task overlays (dirt markers, prompt labels) set properties on
    the same Meshcat while it records, so they are in the replay too.
    """

    def __init__(self, meshcat: Meshcat, visualizer, frames_per_second: float = 30.0, task: str | None = None):
        """`task`: open the replay framed on that task's work area (`replay_camera_pose`), Meshcat's
        grid hidden (the table is the ground); None keeps Meshcat's default camera and grid."""
        if meshcat is None or visualizer is None:
            raise ValueError("Recorder needs a station built with meshcat=True")
        if task is not None:
            meshcat.SetCameraPose(*replay_camera_pose(task))
            # the table top is the ground: Meshcat's grid at z = 0 only shows as streaks past its edge
            meshcat.SetProperty("/Grid", "visible", False)
        self.meshcat = meshcat
        self.visualizer = visualizer
        self._fps = frames_per_second
        self._recording = False

    def start(self) -> None:
        self.visualizer.StartRecording(set_transforms_while_recording=False)
        self._recording = True

    def stop(self) -> None:
        if self._recording:
            self.visualizer.StopRecording()
            self.visualizer.PublishRecording()
            self._recording = False

    def write_html(self, path: str | os.PathLike) -> Path:
        """Stops the recording and writes the replay atomically (readable as any new file under the
        user's umask: it is meant to be shared); returns the path."""
        self.stop()
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_bytes(path, self.meshcat.StaticHtml().encode("utf-8"))
        return path
