"""Compiled kernels of the controller (kernels_jit says how they are compiled): the hybrid task-space law (spec §7)
with the layout of its packed constants (``L_*``) and per-step coefficients (``S_*``), the square reference, and the
computed torque with its linear solve (spec §8). Callers: control_laws.py, law_potentials.py, trajectory.py,
controller.py."""

from __future__ import annotations

import math

import numpy as np

from vslam_control.method.kernels_arm import friction
from vslam_control.method.kernels_jit import njit
from vslam_control.method.kernels_lie import ad_apply, adjoint_inverse_apply

# --------------------------------------------------------------------------- the task-space law (spec §7)
# Constants of Φ(X_θX_e) (law_potentials._RotatedPhi), packed into one float array: the 12×9 map from vec(R_e) to the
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
