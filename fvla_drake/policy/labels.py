"""Supervision labels and action conversions, in NumPy (usable from the data pipeline).

- `orientation_alignment(q, q_target)`: the paper's Theta (section 3.2.2) from two quaternions.
- `transition_label(theta, l, f, n, m)`: the paper's transition label s_hat_t (eq. 10).
- `subtask_transition_label`, `subtask_force_range`, `label_sources`: s_hat_t of the frames of a
  recorded subtask, as the dataset generator (`fvla_drake.data.generate`) labels them.
- `acp_stiffness_label`, `acp_targets_from_actions`, `acp_labels_from_batch`: ACP's labels
  (anchors.md).
- `chunk_to_absolute`, `acp_command`: a predicted chunk (relative to the chunk's first state,
  docs/conventions.md) back to absolute targets in W, for the controller.

Quaternions are [w, x, y, z] (Drake's order; helpers in `fvla_drake.data.quaternion`). Nothing
here imports torch or pydrake.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from fvla_drake.data.quaternion import orientation_canonical, quat_mul, quat_normalize, quat_to_rotation_matrix
from fvla_drake.policy.configuration import ACP_ACTION_DIM

ArrayLike = Any

PAPER_ALPHA = 2.0
"""Exponent of Theta in s_hat_t (section 3.2.2: alpha = 2)."""
PAPER_LAMBDA = 2.0
"""Rate of the distance term in s_hat_t (section 3.2.2: lambda = 2), in 1/(unit of l)."""


# --- the transition label (section 3.2.2) -----------------------------------------------
def orientation_alignment(q: ArrayLike, q_target: ArrayLike, align_hemisphere: bool = True) -> np.ndarray:
    """The paper's Theta = (cos_sim(E, E_t) + 1) / 2 of two quaternions, in [0, 1].

    Args:
        q: current EE orientation, [..., 4] (w, x, y, z); need not be unit.
        q_target: the subtask's target orientation, [..., 4].
        align_hemisphere: q and -q are the same rotation. With True (default), q_target is
            flipped into q's hemisphere first, so the same rotation always gives Theta = 1 and
            Theta falls to 0.5 at 180 deg apart. The paper's formula assumes this implicitly;
            without it the w >= 0 storage convention (docs/conventions.md) flips the sign of a
            downward-pointing tool's quaternion (w ~ 0) at random and the label drops to 0 for
            aligned poses. False is the formula verbatim on the raw 4-vectors.

    Returns:
        Theta, [...] float64; 1 = aligned, 0 = opposite 4-vectors.
    """
    a = np.asarray(q, dtype=np.float64)
    b = np.asarray(q_target, dtype=np.float64)
    cos = np.sum(a * b, axis=-1) / np.maximum(
        np.linalg.norm(a, axis=-1) * np.linalg.norm(b, axis=-1), 1e-12
    )
    if align_hemisphere:
        cos = np.abs(cos)
    return 0.5 * (np.clip(cos, -1.0, 1.0) + 1.0)


def transition_label(
    theta: ArrayLike,
    l: ArrayLike,  # noqa: E741 - the paper's name
    f: ArrayLike,
    n: float,
    m: float,
    alpha: float = PAPER_ALPHA,
    lam: float = PAPER_LAMBDA,
) -> np.ndarray:
    """The paper's subtask-transition label s_hat_t = theta^alpha * exp(-lam * l) * (f - n) / (m - n).

    Section 3.2.2: with Theta ~ Beta(alpha, 1), L ~ Exponential(lam), F ~ Uniform(n, m),
    s_hat = P(Theta <= theta, L >= l, F <= f); the Gamma factor
    Gamma(alpha + 1) / (alpha Gamma(alpha)) is exactly 1.

    Args:
        theta: orientation alignment with the subtask's target, in [0, 1]
            (`orientation_alignment`); clipped to [0, 1].
        l: remaining distance to the subtask's target position, >= 0, in the unit that `lam`
            is the inverse of (metres for the default lam = 2 / m); negative values are
            clipped to 0.
        f: contact-force magnitude |f|, N; clipped to [n, m].
        n, m: the force normalisation limits, N, with m > n (the force at which the force
            term starts to rise and where it saturates at 1).
        alpha, lam: the paper's alpha = 2 and lambda = 2.

    Returns:
        s_hat in [0, 1], broadcast shape of the inputs, float64.
    """
    if not m > n:
        raise ValueError(f"transition_label needs m > n, got n={n}, m={m}")
    theta = np.clip(np.asarray(theta, dtype=np.float64), 0.0, 1.0)
    l = np.maximum(np.asarray(l, dtype=np.float64), 0.0)  # noqa: E741
    f = np.clip(np.asarray(f, dtype=np.float64), n, m)
    return theta**alpha * np.exp(-lam * l) * (f - n) / (m - n)


def transition_label_from_poses(
    p_WE: ArrayLike,
    q_WE: ArrayLike,
    p_WT: ArrayLike,
    q_WT: ArrayLike,
    f_contact: ArrayLike,
    n: float,
    m: float,
    alpha: float = PAPER_ALPHA,
    lam: float = PAPER_LAMBDA,
    align_hemisphere: bool = True,
) -> np.ndarray:
    """s_hat_t from the EE pose, the subtask's target pose and the contact wrench.

    Args:
        p_WE, q_WE: current EE position (m) [..., 3] and orientation [..., 4] (wxyz).
        p_WT, q_WT: the subtask's target position (m) and orientation.
        f_contact: contact wrench [..., 6] (or force [..., 3]), N; its force norm is used.
        n, m, alpha, lam, align_hemisphere: see `transition_label`, `orientation_alignment`.
    """
    theta = orientation_alignment(q_WE, q_WT, align_hemisphere=align_hemisphere)
    dist = np.linalg.norm(np.asarray(p_WT, np.float64) - np.asarray(p_WE, np.float64), axis=-1)
    force = np.linalg.norm(np.asarray(f_contact, np.float64)[..., :3], axis=-1)
    return transition_label(theta, dist, force, n, m, alpha=alpha, lam=lam)


# --- s_hat_t of a recorded subtask (the dataset's labels) ------------------------------
TRANSITION_DISTANCE_UNIT_M = 0.1
"""Unit of the remaining distance l in s_hat_t, m. The paper gives lambda = 2 without a unit; with
l in metres exp(-2 l) only falls from 1 to 0.82 over a 10 cm approach, so the label could not
tell an unfinished approach from a finished one. With l in units of 0.1 m it is 0.14 at 10 cm,
0.67 at 2 cm and 0.98 at 1 mm: the label rises as the subtask's goal is reached."""


