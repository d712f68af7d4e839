"""The compiled numeric kernels of the per-step path (issue 16): plain Python functions that numba compiles.

Every kernel here is written in scalar loops over numpy arrays and ``math`` functions only (no numpy calls inside,
no BLAS: numba has none without SciPy), so the source is its own reference implementation: with
``NUMBA_DISABLE_JIT=1`` :func:`njit` returns each function unchanged and the very same lines run as Python, with the
same IEEE operations in the same order (no ``fastmath``: no reassociation and no fused multiply-adds), and the same
libm calls (``math.tanh``, ``math.sin``, ...) as the compiled code makes. Both paths give the same bits
(``test_kernels.py``). There is no second copy of any formula: the callers (robot.py, world/plant.py, controller.py,
control_laws.py, trajectory.py, observer.py, estimator.py, lie.py, sensors.py) call these functions and keep only
the Pinocchio calls and the bookkeeping in Python.

Compiled code is cached on disk (``cache=True``): in ``$NUMBA_CACHE_DIR`` if it is set; else next to this file in
``__pycache__`` when the package directory is writable; else (a read-only install) in numba's per-user cache
directory (``$XDG_CACHE_HOME/numba``, by default ``~/.cache/numba``); with no writable location at all, in memory
(see :func:`njit`, and the README, Performance). A process compiles or loads a kernel the first time it calls it
(lazily), so a node pays only for the kernels it uses; ``simulation.compile_kernels`` calls every per-step kernel.

Conventions: twists are [ω; v] (spec §1); Pinocchio's [v; ω] is converted only by :func:`swap_twist`. Outputs are
written into arrays the caller passes (returning a new array from compiled code costs more than the arithmetic).
"""

from __future__ import annotations

import math

import numba
import numpy as np

_OPTIONS = {'fastmath': False, 'error_model': 'numpy', 'boundscheck': True, 'nogil': True}


def njit(fn):
    """The one decorator of the package's compiled code: ``numba.njit(cache=True, fastmath=False,
    error_model='numpy', boundscheck=True, nogil=True)``. IEEE semantics (fastmath off: no reassociation, no fused
    multiply-add); numpy's division semantics (x / 0 gives inf or nan, as the numpy code it replaced did, instead of
    raising); an index out of range raises IndexError, as the same source does as Python, instead of reading or
    writing past an array (measured: no cost beyond the noise, the kernels' time is their dispatch).

    Cached on disk; where numba finds no writable cache location at all (numba raises at decoration: neither
    $NUMBA_CACHE_DIR, nor the package's __pycache__, nor the user cache directory), the kernel compiles in memory
    in every process instead of failing the import. With NUMBA_DISABLE_JIT=1 numba returns ``fn`` unchanged.
    """
    try:
        return numba.njit(cache=True, **_OPTIONS)(fn)
    except RuntimeError:            # "cannot cache function ...: no locator available for file ..."
        return numba.njit(cache=False, **_OPTIONS)(fn)


# --------------------------------------------------------------------------- twist ordering (spec §1)
@njit
def swap_twist(x, out):
    """out = S x, S = [[0, I₃], [I₃, 0]]: Pinocchio's [v; ω] ↔ the package's [ω; v] (an involution). ``x`` is a
    6-vector or a 6×n Jacobian (rows swapped); ``out`` has its shape."""
    out[0:3] = x[3:6]
    out[3:6] = x[0:3]


# --------------------------------------------------------------------------- SO(3), SE(3) (spec §1, §2)
@njit
def so3_coefficients(wx, wy, wz):
    """(sinθ/θ, (1−cosθ)/θ², (θ−sinθ)/θ³) for θ = ‖ω‖: Exp ω = I + a ω̂ + b ω̂², J_l(ω) = I + b ω̂ + c ω̂² (spec §2).

    Below θ = 0.1 by their Taylor series to θ¹⁰ (the omitted terms are < 1e-21), where the closed forms cancel;
    above it 1 − cos θ is formed as 2 sin²(θ/2), which does not cancel, and (θ − sin θ)/θ³ loses at most 6ε/θ²
    relative on a term of size θ²/6.
    """
    t2 = wx * wx + wy * wy + wz * wz
    if t2 < 1e-2:
        a = 1.0 - t2 / 6.0 * (1.0 - t2 / 20.0 * (1.0 - t2 / 42.0 * (1.0 - t2 / 72.0 * (1.0 - t2 / 110.0))))
        b = 0.5 - t2 / 24.0 * (1.0 - t2 / 30.0 * (1.0 - t2 / 56.0 * (1.0 - t2 / 90.0 * (1.0 - t2 / 132.0))))
        c = (1.0 - t2 / 20.0 * (1.0 - t2 / 42.0 * (1.0 - t2 / 72.0 * (1.0 - t2 / 110.0 * (1.0 - t2 / 156.0))))) / 6.0
        return a, b, c
    t = math.sqrt(t2)
    s = math.sin(t)
    h = math.sin(0.5 * t)
    return s / t, 2.0 * h * h / t2, (t - s) / (t2 * t)


@njit
def so3_poly(wx, wy, wz, a, b, out):
    """out = I + a ω̂ + b ω̂² (ω̂² = ωωᵀ − θ²I): Exp ω with (a, b) of :func:`so3_coefficients`, J_l(ω) with (b, c)."""
    xx, yy, zz = wx * wx, wy * wy, wz * wz
    xy, xz, yz = wx * wy, wx * wz, wy * wz
    out[0, 0] = 1.0 - b * (yy + zz)
    out[0, 1] = b * xy - a * wz
    out[0, 2] = b * xz + a * wy
    out[1, 0] = b * xy + a * wz
    out[1, 1] = 1.0 - b * (xx + zz)
    out[1, 2] = b * yz - a * wx
    out[2, 0] = b * xz - a * wy
    out[2, 1] = b * yz + a * wx
    out[2, 2] = 1.0 - b * (xx + yy)


@njit
def so3_exp(w, out):
    """out = Exp ω = I + (sinθ/θ) ω̂ + ((1−cosθ)/θ²) ω̂² (spec §1: Rot(θ, u) with θu = ω)."""
    a, b, _ = so3_coefficients(w[0], w[1], w[2])
    so3_poly(w[0], w[1], w[2], a, b, out)


