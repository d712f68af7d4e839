"""Compiled kernels of the observer (kernels_jit says how they are compiled): propagation, the measurement potential,
the jump candidates' potentials and the flow (spec §3, §4, §6), and the frame bookkeeping of estimator.py (splitting
a frame into map landmarks and anchors, the state columns of landmark ids). Callers: observer.py, estimator.py."""

from __future__ import annotations

import math

import numpy as np

from vslam_control.method.kernels_jit import njit
from vslam_control.method.kernels_lie import matmul_into, matvec_into, se3_exp, so3_exp, so3_left_jacobian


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
