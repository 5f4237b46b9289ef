"""Seeded synthetic episodes that honour the data contract, for tests and benchmarks.

No physics: a five-phase scripted trajectory (approach, press, wipe, lift, adjust) with a
matching contact wrench, so that every field has realistic units and ranges and the skill
segmentation of `fvla_drake.data.stats` finds several skills. Images are smooth renders of a
square that follows the end effector, so video compression behaves as on rendered scenes.
"""

from __future__ import annotations

import numpy as np

from fvla_drake.config import CAMERA_NAMES, GRIPPER_MAX_OPENING_M, RATES
from fvla_drake.data.episode import Episode
from fvla_drake.data.quaternion import (orientation_canonical, quat_canonical, quat_conj, quat_from_axis_angle,
                                        quat_mul)

PHASES = ("approach", "press", "wipe", "lift", "adjust")
PHASE_FRACTIONS = (0.2, 0.2, 0.25, 0.15, 0.2)
FORCE_PROMPTS = {
    "approach": "Move to the contact point without touching anything.",
    "press": "Press down along -z with about 15 N.",
    "wipe": "Keep 12 N of normal force and wipe back and forth.",
    "lift": "Lift the object while holding it with about 6 N.",
    "adjust": "Make small corrective motions with gentle force.",
}


def _phase_of(u: np.ndarray) -> np.ndarray:
    edges = np.cumsum(PHASE_FRACTIONS)
    return np.minimum(np.searchsorted(edges, u, side="right"), len(PHASES) - 1)


