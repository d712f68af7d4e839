"""The potentials of the hybrid task-space laws and their gradients (spec §7.3, §7.4), as functions of the error X_e.

Every potential of the laws is of the form Φ(X_θ X_e) with X_θ = (Rot(θ, u), 0), so a single evaluator
(:class:`_RotatedPhi`) serves all variants. It writes Φ as a function of (sin θ, cos θ) through coefficients computed
once per step by one small matrix product, which makes evaluating all N mode candidates in the jump test almost free.
The arithmetic (the coefficients, Φ, ψ, the gradients) is compiled: ``kernels_control.law_*``; the functions here
(:func:`potential_se3`, :func:`warped_potential`, ...) serve the design checks (law_design.py), tools and tests.
"""

from __future__ import annotations

import math

import numpy as np

from vslam_control.method import kernels_control
from vslam_control.method.law_config import _g_matrix
from vslam_control.method.lie import hat, rot, vex

FloatArray = np.ndarray


# --------------------------------------------------------------------------- potentials (spec §7.3, §7.4)
class _RotatedPhi:
    """Φ(X_θX_e) and ψ(X_θX_e) for X_θ = (Rot(θ, u), 0) and a general symmetric G (spec §7.3, §7.4).

    Φ(Z) = tr(G₁(I−R)) − pᵀ(I−R)g + ½g₄‖p‖² for G = [[G₁, g], [gᵀ, g₄]], and
    ψ(Z) = [ψ_R(R_Z) + g×q; g − R_Zᵀg + g₄q] with q = R_Zᵀp_Z, ψ_R(R) = 2vex(skew(G₁R)) (spec §7.3; the
    printed 2vex(skew((I−Rᵀ)G₁ + Rᵀp gᵀ)) rewritten with skew(G₁) = 0 and qgᵀ − gqᵀ = (g×q)^).
    With Rot = I + sû + (1−c)û² every term is affine in (s, c) = (sin θ, cos θ) with coefficients that
    are linear in vec(R_e): one 12×9 matrix product per step (:meth:`load`, kernels_control.law_load) gives them
    all, and R_Zᵀp_Z = R_eᵀp_e does not depend on θ. That is why evaluating all N jump candidates costs a few flops
    each. The constants are packed once into :attr:`c` (layout kernels_control.L_*), the per-step coefficients into an
    array of kernels_control.LOADED_SIZE (layout kernels_control.S_*).
    """

    def __init__(self, g: FloatArray, u: FloatArray):
        self.G1 = g[0:3, 0:3].copy()
        self.g = g[0:3, 3].copy()
        self.g4 = float(g[3, 3])
        self.coupled = bool(np.any(self.g != 0.0))
        self.u = np.asarray(u, dtype=float).copy()
        self.tr_g1 = float(np.trace(self.G1))
        self.uh = hat(self.u)
        self.uh2 = self.uh @ self.uh
        # rows 0-8: ψ_R(R), ψ_R(ûR), ψ_R(û²R); rows 9-11: tr(G₁R), tr(G₁ûR), tr(G₁û²R), all linear in vec(R)
        lin = np.zeros((12, 9))
        for idx in range(9):
            e = np.zeros(9)
            e[idx] = 1.0
            e = e.reshape(3, 3)
            for blk, m in enumerate((e, self.uh @ e, self.uh2 @ e)):
                lin[3 * blk : 3 * blk + 3, idx] = self.psi_r(m)
                lin[9 + blk, idx] = np.trace(self.G1 @ m)
        # R_eᵀ[u, g, ûg, û²g]: R_Tᵀu = R_eᵀu and R_Tᵀg = R_eᵀ(g − sûg + (1−c)û²g)
        w = np.column_stack((self.u, self.g, self.uh @ self.g, self.uh2 @ self.g))
        c = np.zeros(kernels_control.L_PHI)
        c[kernels_control.L_LIN:kernels_control.L_LIN + 108] = lin.ravel()
        c[kernels_control.L_W:kernels_control.L_W + 12] = w.ravel()
        c[kernels_control.L_G:kernels_control.L_G + 3] = self.g
        c[kernels_control.L_G4], c[kernels_control.L_TRG1], c[kernels_control.L_COUPLED] = (
            self.g4, self.tr_g1, float(self.coupled))
        c[kernels_control.L_UH:kernels_control.L_UH + 9] = self.uh.ravel()
        c[kernels_control.L_UH2:kernels_control.L_UH2 + 9] = self.uh2.ravel()
        self.c = c

    def psi_r(self, r: FloatArray) -> FloatArray:
        """ψ_R(R) = 2vex(skew(G₁R)), the gradient of Φ_R (spec §7.3); valid for any 3×3 argument (linear)."""
        m = self.G1 @ r
        return vex(m - m.T)

    def load(self, r: FloatArray, p: FloatArray) -> FloatArray:
        """All θ-independent coefficients for X_e = (r, p) (kernels_control.law_load)."""
        st = np.empty(kernels_control.LOADED_SIZE)
        kernels_control.law_load(self.c, np.asarray(r, dtype=float), np.asarray(p, dtype=float), st)
        return st

    def value(self, st: FloatArray, s, c):
        """Φ(X_θX_e) for (s, c) = (sin θ, cos θ), scalars or arrays (spec §7.3 expanded by Rodrigues)."""
        if np.ndim(s) == 0 and np.ndim(c) == 0:
            return kernels_control.law_value(self.c, st, float(s), float(c))
        s, c = np.broadcast_arrays(np.asarray(s, dtype=float), np.asarray(c, dtype=float))
        out = np.empty(s.size)
        kernels_control.law_values(self.c, st, np.ascontiguousarray(s).ravel(), np.ascontiguousarray(c).ravel(), out)
        return out.reshape(s.shape)

    def phi_r(self, st: FloatArray) -> float:
        """Φ_R(R_e) = tr(G₁(I − R_e)) (spec §7.3), used by the warping θ_h = k_h Φ_R(R_e)."""
        return kernels_control.law_phi_r(self.c, st)

    def psi(self, st: FloatArray, s: float = 0.0, c: float = 1.0) -> FloatArray:
        """ψ(X_θX_e) (spec §7.3; §7.4 ∇_{z_e}U = ψ(Z), no Ad factor, C6). θ = 0 gives ψ(X_e)."""
        out = np.empty(6)
        kernels_control.law_psi(self.c, st, float(s), float(c), out)
        return out

    def u_body(self, st: FloatArray) -> FloatArray:
        """w = Ad_{X_e⁻¹}[u; 0] = [R_eᵀu; −R_eᵀ(p_e×u)] = [R_eᵀu; (R_eᵀu)×q] (spec §7.4)."""
        out = np.empty(6)
        kernels_control.law_u_body(st, out)
        return out


