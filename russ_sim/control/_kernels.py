"""Compiled arithmetic of the impedance law and its first-order hold.

The law acts on 6×7 and 7×7 matrices; in NumPy each of its ~60 small operations costs
~1 µs of call overhead, which would make the 1 kHz control loop 3× slower than the
physics. Numba compiles the same arithmetic (nothing here calls MuJoCo: the caller
passes the Jacobian, M⁻¹Jᵀ and bias forces it got from MuJoCo).
"""

from __future__ import annotations

import numpy as np
from numba import njit

# Layout of the `params` vector passed to `impedance_kernel`.
(P_K_TRANS, P_K_ROT, P_K_AXIAL, P_ZETA, P_K_CONTACT, P_K_NULL, P_D_NULL, P_K_LIM, P_LIM_MARGIN,
 P_MAX_POS_ERR, P_MAX_ROT_ERR, P_REACH_MIN, P_REACH_MAX, P_VEL_FRACTION, P_BRAKE_TIME) = range(15)
N_PARAMS = 15
SHOULDER = np.array([0.0, 0.0, 0.36])  # joint-2 axis in the base frame: reach is measured from it
# Indices of the `flags` output of `impedance_kernel`.
F_CLIPPED_TARGET, F_NEAR_LIMIT, F_TOO_FAST, F_CLIPPED_TORQUE = range(4)