def subtask_transition_label(
    p_WE: np.ndarray,
    q_WE: np.ndarray,
    contact_wrench: np.ndarray,
    goal_p: np.ndarray,
    goal_q: np.ndarray,
    *,
    contact: bool,
    force_range_N: tuple[float, float],
    dwell_fraction: np.ndarray | float | None = None,
) -> np.ndarray:
    """The transition label s_hat_t (paper section 3.2.2) of frames of one subtask, in [0, 1].

    s_hat = Theta^alpha * exp(-lambda * l) * (f - n) / (m - n) * dwell, with alpha = lambda = 2
    (`fvla_drake.policy.labels.transition_label`) and:

    - Theta = `orientation_alignment(q_WE, goal_q)` (q and -q count as the same rotation);
    - l = ||p_WE - goal_p|| in units of `TRANSITION_DISTANCE_UNIT_M` (0.1 m; see there why);
    - f = ||contact force|| (the force part of the contact wrench), clipped to [n, m] =
      `force_range_N`, for **contact** subtasks. For free-space subtasks (`contact` False) the
      force factor is replaced by 1: the paper's product is 0 without contact, so an approach
      or a lift could never complete. (Our extension.)
    - dwell = `dwell_fraction` in [0, 1], the fraction of the subtask's hold time done, for
      subtasks with a hold (`Subtask.dwell_s > 0`; pass None for the others: factor 1). The
      paper's label has no hold time, but holding the force is part of e.g. press_bottle's goal,
      so the label only reaches 1 once the hold is over. (Our extension.)

    Args:
        p_WE: EE positions [T, 3], m, in W.
        q_WE: EE orientations [T, 4], wxyz.
        contact_wrench: [T, 6] (or [T, 3]) contact wrench in S, N (Nm); its force norm is used.
        goal_p, goal_q: the subtask's goal position [T, 3] (m) and orientation [T, 4] per frame.
        contact: whether the subtask is a contact subtask (`Subtask.contact`).
        force_range_N: (n, m) of the force term, N, m > n (`Subtask.force_range_N`).
        dwell_fraction: [T] (or scalar) hold fraction, or None for subtasks without a hold.

    Returns:
        s_hat [T], float64, in [0, 1].
    """
    theta = orientation_alignment(q_WE, goal_q)
    dist_m = np.linalg.norm(np.asarray(p_WE, np.float64) - np.asarray(goal_p, np.float64), axis=-1)
    l = dist_m / TRANSITION_DISTANCE_UNIT_M  # noqa: E741 - the paper's name
    n, m = (float(v) for v in force_range_N)
    if contact:
        f = np.linalg.norm(np.asarray(contact_wrench, np.float64)[..., :3], axis=-1)
        s = transition_label(theta, l, f, n, m)
    else:
        s = np.clip(theta, 0.0, 1.0) ** PAPER_ALPHA * np.exp(-PAPER_LAMBDA * np.maximum(l, 0.0))
    if dwell_fraction is not None:
        s = s * np.clip(np.asarray(dwell_fraction, np.float64), 0.0, 1.0)
    return np.clip(s, 0.0, 1.0)


