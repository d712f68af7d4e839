"""Compiled kernels of SO(3) and SE(3) (spec §1, §2): Exp, J_l and the SE(3) exponential, Ad_{X⁻¹} and ad applied
to a twist, the twist ordering, and the small dense products the other kernels use (kernels_jit says how they are
compiled). Callers: lie.py and the other kernels_* modules."""

from __future__ import annotations

import math

import numpy as np

from vslam_control.method.kernels_jit import njit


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


# --------------------------------------------------------------------------- products with twists (spec §1)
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
