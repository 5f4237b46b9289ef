"""The arithmetic of one 1 kHz step of the hybrid force-position controller, compiled with numba.

`HybridForcePositionController` evaluates the model with Pinocchio (C++) and hands the numbers to
`hybrid_step`, which does the task-space arithmetic in compiled code: interpreted numpy costs
about 1 us per small-array call, and one step needs ~60 of them, which made the controller the
largest cost of a whole simulation step. The maths is that of the class docstring; vectors are
6-D in the paper's and Pinocchio's order [linear; angular].
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

FAULT_NONE = 0
FAULT_OVERLOAD = 1
FAULT_INVALID_COMMAND = 2

# Memory layout (one discrete state group of the controller).
MEM_FAULT = 0
MEM_SEL = 1          # 6: the selection in force (1 = force axis)
MEM_INTEGRAL = 7     # 6: force-loop integrator, N and Nm
MEM_HOLD = 13        # 7: the pose held after a fault
MEM_SETPOINT = 20    # 6: the slewed force set-point, N and Nm
MEM_SIZE = 26

# Indices into the packed gains array `g` (see pack_gains).
G_KP, G_KD, G_KPF, G_KIF, G_KDF, G_ILIM, G_SLEW = 0, 6, 12, 18, 24, 30, 36
G_Q0, G_TAUMAX, G_PSE = 42, 49, 56
G_KNULL, G_DNULL, G_MAXP, G_MAXR, G_FAULTGAIN, G_OVF2, G_OVT2, G_THRESH = 59, 60, 61, 62, 63, 64, 65, 66
G_ICONTACT = 72
G_SIZE = 78


@njit(cache=True)
def quat_to_matrix(w, x, y, z):
    n = math.sqrt(w * w + x * x + y * y + z * z)
    w, x, y, z = w / n, x / n, y / n, z / n
    R = np.empty((3, 3))
    R[0, 0] = 1 - 2 * (y * y + z * z); R[0, 1] = 2 * (x * y - z * w); R[0, 2] = 2 * (x * z + y * w)
    R[1, 0] = 2 * (x * y + z * w); R[1, 1] = 1 - 2 * (x * x + z * z); R[1, 2] = 2 * (y * z - x * w)
    R[2, 0] = 2 * (x * z - y * w); R[2, 1] = 2 * (y * z + x * w); R[2, 2] = 1 - 2 * (x * x + y * y)
    return R


@njit(cache=True)
def matrix_to_quat(R):
    """[w, x, y, z] with w >= 0 (Shepperd's method)."""
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    q = np.empty(4)
    if tr > 0:
        s = math.sqrt(tr + 1.0) * 2
        q[0] = 0.25 * s; q[1] = (R[2, 1] - R[1, 2]) / s; q[2] = (R[0, 2] - R[2, 0]) / s; q[3] = (R[1, 0] - R[0, 1]) / s
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = math.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2]) * 2
        q[0] = (R[2, 1] - R[1, 2]) / s; q[1] = 0.25 * s; q[2] = (R[0, 1] + R[1, 0]) / s; q[3] = (R[0, 2] + R[2, 0]) / s
    elif R[1, 1] > R[2, 2]:
        s = math.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2]) * 2
        q[0] = (R[0, 2] - R[2, 0]) / s; q[1] = (R[0, 1] + R[1, 0]) / s; q[2] = 0.25 * s; q[3] = (R[1, 2] + R[2, 1]) / s
    else:
        s = math.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1]) * 2
        q[0] = (R[1, 0] - R[0, 1]) / s; q[1] = (R[0, 2] + R[2, 0]) / s; q[2] = (R[1, 2] + R[2, 1]) / s; q[3] = 0.25 * s
    if q[0] < 0:
        q = -q
    return q