@njit
def so3_left_jacobian(w, out):
    """out = J_l(ω) = I + (1−cosθ)/θ² ω̂ + (θ−sinθ)/θ³ ω̂² (spec §2)."""
    _, b, c = so3_coefficients(w[0], w[1], w[2])
    so3_poly(w[0], w[1], w[2], b, c, out)


@njit
def se3_exp(z, r_out, p_out):
    """exp of the body twist z = [ω; v]: r_out = Exp ω, p_out = J_l(ω) v (spec §2, SLAM_n(3) with n = 0)."""
    wx, wy, wz = z[0], z[1], z[2]
    a, b, c = so3_coefficients(wx, wy, wz)
    so3_poly(wx, wy, wz, a, b, r_out)
    jl = np.empty((3, 3))
    so3_poly(wx, wy, wz, b, c, jl)
    for i in range(3):
        p_out[i] = jl[i, 0] * z[3] + jl[i, 1] * z[4] + jl[i, 2] * z[5]


# --------------------------------------------------------------------------- small dense products
@njit
def matmul_into(a, b, out):
    """out = a @ b for 2-D arrays, each entry summed in index order (the kernels' one matrix product)."""
    n, m = a.shape
    k = b.shape[1]
    for i in range(n):
        for j in range(k):
            acc = 0.0
            for l in range(m):
                acc += a[i, l] * b[l, j]
            out[i, j] = acc


@njit
def matvec_into(a, x, out):
    """out = a @ x, summed in index order."""
    n, m = a.shape
    for i in range(n):
        acc = 0.0
        for l in range(m):
            acc += a[i, l] * x[l]
        out[i] = acc


# --------------------------------------------------------------------------- friction (spec §8, the F term)
@njit
def friction(viscous, coulomb, velocity_scale, v):
    """F(q̇) of one joint: viscous·q̇ + coulomb·tanh(q̇ / velocity_scale) (Coulomb smoothed so that the plant stays
    Lipschitz; robot.Friction)."""
    return viscous * v + coulomb * math.tanh(v / velocity_scale)


@njit
def friction_torque(viscous, coulomb, velocity_scale, dq, out):
    """out = F(q̇), elementwise."""
    for i in range(dq.shape[0]):
        out[i] = friction(viscous[i], coulomb[i], velocity_scale, dq[i])


# --------------------------------------------------------------------------- the plant: RK4 around Pinocchio's ABA
# Rows of the plant's work array (simulation.ArmSimulator): the state and every RK4 stage live in one (PLANT_ROWS, nv)
# array, so a kernel call passes one array; the rows given to pin.aba are views of it made once.
P_Q, P_DQ, P_TAU, P_QS, P_TAUS, P_DQ2, P_DQ3, P_DQ4, P_A1, P_A2, P_A3 = range(11)
P_VISC, P_COUL, P_TAU_MAX, P_V_MAX, P_Q_LO, P_Q_HI = range(11, 17)
PLANT_ROWS = 17


@njit
def _plant_net_torque(w, dq_row, velocity_scale):
    """Row P_TAUS = τ − F(q̇) at the stage velocity (row ``dq_row``): the right-hand side's torque, paper eq. (13)."""
    for i in range(w.shape[1]):
        v = w[dq_row, i]
        w[P_TAUS, i] = w[P_TAU, i] - friction(w[P_VISC, i], w[P_COUL, i], velocity_scale, v)


@njit
def plant_begin(w, q, dq, tau, limit_scale, velocity_scale):
    """Load the state, make the commanded τ the delivered one, and set up RK4's first stage.

    A non-finite command entry becomes 0 (it never reaches the arm); the torque saturates at limit_scale × the URDF
    effort limit. Returns 1 if it saturated, else 0.
    """
    n = w.shape[1]
    clamped = 0
    for i in range(n):
        w[P_Q, i] = q[i]
        w[P_DQ, i] = dq[i]
        t = tau[i]
        if not math.isfinite(t):
            t = 0.0
        w[P_TAU, i] = t
    for i in range(n):
        lim = w[P_TAU_MAX, i] * limit_scale
        if abs(w[P_TAU, i]) > lim:
            clamped = 1
    if clamped:
        for i in range(n):
            lim = w[P_TAU_MAX, i] * limit_scale
            w[P_TAU, i] = min(max(w[P_TAU, i], -lim), lim)
    _plant_net_torque(w, P_DQ, velocity_scale)
    return clamped


@njit
def plant_stage(w, acc, stage, h, velocity_scale):
    """Classical RK4 on (q, q̇) under a zero-order-hold τ: store the stage's q̈ = ``acc`` (from pin.aba) and form the
    next stage's point (q at row P_QS, q̇ at row P_DQ2/3/4, net torque at P_TAUS). Stages 1, 2, 3:
    q̇₂ = q̇ + h/2·a₁ at q + h/2·q̇;  q̇₃ = q̇ + h/2·a₂ at q + h/2·q̇₂;  q̇₄ = q̇ + h·a₃ at q + h·q̇₃."""
    h2 = 0.5 * h
    if stage == 1:
        a_row, dq_row, step, dq_prev = P_A1, P_DQ2, h2, P_DQ
    elif stage == 2:
        a_row, dq_row, step, dq_prev = P_A2, P_DQ3, h2, P_DQ2
    else:
        a_row, dq_row, step, dq_prev = P_A3, P_DQ4, h, P_DQ3
    for i in range(w.shape[1]):
        a = acc[i]
        w[a_row, i] = a
        w[dq_row, i] = w[P_DQ, i] + step * a
        w[P_QS, i] = w[P_Q, i] + step * w[dq_prev, i]
    _plant_net_torque(w, dq_row, velocity_scale)