MIN_END_FORCE_N = 0.5
"""Lower bound of m, the force at which a contact subtask's force factor reaches 1 (N)."""


def subtask_force_range(subtask: Any, end_wrench: np.ndarray) -> tuple[float, float]:
    """[n, m] of the force term of a contact subtask, from the recorded episode itself.

    The paper computes s_hat_t "based on the observed quantities", with subtask boundaries
    annotated offline. We do the same: a subtask's goal is what the demonstrator reached at the
    subtask's last frame: its pose (goal position and orientation) and its contact force,
    m = ||f|| there (at least MIN_END_FORCE_N), n = the task's lower bound. So s_hat_t is exactly 1
    (times the hold fraction) on the frame that completes the subtask, whatever threshold the
    demonstrator used to decide it, and rises towards it as the pose and force approach the goal.
    """
    n = float(subtask.force_range_N[0])
    m = max(float(np.linalg.norm(np.asarray(end_wrench, np.float64)[:3])), n + MIN_END_FORCE_N)
    return n, m


def label_sources(expert_transition: np.ndarray, subtask_index: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Which frame's expert label describes each frame's subtask, and whether it is finished.

    The demonstrator (`ScriptedExpert`) raises its transition indicator on the action step that
    starts its next subtask, and from that step on its `label` output describes the next
    subtask; the supervisor advances `subtask_index` (and the force prompt) one step later. So
    on the frame where the indicator is 1 the frame's subtask is still the old one, already
    completed by the demonstrator, while the frame's label belongs to the new one. This maps
    each frame t to the latest frame t' <= t whose label describes subtask `subtask_index[t]`.

    Args:
        expert_transition: [T] the demonstrator's indicator (1.0 on the step a subtask ends).
        subtask_index: [T] the supervisor's subtask index of each frame (non-decreasing).

    Returns:
        (source [T] int64, completed [T] bool): `completed[t]` says that the demonstrator has
        finished the frame's subtask by frame t: its last primitive ended at frame t (the
        indicator rises on frame t + 1) or earlier.

    Raises:
        ValueError: the indices are inconsistent (the supervisor ahead of the demonstrator,
            or no frame describes a subtask), naming the frame.
    """
    ind = np.asarray(expert_transition, np.float64).reshape(-1) >= 0.5
    sub = np.asarray(subtask_index).reshape(-1).astype(np.int64)
    T = sub.shape[0]
    expert_sub = np.cumsum(ind)  # the demonstrator's subtask at each frame
    source = np.empty(T, dtype=np.int64)
    latest: dict[int, int] = {}
    for t in range(T):
        latest[int(expert_sub[t])] = t
        s = int(sub[t])
        if s > expert_sub[t]:
            raise ValueError(f"subtask_index: frame {t} is in subtask {s}, but the demonstrator "
                             f"has only reached subtask {int(expert_sub[t])}")
        if s not in latest:
            raise ValueError(f"subtask_index: frame {t} is in subtask {s}, but no frame up to it "
                             f"carries the demonstrator's label of subtask {s}")
        source[t] = latest[s]
    ahead = np.concatenate([expert_sub[1:], expert_sub[-1:]]) if T else expert_sub
    completed = (expert_sub > sub) | (ahead > sub)
    return source, completed



# --- ACP (Adaptive Compliance Policy) labels --------------------------------------------
def acp_stiffness_label(
    force_magnitude: ArrayLike, k_min: float, k_max: float, f_low: float, f_high: float
) -> np.ndarray:
    """ACP's stiffness label, N/m: k_max below f_low, k_min above f_high, linear between.

    Args:
        force_magnitude: |f| of the contact force, N.
        k_min, k_max: stiffness in firm contact / free space, N/m (ACP: 200 / 5000).
        f_low, f_high: the force magnitudes, N, of the two plateaus (ACP: 0.5 / 5).
    """
    frac = np.clip((np.asarray(force_magnitude, np.float64) - f_low) / (f_high - f_low), 0.0, 1.0)
    return k_max + frac * (k_min - k_max)


def acp_targets_from_actions(
    action: ArrayLike, k_min: float, k_max: float, f_low: float, f_high: float,
    measured_force: ArrayLike | None = None,
) -> np.ndarray:
    """ACP's per-step target [ref dp (7); offset p_S (3, m); stiffness (1, N/m); gripper (1, m)].

    ACP learns from the wrench the demonstration *measured*: `measured_force` [..., 6] (or
    [..., 3]) is the F/T sensor's contact wrench at each step of the chunk, in S, in the
    sensor's convention (the wrench that the tool exerts on the sensor); None reads the action's
    commanded wrench (action[..., 7:10]) in its place, as the code before the measured one did.
    ACP's labels per step:

    - reference pose = the recorded motion dp (relative to the chunk's first state);
    - stiffness k from |f[0:3]| (`acp_stiffness_label`);
    - virtual-target offset = F_robot / k in the tool frame, where F_robot = -f[0:3] is the
      force that the robot applies through the tool to the world (conventions.md: pressing
      down reads f_z < 0 in S, the robot pushes along +z_S). A spring of stiffness k stretched
      from the reference to the virtual target then presses with F_robot. S and E are parallel.

    Returns:
        [..., 12] float64 (ACP_ACTION_DIM).
    """
    a = np.asarray(action, dtype=np.float64)
    force_S = a[..., 7:10] if measured_force is None else np.asarray(measured_force, dtype=np.float64)[..., 0:3]
    if force_S.shape != a[..., 7:10].shape:
        raise ValueError(f"measured_force must be [..., H, 6] like the action chunk {a.shape}, got {np.shape(measured_force)}")
    k = acp_stiffness_label(np.linalg.norm(force_S, axis=-1), k_min, k_max, f_low, f_high)
    offset_S = -force_S / k[..., None]
    out = np.concatenate([a[..., 0:7], offset_S, k[..., None], a[..., 13:14]], axis=-1)
    assert out.shape[-1] == ACP_ACTION_DIM
    return out


MEASURED_FORCE_CHUNK_KEY = "measured_force_chunk"
"""A batch's measured contact wrench at every step of the action chunk, [B, H, 6] (the reader's
`measured_force_chunk`): ACP's labels; no policy reads it as an input."""