def _trajectory(u: np.ndarray, rng_params: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """EE position (m), contact wrench (N, Nm) and gripper opening (m) at progress u in [0, 1]."""
    e = np.concatenate([[0.0], np.cumsum(PHASE_FRACTIONS)])
    x0, y0 = rng_params["x0"], rng_params["y0"]
    f_press, f_wipe = rng_params["f_press"], rng_params["f_wipe"]
    pos = np.zeros(u.shape + (3,))
    wrench = np.zeros(u.shape + (6,))
    grip = np.full(u.shape, 0.08)
    for i, name in enumerate(PHASES):
        m = (u >= e[i]) & ((u < e[i + 1]) | (i == len(PHASES) - 1))
        s = np.clip((u[m] - e[i]) / (e[i + 1] - e[i]), 0.0, 1.0)
        if name == "approach":
            pos[m] = np.stack([x0 + 0.05 * s, y0 + 0 * s, 0.30 - 0.18 * s], -1)
        elif name == "press":
            pos[m] = np.stack([x0 + 0.05 + 0 * s, y0 + 0 * s, 0.12 - 0.07 * s], -1)
            wrench[m, 2] = -f_press * np.minimum(1.0, 2 * s)
        elif name == "wipe":
            pos[m] = np.stack([x0 + 0.05 + 0.08 * np.sin(2 * np.pi * s), y0 + 0.02 * s,
                               0.05 + 0 * s], -1)
            wrench[m, 2] = -f_wipe
            wrench[m, 0] = 4.0 * np.cos(2 * np.pi * s)
            wrench[m, 4] = 0.3 * np.cos(2 * np.pi * s)
        elif name == "lift":
            pos[m] = np.stack([x0 + 0.05 + 0 * s, y0 + 0.02 + 0 * s, 0.05 + 0.15 * s], -1)
            wrench[m, 2] = 6.0
            grip[m] = 0.03
        else:
            pos[m] = np.stack([x0 + 0.05 + 0.004 * np.sin(6 * s), y0 + 0.02 + 0 * s,
                               0.20 + 0 * s], -1)
            wrench[m, 0:3] = np.stack([2.0 * np.sin(4 * np.pi * s), 2.0 * np.cos(4 * np.pi * s),
                                       1.5 * np.sin(2 * np.pi * s)], -1)
            wrench[m, 5] = 0.2 * np.sin(2 * np.pi * s)
            grip[m] = 0.03
    return pos, wrench, grip


def _render(pos: np.ndarray, cam_index: int, H: int, W: int) -> np.ndarray:
    """[T, H, W, 3] uint8: a gradient backdrop and a square at the EE's projected position."""
    T = pos.shape[0]
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
    base = np.empty((H, W, 3), np.float32)
    base[..., 0] = 60 + 80 * xx / W
    base[..., 1] = 70 + 60 * yy / H
    base[..., 2] = 90 + 40 * cam_index
    frames = np.repeat(base[None], T, axis=0)
    cx = (0.5 + 2.5 * (pos[:, 0] - 0.45) + 0.1 * cam_index) * W
    cy = (0.9 - 2.5 * pos[:, 2]) * H
    half = max(2.0, W / 10)
    for t in range(T):
        mask = (np.abs(xx - cx[t]) < half) & (np.abs(yy - cy[t]) < half)
        frames[t][mask] = (210, 60 + 50 * cam_index, 40)
    return np.clip(frames, 0, 255).astype(np.uint8)


def make_synthetic_episode(
    task_name: str = "synthetic_task",
    seed: int = 0,
    length: int = 60,
    image_shape: tuple[int, int] = (32, 32),
    cameras: tuple[str, ...] = CAMERA_NAMES,
    fps: float = RATES.frame_hz,
    success: bool = True,
) -> Episode:
    """A deterministic synthetic episode of `length` frames (a function of its arguments)."""
    rng = np.random.default_rng(seed)
    params = {
        "x0": 0.40 + 0.05 * rng.random(),
        "y0": -0.05 + 0.1 * rng.random(),
        "f_press": 12.0 + 8.0 * rng.random(),
        "f_wipe": 11.0 + 4.0 * rng.random(),
    }
    H, W = image_shape
    n_hist = RATES.force_samples_per_frame
    ft_dt = 1.0 / RATES.ft_sensor_hz
    duration = max(length - 1, 1) / fps
    t_frame = np.arange(length) / fps
    u_frame = t_frame / duration
    pos, _, grip = _trajectory(u_frame, params)

    # 300 Hz wrench: the last n_hist samples up to each frame time, oldest first
    t_hist = t_frame[:, None] - ft_dt * np.arange(n_hist - 1, -1, -1)[None, :]
    _, wrench_hist, _ = _trajectory(np.clip(t_hist / duration, 0.0, 1.0), params)
    wrench_hist = wrench_hist + rng.normal(0.0, 0.05, wrench_hist.shape)
    wrench_hist[t_hist < 0] = 0.0
    force = wrench_hist[:, -1, :]

    yaw = 0.3 * np.sin(2 * np.pi * u_frame) + 0.1 * rng.standard_normal()
    q_down = quat_from_axis_angle(np.array([1.0, 0.0, 0.0]), np.pi - 0.2)
    q = orientation_canonical(quat_mul(quat_from_axis_angle(np.array([0.0, 0.0, 1.0]), yaw), q_down))
    state = np.concatenate([pos, q, grip[:, None]], axis=1)

    nxt = np.minimum(np.arange(length) + 1, length - 1)
    dp = pos[nxt] - pos
    dq = quat_canonical(quat_mul(q[nxt], quat_conj(q)))
    dq /= np.linalg.norm(dq, axis=-1, keepdims=True)
    grip_cmd = np.clip(grip[nxt] - 0.005, 0.0, GRIPPER_MAX_OPENING_M)
    action = np.concatenate([dp, dq, force[nxt], grip_cmd[:, None]], axis=1)

    phase = _phase_of(u_frame)
    e = np.concatenate([[0.0], np.cumsum(PHASE_FRACTIONS)])
    transition = np.clip((u_frame - e[phase]) / (e[phase + 1] - e[phase]), 0.0, 1.0)
    images = {cam: _render(pos, i, H, W) for i, cam in enumerate(cameras)}
    return Episode.from_raw(
        images=images,
        state=state,
        force=force,
        force_history=wrench_hist,
        action=action,
        transition=transition,
        subtask_index=phase,
        timestamp=(np.arange(length) / fps).astype(np.float32),
        force_prompt=[FORCE_PROMPTS[PHASES[p]] for p in phase],
        task=f"Do the {task_name.replace('_', ' ')} task.",
        task_name=task_name,
        seed=seed,
        success=success,
        metadata={"peak_force_N": float(np.abs(force[:, :3]).max()), "synthetic": True},
    )