@njit
def plant_finish(w, a4, h, q_out, dq_out):
    """q⁺ = q + h/6 (q̇ + q̇₄ + 2(q̇₂ + q̇₃)), q̇⁺ = q̇ + h/6 (a₁ + a₄ + 2(a₂ + a₃)), then the URDF limits as hard stops:
    the velocity saturates; a joint past an end stop is put at the stop with zero velocity.
    Returns 1 (a velocity saturated) + 2 (a joint hit an end stop)."""
    n = w.shape[1]
    h6 = h / 6.0
    flags = 0
    for i in range(n):
        q_out[i] = w[P_Q, i] + h6 * (w[P_DQ, i] + w[P_DQ4, i] + 2.0 * (w[P_DQ2, i] + w[P_DQ3, i]))
        dq_out[i] = w[P_DQ, i] + h6 * (w[P_A1, i] + a4[i] + 2.0 * (w[P_A2, i] + w[P_A3, i]))
    for i in range(n):
        if abs(dq_out[i]) > w[P_V_MAX, i]:
            flags |= 1
    if flags & 1:
        for i in range(n):
            v = w[P_V_MAX, i]
            dq_out[i] = min(max(dq_out[i], -v), v)
    for i in range(n):
        if q_out[i] < w[P_Q_LO, i] or q_out[i] > w[P_Q_HI, i]:
            flags |= 2
    if flags & 2:
        for i in range(n):
            lo, hi = w[P_Q_LO, i], w[P_Q_HI, i]
            if q_out[i] < lo or q_out[i] > hi:
                q_out[i] = min(max(q_out[i], lo), hi)
                dq_out[i] = 0.0
    return flags


# --------------------------------------------------------------------------- camera kinematics (spec §8)
@njit
def camera_kinematics(jac, acc_pin, dq, jdot_dq, z):
    """From Pinocchio's LOCAL frame Jacobian (``jac``, turned into J = S J_LOCAL in place) and spatial acceleration at
    q̈ = 0 ([v; ω]): J̇q̇ = S a, and the body twist z = J q̇ ([ω; v], spec §1, §8)."""
    for c in range(jac.shape[1]):
        for i in range(3):
            jac[i, c], jac[3 + i, c] = jac[3 + i, c], jac[i, c]
    swap_twist(acc_pin, jdot_dq)
    matvec_into(jac, dq, z)


@njit
def cross3_into(a, b, out):
    """out = a × b."""
    out[0] = a[1] * b[2] - a[2] * b[1]
    out[1] = a[2] * b[0] - a[0] * b[2]
    out[2] = a[0] * b[1] - a[1] * b[0]


@njit
def ad_apply(z, y, out):
    """out = ad_z y = [ω×ω_y; v×ω_y + ω×v_y] (spec §1, the twist bracket), without forming the 6×6 matrix."""
    w0, w1, w2, v0, v1, v2 = z[0], z[1], z[2], z[3], z[4], z[5]
    a0, a1, a2, b0, b1, b2 = y[0], y[1], y[2], y[3], y[4], y[5]
    out[0] = w1 * a2 - w2 * a1
    out[1] = w2 * a0 - w0 * a2
    out[2] = w0 * a1 - w1 * a0
    out[3] = v1 * a2 - v2 * a1 + w1 * b2 - w2 * b1
    out[4] = v2 * a0 - v0 * a2 + w2 * b0 - w0 * b2
    out[5] = v0 * a1 - v1 * a0 + w0 * b1 - w1 * b0


@njit
def adjoint_inverse_apply(r, p, z, out):
    """out = Ad_{X⁻¹} z = [Rᵀω; Rᵀ(v − p×ω)] for X = (R, p) (spec §1)."""
    w0, w1, w2 = z[0], z[1], z[2]
    u0 = z[3] - (p[1] * w2 - p[2] * w1)
    u1 = z[4] - (p[2] * w0 - p[0] * w2)
    u2 = z[5] - (p[0] * w1 - p[1] * w0)
    for i in range(3):
        out[i] = r[0, i] * w0 + r[1, i] * w1 + r[2, i] * w2
        out[3 + i] = r[0, i] * u0 + r[1, i] * u1 + r[2, i] * u2


# --------------------------------------------------------------------------- the task-space law (spec §7)
# Constants of Φ(X_θX_e) (control_laws._RotatedPhi), packed into one float array: the 12×9 map from vec(R_e) to the
# coefficients, W = [u, g, ûg, û²g] (3×4), g, g₄, tr G₁, coupled (1.0 when g ≠ 0), û and û², all row-major.
L_LIN, L_W, L_G, L_G4, L_TRG1, L_COUPLED, L_UH, L_UH2 = 0, 108, 120, 123, 124, 125, 126, 135
L_PHI = 144
# ...followed, for a TaskSpaceLaw, by the law's own constants and its N modes (gains k_h, or angles with their sines,
# cosines and ½γθ² penalties).
L_KD, L_FF, L_DELTA, L_GAMMA, L_KTHETA, L_VARIANT, L_PRINTED, L_NMODES, L_MODES = (
    L_PHI, L_PHI + 6, L_PHI + 7, L_PHI + 8, L_PHI + 9, L_PHI + 10, L_PHI + 11, L_PHI + 12, L_PHI + 13)
VARIANT_CODES = {'warped': 0, 'smooth': 1, 'auxiliary': 2, 'paper': 3}
# The θ-independent coefficients of one X_e (_RotatedPhi.load): ψ_R(R_e), ψ_R(ûR_e), ψ_R(û²R_e) (3 each),
# tr(G₁R_e), tr(G₁ûR_e), tr(G₁û²R_e), q = R_eᵀp_e, R_eᵀu, R_eᵀ[g, ûg, û²g] (3×3), d₀, d₁, d₂, ½g₄‖p_e‖².
S_B, S_C, S_Q, S_RTU, S_RTG, S_D, S_PP = 0, 9, 12, 15, 18, 27, 30
LOADED_SIZE = 31


