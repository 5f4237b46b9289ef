"""One recorded demonstration in memory: the unit the dataset writer takes.

The fields, shapes and units are the data contract of docs/conventions.md. Every per-frame
array has the episode length T as its first axis; frames are at `RATES.frame_hz` (10 Hz).

| field | shape | dtype | unit / meaning |
|---|---|---|---|
| images[camera] | [T, H, W, 3] | uint8 | RGB, one entry per name of `CAMERA_NAMES` |
| state | [T, 8] | float32 | `[p_WE (m, 3), q_WE (wxyz, 4), gripper opening (m)]` |
| force | [T, 6] | float32 | contact wrench in S at the frame time, `[N, N, N, Nm, Nm, Nm]` |
| force_history | [T, 30, 6] | float32 | the 300 Hz wrench samples of the last 0.1 s, oldest first (stored flat, 180 values a frame) |
| environment_state | [T, E] | float32 | privileged world state of the task's objects and targets, the fields of `DatasetSpec.environment_state_names` (None: not recorded) |
| action | [T, 14] | float32 | `[dp (m, 3), dq (wxyz, 4), f target (N/Nm, 6), gripper target (m)]`, relative to the state at the same frame |
| transition | [T] | float32 | the paper's label s_hat_t in [0, 1] |
| subtask_index | [T] | int64 | index of the current subtask, >= 0 |
| timestamp | [T] | float32 | s since the episode start, `frame_index / fps` |
| force_prompt | T strings | str | the current subtask's force prompt |
| task | one string | str | the task prompt (constant over the episode) |

Derived by the reader, not stored: `observation.prompt_time` [T] float32, s since the current
force prompt started (`prompt_time`).

Episode metadata: `task_name` (the task's registry name, e.g. "press_bottle"), `seed` (the
episode's randomisation seed), `success` (the task's success check at the end), and `metadata`,
a free dict of JSON scalars (int, float, bool, str) such as the controller's peak force.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from fvla_drake.config import (
    ACTION_DIM,
    CAMERA_NAMES,
    FORCE_DIM,
    GRIPPER_MAX_OPENING_M,
    RATES,
    STATE_DIM,
)
from fvla_drake.data.quaternion import quat_check

GRIPPER_TOL_M = 2e-3
"""Slack on the gripper range [0, GRIPPER_MAX_OPENING_M] (m): simulated fingers may overshoot the
stroke by a fraction of a millimetre under contact."""

TIMESTAMP_TOL_S = 1e-4
"""Largest accepted |timestamp - frame_index / fps| (s); LeRobot matches video frames to
timestamps with this tolerance."""

Scalar = int | float | bool | str


@dataclass
class Episode:
    """A demonstration, as numpy arrays per feature (see the module table for units).

    Construct it with arrays of the exact dtypes (or use `Episode.from_raw`, which casts), then
    call `validate()`; the writer validates again before it writes anything.
    """

    images: dict[str, np.ndarray]
    state: np.ndarray
    force: np.ndarray
    force_history: np.ndarray
    action: np.ndarray
    transition: np.ndarray
    subtask_index: np.ndarray
    timestamp: np.ndarray
    force_prompt: list[str]
    task: str
    task_name: str
    seed: int
    success: bool
    metadata: dict[str, Scalar] = field(default_factory=dict)
    environment_state: np.ndarray | None = None
    """[T, E] float32, or None (a dataset whose spec names no environment-state fields)."""

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_raw(cls, **fields: Any) -> "Episode":
        """Build an episode from array-likes, casting each numeric field to its contract dtype.

        Shapes and values are not changed; call `validate()` to check them.
        """
        f = dict(fields)
        f["images"] = {k: np.ascontiguousarray(v, dtype=np.uint8) for k, v in f["images"].items()}
        for name in ("state", "force", "force_history", "action", "transition", "timestamp"):
            f[name] = np.ascontiguousarray(f[name], dtype=np.float32)
        if f.get("environment_state") is not None:
            f["environment_state"] = np.ascontiguousarray(f["environment_state"], dtype=np.float32)
        f["subtask_index"] = np.ascontiguousarray(f["subtask_index"], dtype=np.int64)
        f["force_prompt"] = [str(s) for s in f["force_prompt"]]
        f["seed"] = int(f["seed"])
        f["success"] = bool(f["success"])
        f.setdefault("metadata", {})
        return cls(**f)

    @property
    def length(self) -> int:
        """Number of frames T."""
        return int(np.shape(self.state)[0])

    # ------------------------------------------------------------------ validation
    def validate(
        self,
        fps: float = RATES.frame_hz,
        cameras: tuple[str, ...] = CAMERA_NAMES,
        image_shapes: dict[str, tuple[int, int]] | None = None,
        environment_state_width: int | None = None,
    ) -> None:
        """Check shapes, dtypes, finiteness and the value ranges of the contract.

        Args:
            fps: frame rate (Hz) the timestamps must follow (`timestamp[i] = i / fps`).
            cameras: the camera names `images` must hold, exactly.
            image_shapes: optional `{camera: (H, W)}` the images must have.
            environment_state_width: E, the fields `environment_state` must have (0: it must be
                None); None accepts any width or None.

        Raises:
            ValueError: naming the first offending field and, where it applies, the frame.
        """
        T = self._check_array("state", self.state, np.float32, (None, STATE_DIM))
        if T < 1:
            raise ValueError("state: an episode needs at least one frame")
        self._check_array("force", self.force, np.float32, (T, FORCE_DIM))
        n_hist = RATES.force_samples_per_frame
        self._check_array("force_history", self.force_history, np.float32, (T, n_hist, FORCE_DIM))
        self._check_array("action", self.action, np.float32, (T, ACTION_DIM))
        self._check_array("transition", self.transition, np.float32, (T,))
        self._check_array("subtask_index", self.subtask_index, np.int64, (T,))
        self._check_array("timestamp", self.timestamp, np.float32, (T,))
        if self.environment_state is not None:
            if environment_state_width == 0:
                raise ValueError("environment_state: the dataset's spec names no environment-state fields; "
                                 "record it with a spec that does, or leave it None")
            self._check_array("environment_state", self.environment_state, np.float32, (T, environment_state_width))
        elif environment_state_width:
            raise ValueError(f"environment_state: missing; the dataset stores {environment_state_width} fields "
                             "a frame (DatasetSpec.environment_state_names)")

        if not isinstance(self.images, dict):
            raise ValueError("images: expected a dict {camera name: [T, H, W, 3] uint8 array}")
        if set(self.images) != set(cameras):
            raise ValueError(
                f"images: cameras {sorted(self.images)} do not match the expected {sorted(cameras)}"
            )
        for cam in cameras:
            img = self.images[cam]
            self._check_array(f"images[{cam}]", img, np.uint8, (T, None, None, 3), finite=False)
            if image_shapes is not None and tuple(img.shape[1:3]) != tuple(image_shapes[cam]):
                raise ValueError(
                    f"images[{cam}]: frames are {tuple(img.shape[1:3])} (H, W), expected "
                    f"{tuple(image_shapes[cam])}"
                )
            if img.shape[1] < 2 or img.shape[2] < 2 or img.shape[1] % 2 or img.shape[2] % 2:
                raise ValueError(
                    f"images[{cam}]: H and W must be even and >= 2 for the video codec, got "
                    f"{tuple(img.shape[1:3])}"
                )

        quat_check(self.state[:, 3:7], "state (q_WE, columns 3:7)", absolute=True)
        quat_check(self.action[:, 3:7], "action (dq, columns 3:7)")
        self._check_range("state (gripper opening, column 7)", self.state[:, 7],
                          -GRIPPER_TOL_M, GRIPPER_MAX_OPENING_M + GRIPPER_TOL_M)
        self._check_range("action (gripper target, column 13)", self.action[:, 13],
                          -GRIPPER_TOL_M, GRIPPER_MAX_OPENING_M + GRIPPER_TOL_M)
        self._check_range("transition", self.transition, 0.0, 1.0)
        if np.any(self.subtask_index < 0):
            i = int(np.argmax(self.subtask_index < 0))
            raise ValueError(f"subtask_index: negative value at frame {i}")
        expected_t = np.arange(T, dtype=np.float64) / float(fps)
        err = np.abs(self.timestamp.astype(np.float64) - expected_t)
        if np.any(err > TIMESTAMP_TOL_S):
            i = int(np.argmax(err > TIMESTAMP_TOL_S))
            raise ValueError(
                f"timestamp: frame {i} is at {float(self.timestamp[i]):.6f} s, expected "
                f"{expected_t[i]:.6f} s (frame_index / fps at {fps} Hz)"
            )

        if not isinstance(self.force_prompt, (list, tuple)) or len(self.force_prompt) != T:
            raise ValueError(f"force_prompt: expected a list of {T} strings, one per frame")
        for i, s in enumerate(self.force_prompt):
            if not isinstance(s, str):
                raise ValueError(f"force_prompt: frame {i} is {type(s).__name__}, expected str")
        for name in ("task", "task_name"):
            value = getattr(self, name)
            if not isinstance(value, str) or not value.strip():
                raise ValueError(f"{name}: expected a non-empty string, got {value!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, (int, np.integer)):
            raise ValueError(f"seed: expected an int, got {type(self.seed).__name__}")
        if not isinstance(self.success, (bool, np.bool_)):
            raise ValueError(f"success: expected a bool, got {type(self.success).__name__}")
        if not isinstance(self.metadata, dict):
            raise ValueError("metadata: expected a dict of JSON scalars")
        for k, v in self.metadata.items():
            if not isinstance(k, str):
                raise ValueError(f"metadata: key {k!r} is not a string")
            if not isinstance(v, (bool, int, float, str)) or (
                isinstance(v, float) and not math.isfinite(v)
            ):
                raise ValueError(
                    f"metadata[{k!r}]: expected a finite int, float, bool or str, got {v!r}"
                )

    @staticmethod
    def _check_array(
        name: str,
        arr: Any,
        dtype: type,
        shape: tuple[int | None, ...],
        finite: bool = True,
    ) -> int:
        """Check one array's type, dtype, shape (None = any) and finiteness; return its length."""
        if not isinstance(arr, np.ndarray):
            raise ValueError(f"{name}: expected a numpy array, got {type(arr).__name__}")
        if arr.dtype != np.dtype(dtype):
            raise ValueError(f"{name}: dtype {arr.dtype}, expected {np.dtype(dtype)}")
        if arr.ndim != len(shape) or any(
            s is not None and a != s for a, s in zip(arr.shape, shape)
        ):
            want = "[" + ", ".join("*" if s is None else str(s) for s in shape) + "]"
            raise ValueError(f"{name}: shape {list(arr.shape)}, expected {want}")
        if finite and not np.all(np.isfinite(arr)):
            bad = ~np.isfinite(arr)
            i = int(np.argwhere(bad)[0][0])
            raise ValueError(f"{name}: non-finite value at frame {i}")
        return int(arr.shape[0])

    @staticmethod
    def _check_range(name: str, values: np.ndarray, lo: float, hi: float) -> None:
        bad = (values < lo) | (values > hi)
        if np.any(bad):
            i = int(np.argmax(bad))
            raise ValueError(
                f"{name}: value {float(values[i]):.6g} at frame {i} is outside [{lo:.6g}, {hi:.6g}]"
            )