@njit(cache=True, inline="always")
def _mm(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """A @ B by explicit loops: for 6×7-sized operands cheaper than a BLAS call."""
    n, k = A.shape
    m = B.shape[1]
    C = np.zeros((n, m))
    for i in range(n):
        for p in range(k):
            a = A[i, p]
            for j in range(m):
                C[i, j] += a * B[p, j]
    return C


@njit(cache=True, inline="always")
def _mv(A: np.ndarray, x: np.ndarray) -> np.ndarray:
    n, k = A.shape
    y = np.zeros(n)
    for i in range(n):
        s = 0.0
        for p in range(k):
            s += A[i, p] * x[p]
        y[i] = s
    return y


@njit(cache=True)
def _spd_inverse(A: np.ndarray) -> np.ndarray:
    """Inverse of a small symmetric positive-definite matrix by Cholesky (no LAPACK call)."""
    n = A.shape[0]
    L = np.zeros((n, n))
    for i in range(n):
        for j in range(i + 1):
            s = A[i, j]
            for k in range(j):
                s -= L[i, k] * L[j, k]
            if i == j:
                L[i, i] = np.sqrt(max(s, 1e-18))
            else:
                L[i, j] = s / L[j, j]
    Linv = np.zeros((n, n))
    for i in range(n):
        Linv[i, i] = 1.0 / L[i, i]
        for j in range(i):
            s = 0.0
            for k in range(j, i):
                s -= L[i, k] * Linv[k, j]
            Linv[i, j] = s / L[i, i]
    out = np.zeros((n, n))
    for i in range(n):
        for j in range(i + 1):
            s = 0.0
            for k in range(i, n):
                s += Linv[k, i] * Linv[k, j]
            out[i, j] = s
            out[j, i] = s
    return out


@njit(cache=True)
def target_check(pos: np.ndarray, quat: np.ndarray, vel: np.ndarray, force: float) -> tuple[int, float]:
    """(code, |quat|): 0 valid, 1 position, 2 quaternion, 3 zero quaternion, 4 force, 5 velocity."""
    for i in range(pos.shape[0]):
        if not np.isfinite(pos[i]):
            return 1, 0.0
    n2 = 0.0
    for i in range(quat.shape[0]):
        if not np.isfinite(quat[i]):
            return 2, 0.0
        n2 += quat[i] * quat[i]
    if n2 < 1e-12:
        return 3, 0.0
    if not np.isfinite(force) or force < 0.0:
        return 4, 0.0
    for i in range(vel.shape[0]):
        if not np.isfinite(vel[i]):
            return 5, 0.0
    return 0, np.sqrt(n2)


@njit(cache=True)
def rotation_error(quat_d: np.ndarray, R: np.ndarray, out: np.ndarray) -> None:
    """out = rotation vector of R_d Rᵀ (base frame), R_d from the unit quaternion (wxyz)."""
    w, x, y, z = quat_d[0], quat_d[1], quat_d[2], quat_d[3]
    Rd = np.empty((3, 3))
    Rd[0, 0] = 1 - 2 * (y * y + z * z)
    Rd[0, 1] = 2 * (x * y - z * w)
    Rd[0, 2] = 2 * (x * z + y * w)
    Rd[1, 0] = 2 * (x * y + z * w)
    Rd[1, 1] = 1 - 2 * (x * x + z * z)
    Rd[1, 2] = 2 * (y * z - x * w)
    Rd[2, 0] = 2 * (x * z - y * w)
    Rd[2, 1] = 2 * (y * z + x * w)
    Rd[2, 2] = 1 - 2 * (x * x + y * y)
    E = Rd @ R.T
    c = min(max(0.5 * (E[0, 0] + E[1, 1] + E[2, 2] - 1.0), -1.0), 1.0)
    angle = np.arccos(c)
    vx, vy, vz = E[2, 1] - E[1, 2], E[0, 2] - E[2, 0], E[1, 0] - E[0, 1]
    s = np.sqrt(vx * vx + vy * vy + vz * vz)  # = 2 sin(angle)
    if angle < 1e-6:
        f = 0.5  # small-angle limit of angle / (2 sin angle)
    elif np.pi - angle < 1e-4:
        # Near 180°: the axis from the symmetric part (sign is arbitrary there).
        ax = np.array([np.sqrt(max((E[0, 0] + 1) / 2, 0.0)), np.sqrt(max((E[1, 1] + 1) / 2, 0.0)),
                       np.sqrt(max((E[2, 2] + 1) / 2, 0.0))])
        if E[0, 1] < 0:
            ax[1] = -ax[1]
        if E[0, 2] < 0:
            ax[2] = -ax[2]
        out[0], out[1], out[2] = angle * ax[0], angle * ax[1], angle * ax[2]
        return
    else:
        f = angle / s
    out[0], out[1], out[2] = f * vx, f * vy, f * vz


@njit(cache=True)
def impedance_kernel(
    pos_d: np.ndarray,  # (3,) desired probe position, base frame
    quat_d: np.ndarray,  # (4,) desired orientation, unit wxyz
    x: np.ndarray,  # (3,) probe position
    R: np.ndarray,  # (3, 3) probe orientation (columns = probe axes in base)
    jac_full: np.ndarray,  # (6, nv) probe Jacobian [J_p; J_r] over all DoFs, base frame
    minv_jac_full: np.ndarray,  # (6, nv) rows of (M⁻¹ Jᵀ)ᵀ over all DoFs (mj_solveM of jac_full)
    M_full: np.ndarray,  # (nv, nv) mass matrix
    qfrc_bias: np.ndarray,  # (nv,)
    qpos: np.ndarray,  # (nq,)
    qvel: np.ndarray,  # (nv,)
    d0: int,  # first robot DoF (joints 1…7 are consecutive)
    p0: int,  # first robot qpos address
    v_d: np.ndarray,  # (6,) desired twist, base frame
    f_axial: float,  # N along +z_p
    in_contact: bool,
    q_null: np.ndarray,
    q_low: np.ndarray,
    q_high: np.ndarray,
    v_limit: np.ndarray,
    torque_low: np.ndarray,
    torque_high: np.ndarray,
    params: np.ndarray,
    tau: np.ndarray,  # out (7,) before the torque limits
    tau_clipped: np.ndarray,  # out (7,) within the torque limits
    K_q: np.ndarray,  # out (7, 7)
    D_q: np.ndarray,  # out (7, 7)
    err: np.ndarray,  # out (6,) pose error after clipping [x_d − x; rotvec(R_d Rᵀ)]
    flags: np.ndarray,  # out (4,) bool: clipped target, near a joint limit, braking a fast joint, clipped torque
    q: np.ndarray,  # out (7,) joint positions used
    qd: np.ndarray,  # out (7,) joint velocities used
    hold_c: np.ndarray,  # out (7,) c = τ + K_q q + D_q q̇, so that the hold is τ(q, q̇) = c − K_q q − D_q q̇
) -> None:
    """Eq. 3 with workspace clipping, null-space posture, joint-limit and speed guards."""
    flags[:] = False
    J = np.ascontiguousarray(jac_full[:, d0:d0 + 7])
    Minv_JT = np.ascontiguousarray(minv_jac_full[:, d0:d0 + 7].T)
    M_diag = np.empty(7)
    bias = np.empty(7)
    for j in range(7):
        q[j] = qpos[p0 + j]
        qd[j] = qvel[d0 + j]
        M_diag[j] = M_full[d0 + j, d0 + j]
        bias[j] = qfrc_bias[d0 + j]
    # Workspace: keep the target inside the reachable shell around the shoulder.
    rel = pos_d - SHOULDER
    dist = np.sqrt(rel @ rel)
    target = pos_d.copy()
    if dist > params[P_REACH_MAX] or dist < params[P_REACH_MIN]:
        flags[F_CLIPPED_TARGET] = True
        r = min(max(dist, params[P_REACH_MIN]), params[P_REACH_MAX])
        if dist > 1e-9:
            target = SHOULDER + rel * (r / dist)
        else:
            target = SHOULDER + np.array([r, 0.0, 0.0])
    for a in range(3):
        err[a] = target[a] - x[a]
    rot = np.empty(3)
    rotation_error(quat_d, R, rot)
    err[3:] = rot
    n_p = np.sqrt(err[0] ** 2 + err[1] ** 2 + err[2] ** 2)
    if n_p > params[P_MAX_POS_ERR]:
        err[:3] *= params[P_MAX_POS_ERR] / n_p
        flags[F_CLIPPED_TARGET] = True
    n_r = np.sqrt(err[3] ** 2 + err[4] ** 2 + err[5] ** 2)
    if n_r > params[P_MAX_ROT_ERR]:
        err[3:] *= params[P_MAX_ROT_ERR] / n_r
        flags[F_CLIPPED_TARGET] = True

    Lambda = _spd_inverse(_mm(J, Minv_JT) + 1e-6 * np.eye(6))
    k_lin = np.array([params[P_K_TRANS], params[P_K_TRANS], params[P_K_AXIAL]])
    k_lin_damp = k_lin.copy()
    if in_contact:
        k_lin_damp[2] += params[P_K_CONTACT]
    k_rot = params[P_K_ROT]
    zeta2 = 2.0 * params[P_ZETA]
    # Stiffness and damping set along the probe axes u_i (columns of R), in the base
    # frame; damping from the effective inertia along u_i: diag(Rᵀ Λ R).
    K_w = np.zeros((6, 6))
    D_w = np.zeros((6, 6))
    for i in range(3):
        m_lin = 0.0
        m_rot = 0.0
        for a in range(3):
            for b in range(3):
                m_lin += R[a, i] * Lambda[a, b] * R[b, i]
                m_rot += R[a, i] * Lambda[3 + a, 3 + b] * R[b, i]
        d_lin = zeta2 * np.sqrt(k_lin_damp[i] * max(m_lin, 1e-6))
        d_rot = zeta2 * np.sqrt(k_rot * max(m_rot, 1e-8))
        for a in range(3):
            for b in range(3):
                uu = R[a, i] * R[b, i]
                K_w[a, b] += k_lin[i] * uu
                D_w[a, b] += d_lin * uu
                D_w[3 + a, 3 + b] += d_rot * uu
        K_w[3 + i, 3 + i] = k_rot
    wrench = _mv(K_w, err) + _mv(D_w, v_d - _mv(J, qd))
    for a in range(3):
        wrench[a] += f_axial * R[a, 2]
    JT = np.ascontiguousarray(J.T)
    tau[:] = _mv(JT, wrench) + bias

    # Null space: N = I − Jᵀ (Λ J M⁻¹) (dynamically consistent).
    N = np.eye(7) - _mm(JT, _mm(Lambda, np.ascontiguousarray(Minv_JT.T)))
    k_null = params[P_K_NULL]
    d_null = params[P_D_NULL]
    tau += _mv(N, k_null * (q_null - q) - d_null * qd)
    K_q[:, :] = _mm(JT, _mm(K_w, J)) + k_null * N
    D_q[:, :] = _mm(JT, _mm(D_w, J)) + d_null * N

    k_lim = params[P_K_LIM]
    margin = params[P_LIM_MARGIN]
    for j in range(7):
        # Joint limits: a spring pushing back inside the margin.
        lo = q[j] - (q_low[j] + margin)
        hi = (q_high[j] - margin) - q[j]
        if lo < 0.0 or hi < 0.0:
            flags[F_NEAR_LIMIT] = True
            d_lim = 2.0 * np.sqrt(k_lim * M_diag[j])
            tau[j] += k_lim * (max(-lo, 0.0) - max(-hi, 0.0)) - d_lim * qd[j]
            K_q[j, j] += k_lim
            D_q[j, j] += d_lim
        # Rated speed: brake the excess above a fraction of it.
        v_max = params[P_VEL_FRACTION] * v_limit[j]
        excess = qd[j] - min(max(qd[j], -v_max), v_max)
        if excess != 0.0:
            flags[F_TOO_FAST] = True
            brake = M_diag[j] / params[P_BRAKE_TIME]
            tau[j] -= brake * excess
            D_q[j, j] += brake
    hold_c[:] = tau + _mv(K_q, q) + _mv(D_q, qd)
    for j in range(7):
        tau_clipped[j] = min(max(tau[j], torque_low[j]), torque_high[j])
        if tau_clipped[j] != tau[j]:
            flags[F_CLIPPED_TORQUE] = True


@njit(cache=True)
def hold_torque(
    c: np.ndarray, K_q: np.ndarray, D_q: np.ndarray, qpos: np.ndarray, qvel: np.ndarray,
    ctrl: np.ndarray, q0: int, v0: int, a0: int,
) -> None:
    """ctrl[a0:a0+7] = c − K_q q − D_q q̇ (the law's first-order hold between updates)."""
    for i in range(7):
        s = c[i]
        for j in range(7):
            s -= K_q[i, j] * qpos[q0 + j] + D_q[i, j] * qvel[v0 + j]
        ctrl[a0 + i] = s


@njit(cache=True)
def wrench_kernel(
    M_full: np.ndarray, d0: int, qd: np.ndarray, qd_prev: np.ndarray, dt: float, qfrc_bias: np.ndarray,
    dof_damping: np.ndarray, sensordata: np.ndarray, sensor_adr: np.ndarray, tau_ext_prev: np.ndarray,
    alpha: float, jac_full: np.ndarray, R: np.ndarray, tau_ext: np.ndarray, wrench_probe: np.ndarray,
) -> None:
    """τ_ext = M q̈ + b + D_j q̇ − τ_meas (low-passed), then F = (J Jᵀ)⁻¹ J τ_ext in {p}."""
    J = np.ascontiguousarray(jac_full[:, d0:d0 + 7])
    bias = np.empty(7)
    damping = np.empty(7)
    tau_meas = np.empty(7)
    for i in range(7):
        bias[i] = qfrc_bias[d0 + i]
        damping[i] = dof_damping[d0 + i]
        tau_meas[i] = sensordata[sensor_adr[i]]
    for i in range(7):
        s = bias[i] + damping[i] * qd_prev[i] - tau_meas[i]
        for j in range(7):
            s += M_full[d0 + i, d0 + j] * (qd[j] - qd_prev[j]) / dt
        tau_ext[i] = tau_ext_prev[i] + alpha * (s - tau_ext_prev[i])
    F = _mv(_spd_inverse(_mm(J, np.ascontiguousarray(J.T))), _mv(J, tau_ext))
    for a in range(3):
        f = 0.0
        t = 0.0
        for b in range(3):
            f += R[b, a] * F[b]
            t += R[b, a] * F[3 + b]
        wrench_probe[a] = f
        wrench_probe[3 + a] = t