@njit
def law_load(c, r, p, st):
    """st = every θ-independent coefficient of Φ(X_θX_e), ψ(X_θX_e) for X_e = (r, p) (spec §7.3 by Rodrigues:
    Rot(θ,u) = I + sû + (1−c)û², so each term is affine in (sin θ, cos θ) and linear in vec(R_e))."""
    for i in range(12):
        acc = 0.0
        for k in range(9):
            acc += c[L_LIN + 9 * i + k] * r[k // 3, k % 3]
        st[i] = acc
    for i in range(3):
        st[S_Q + i] = r[0, i] * p[0] + r[1, i] * p[1] + r[2, i] * p[2]       # R_Zᵀp_Z = R_eᵀp_e for every θ
        for j in range(4):
            v = r[0, i] * c[L_W + j] + r[1, i] * c[L_W + 4 + j] + r[2, i] * c[L_W + 8 + j]
            if j == 0:
                st[S_RTU + i] = v
            else:
                st[S_RTG + 3 * i + j - 1] = v
    if c[L_COUPLED] != 0.0:
        # pᵀ_T(I−R_T)g = d₀ − s d₁ + (1−c) d₂ with d₀ = p·g − p·(R_e g), d₁ = p·ûg, d₂ = p·û²g
        pg = np.empty(3)
        for j in range(3):
            pg[j] = p[0] * c[L_W + 1 + j] + p[1] * c[L_W + 5 + j] + p[2] * c[L_W + 9 + j]
        qg = st[S_Q] * c[L_G] + st[S_Q + 1] * c[L_G + 1] + st[S_Q + 2] * c[L_G + 2]
        st[S_D] = pg[0] - qg
        st[S_D + 1] = pg[1]
        st[S_D + 2] = pg[2]
    else:
        st[S_D] = st[S_D + 1] = st[S_D + 2] = 0.0
    st[S_PP] = 0.5 * c[L_G4] * (p[0] * p[0] + p[1] * p[1] + p[2] * p[2])


@njit
def law_value(c, st, s, co):
    """Φ(X_θX_e) for (s, co) = (sin θ, cos θ) (spec §7.3: tr(G₁(I−R)) − pᵀ(I−R)g + ½g₄‖p‖², expanded by Rodrigues)."""
    omc = 1.0 - co
    out = c[L_TRG1] - st[S_C] - s * st[S_C + 1] - omc * st[S_C + 2] + st[S_PP]
    if c[L_COUPLED] != 0.0:
        out = out - (st[S_D] - s * st[S_D + 1] + omc * st[S_D + 2])
    return out


@njit
def law_phi_r(c, st):
    """Φ_R(R_e) = tr(G₁(I − R_e)) (spec §7.3), from the loaded coefficients."""
    return c[L_TRG1] - st[S_C]


@njit
def law_values(c, st, s, co, out):
    """out[i] = Φ(X_θᵢX_e) for arrays of sines and cosines (the jump candidates)."""
    for i in range(s.shape[0]):
        out[i] = law_value(c, st, s[i], co[i])


@njit
def law_psi(c, st, s, co, out):
    """ψ(X_θX_e) (spec §7.3, general G: [ψ_R(R_T) + g×q; g − R_Tᵀg + g₄q], q = R_eᵀp_e; §7.4 ∇_{z_e}U = ψ(Z))."""
    omc = 1.0 - co
    g4 = c[L_G4]
    for i in range(3):
        out[i] = st[S_B + i] + s * st[S_B + 3 + i] + omc * st[S_B + 6 + i]     # ψ_R(R_T)
        out[3 + i] = g4 * st[S_Q + i]
    if c[L_COUPLED] != 0.0:
        g0, g1, g2 = c[L_G], c[L_G + 1], c[L_G + 2]
        q0, q1, q2 = st[S_Q], st[S_Q + 1], st[S_Q + 2]
        out[0] += g1 * q2 - g2 * q1
        out[1] += g2 * q0 - g0 * q2
        out[2] += g0 * q1 - g1 * q0
        for i in range(3):      # R_Tᵀg = R_eᵀ(g − s ûg + (1−c) û²g)
            rtg = st[S_RTG + 3 * i] * 1.0 + st[S_RTG + 3 * i + 1] * -s + st[S_RTG + 3 * i + 2] * omc
            out[3 + i] += c[L_G + i] - rtg


@njit
def law_u_body(st, out):
    """w = Ad_{X_e⁻¹}[u; 0] = [R_eᵀu; (R_eᵀu)×q] (spec §7.4)."""
    u0, u1, u2 = st[S_RTU], st[S_RTU + 1], st[S_RTU + 2]
    q0, q1, q2 = st[S_Q], st[S_Q + 1], st[S_Q + 2]
    out[0], out[1], out[2] = u0, u1, u2
    out[3] = u1 * q2 - u2 * q1
    out[4] = u2 * q0 - u0 * q2
    out[5] = u0 * q1 - u1 * q0


@njit
def _dot6(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2] + a[3] * b[3] + a[4] * b[4] + a[5] * b[5]


@njit
def law_warped_gradient(c, st, k_h, th, out):
    """∇U_h(X_e) = ψ(T) + k_h (ψ(T)·Ad_{X_e⁻¹}[u;0]) [ψ_R(R_e); 0] (spec §7.3, general G), θ_h = ``th``:
    T⁻¹Ṫ = z_e + θ̇_h Ad_{X_e⁻¹}[u;0] and θ̇_h = k_h ψ_R(R_e)·ω_e. For block-diagonal G this is the printed
    [ψ_R(R_T) + k_h(ψ_R(R_T)·R_Tᵀu)ψ_R(R_e); g₄R_eᵀp_e] (the v-part of Ad_{X_e⁻¹}[u;0] ⊥ R_eᵀp_e)."""
    law_psi(c, st, math.sin(th), math.cos(th), out)
    w = np.empty(6)
    law_u_body(st, w)
    coef = k_h * _dot6(out, w)
    for i in range(3):
        out[i] += coef * st[S_B + i]        # S_B: ψ_R(R_e)


@njit
def law_step(c, st, r, p, z, r_d, p_d, z_d, zd_dot, dt, mode, theta, a_cmd, r_e, p_e, z_e):
    """One step of the hybrid law (spec §7.5): errors, jump test first, then a_cmd; the auxiliary θ flows over dt.

    a_cmd = Ad_{X_e⁻¹}ż_d + ad_{z_r}z_e − ∇U_h(X_e) − K_d z_e (spec §7.2; without feedforward the first two terms are
    dropped). Writes a_cmd, X_e = (r_e, p_e) and z_e; returns (U after the jump test, mode, jumped, θ used, θ next).
    """
    # spec §7.1: X_e = X_d⁻¹X, z_r = Ad_{X_e⁻¹}z_d, z_e = z − z_r
    d0, d1, d2 = p[0] - p_d[0], p[1] - p_d[1], p[2] - p_d[2]
    for i in range(3):
        for j in range(3):
            r_e[i, j] = r_d[0, i] * r[0, j] + r_d[1, i] * r[1, j] + r_d[2, i] * r[2, j]
        p_e[i] = r_d[0, i] * d0 + r_d[1, i] * d1 + r_d[2, i] * d2
    z_r = np.empty(6)
    adjoint_inverse_apply(r_e, p_e, z_d, z_r)
    for i in range(6):
        z_e[i] = z[i] - z_r[i]
    law_load(c, r_e, p_e, st)
    variant = int(c[L_VARIANT])
    n_modes = int(c[L_NMODES])
    modes = c[L_MODES:L_MODES + n_modes]
    jumped = False
    grad = np.empty(6)
    theta_next = theta
    if variant == 0:                                    # warped, spec §7.3
        phi_r = law_phi_r(c, st)                        # Φ_R(R_e) = tr(G₁(I − R_e))
        th = modes[mode] * phi_r                         # θ_h = k_h Φ_R(R_e)
        pot = law_value(c, st, math.sin(th), math.cos(th))    # U_h = Φ(T)
        best_u, best = pot, mode
        for i in range(n_modes):
            if i != mode:
                th_i = modes[i] * phi_r
                u_i = law_value(c, st, math.sin(th_i), math.cos(th_i))
                if u_i < best_u:
                    best_u, best = u_i, i
        if pot - best_u >= c[L_DELTA]:                   # jump set: U_h − min U_h' ≥ δ → h⁺ = argmin
            mode, jumped, pot = best, True, best_u
            th = modes[mode] * phi_r
        law_warped_gradient(c, st, modes[mode], th, grad)
    elif variant == 1:                                  # smooth: Φ(X_e), ψ(X_e)
        th = 0.0
        pot = law_value(c, st, 0.0, 1.0)
        law_psi(c, st, 0.0, 1.0, grad)
    else:
        sins = c[L_MODES + n_modes:L_MODES + 2 * n_modes]
        coss = c[L_MODES + 2 * n_modes:L_MODES + 3 * n_modes]
        pens = c[L_MODES + 3 * n_modes:L_MODES + 4 * n_modes]
        u_all = np.empty(n_modes)
        best = 0
        for i in range(n_modes):
            u_all[i] = law_value(c, st, sins[i], coss[i]) + pens[i]
            if u_all[i] < u_all[best]:
                best = i
        if variant == 2:                                # auxiliary, spec §7.4
            gamma = c[L_GAMMA]
            th = theta
            pot = law_value(c, st, math.sin(th), math.cos(th)) + 0.5 * gamma * th * th
            if pot - u_all[best] >= c[L_DELTA]:          # θ⁺ = argmin_{θ'∈Θ} U(X_e, θ')
                th, jumped, pot = modes[best], True, u_all[best]
                mode = best
            law_psi(c, st, math.sin(th), math.cos(th), grad)    # ∇_{z_e}U = ψ(Z), no Ad factor (C6)
            w = np.empty(6)
            law_u_body(st, w)
            dtheta = _dot6(grad, w) + gamma * th         # ∂_θU = ψ(Z)·Ad_{Z⁻¹}[u;0] + γθ
            theta_next = th - dt * c[L_KTHETA] * dtheta  # θ̇ = −k_θ∂_θU, explicit Euler
        else:                                           # paper, eqs. (21)-(24) on a finite grid, ḣ = 0, γ = 0
            if u_all[mode] - u_all[best] >= c[L_DELTA]:
                mode, jumped = best, True
            th = modes[mode]
            theta_next = th
            pot = u_all[mode]
            s, co = sins[mode], coss[mode]
            law_psi(c, st, s, co, grad)                  # exact ψ(X_hX_e) (C6)
            if c[L_PRINTED] != 0.0:
                # the printed AD_{X_h}^{-T} = blockdiag(R_h, R_h) of eq. (22), R_h = I + s û + (1 − c) û²
                omc = 1.0 - co
                r_h = np.empty((3, 3))
                for i in range(3):
                    for j in range(3):
                        r_h[i, j] = (1.0 if i == j else 0.0) + s * c[L_UH + 3 * i + j] + omc * c[L_UH2 + 3 * i + j]
                g = grad.copy()
                for i in range(3):
                    grad[i] = r_h[i, 0] * g[0] + r_h[i, 1] * g[1] + r_h[i, 2] * g[2]
                    grad[3 + i] = r_h[i, 0] * g[3] + r_h[i, 1] * g[4] + r_h[i, 2] * g[5]
    # spec §7.2: a_cmd = Ad_{X_e⁻¹}ż_d + ad_{z_r}z_e − ∇U_h(X_e) − K_d z_e
    for i in range(6):
        a_cmd[i] = -grad[i] - c[L_KD + i] * z_e[i]
    if c[L_FF] != 0.0:
        zd_dot_r = np.empty(6)
        adjoint_inverse_apply(r_e, p_e, zd_dot, zd_dot_r)
        bracket = np.empty(6)
        ad_apply(z_r, z_e, bracket)
        for i in range(6):
            a_cmd[i] += zd_dot_r[i] + bracket[i]
    return pot, mode, jumped, th, theta_next


# --------------------------------------------------------------------------- the reference (trajectory.py)
@njit
def square_reference(geom, tau, side, side_duration, p, z, z_dot):
    """The square's pose and body twist on side k = min(⌊τ⌋, 3), τ = (t − t_start)/side_duration in (0, 4): the quintic
    time law σ(x) = 10x³ − 15x⁴ + 6x⁵ and its derivatives at x = τ − k, constant orientation (ω_d = 0), body linear
    velocity R_dᵀṗ_d and its derivative R_dᵀp̈_d (spec §7.1-§7.2). ``geom``: rows 0-4 the corners, 5-8 the side
    directions d, 9-12 R_dᵀd."""
    k = min(int(tau), 3)
    x = tau - k
    x2 = x * x
    s = x2 * x * (10.0 - 15.0 * x + 6.0 * x2)
    ds = 30.0 * x2 * (1.0 - 2.0 * x + x2)
    dds = 60.0 * x * (1.0 - 3.0 * x + 2.0 * x2)
    vel = side * ds / side_duration
    acc = side * dds / (side_duration * side_duration)
    step = side * s
    for i in range(3):
        p[i] = geom[k, i] + step * geom[5 + k, i]
        z[i] = 0.0
        z_dot[i] = 0.0
        z[3 + i] = vel * geom[9 + k, i]
        z_dot[3 + i] = acc * geom[9 + k, i]


# --------------------------------------------------------------------------- computed torque (spec §8)
@njit
def inverse_solve(a, b, x):
    """x = A⁻¹b with A⁻¹ from an LU factorisation with partial pivoting (controller.damped_pinv_solve's fast path);
    returns ‖A⁻¹‖_F², inf when a pivot is exactly zero (A singular) and nan for a non-finite A."""
    n = a.shape[0]
    lu = a.copy()
    perm = np.arange(n)
    for k in range(n):
        piv, big = k, abs(lu[k, k])
        for i in range(k + 1, n):
            if abs(lu[i, k]) > big:
                piv, big = i, abs(lu[i, k])
        if not big > 0.0:
            return np.inf if big == 0.0 else np.nan
        if piv != k:
            for j in range(n):
                lu[k, j], lu[piv, j] = lu[piv, j], lu[k, j]
            perm[k], perm[piv] = perm[piv], perm[k]
        for i in range(k + 1, n):
            f = lu[i, k] / lu[k, k]
            lu[i, k] = f
            for j in range(k + 1, n):
                lu[i, j] -= f * lu[k, j]
    inv = np.empty((n, n))
    y = np.empty(n)
    for col in range(n):
        for i in range(n):                  # L y = P e_col
            acc = 1.0 if perm[i] == col else 0.0
            for j in range(i):
                acc -= lu[i, j] * y[j]
            y[i] = acc
        for i in range(n - 1, -1, -1):      # U x = y
            acc = y[i]
            for j in range(i + 1, n):
                acc -= lu[i, j] * inv[j, col]
            inv[i, col] = acc / lu[i, i]
    bound = 0.0
    for i in range(n):
        acc = 0.0
        for j in range(n):
            v = inv[i, j]
            bound += v * v
            acc += v * b[j]
        x[i] = acc
    return bound


@njit
def computed_torque(tau_rnea, dq, fc, velocity_scale, out):
    """out = τ_rnea + F̂(q̇) (τ = M q̈* + C q̇ + g + F̂, spec §8); ``fc`` rows: viscous, Coulomb, effort limit.
    Returns True when every |τ_i| ≤ τ_max,i (False for a non-finite τ too: one test for the common case)."""
    ok = True
    for i in range(dq.shape[0]):
        t = tau_rnea[i] + friction(fc[0, i], fc[1, i], velocity_scale, dq[i])
        out[i] = t
        if not abs(t) <= fc[2, i]:
            ok = False
    return ok


# --------------------------------------------------------------------------- the observer (spec §3, §4, §6)
@njit
def observer_propagate(r, p, z, dt, r_out, p_out):
    """X̂ ← X̂ exp(dt V(ω, v, 0)): R̂⁺ = R̂ Exp(dt ω), p̂⁺ = p̂ + R̂ J_l(dt ω)(dt v), the map unchanged (spec §4; exact
    for a body twist held over dt)."""
    w = np.empty(6)
    for i in range(6):
        w[i] = dt * z[i]
    dr = np.empty((3, 3))
    dp = np.empty(3)
    se3_exp(w, dr, dp)
    for i in range(3):
        p_out[i] = p[i] + (r[i, 0] * dp[0] + r[i, 1] * dp[1] + r[i, 2] * dp[2])
    matmul_into(r, dr, r_out)


@njit
def _map_residuals(r, p, eta, cols, y, eps):
    """ε_i = η̂_i − p̂ − R̂y_i of the visible map landmarks (spec §3), as columns of ``eps`` (3×k)."""
    for j in range(cols.shape[0]):
        c = cols[j]
        for i in range(3):
            eps[i, j] = eta[i, c] - p[i] - (r[i, 0] * y[0, j] + r[i, 1] * y[1, j] + r[i, 2] * y[2, j])


@njit
def _sum_squares(x):
    acc = 0.0
    for v in x.flat:
        acc += v * v
    return acc


@njit
def _weighted_residuals(r, p, pts, b, k):
    """Σ_j k_j ‖pts_j − p̂ − R̂b_j‖² over the rows of ``pts`` and ``b`` (anchors: pts = a_j; directions: pass
    p = 0 and pts = d_l)."""
    total = 0.0
    for j in range(pts.shape[0]):
        s = 0.0
        for i in range(3):
            e = pts[j, i] - p[i] - (r[i, 0] * b[j, 0] + r[i, 1] * b[j, 1] + r[i, 2] * b[j, 2])
            s += e * e
        total += k[j] * s
    return total


@njit
def measurement_potential(r, p, eta, cols, y, k_i, a, b_anchor, k_a, d, b_dir, k_d):
    """U = ½ Σ k ‖r − X̂b‖² from the measurements only (spec §3, C3): map landmarks (columns ``cols`` of η̂, seen as
    the columns of y), anchors a_j seen as b_j, directions d_l seen as b_l."""
    eps = np.empty((3, cols.shape[0]))
    _map_residuals(r, p, eta, cols, y, eps)
    zero = np.zeros(3)
    return 0.5 * (k_i * _sum_squares(eps) + _weighted_residuals(r, p, a, b_anchor, k_a)
                  + _weighted_residuals(r, zero, d, b_dir, k_d))


@njit
def rigid_inverse_apply(rj, tj, r, p, r_out, p_out):
    """The pose part of X_j⁻¹X̂ for X_j = (R_j, t_j): R_jᵀR̂ and R_jᵀ(p̂ − t_j) (spec §6)."""
    for i in range(3):
        p_out[i] = rj[0, i] * (p[0] - tj[0]) + rj[1, i] * (p[1] - tj[1]) + rj[2, i] * (p[2] - tj[2])
        for j in range(3):
            r_out[i, j] = rj[0, i] * r[0, j] + rj[1, i] * r[1, j] + rj[2, i] * r[2, j]


@njit
def jump_potentials(r, p, eta, cols, y, k_i, a, b_anchor, k_a, d, b_dir, k_d, cand_r, cand_t, u_out):
    """The potential after each candidate jump X̂⁺ = X_j⁻¹X̂ (spec §6): returns its map part, the same for every
    candidate (map residuals do not change under a rigid motion of the whole estimated scene), and writes the anchor
    and direction part of each candidate into u_out."""
    eps = np.empty((3, cols.shape[0]))
    _map_residuals(r, p, eta, cols, y, eps)
    u_map = 0.5 * k_i * _sum_squares(eps)
    r_j = np.empty((3, 3))
    p_j = np.empty(3)
    zero = np.zeros(3)
    for j in range(cand_r.shape[0]):
        rigid_inverse_apply(cand_r[j], cand_t[j], r, p, r_j, p_j)
        u_out[j] = 0.5 * (_weighted_residuals(r_j, p_j, a, b_anchor, k_a)
                          + _weighted_residuals(r_j, zero, d, b_dir, k_d))
    return u_map


@njit
def paper_jump_potentials(r, p, eta, cols, y, k_i, cand_r, u_out):
    """The paper's candidates X̂⁺ = Ψ(R_q, 0, 0)X̂ (eq. (20)): U_q = ½k_i Σ‖R_q(η̂_i − p̂ − R̂y_i)‖² into u_out, which
    equals U for every q (landmark-only measurements, spec §5.2, C2)."""
    eps = np.empty((3, cols.shape[0]))
    _map_residuals(r, p, eta, cols, y, eps)
    e = np.empty((3, cols.shape[0]))
    for q in range(cand_r.shape[0]):
        matmul_into(cand_r[q], eps, e)
        u_out[q] = 0.5 * k_i * _sum_squares(e)


@njit
def rigid_inverse_apply_map(rj, tj, eta, out):
    """The map part of X_j⁻¹X̂: R_jᵀ(η̂_i − t_j) for every column (spec §6)."""
    for c in range(eta.shape[1]):
        for i in range(3):
            out[i, c] = rj[0, i] * (eta[0, c] - tj[0]) + rj[1, i] * (eta[1, c] - tj[1]) + rj[2, i] * (eta[2, c] - tj[2])


@njit
def observer_flow(r, p, eta, cols, y, k_i, a, b_anchor, k_a, d, b_dir, k_d, h, k_o, n_sub):
    """``n_sub`` exact steps X̂ ← exp(−hΔ) X̂, Δ = −k_o Υ(M), so that X̃⁺ = X̃ exp(hΔ) (spec §4), in place on R̂ (3×3),
    p̂ (3) and η̂ (3×n); the residuals of this frame are re-evaluated after each step (between frames X̃ is constant).

    Anchor and direction sums in closed form, formed once per frame (no per-anchor work in the steps): with
    ε_j = a_j − p̂ − R̂b_j, Σ k_j a_j × ε_j = −s_a × p̂ − 2 vex(skew(R̂B)), B = Σ k_j b_j a_jᵀ + Σ k_l b_l d_lᵀ,
    s_a = Σ k_j a_j, k_sum = Σ k_j, kb = Σ k_j b_j. Map landmarks: ξ_Δ,i = k_o k_i ε_i.
    """
    s_a = np.zeros(3)
    kb = np.zeros(3)
    b_mat = np.zeros((3, 3))
    k_sum = 0.0
    for j in range(a.shape[0]):
        k_sum += k_a[j]
        for i in range(3):
            s_a[i] += k_a[j] * a[j, i]
            kb[i] += k_a[j] * b_anchor[j, i]
            for m in range(3):
                b_mat[i, m] += b_anchor[j, i] * k_a[j] * a[j, m]
    for j in range(d.shape[0]):
        for i in range(3):
            for m in range(3):
                b_mat[i, m] += b_dir[j, i] * k_d[j] * d[j, m]
    k = cols.shape[0]
    eps = np.empty((3, k))
    rb = np.empty((3, 3))
    w_delta = np.empty(3)
    v_delta = np.empty(3)
    w_step = np.empty(3)
    jl = np.empty((3, 3))
    r_c = np.empty((3, 3))
    r_old = np.empty((3, 3))
    p_old = np.empty(3)
    jv = np.empty(3)
    gain_map = k_o * k_i
    for _ in range(n_sub):
        matmul_into(r, b_mat, rb)
        # ω_Δ = ½k_o(s_a × p̂ + 2 vex(skew(R̂B)))   (spec §4)
        w_delta[0] = 0.5 * k_o * ((s_a[1] * p[2] - s_a[2] * p[1]) + 2.0 * (0.5 * (rb[2, 1] - rb[1, 2])))
        w_delta[1] = 0.5 * k_o * ((s_a[2] * p[0] - s_a[0] * p[2]) + 2.0 * (0.5 * (rb[0, 2] - rb[2, 0])))
        w_delta[2] = 0.5 * k_o * ((s_a[0] * p[1] - s_a[1] * p[0]) + 2.0 * (0.5 * (rb[1, 0] - rb[0, 1])))
        for i in range(3):
            # v_Δ = −k_o(s_a − k_sum p̂ − R̂ kb) − k_o k_i Σ_map ε_i
            v_delta[i] = -k_o * (s_a[i] - k_sum * p[i] - (r[i, 0] * kb[0] + r[i, 1] * kb[1] + r[i, 2] * kb[2]))
        if k > 0:
            _map_residuals(r, p, eta, cols, y, eps)
            for i in range(3):
                acc = 0.0
                for j in range(k):
                    acc += eps[i, j]
                v_delta[i] = v_delta[i] - gain_map * acc
        for i in range(3):
            w_step[i] = -h * w_delta[i]
        so3_left_jacobian(w_step, jl)
        so3_exp(w_step, r_c)
        r_old[:, :] = r
        p_old[:] = p
        matmul_into(r_c, r_old, r)                          # R̂⁺ = Exp(−hω_Δ) R̂
        matvec_into(jl, v_delta, jv)
        for i in range(3):                                 # p̂⁺ = Exp(−hω_Δ) p̂ − h J_l v_Δ
            p[i] = (r_c[i, 0] * p_old[0] + r_c[i, 1] * p_old[1] + r_c[i, 2] * p_old[2]) - h * jv[i]
        for c in range(eta.shape[1]):                      # η̂⁺ = Exp(−hω_Δ) η̂ − h J_l ξ_Δ
            e0, e1, e2 = eta[0, c], eta[1, c], eta[2, c]
            for i in range(3):
                eta[i, c] = r_c[i, 0] * e0 + r_c[i, 1] * e1 + r_c[i, 2] * e2
        step = h * k_o * k_i
        for j in range(k):
            c = cols[j]
            for i in range(3):
                eta[i, c] -= step * (jl[i, 0] * eps[0, j] + jl[i, 1] * eps[1, j] + jl[i, 2] * eps[2, j])


# --------------------------------------------------------------------------- sensors (sensors.py, spec §2)
@njit
def landmark_view(positions, r, p, cos_fov, min_range, max_range, use_occ, occ_axis, cos_occ, y, ranges, visible):
    """The camera-frame points y_i = Rᵀ(η_i − p) (rows of y), their ranges, and which are in view: within
    [min_range, max_range], inside the cone y_z ≥ cos(fov/2)·‖y‖ about the optical axis +z, and, with ``use_occ``
    (an occluder is configured), outside the occluder's cone y·axis < cos_occ·‖y‖."""
    for j in range(positions.shape[0]):
        d0, d1, d2 = positions[j, 0] - p[0], positions[j, 1] - p[1], positions[j, 2] - p[2]
        for i in range(3):
            y[j, i] = d0 * r[0, i] + d1 * r[1, i] + d2 * r[2, i]
        rj = math.sqrt(y[j, 0] * y[j, 0] + y[j, 1] * y[j, 1] + y[j, 2] * y[j, 2])
        ranges[j] = rj
        safe = max(rj, 1e-12)
        ok = rj >= min_range and rj <= max_range and y[j, 2] >= cos_fov * safe
        if use_occ and ok:
            ok = (y[j, 0] * occ_axis[0] + y[j, 1] * occ_axis[1] + y[j, 2] * occ_axis[2]) < cos_occ * safe
        visible[j] = ok


@njit
def rotate_by_noise(u, w, angle, out):
    """out_i = Exp(angle · (u_i × w_i)) u_i: each row u_i turned by a small angle about an axis perpendicular to it,
    ``w`` the rows of standard normal draws (bearing and direction noise)."""
    axis = np.empty(3)
    rot = np.empty((3, 3))
    for j in range(u.shape[0]):
        a0 = u[j, 1] * w[j, 2] - u[j, 2] * w[j, 1]
        a1 = u[j, 2] * w[j, 0] - u[j, 0] * w[j, 2]
        a2 = u[j, 0] * w[j, 1] - u[j, 1] * w[j, 0]
        axis[0], axis[1], axis[2] = angle * a0, angle * a1, angle * a2
        so3_exp(axis, rot)
        u0, u1, u2 = u[j, 0], u[j, 1], u[j, 2]
        for i in range(3):
            out[j, i] = rot[i, 0] * u0 + rot[i, 1] * u1 + rot[i, 2] * u2


@njit
def landmark_noise(y, ranges, dr, db, bearing_noise, range_noise, range_noise_rel, out):
    """Range × bearing noise on the visible points (rows of y, their ranges r, draws dr (k,) and db (k,3)): the bearing
    u = y/r is turned by ``bearing_noise`` × a standard normal axis ⊥ u (:func:`rotate_by_noise`, when > 0), the range
    becomes r + (range_noise + range_noise_rel·r)·dr, and out = u·r."""
    k = y.shape[0]
    u = np.empty((k, 3))
    for j in range(k):
        for i in range(3):
            u[j, i] = y[j, i] / ranges[j]
    if bearing_noise > 0:
        turned = np.empty((k, 3))
        rotate_by_noise(u, db, bearing_noise, turned)
        u = turned
    for j in range(k):
        rj = ranges[j] + (range_noise + range_noise_rel * ranges[j]) * dr[j]
        for i in range(3):
            out[j, i] = u[j, i] * rj



# --------------------------------------------------------------------------- frame bookkeeping (estimator.py)
@njit
def lower_bound(sorted_keys, x):
    """The first index i with sorted_keys[i] >= x (len(sorted_keys) if none): a binary search."""
    lo, hi = 0, sorted_keys.shape[0]
    while lo < hi:
        mid = (lo + hi) // 2
        if sorted_keys[mid] < x:
            lo = mid + 1
        else:
            hi = mid
    return lo


@njit
def split_frame(ids, points, anchor_ids, anchor_pos, map_ids, y, frame_anchor_ids, a, b_anchor):
    """Split a frame's (ids, points) into map landmarks (map_ids, y) and anchors (frame_anchor_ids, their calibrated
    positions a, their points b_anchor), keeping the frame's order, by a binary search in the sorted anchor ids.
    The outputs have room for every point; returns (number of map landmarks, number of anchors)."""
    n_map = 0
    n_anc = 0
    m = anchor_ids.shape[0]
    for j in range(ids.shape[0]):
        lid = ids[j]
        lo = lower_bound(anchor_ids, lid)
        if lo < m and anchor_ids[lo] == lid:
            frame_anchor_ids[n_anc] = lid
            for i in range(3):
                a[n_anc, i] = anchor_pos[lo, i]
                b_anchor[n_anc, i] = points[j, i]
            n_anc += 1
        else:
            map_ids[n_map] = lid
            for i in range(3):
                y[n_map, i] = points[j, i]
            n_map += 1
    return n_map, n_anc


@njit
def lookup_columns(keys, order, ids, out):
    """out[j] = the state column of ids[j] (``order[i]`` for the sorted known id ``keys[i]``), or -1 if unknown."""
    n = keys.shape[0]
    for j in range(ids.shape[0]):
        lid = ids[j]
        lo = lower_bound(keys, lid)
        out[j] = order[lo] if lo < n and keys[lo] == lid else -1


@njit
def all_finite(r, p, eta):
    """Whether every entry of R̂, p̂ and η̂ is finite."""
    for v in r.flat:
        if not math.isfinite(v):
            return False
    for v in p.flat:
        if not math.isfinite(v):
            return False
    for v in eta.flat:
        if not math.isfinite(v):
            return False
    return True