@njit(cache=True)
def log3(R):
    """Axis-angle vector of a rotation matrix (the inverse of Rodrigues' formula)."""
    c = 0.5 * (R[0, 0] + R[1, 1] + R[2, 2] - 1.0)
    c = min(1.0, max(-1.0, c))
    theta = math.acos(c)
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    if theta < 1e-6:
        return 0.5 * w
    if math.pi - theta < 1e-4:
        # Near pi the skew part vanishes: the axis is the dominant column of (R + I) / 2.
        k = 0
        if R[1, 1] > R[k, k]:
            k = 1
        if R[2, 2] > R[k, k]:
            k = 2
        n = np.array([R[0, k], R[1, k], R[2, k]])
        n[k] += 1.0
        n /= math.sqrt(n[0] * n[0] + n[1] * n[1] + n[2] * n[2])
        if n[0] * w[0] + n[1] * w[1] + n[2] * w[2] < 0:
            n = -n
        return theta * n
    return (theta / (2.0 * math.sin(theta))) * w


@njit(cache=True)
def _clip_norm(x, limit):
    n = math.sqrt(x[0] * x[0] + x[1] * x[1] + x[2] * x[2])
    if n > limit:
        return x * (limit / n)
    return x


@njit(cache=True)
def _cross(a, b):
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


@njit(cache=True)
def _matmul(A, B):
    """A @ B by loops: numba's own @ needs SciPy's BLAS, and these matrices are tiny."""
    n, k = A.shape
    m = B.shape[1]
    C = np.zeros((n, m))
    for i in range(n):
        for j in range(m):
            acc = 0.0
            for l in range(k):
                acc += A[i, l] * B[l, j]
            C[i, j] = acc
    return C


@njit(cache=True)
def _matvec(A, x):
    n, k = A.shape
    y = np.zeros(n)
    for i in range(n):
        acc = 0.0
        for l in range(k):
            acc += A[i, l] * x[l]
        y[i] = acc
    return y


@njit(cache=True)
def _matTvec(A, x):
    """A.T @ x."""
    k, n = A.shape
    y = np.zeros(n)
    for i in range(n):
        acc = 0.0
        for l in range(k):
            acc += A[l, i] * x[l]
        y[i] = acc
    return y


@njit(cache=True)
def _cholesky_solve(A, b):
    """Solves A x = b for a symmetric positive-definite A (Cholesky, in place on a copy)."""
    n = A.shape[0]
    L = np.zeros((n, n))
    for j in range(n):
        s = A[j, j]
        for k in range(j):
            s -= L[j, k] * L[j, k]
        L[j, j] = math.sqrt(max(s, 1e-12))
        for i in range(j + 1, n):
            s = A[i, j]
            for k in range(j):
                s -= L[i, k] * L[j, k]
            L[i, j] = s / L[j, j]
    y = np.zeros(n)
    for i in range(n):
        s = b[i]
        for k in range(i):
            s -= L[i, k] * y[k]
        y[i] = s / L[i, i]
    x = np.zeros(n)
    for i in range(n - 1, -1, -1):
        s = y[i]
        for k in range(i + 1, n):
            s -= L[k, i] * x[k]
        x[i] = s / L[i, i]
    return x