def acp_labels_from_batch(batch: Any, config: Any) -> np.ndarray:
    """ACP's targets [B, H, 12] of a batch of the data contract: the ``action`` chunk [B, H, 14]
    and the wrench measured at its steps, ``measured_force_chunk`` [B, H, 6], with the stiffness
    rule of `config` (a PolicyConfig: acp_k_min, acp_k_max, acp_f_low, acp_f_high). Accepts
    arrays or CPU tensors.

    Raises:
        KeyError: the batch has no ``measured_force_chunk`` (the dataset reader adds it).
    """
    if MEASURED_FORCE_CHUNK_KEY not in batch:
        raise KeyError(f"ACP's labels need the batch's {MEASURED_FORCE_CHUNK_KEY!r} [B, H, 6] (the wrench measured at "
                       "each step of the chunk; fvla_drake.data.LeRobotV3Dataset's samples carry it)")
    return acp_targets_from_actions(
        np.asarray(batch["action"], dtype=np.float64),
        config.acp_k_min,
        config.acp_k_max,
        config.acp_f_low,
        config.acp_f_high,
        measured_force=np.asarray(batch[MEASURED_FORCE_CHUNK_KEY], dtype=np.float64),
    )


# --- relative chunk -> absolute targets -------------------------------------------------
def chunk_to_absolute(action: ArrayLike, state: ArrayLike) -> dict[str, np.ndarray]:
    """Absolute targets of a predicted chunk (actions relative to the chunk's first state).

    Args:
        action: [..., H, 14] = [dp (7); f (6); gripper (1)] (docs/conventions.md):
            dp[0:3] = p_target - p (m, in W), dp[3:7] = q_target * conj(q) (wxyz).
        state: the state at the chunk's first frame, [..., 8] = [p_WE (3); q_WE (4); opening].

    Returns:
        dict with p_WE [..., H, 3] (m), q_WE [..., H, 4] (unit, reference hemisphere), wrench_S [..., H, 6]
        (target contact wrench, N / Nm, frame S), gripper [..., H] (m).
    """
    a = np.asarray(action, dtype=np.float64)
    s = np.asarray(state, dtype=np.float64)[..., None, :]
    p = s[..., 0:3] + a[..., 0:3]
    q = orientation_canonical(quat_normalize(quat_mul(quat_normalize(a[..., 3:7], 1e-12),
                                                      quat_normalize(s[..., 3:7], 1e-12)), 1e-12))
    return {"p_WE": p, "q_WE": q, "wrench_S": a[..., 7:13], "gripper": a[..., 13]}


