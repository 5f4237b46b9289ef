"""Vectorised unit-quaternion helpers for the data layer (numpy, `[w, x, y, z]`, Drake's order).

All functions broadcast over leading axes: a quaternion array has shape `[..., 4]`.
Products follow the Hamilton convention, so `quat_mul(q_a, q_b)` is the rotation `R_a @ R_b`.
"""

from __future__ import annotations

import numpy as np

from fvla_drake.config import ORIENTATION_HEMISPHERE_REF

QUAT_NORM_TOL = 1e-3
"""Largest accepted | ||q|| - 1 | for a quaternion written into data (float32 round-off of a
normalised quaternion is about 1e-7; 1e-3 rejects anything that was never normalised)."""

QUAT_W_TOL = 1e-6
"""Largest accepted negative w: data quaternions are written with w >= 0 (docs/conventions.md)."""


def quat_mul(q_a: np.ndarray, q_b: np.ndarray) -> np.ndarray:
    """Hamilton product `q_a * q_b` of `[..., 4]` wxyz arrays (rotation `R_a @ R_b`)."""
    aw, ax, ay, az = np.moveaxis(np.asarray(q_a), -1, 0)
    bw, bx, by, bz = np.moveaxis(np.asarray(q_b), -1, 0)
    return np.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def quat_conj(q: np.ndarray) -> np.ndarray:
    """Conjugate (the inverse for unit quaternions) of `[..., 4]` wxyz arrays."""
    q = np.asarray(q)
    return q * np.array([1.0, -1.0, -1.0, -1.0], dtype=q.dtype)


def quat_canonical(q: np.ndarray) -> np.ndarray:
    """The same rotations with `w >= 0` (q and -q are one rotation)."""
    q = np.asarray(q)
    sign = np.where(q[..., :1] < 0.0, -1.0, 1.0).astype(q.dtype)
    return q * sign


def orientation_canonical(q: np.ndarray) -> np.ndarray:
    """Absolute orientations with q . ORIENTATION_HEMISPHERE_REF >= 0 (config.py says why)."""
    q = np.asarray(q)
    ref = np.asarray(ORIENTATION_HEMISPHERE_REF, dtype=q.dtype)
    sign = np.where((q * ref).sum(axis=-1, keepdims=True) < 0.0, -1.0, 1.0).astype(q.dtype)
    return q * sign


def quat_normalize(q: np.ndarray, eps: float = 0.0) -> np.ndarray:
    """Unit-norm copies of `[..., 4]` quaternions; norms below `eps` divide by `eps` instead (a
    policy's predicted quaternion may be near zero; data quaternions never are)."""
    q = np.asarray(q)
    return q / np.maximum(np.linalg.norm(q, axis=-1, keepdims=True), eps)


def quat_to_rotation_matrix(q: np.ndarray) -> np.ndarray:
    """R `[..., 3, 3]` of `[..., 4]` wxyz quaternions (normalised first)."""
    w, x, y, z = np.moveaxis(quat_normalize(np.asarray(q, dtype=np.float64), 1e-12), -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        axis=-2,
    )


def quat_from_axis_angle(axis: np.ndarray, angle_rad: np.ndarray) -> np.ndarray:
    """Quaternions `[..., 4]` for rotations of `angle_rad` (rad) about unit `axis` `[..., 3]`."""
    axis = np.asarray(axis, dtype=np.float64)
    half = 0.5 * np.asarray(angle_rad, dtype=np.float64)[..., None]
    return np.concatenate([np.cos(half), np.sin(half) * axis], axis=-1)


def quat_check(q: np.ndarray, name: str, absolute: bool = False) -> None:
    """Raise ValueError naming `name` unless every quaternion is unit norm and canonical: w >= 0
    for relative rotations, q . ORIENTATION_HEMISPHERE_REF >= 0 for `absolute` orientations."""
    norms = np.linalg.norm(np.asarray(q, dtype=np.float64), axis=-1)
    bad = np.abs(norms - 1.0) > QUAT_NORM_TOL
    if np.any(bad):
        i = int(np.argmax(bad))
        raise ValueError(
            f"{name}: quaternion at frame {i} has norm {norms.flat[i]:.6f}, expected 1 "
            f"(tolerance {QUAT_NORM_TOL})"
        )
    if absolute:
        dot = (np.asarray(q, np.float64) * np.asarray(ORIENTATION_HEMISPHERE_REF)).sum(axis=-1)
        neg = dot < -QUAT_W_TOL
        if np.any(neg):
            i = int(np.argmax(neg))
            raise ValueError(f"{name}: orientation at frame {i} is not in the reference hemisphere "
                             f"(q . ref = {dot.flat[i]:.6f} < 0; use orientation_canonical)")
        return
    neg = np.asarray(q)[..., 0] < -QUAT_W_TOL
    if np.any(neg):
        i = int(np.argmax(neg))
        raise ValueError(
            f"{name}: quaternion at frame {i} has w = {np.asarray(q)[..., 0].flat[i]:.6f} < 0; "
            "relative rotations are written with w >= 0 (use quat_canonical)"
        )