def _as_g(g) -> FloatArray:
    g = np.asarray(g, dtype=float)
    return g if g.shape == (4, 4) else _g_matrix(tuple(g.ravel()))


def _unit(u) -> FloatArray:
    u = np.asarray(u, dtype=float)
    return u / np.linalg.norm(u)


def potential_se3(G, R: FloatArray, p: FloatArray) -> float:
    """Φ(Z) = ½tr((I−Z)G(I−Z)ᵀ) = tr(G₁(I−R)) − pᵀ(I−R)g + ½g₄‖p‖² (spec §7.3). G: 4×4 or 4/16 numbers."""
    ev = _RotatedPhi(_as_g(G), np.array([0.0, 0.0, 1.0]))
    return float(ev.value(ev.load(np.asarray(R, dtype=float), np.asarray(p, dtype=float)), 0.0, 1.0))


def gradient_se3(G, R: FloatArray, p: FloatArray) -> FloatArray:
    """ψ(Z) = 2φ̄((I−Z⁻¹)G), the 6-vector with Φ̇ = ψᵀz for Ż = Zẑ (spec §1, §7.3)."""
    ev = _RotatedPhi(_as_g(G), np.array([0.0, 0.0, 1.0]))
    return ev.psi(ev.load(np.asarray(R, dtype=float), np.asarray(p, dtype=float)))