@njit(cache=True)
def hybrid_step(q, v, J, Minv, nle, R_WE, p_WE, R_WS, reading, target, wrench_cmd, selection,
                use_threshold, mem, g):
    """One control step. Updates `mem` in place and returns the joint torques (7).

    q, v: arm joints; J: 6 x 7 TCP Jacobian [Jv; Jw] in W; Minv: inverse mass matrix; nle: gravity
    + Coriolis; R_WE, p_WE: TCP pose; R_WS: sensor orientation; reading: contact wrench in S;
    target: pose [p, q wxyz]; wrench_cmd: target reading in S; selection: 1 = force axis
    (ignored when use_threshold, then the paper's rule |wrench_cmd| > threshold decides).
    """
    sel = np.empty(6)
    for i in range(6):
        if use_threshold:
            sel[i] = 1.0 if abs(wrench_cmd[i]) > g[G_THRESH + i] else 0.0
        else:
            sel[i] = selection[i]

    was_fault = int(mem[MEM_FAULT])
    fault = was_fault
    if fault == FAULT_NONE:
        qn = target[3] ** 2 + target[4] ** 2 + target[5] ** 2 + target[6] ** 2
        total = qn + np.sum(target) + np.sum(wrench_cmd) + np.sum(sel)
        if not (math.isfinite(total) and 0.25 < qn < 4.0):
            fault = FAULT_INVALID_COMMAND
        elif (reading[0] ** 2 + reading[1] ** 2 + reading[2] ** 2 > g[G_OVF2]
              or reading[3] ** 2 + reading[4] ** 2 + reading[5] ** 2 > g[G_OVT2]):
            fault = FAULT_OVERLOAD
    tgt = target
    cmd = wrench_cmd
    gain = 1.0
    if fault != FAULT_NONE:
        if was_fault == FAULT_NONE:
            mem[MEM_HOLD:MEM_HOLD + 3] = p_WE
            mem[MEM_HOLD + 3:MEM_HOLD + 7] = matrix_to_quat(R_WE)
        tgt = mem[MEM_HOLD:MEM_HOLD + 7].copy()
        cmd = np.zeros(6)
        sel[:] = 0.0
        gain = g[G_FAULTGAIN]

    R_WT = quat_to_matrix(tgt[3], tgt[4], tgt[5], tgt[6])
    R_TW = R_WT.T.copy()
    e_p = _clip_norm(tgt[:3] - p_WE, g[G_MAXP])
    e_r = _clip_norm(log3(_matmul(R_WT, R_WE.T)), g[G_MAXR])
    V_W = _matvec(J, v)
    e_T = np.empty(6)
    V_T = np.empty(6)
    e_T[:3] = _matvec(R_TW, e_p)
    e_T[3:] = _matvec(R_TW, e_r)
    V_T[:3] = _matvec(R_TW, V_W[:3])
    V_T[3:] = _matvec(R_TW, V_W[3:])

    # Wrench the tool applies to the world, about E, in T: minus the reading, moved S -> E.
    p_SE = g[G_PSE:G_PSE + 3]
    R_TS = _matmul(R_TW, R_WS)
    f_S = -reading[:3]
    t_S = -reading[3:] - _cross(p_SE, f_S)
    f_meas = np.empty(6)
    f_meas[:3] = _matvec(R_TS, f_S)
    f_meas[3:] = _matvec(R_TS, t_S)
    # The target reading is "in S at the target pose", i.e. in T.
    f_target = np.empty(6)
    f_target[:3] = -cmd[:3]
    f_target[3:] = -cmd[3:] - _cross(p_SE, f_target[:3])

    F_T = np.empty(6)
    sg = math.sqrt(gain)
    for i in range(6):
        if sel[i] > 0.5:
            if mem[MEM_SEL + i] > 0.5:
                sp = mem[MEM_SETPOINT + i]
            else:
                sp = f_meas[i]                       # bumpless start from the measured wrench
                mem[MEM_INTEGRAL + i] = 0.0
            step = f_target[i] - sp
            lim = g[G_SLEW + i]
            sp += min(lim, max(-lim, step))
            err = sp - f_meas[i]
            ii = mem[MEM_INTEGRAL + i]
            if abs(f_meas[i]) > g[G_ICONTACT + i]:
                ii += g[G_KIF + i] * err             # integrate in contact only: no free-space wind-up
            ilim = g[G_ILIM + i]
            ii = min(ilim, max(-ilim, ii))
            mem[MEM_INTEGRAL + i] = ii
            mem[MEM_SETPOINT + i] = sp
            F_T[i] = sp + g[G_KPF + i] * err + ii - g[G_KDF + i] * V_T[i]
        else:
            mem[MEM_INTEGRAL + i] = 0.0
            mem[MEM_SETPOINT + i] = f_meas[i]
            F_T[i] = gain * g[G_KP + i] * e_T[i] - sg * g[G_KD + i] * V_T[i]
        mem[MEM_SEL + i] = sel[i]
    mem[MEM_FAULT] = fault

    F_W = np.empty(6)
    F_W[:3] = _matvec(R_WT, F_T[:3])
    F_W[3:] = _matvec(R_WT, F_T[3:])
    # tau = J^T F + N^T tau0 + h with N^T = I - J^T Jbar^T, Jbar = M^-1 J^T Lambda.
    JMinv = _matmul(J, Minv)
    A = _matmul(JMinv, J.T)
    for i in range(6):
        A[i, i] += 1e-6
    q0 = g[G_Q0:G_Q0 + 7]
    tau0 = g[G_KNULL] * (q0 - q) - g[G_DNULL] * v
    tau = _matTvec(J, F_W - _cholesky_solve(A, _matvec(JMinv, tau0))) + tau0 + nle
    for i in range(7):
        lim = g[G_TAUMAX + i]
        tau[i] = min(lim, max(-lim, tau[i]))
    return tau