WRENCH_RESOLUTION = (2.0 ** -6, 2.0 ** -6, 2.0 ** -6, 2.0 ** -11, 2.0 ** -11, 2.0 ** -11)
"""The resolution the dataset stores a wrench at, per axis (N: 1/64 = 0.016, Nm: 1/2048 = 0.0005):
a real F/T sensor reports counts, and these are finer than the simulated sensor's noise
(`FTSensorConfig.noise_std` 0.05 N, 0.002 Nm; the rounding adds an error of std resolution / sqrt(12),
0.0045 N and 0.00014 Nm). Powers of two, so the rounded values are exact in float32 and their low
mantissa bits are zero, which is what lets the parquet files compress them (docs/dataset.md, "Size")."""


def quantize_wrench(wrench: np.ndarray) -> np.ndarray:
    """[..., 6] wrench values rounded to `WRENCH_RESOLUTION` (float32, exact)."""
    w = np.asarray(wrench, dtype=np.float64)
    if w.shape[-1:] != (6,):
        raise ValueError(f"quantize_wrench: expected [..., 6] values, got {list(w.shape)}")
    res = np.asarray(WRENCH_RESOLUTION)
    return (np.rint(w / res) * res).astype(np.float32)


def prompt_time(subtask_index: np.ndarray, timestamp: np.ndarray, episode_start: np.ndarray | None = None) -> np.ndarray:
    """Seconds since the current force prompt started, per frame: `timestamp` minus the
    timestamp of the first frame of the frame's run of equal `subtask_index` (0 on that frame).

    This is what the ForcePromptSupervisor's clock gives a policy in closed loop (the time
    since it last advanced the subtask; `observation.prompt_time` of the data contract).

    Args:
        subtask_index: [N] int, one or several episodes back to back.
        timestamp: [N] s.
        episode_start: [N] bool, True on each episode's first frame (default: frame 0 only).

    Returns:
        [N] float32, >= 0.
    """
    s = np.asarray(subtask_index)
    t = np.asarray(timestamp, dtype=np.float64)
    if s.shape != t.shape or s.ndim != 1:
        raise ValueError(f"subtask_index {s.shape} and timestamp {t.shape} must be equal 1-D shapes")
    start = np.zeros(s.shape, dtype=bool)
    if s.size:
        start[0] = True
        start[1:] = s[1:] != s[:-1]
    if episode_start is not None:
        start |= np.asarray(episode_start, dtype=bool)
    first = np.maximum.accumulate(np.where(start, np.arange(s.size), 0)) if s.size else np.zeros(0, int)
    return np.maximum(t - t[first], 0.0).astype(np.float32)