def acp_command(prediction: ArrayLike, state: ArrayLike) -> dict[str, np.ndarray]:
    """An executable admittance command from ACP's predicted chunk.

    Args:
        prediction: [..., H, 12] = [ref dp (7); offset p_S (3, m); stiffness (1, N/m);
            gripper (1, m)], unnormalised (the policy's ``acp`` output).
        state: [..., 8], the state at the chunk's first frame.

    Returns:
        dict, per step of the chunk:
        - ``p_WE_ref`` [..., H, 3], ``q_WE_ref`` [..., H, 4]: the reference pose in W;
        - ``p_WE_virtual`` [..., H, 3]: the virtual target = p_ref + R_WE_ref @ offset_S
          (orientation of the virtual target = the reference's);
        - ``stiffness`` [..., H]: N/m, the spring the admittance controller renders between the
          EE and the virtual target along the offset direction (ACP keeps k_max orthogonal);
        - ``gripper`` [..., H]: target opening, m.

        The admittance law M x'' + D x' + k (x - x_virtual) = F_ext then tracks the reference
        in free space (offset 0, stiff) and presses with k * |offset| in contact.
    """
    pred = np.asarray(prediction, dtype=np.float64)
    if pred.shape[-1] != ACP_ACTION_DIM:
        raise ValueError(f"ACP prediction must end in {ACP_ACTION_DIM} features, got {pred.shape}")
    ref_action = np.concatenate([pred[..., 0:7], np.zeros(pred.shape[:-1] + (6,)), pred[..., 11:12]], -1)
    ref = chunk_to_absolute(ref_action, state)
    R_WE = quat_to_rotation_matrix(ref["q_WE"])
    offset_W = np.einsum("...ij,...j->...i", R_WE, pred[..., 7:10])
    return {
        "p_WE_ref": ref["p_WE"],
        "q_WE_ref": ref["q_WE"],
        "p_WE_virtual": ref["p_WE"] + offset_W,
        "stiffness": pred[..., 10],
        "gripper": pred[..., 11],
    }