@njit(cache=True)
def controller_step(x, J, Minv, nle, R_WE, p_WE, R_WS, reading, target, wrench_cmd, selection,
                    use_threshold, mem, g, tau):
    """`hybrid_step` from the controller's raw inputs, writing into the update's state.

    x: the robot state [q (7); v (7)]; Minv: Pinocchio's inverse mass matrix, of which only the
    upper triangle is filled (the lower one is filled here, in place); tau: the 7 joint torques,
    written in place. One compiled call instead of the slicing and fancy indexing around it.
    """
    n = Minv.shape[0]
    for i in range(n):
        for j in range(i + 1, n):
            Minv[j, i] = Minv[i, j]
    out = hybrid_step(x[:n], x[n:], J, Minv, nle, R_WE, p_WE, R_WS, reading, target, wrench_cmd,
                      selection, use_threshold, mem, g)
    for i in range(n):
        tau[i] = out[i]


def pack_gains(config, p_SE: np.ndarray, tau_max: np.ndarray, dt: float) -> np.ndarray:
    """All of a ControllerConfig's numbers in the flat array that `hybrid_step` reads."""
    g = np.zeros(G_SIZE)
    g[G_KP:G_KP + 6] = config.kp_pose
    g[G_KD:G_KD + 6] = config.kd_pose
    g[G_KPF:G_KPF + 6] = config.kp_force
    g[G_KIF:G_KIF + 6] = np.asarray(config.ki_force, dtype=float) * dt
    g[G_KDF:G_KDF + 6] = config.kd_force
    g[G_ILIM:G_ILIM + 6] = config.force_integral_limit
    g[G_SLEW:G_SLEW + 6] = np.asarray(config.force_slew_rate, dtype=float) * dt
    g[G_Q0:G_Q0 + 7] = config.nominal_posture
    g[G_TAUMAX:G_TAUMAX + 7] = tau_max
    g[G_PSE:G_PSE + 3] = p_SE
    g[G_KNULL] = config.kp_null
    g[G_DNULL] = config.kd_null
    g[G_MAXP] = config.max_position_error_m
    g[G_MAXR] = config.max_rotation_error_rad
    g[G_FAULTGAIN] = config.fault_gain_scale
    g[G_OVF2] = config.overload_force_N ** 2
    g[G_OVT2] = config.overload_torque_Nm ** 2
    g[G_THRESH:G_THRESH + 3] = config.force_axis_threshold_N
    g[G_THRESH + 3:G_THRESH + 6] = config.force_axis_threshold_Nm
    g[G_ICONTACT:G_ICONTACT + 3] = config.integrate_above_N
    g[G_ICONTACT + 3:G_ICONTACT + 6] = config.integrate_above_Nm
    return g


@njit(cache=True)
def interpolate_pose(a, b, s):
    """Pose [p, q wxyz] at fraction s from a to b: linear in position, slerp in orientation."""
    out = np.empty(7)
    for i in range(3):
        out[i] = a[i] + s * (b[i] - a[i])
    qa, qb = a[3:7], b[3:7].copy()
    d = qa[0] * qb[0] + qa[1] * qb[1] + qa[2] * qb[2] + qa[3] * qb[3]
    if d < 0:
        qb = -qb
        d = -d
    if d > 0.9995:
        q = qa + s * (qb - qa)
    else:
        th = math.acos(min(1.0, d))
        q = (math.sin((1 - s) * th) * qa + math.sin(s * th) * qb) / math.sin(th)
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    out[3:7] = q / n
    return out
