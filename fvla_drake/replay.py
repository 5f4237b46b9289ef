"""Meshcat recordings exported as self-contained HTML replays."""

from __future__ import annotations

import os
from pathlib import Path

from pydrake.geometry import Meshcat

from fvla_drake.utils.atomic import atomic_write_bytes


class Recorder:
    """Records everything the station's Meshcat shows during a simulation, then writes HTML.

    `MeshcatVisualizer.StartRecording` records the scene graph's poses as an animation; the
    contact-force arrows and any task overlays (dirt markers, prompt labels) set properties on
    the same Meshcat while it records, so they are in the replay too.
    """

    def __init__(self, meshcat: Meshcat, visualizer, frames_per_second: float = 30.0):
        if meshcat is None or visualizer is None:
            raise ValueError("Recorder needs a station built with meshcat=True")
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