def warped_potential(G, u, k_h: float, R: FloatArray, p: FloatArray) -> float:
    """U_h(X_e) = Φ(T), T = (Rot(θ_h,u)R_e, Rot(θ_h,u)p_e), θ_h = k_h Φ_R(R_e) (spec §7.3). u in world axes."""
    ev = _RotatedPhi(_as_g(G), _unit(u))
    st = ev.load(np.asarray(R, dtype=float), np.asarray(p, dtype=float))
    th = k_h * ev.phi_r(st)
    return float(ev.value(st, math.sin(th), math.cos(th)))


def _warped_gradient(ev: _RotatedPhi, st: FloatArray, k_h: float, th: float) -> FloatArray:
    """∇U_h(X_e) for mode gain k_h at θ_h = ``th`` (spec §7.3, general G; kernels_control.law_warped_gradient)."""
    out = np.empty(6)
    kernels_control.law_warped_gradient(ev.c, st, float(k_h), float(th), out)
    return out


def warped_gradient(G, u, k_h: float, R: FloatArray, p: FloatArray) -> FloatArray:
    """∇U_h(X_e), with U̇_h = ∇U_hᵀz_e (spec §7.3). u in world axes."""
    ev = _RotatedPhi(_as_g(G), _unit(u))
    st = ev.load(np.asarray(R, dtype=float), np.asarray(p, dtype=float))
    return _warped_gradient(ev, st, k_h, k_h * ev.phi_r(st))


def auxiliary_potential(G, u, gamma: float, theta: float, R: FloatArray, p: FloatArray) -> float:
    """U(X_e, θ) = Φ(X_θX_e) + ½γθ² (spec §7.4); with γ = 0 it is the paper's 𝕌(X_e, h), eq. (21)."""
    ev = _RotatedPhi(_as_g(G), _unit(u))
    st = ev.load(np.asarray(R, dtype=float), np.asarray(p, dtype=float))
    return float(ev.value(st, math.sin(theta), math.cos(theta))) + 0.5 * gamma * theta * theta


def auxiliary_gradient(G, u, gamma: float, theta: float, R: FloatArray, p: FloatArray) -> tuple[FloatArray, float]:
    """(∇_{z_e}U, ∂_θU) = (ψ(Z), ψ(Z)·Ad_{Z⁻¹}[u;0] + γθ), Z = X_θX_e (spec §7.4, no Ad factor: C6)."""
    ev = _RotatedPhi(_as_g(G), _unit(u))
    st = ev.load(np.asarray(R, dtype=float), np.asarray(p, dtype=float))
    psi_z = ev.psi(st, math.sin(theta), math.cos(theta))
    return psi_z, float(psi_z @ ev.u_body(st)) + gamma * theta


def paper_potential(G, u, theta_h: float, R: FloatArray, p: FloatArray) -> float:
    """The paper's 𝕌(X_e, h) = ½tr((I−X_hX_e)G(I−X_hX_e)ᵀ), X_h = (Rot(θ_h,u), 0) (eq. (21), spec C5)."""
    return auxiliary_potential(G, u, 0.0, theta_h, R, p)


def paper_gradient(G, u, theta_h: float, R: FloatArray, p: FloatArray, printed: bool = False) -> FloatArray:
    """Exact ψ(X_hX_e) (spec C6), or with ``printed`` the paper's AD_{X_h}^{−T}ψ(X_hX_e) of eq. (22) (wrong).

    AD_{X_h}^{−T} = blockdiag(R_h, R_h) for X_h = (R_h, 0).
    """
    psi_z, _ = auxiliary_gradient(G, u, 0.0, theta_h, R, p)
    if printed:
        r_h = rot(theta_h, _unit(u))
        psi_z = np.concatenate((r_h @ psi_z[0:3], r_h @ psi_z[3:6]))
    return psi_z


__all__ = [
    'auxiliary_gradient',
    'auxiliary_potential',
    'gradient_se3',
    'paper_gradient',
    'paper_potential',
    'potential_se3',
    'warped_gradient',
    'warped_potential',
]
