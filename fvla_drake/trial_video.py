"""What the policy saw in one trial, as an mp4: the camera views side by side, the measured and
commanded contact force over time, the subtask and its force prompt (`--video PATH` of the
scenario commands)."""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np

from fvla_drake.data.video import VideoConfig, encode_video
from fvla_drake.utils.atomic import atomic_write_bytes

VIEW_SCALE = 3
"""Each camera image is shown this many times larger (nearest neighbour: the policy's pixels)."""
PLOT_HEIGHT_PX = 180
TEXT_HEIGHT_PX = 48
FORCE_RANGE_N = (-30.0, 30.0)
"""The plot's vertical range, N (clipped beyond); the overload limit is 60 N."""
MEASURED_BGR = {"fx": (60, 60, 220), "fy": (60, 170, 60), "fz": (220, 120, 30)}
COMMANDED_BGR = {"fx": (150, 150, 255), "fy": (150, 230, 150), "fz": (255, 200, 140)}


def compose_frames(frames: list[dict], camera_names, subtask_names, fps: float) -> np.ndarray:
    """[T, H, W, 3] uint8 RGB: per recorded frame, the views side by side; under them the contact
    force in S (fx, fy, fz: measured solid, commanded target thin) from the start to that frame;
    a text line with t, the subtask and the force prompt.

    Args:
        frames: `EpisodeResult.frames` (`run_episode(..., record=True)`): `image_<name>`,
            `contact_wrench`, `action` (its [7:10] the commanded force), `subtask_index`,
            `force_prompt`, `t`.
        camera_names: the views, left to right. subtask_names: the task's subtask names.
        fps: the frames' rate (the time axis spans the trial).

    Raises:
        ValueError: no frames, or a frame without one of those fields.
    """
    if not frames:
        raise ValueError("the trial recorded no frames")
    needed = [f"image_{c}" for c in camera_names] + ["contact_wrench", "action", "subtask_index", "force_prompt", "t"]
    missing = [k for k in needed if k not in frames[0]]
    if missing:
        raise ValueError(f"recorded frames lack {missing}")
    views = [np.concatenate([np.repeat(np.repeat(f[f"image_{c}"], VIEW_SCALE, 0), VIEW_SCALE, 1)
                             for c in camera_names], axis=1) for f in frames]
    width = views[0].shape[1] + views[0].shape[1] % 2
    measured = np.array([f["contact_wrench"][:3] for f in frames])
    commanded = np.array([f["action"][7:10] for f in frames])
    n = len(frames)
    lo, hi = FORCE_RANGE_N

    def y(v):
        v = np.clip(v, lo, hi)
        return (PLOT_HEIGHT_PX - 8 - (v - lo) / (hi - lo) * (PLOT_HEIGHT_PX - 16)).astype(np.int32)

    xs = (8 + np.arange(n) * (width - 16) / max(n - 1, 1)).astype(np.int32)
    out = []
    for k, (view, frame) in enumerate(zip(views, frames)):
        img = np.full((view.shape[0] + PLOT_HEIGHT_PX + TEXT_HEIGHT_PX, width, 3), 255, np.uint8)
        img[:view.shape[0], :view.shape[1]] = view[:, :, ::-1]          # RGB -> BGR for cv2
        plot = img[view.shape[0]:view.shape[0] + PLOT_HEIGHT_PX]
        cv2.line(plot, (8, int(y(np.array(0.0)))), (width - 8, int(y(np.array(0.0)))), (200, 200, 200), 1)
        for j, axis in enumerate(("fx", "fy", "fz")):
            if k > 0:
                pts_c = np.stack([xs[:k + 1], y(commanded[:k + 1, j])], 1).reshape(-1, 1, 2)
                pts_m = np.stack([xs[:k + 1], y(measured[:k + 1, j])], 1).reshape(-1, 1, 2)
                cv2.polylines(plot, [pts_c], False, COMMANDED_BGR[axis], 1, cv2.LINE_AA)
                cv2.polylines(plot, [pts_m], False, MEASURED_BGR[axis], 2, cv2.LINE_AA)
            cv2.putText(plot, f"{axis} {measured[k, j]:+5.1f} N (cmd {commanded[k, j]:+5.1f})", (12 + 230 * j, 18),
                        cv2.FONT_HERSHEY_SIMPLEX, 0.45, MEASURED_BGR[axis], 1, cv2.LINE_AA)
        cv2.putText(plot, f"{hi:+.0f} N", (width - 60, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (120, 120, 120), 1, cv2.LINE_AA)
        cv2.putText(plot, f"{lo:+.0f} N", (width - 60, PLOT_HEIGHT_PX - 4), cv2.FONT_HERSHEY_SIMPLEX, 0.4,
                    (120, 120, 120), 1, cv2.LINE_AA)
        s = int(round(float(np.asarray(frame["subtask_index"]).reshape(-1)[0])))
        name = subtask_names[s] if 0 <= s < len(subtask_names) else "done"
        text = img[view.shape[0] + PLOT_HEIGHT_PX:]
        cv2.putText(text, f"t = {float(frame['t']):5.1f} s   subtask {min(s + 1, len(subtask_names))}/{len(subtask_names)} {name}",
                    (8, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
        cv2.putText(text, f"force prompt: {frame['force_prompt']}"[:110], (8, 40), cv2.FONT_HERSHEY_SIMPLEX, 0.45,
                    (60, 60, 60), 1, cv2.LINE_AA)
        out.append(img[:, :, ::-1])
    video = np.stack(out)
    if video.shape[1] % 2:
        video = np.concatenate([video, np.full_like(video[:, :1], 255)], axis=1)
    return np.ascontiguousarray(video)


def write_trial_video(path: str | os.PathLike, frames: list[dict], camera_names, subtask_names, fps: float) -> Path:
    """Composes (`compose_frames`) and writes the trial's video to `path` atomically (H.264,
    yuv420p, CRF 23: a file every player opens); returns the path."""
    video = compose_frames(frames, camera_names, subtask_names, fps)
    data = encode_video(video, fps, VideoConfig(crf=23))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(path, data)
    return path
