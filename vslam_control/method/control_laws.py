"""Robot-independent hybrid task-space control laws on SE(3) (math spec §7).

Given the pose estimate X = (R, p), the measured EE body twist z = [ω; v] and a reference
(R_d, p_d, z_d, ż_d), :class:`TaskSpaceLaw` returns the commanded body-twist derivative
a_cmd (spec §7.2) and the hybrid state. Mapping a_cmd to joint torques (spec §8) is done
elsewhere, so nothing here knows about the robot, and nothing imports rclpy.

Variants (``LawConfig.variant``):

* ``'warped'`` (recommended, spec §7.3): finite modes with angular warping θ_h = k_h Φ_R(R_e);
  every mode has its unique minimum at X_e = I, ḣ = 0 between jumps, hysteresis δ.
* ``'auxiliary'`` (spec §7.4): a continuous auxiliary angle θ with flow θ̇ = −k_θ ∂_θU and
  jumps θ⁺ ∈ Θ (Wang–Tayebi type). Globally correct but slow to return θ → 0.
* ``'smooth'``: the single potential Φ(X_e); stuck at its undesired critical points (spec §10).
* ``'paper'``: the paper's (21)–(24) on a finite θ_h grid, ḣ = 0, γ = 0. Kept to reproduce
  corrections C5/C6/C8/C9: it converges to X_e = X_h⁻¹, not I.

Every potential in this module is of the form Φ(X_θ X_e) with X_θ = (Rot(θ, u), 0), so a single
evaluator (:class:`_RotatedPhi`) serves all variants. It writes Φ as a function of (sin θ, cos θ)
through coefficients computed once per step by one small matrix product, which makes evaluating all
N mode candidates in the jump test almost free. The per-step arithmetic (the coefficients, Φ, ψ, the gradients and
the whole law step) is compiled: ``kernels.law_*``; this module keeps the configuration, the design checks and the
hybrid state.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from vslam_control.errors import ConfigError
from vslam_control.method import kernels
from vslam_control.method.lie import hat, rot, rotation_angle, vex

FloatArray = np.ndarray

VARIANTS = ('warped', 'auxiliary', 'smooth', 'paper')
#: Variant-specific hysteresis defaults (spec §7.3: δ = 10, §7.4: δ = 8); see :func:`law_config_for`.
DEFAULT_DELTA = {'warped': 10.0, 'auxiliary': 8.0, 'smooth': 10.0}
_PARAM = 'controller_node.'
_INV_SQRT3 = 1.0 / math.sqrt(3.0)


# --------------------------------------------------------------------------- configuration
@dataclass(frozen=True)
class LawConfig:
    """Gains and hybrid design of the task-space law (spec §7, §9). Plain tuples so it maps to ROS parameters."""

    variant: str = 'warped'
    #: 4 numbers = diag(G) = (G₁ diagonal, g₄); or 16 = full symmetric 4×4, row-major (spec §7.3).
    G: tuple[float, ...] = (40.0, 50.0, 60.0, 100.0)
    #: diagonal of K_d (6 numbers) or one number broadcast (spec §9).
    kd: tuple[float, ...] = (20.0,) * 6
    #: spec §7.2 terms Ad_{X_e⁻¹}ż_d + ad_{z_r}z_e; the paper's printed law has none (C8).
    feedforward: bool = True
    #: u, in the eigen-basis of G₁ (spec §7.3); normalised internally. For diagonal G₁ it is u itself.
    axis: tuple[float, float, float] = (_INV_SQRT3, _INV_SQRT3, _INV_SQRT3)
    #: k_h per mode (warped, spec §7.3, §9).
    warp_gains: tuple[float, ...] = (0.005, -0.005)
    #: hysteresis δ (spec §7.3/§7.4); use :func:`law_config_for` for the variant-specific default.
    delta: float = 10.0
    #: Θ (auxiliary, spec §7.4).
    aux_angles: tuple[float, ...] = (0.0, 2.0944, -2.0944)
    aux_gamma: float = 5.0
    aux_k_theta: float = 1.0
    #: finite θ_h grid replacing the paper's continuum Ξ = [−π/2, π/2] (C5).
    paper_angles: tuple[float, ...] = field(
        default_factory=lambda: tuple(float(x) for x in np.linspace(-np.pi / 2, np.pi / 2, 7))
    )
    #: apply the printed AD_{X_h}^{−T} factor of the paper's eq. (22) (wrong, C6); default: exact ψ(X_hX_e).
    paper_printed_gradient: bool = False


def law_config_for(variant: str, **overrides) -> LawConfig:
    """A LawConfig with the variant-specific δ default unless ``delta`` is given.

    The paper gives no δ; for ``'paper'`` we use the §9 rule δ ≈ 0.2·mean(eig G₁) of the chosen G.
    """
    cfg = replace(LawConfig(variant=variant), **overrides)
    if 'delta' not in overrides:
        if variant == 'paper':
            g1 = _g_matrix(cfg.G)[0:3, 0:3]
            cfg = replace(cfg, delta=0.2 * float(np.trace(g1)) / 3.0)
        elif variant in DEFAULT_DELTA:
            cfg = replace(cfg, delta=DEFAULT_DELTA[variant])
    return cfg


def _g_matrix(g: tuple[float, ...]) -> FloatArray:
    vals = np.asarray(g, dtype=float).ravel()
    if vals.size == 4:
        return np.diag(vals)
    if vals.size == 16:
        return vals.reshape(4, 4).copy()
    raise ConfigError(_PARAM + 'G', f'needs 4 (diagonal) or 16 (full 4x4 row-major) numbers, got {vals.size}')


def _kd_vector(kd: tuple[float, ...]) -> FloatArray:
    vals = np.asarray(kd, dtype=float).ravel()
    if vals.size == 1:
        return np.full(6, vals[0])
    if vals.size == 6:
        return vals.copy()
    raise ConfigError(_PARAM + 'kd', f'needs 1 or 6 numbers (diagonal of K_d), got {vals.size}')


def axis_in_world(g1: FloatArray, axis: FloatArray) -> FloatArray:
    """u expressed in the frame of X_e from its coordinates in the eigen-basis of G₁ (spec §7.3).

    For diagonal G₁ the eigen-basis is taken to be the coordinate axes in their given order, so u is
    returned unchanged. Otherwise the eigenvectors are sorted by ascending eigenvalue, each is signed
    so that its largest-magnitude entry is positive and the basis is made right-handed (a convention:
    the spec leaves order and sign of the eigen-basis open).
    """
    u = np.asarray(axis, dtype=float)
    u = u / np.linalg.norm(u)
    if np.allclose(g1, np.diag(np.diag(g1)), rtol=0.0, atol=1e-12 * max(1.0, np.abs(g1).max())):
        return u
    _, vecs = np.linalg.eigh(g1)
    for k in range(3):
        if vecs[np.argmax(np.abs(vecs[:, k])), k] < 0:
            vecs[:, k] = -vecs[:, k]
    if np.linalg.det(vecs) < 0:
        vecs[:, 2] = -vecs[:, 2]
    return vecs @ u


# --------------------------------------------------------------------------- potentials (spec §7.3, §7.4)
class _RotatedPhi:
    """Φ(X_θX_e) and ψ(X_θX_e) for X_θ = (Rot(θ, u), 0) and a general symmetric G (spec §7.3, §7.4).

    Φ(Z) = tr(G₁(I−R)) − pᵀ(I−R)g + ½g₄‖p‖² for G = [[G₁, g], [gᵀ, g₄]], and
    ψ(Z) = [ψ_R(R_Z) + g×q; g − R_Zᵀg + g₄q] with q = R_Zᵀp_Z, ψ_R(R) = 2vex(skew(G₁R)) (spec §7.3; the
    printed 2vex(skew((I−Rᵀ)G₁ + Rᵀp gᵀ)) rewritten with skew(G₁) = 0 and qgᵀ − gqᵀ = (g×q)^).
    With Rot = I + sû + (1−c)û² every term is affine in (s, c) = (sin θ, cos θ) with coefficients that
    are linear in vec(R_e): one 12×9 matrix product per step (:meth:`load`, kernels.law_load) gives them all, and
    R_Zᵀp_Z = R_eᵀp_e does not depend on θ. That is why evaluating all N jump candidates costs a few flops each.
    The constants are packed once into :attr:`c` (layout kernels.L_*), the per-step coefficients into an array of
    kernels.LOADED_SIZE (layout kernels.S_*).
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
        c = np.zeros(kernels.L_PHI)
        c[kernels.L_LIN:kernels.L_LIN + 108] = lin.ravel()
        c[kernels.L_W:kernels.L_W + 12] = w.ravel()
        c[kernels.L_G:kernels.L_G + 3] = self.g
        c[kernels.L_G4], c[kernels.L_TRG1], c[kernels.L_COUPLED] = self.g4, self.tr_g1, float(self.coupled)
        c[kernels.L_UH:kernels.L_UH + 9] = self.uh.ravel()
        c[kernels.L_UH2:kernels.L_UH2 + 9] = self.uh2.ravel()
        self.c = c

    def psi_r(self, r: FloatArray) -> FloatArray:
        """ψ_R(R) = 2vex(skew(G₁R)), the gradient of Φ_R (spec §7.3); valid for any 3×3 argument (linear)."""
        m = self.G1 @ r
        return vex(m - m.T)

    def load(self, r: FloatArray, p: FloatArray) -> FloatArray:
        """All θ-independent coefficients for X_e = (r, p) (kernels.law_load)."""
        st = np.empty(kernels.LOADED_SIZE)
        kernels.law_load(self.c, np.asarray(r, dtype=float), np.asarray(p, dtype=float), st)
        return st

    def value(self, st: FloatArray, s, c):
        """Φ(X_θX_e) for (s, c) = (sin θ, cos θ), scalars or arrays (spec §7.3 expanded by Rodrigues)."""
        if np.ndim(s) == 0 and np.ndim(c) == 0:
            return kernels.law_value(self.c, st, float(s), float(c))
        s, c = np.broadcast_arrays(np.asarray(s, dtype=float), np.asarray(c, dtype=float))
        out = np.empty(s.size)
        kernels.law_values(self.c, st, np.ascontiguousarray(s).ravel(), np.ascontiguousarray(c).ravel(), out)
        return out.reshape(s.shape)

    def phi_r(self, st: FloatArray) -> float:
        """Φ_R(R_e) = tr(G₁(I − R_e)) (spec §7.3), used by the warping θ_h = k_h Φ_R(R_e)."""
        return kernels.law_phi_r(self.c, st)

    def psi(self, st: FloatArray, s: float = 0.0, c: float = 1.0) -> FloatArray:
        """ψ(X_θX_e) (spec §7.3; §7.4 ∇_{z_e}U = ψ(Z), no Ad factor, C6). θ = 0 gives ψ(X_e)."""
        out = np.empty(6)
        kernels.law_psi(self.c, st, float(s), float(c), out)
        return out

    def u_body(self, st: FloatArray) -> FloatArray:
        """w = Ad_{X_e⁻¹}[u; 0] = [R_eᵀu; −R_eᵀ(p_e×u)] = [R_eᵀu; (R_eᵀu)×q] (spec §7.4)."""
        out = np.empty(6)
        kernels.law_u_body(st, out)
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
    """∇U_h(X_e) for mode gain k_h at θ_h = ``th`` (spec §7.3, general G; kernels.law_warped_gradient)."""
    out = np.empty(6)
    kernels.law_warped_gradient(ev.c, st, float(k_h), float(th), out)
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


# --------------------------------------------------------------------------- design checks (spec §7.3 (i), (ii); §7.4)
def _haar_batch(n: int, rng: np.random.Generator) -> FloatArray:
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    return np.stack(
        (
            np.stack((1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)), axis=-1),
            np.stack((2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)), axis=-1),
            np.stack((2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)), axis=-1),
        ),
        axis=1,
    )


def _cond_i_batch(g1: FloatArray, u: FloatArray, k: float, rs: FloatArray) -> FloatArray:
    # spec §7.3 (i): det of dR_T/dR_e = 1 + k ψ_R(R)·(Rᵀu)
    m = g1 @ rs
    psi = np.stack((m[:, 2, 1] - m[:, 1, 2], m[:, 0, 2] - m[:, 2, 0], m[:, 1, 0] - m[:, 0, 1]), axis=-1)
    rtu = np.einsum('nji,j->ni', rs, u)
    return 1.0 + k * np.einsum('ni,ni->n', psi, rtu)


def _cond_i_min(g1: FloatArray, u: FloatArray, k: float, n_samples: int = 4096, n_refine: int = 6) -> float:
    """Dense Haar sampling of condition (i), then a pattern search from the best samples (no scipy)."""
    rng = np.random.default_rng(0)
    rs = _haar_batch(n_samples, rng)
    f = _cond_i_batch(g1, u, k, rs)
    best = np.argsort(f)[:n_refine]
    out = float(f.min())
    for idx in best:
        r = rs[idx]
        fr = float(f[idx])
        step = 0.2
        while step > 1e-7:
            nbrs = np.stack([r @ rot(sgn * step, e) for e in np.eye(3) for sgn in (1.0, -1.0)])
            fn = _cond_i_batch(g1, u, k, nbrs)
            j = int(np.argmin(fn))
            if fn[j] < fr:
                r, fr = nbrs[j], float(fn[j])
            else:
                step *= 0.5
        out = min(out, fr)
    return out


def _critical_axes(m: FloatArray) -> list[tuple[int, FloatArray]]:
    """Axes v of the undesired critical rotations Rot(π, v) of tr(M(I−R)): eigenvectors of M (spec §7.3 (ii)).

    For repeated eigenvalues the critical set is a continuum; it is sampled (eigenvalue index, unit vector).
    """
    lam, vecs = np.linalg.eigh(m)
    scale = max(1.0, float(np.abs(lam).max()))
    out: list[tuple[int, FloatArray]] = []
    i = 0
    while i < 3:
        j = i + 1
        while j < 3 and abs(lam[j] - lam[i]) <= 1e-9 * scale:
            j += 1
        basis = vecs[:, i:j]
        if j - i == 1:
            out.append((i, basis[:, 0]))
        elif j - i == 2:
            for a in np.linspace(0.0, np.pi, 24, endpoint=False):
                out.append((i, basis @ np.array([math.cos(a), math.sin(a)])))
        else:
            n = 120
            for t in range(n):  # Fibonacci points on a hemisphere
                zc = 1.0 - (t + 0.5) / n
                rr = math.sqrt(max(0.0, 1.0 - zc * zc))
                ph = t * math.pi * (3.0 - math.sqrt(5.0))
                out.append((i, basis @ np.array([rr * math.cos(ph), rr * math.sin(ph), zc])))
        i = j
    return out


def _fixed_points(f, s_max: float, n_scan: int = 4000) -> list[float]:
    """All roots s ∈ (0, s_max] of f(s) = 0 by a scan for sign changes and bisection."""
    ss = np.linspace(1e-9, s_max, n_scan)
    fs = np.array([f(s) for s in ss])
    roots = []
    for a, b, fa, fb in zip(ss[:-1], ss[1:], fs[:-1], fs[1:]):
        if fa == 0.0:
            roots.append(float(a))
        elif fa * fb < 0.0:
            for _ in range(200):
                mid = 0.5 * (a + b)
                fm = f(mid)
                if fa * fm <= 0.0:
                    b = mid
                else:
                    a, fa = mid, fm
                if b - a < 1e-15 * max(1.0, s_max):
                    break
            roots.append(0.5 * (a + b))
    return roots


def _validate_basic(cfg: LawConfig) -> tuple[FloatArray, FloatArray, FloatArray]:
    if cfg.variant not in VARIANTS:
        raise ConfigError(_PARAM + 'variant', f'unknown variant {cfg.variant!r}; expected one of {", ".join(VARIANTS)}')
    g = _g_matrix(cfg.G)
    if not np.all(np.isfinite(g)):
        raise ConfigError(_PARAM + 'G', 'contains a non-finite number')
    if not np.allclose(g, g.T, rtol=0.0, atol=1e-12 * max(1.0, np.abs(g).max())):
        raise ConfigError(_PARAM + 'G', 'must be symmetric')
    lam = np.linalg.eigvalsh(g)
    if lam.min() <= 0.0:
        raise ConfigError(_PARAM + 'G', f'must be positive definite (smallest eigenvalue {lam.min():.6g})')
    kd = _kd_vector(cfg.kd)
    if not np.all(np.isfinite(kd)) or kd.min() <= 0.0:
        raise ConfigError(_PARAM + 'kd', f'every entry must be > 0, got {tuple(float(x) for x in kd)}')
    ax = np.asarray(cfg.axis, dtype=float).ravel()
    if ax.size != 3 or not np.all(np.isfinite(ax)) or np.linalg.norm(ax) < 1e-12:
        raise ConfigError(_PARAM + 'axis', 'must be a non-zero 3-vector')
    if not math.isfinite(cfg.delta) or cfg.delta <= 0.0:
        raise ConfigError(_PARAM + 'delta', f'must be > 0, got {cfg.delta}')
    if cfg.variant == 'warped':
        if len(cfg.warp_gains) < 1 or not np.all(np.isfinite(cfg.warp_gains)):
            raise ConfigError(_PARAM + 'warp_gains', 'needs at least one finite gain k_h per mode')
    if cfg.variant == 'auxiliary':
        if len(cfg.aux_angles) < 1 or not np.all(np.isfinite(cfg.aux_angles)):
            raise ConfigError(_PARAM + 'aux_angles', 'needs at least one finite jump angle')
        if not math.isfinite(cfg.aux_gamma) or cfg.aux_gamma < 0.0:
            raise ConfigError(_PARAM + 'aux_gamma', f'must be >= 0, got {cfg.aux_gamma}')
        if not math.isfinite(cfg.aux_k_theta) or cfg.aux_k_theta <= 0.0:
            raise ConfigError(_PARAM + 'aux_k_theta', f'must be > 0, got {cfg.aux_k_theta}')
    if cfg.variant == 'paper':
        if len(cfg.paper_angles) < 1 or not np.all(np.isfinite(cfg.paper_angles)):
            raise ConfigError(_PARAM + 'paper_angles', 'needs at least one finite grid angle')
    return g, kd, axis_in_world(g[0:3, 0:3], ax)


def _schur_g1(g: FloatArray) -> FloatArray:
    # Eliminating p from ψ(Z) = 0 (p = (I−R)g/g₄) leaves tr((G₁ − ggᵀ/g₄)(I−R)): critical axes are its eigenvectors.
    return g[0:3, 0:3] - np.outer(g[0:3, 3], g[0:3, 3]) / g[3, 3]


def _warped_report(cfg: LawConfig, g: FloatArray, u: FloatArray) -> dict:
    ev = _RotatedPhi(g, u)
    ks = [float(k) for k in cfg.warp_gains]
    g1 = ev.G1
    max_psi_bound = math.sqrt(2.0) * float(np.linalg.norm(g1))  # ‖ψ_R‖ = √2‖skew(G₁R)‖_F ≤ √2‖G₁‖_F
    bound_min = 1.0 - max(abs(k) for k in ks) * max_psi_bound
    sampled = [_cond_i_min(g1, u, k) for k in ks]
    crit = []
    gaps = [math.inf] * len(ks)
    s_max = 2.0 * ev.tr_g1 + 1.0  # Φ_R ≤ 2(tr G₁ − λ_min) < 2 tr G₁
    for h, k in enumerate(ks):
        for m_idx, v in _critical_axes(_schur_g1(g)):
            r_t = rot(math.pi, v)
            p_t = (np.eye(3) - r_t) @ ev.g / ev.g4

            def resid(s: float, r_t=r_t, k=k) -> float:
                # spec §7.3 (ii): s = Φ_R(Rot(−k_h s, u) Rot(π, v_m))
                return ev.tr_g1 - float(np.vdot(g1, rot(-k * s, u) @ r_t)) - s

            for s in _fixed_points(resid, s_max):
                rth_inv = rot(-k * s, u)
                r_e, p_e = rth_inv @ r_t, rth_inv @ p_t
                st = ev.load(r_e, p_e)
                th_all = np.array(ks) * ev.phi_r(st)
                u_all = ev.value(st, np.sin(th_all), np.cos(th_all))
                grad = _warped_gradient(ev, st, k, k * ev.phi_r(st))
                gap = float(u_all[h] - u_all.min())
                gaps[h] = min(gaps[h], gap)
                crit.append(
                    {
                        'mode': h,
                        'k_h': k,
                        'eig_index': m_idx,
                        'v': v.copy(),
                        's': s,
                        'R': r_e,
                        'p': p_e,
                        'angle_deg': math.degrees(rotation_angle(r_e)),
                        'grad_norm': float(np.linalg.norm(grad)),
                        'U': float(u_all[h]),
                        'gap': gap,
                        'best_mode': int(np.argmin(u_all)),
                    }
                )
    return {
        'variant': 'warped',
        'delta': cfg.delta,
        'axis_world': u,
        'G1_eigenvalues': np.linalg.eigvalsh(g1),
        'condition_i_bound_min': bound_min,
        'condition_i_sampled_min': sampled,
        'condition_i_min': min(sampled),
        'critical_points': crit,
        'gaps_per_mode': gaps,
        'min_gap': min(gaps) if gaps else math.inf,
    }


def _auxiliary_report(cfg: LawConfig, g: FloatArray, u: FloatArray) -> dict:
    ev = _RotatedPhi(g, u)
    angles = np.asarray(cfg.aux_angles, dtype=float)
    pen = 0.5 * cfg.aux_gamma * angles**2
    lam, vecs = np.linalg.eigh(ev.G1)
    c = vecs.T @ u  # u in the G₁ eigen-basis
    crit = []
    for m_idx, v in _critical_axes(_schur_g1(g)):
        # spec §7.4: critical points of U(·, θ) with the θ-flow are (Rot(π, v_m), θ = 0)
        r_e = rot(math.pi, v)
        p_e = (np.eye(3) - r_e) @ ev.g / ev.g4
        st = ev.load(r_e, p_e)
        u0 = float(ev.value(st, 0.0, 1.0))
        cand = ev.value(st, np.sin(angles), np.cos(angles)) + pen
        i, j = [x for x in range(3) if x != m_idx][:2]
        # closed form of spec §7.4, block-diagonal G only: gap = (1 − cos θ')β_m − ½γθ'²
        beta = c[m_idx] ** 2 * (lam[i] + lam[j]) + c[i] ** 2 * (lam[j] - lam[m_idx]) + c[j] ** 2 * (lam[i] - lam[m_idx])
        if ev.coupled:
            beta = math.nan
        crit.append(
            {
                'eig_index': m_idx,
                'v': v.copy(),
                'R': r_e,
                'p': p_e,
                'U': u0,
                'gap': u0 - float(cand.min()),
                'best_angle': float(angles[int(np.argmin(cand))]),
                'beta': float(beta),
            }
        )
    return {
        'variant': 'auxiliary',
        'delta': cfg.delta,
        'axis_world': u,
        'G1_eigenvalues': lam,
        'critical_points': crit,
        'gaps': [cp['gap'] for cp in crit],
        'min_gap': min(cp['gap'] for cp in crit),
    }


def design_report(cfg: LawConfig) -> dict:
    """Numbers of the hybrid design (spec §7.3 (i)/(ii), §7.4) for tools to print; raises ConfigError on bad input.

    warped: ``condition_i_bound_min`` (1 − max|k_h|√2‖G₁‖_F, sufficient), ``condition_i_sampled_min`` per mode
    (dense sampling), ``critical_points`` (R, p, s, angle, ‖∇U_h‖, U_h, gap per mode and eigenvector),
    ``gaps_per_mode``, ``min_gap``. auxiliary: ``critical_points`` with gap and the closed-form β_m, ``min_gap``.
    smooth / paper: the G₁ eigenvalues only (the paper's design has no valid gap, C5/C9).
    """
    try:
        cached = _REPORTS.get(cfg)
    except TypeError:                       # a config built with lists instead of tuples: not hashable
        cached = None
    if cached is not None:
        return dict(cached)
    rep = _design_report(cfg)
    try:
        if len(_REPORTS) > 64:
            _REPORTS.clear()
        _REPORTS[cfg] = rep
    except TypeError:
        pass
    return dict(rep)


# The critical-point search behind a report takes ~0.3 s; a study builds the same law thousands of times.
_REPORTS: dict[LawConfig, dict] = {}


def _design_report(cfg: LawConfig) -> dict:
    g, _, u = _validate_basic(cfg)
    if cfg.variant == 'warped':
        return _warped_report(cfg, g, u)
    if cfg.variant == 'auxiliary':
        return _auxiliary_report(cfg, g, u)
    return {
        'variant': cfg.variant,
        'delta': cfg.delta,
        'axis_world': u,
        'G1_eigenvalues': np.linalg.eigvalsh(g[0:3, 0:3]),
    }


def validate_law_config(cfg: LawConfig) -> dict:
    """Raise ConfigError (param ``controller_node.<key>``) if the law cannot work as designed; return the report."""
    rep = design_report(cfg)
    if cfg.variant == 'warped':
        if rep['condition_i_bound_min'] <= 0.0 and rep['condition_i_min'] <= 0.0:
            raise ConfigError(
                _PARAM + 'warp_gains',
                'warping is not a local diffeomorphism: min of 1 + k_h psi_R(R).(R^T u) = '
                f'{rep["condition_i_min"]:.4g} <= 0 (spec 7.3 (i)); reduce |k_h|',
            )
        bad = [cp for cp in rep['critical_points'] if cp['grad_norm'] > 1e-6 * max(1.0, cp['U'])]
        if bad:
            msg = f'critical-point computation failed (|grad| = {bad[0]["grad_norm"]:.3g})'
            raise ConfigError(_PARAM + 'warp_gains', msg)
        if not cfg.delta < rep['min_gap']:
            raise ConfigError(
                _PARAM + 'delta',
                f'{cfg.delta:g} must be below the synergy gap {rep["min_gap"]:.4g} '
                f'(per mode {", ".join(f"{x:.4g}" for x in rep["gaps_per_mode"])}; spec 7.3 (ii))',
            )
    elif cfg.variant == 'auxiliary':
        if not cfg.delta < rep['min_gap']:
            raise ConfigError(
                _PARAM + 'delta',
                f'{cfg.delta:g} must be below the auxiliary gap {rep["min_gap"]:.4g} '
                f'(per axis {", ".join(f"{x:.4g}" for x in rep["gaps"])}; spec 7.4)',
            )
    return rep


# --------------------------------------------------------------------------- the law
@dataclass(slots=True)
class LawOutput:
    """Result of one :meth:`TaskSpaceLaw.step` (spec §7.5)."""

    a_cmd: FloatArray  # (6,) commanded body-twist derivative [ω̇; v̇] (spec §7.2)
    potential: float  # U of the mode in force after the jump test (auxiliary: incl. ½γθ²)
    mode: int  # h after the jump test (auxiliary: index in Θ of the last jump target)
    jumped: bool
    error_R: FloatArray  # R_e = R_dᵀR
    error_p: FloatArray  # p_e = R_dᵀ(p − p_d)
    error_z: FloatArray = field(default_factory=lambda: np.zeros(6))  # z_e = z − Ad_{X_e⁻¹}z_d
    theta: float = 0.0  # angle of X_θ used this step (warped: θ_h, auxiliary: θ before its flow, paper: θ_h)


class TaskSpaceLaw:
    """Hybrid task-space law of spec §7: a_cmd = Ad_{X_e⁻¹}ż_d + ad_{z_r}z_e − ∇U_h(X_e) − K_d z_e.

    Stateful only in the hybrid variable (mode h, and θ for the auxiliary variant). All constants are packed here
    into one array (kernels.L_*) for the compiled step, kernels.law_step.
    """

    def __init__(self, cfg: LawConfig | None = None, validate: bool = True):
        self.cfg = cfg or LawConfig()
        if validate:
            self.report = validate_law_config(self.cfg)
        else:
            self.report = None
        g, kd, u = _validate_basic(self.cfg)
        self._ev = _RotatedPhi(g, u)
        self._kd = kd
        self._delta = float(self.cfg.delta)
        self._ff = bool(self.cfg.feedforward)
        v = self.cfg.variant
        self._variant = v
        if v == 'warped':
            self._k_list = [float(k) for k in self.cfg.warp_gains]
        elif v == 'auxiliary':
            self._angles = np.asarray(self.cfg.aux_angles, dtype=float)
        elif v == 'paper':
            self._angles = np.asarray(self.cfg.paper_angles, dtype=float)
        if v in ('auxiliary', 'paper'):
            self._sin = np.sin(self._angles)
            self._cos = np.cos(self._angles)
            self._pen = 0.5 * self.cfg.aux_gamma * self._angles**2 if v == 'auxiliary' else np.zeros_like(self._angles)
            self._home = int(np.argmin(np.abs(self._angles)))
        self._gamma = float(self.cfg.aux_gamma)
        self._k_theta = float(self.cfg.aux_k_theta)
        modes = (np.asarray(self._k_list) if v == 'warped' else
                 np.concatenate((self._angles, self._sin, self._cos, self._pen)) if v in ('auxiliary', 'paper')
                 else np.zeros(0))
        law = np.zeros(kernels.L_MODES - kernels.L_PHI)
        law[0:6] = kd
        law[6:13] = (float(self._ff), self._delta, self._gamma, self._k_theta, kernels.VARIANT_CODES[v],
                     float(self.cfg.paper_printed_gradient), len(self._k_list if v == 'warped' else
                                                                   self._angles if v in ('auxiliary', 'paper') else ()))
        self._c = np.concatenate((self._ev.c, law, modes))
        self._st = np.empty(kernels.LOADED_SIZE)
        self.reset()

    def reset(self, mode: int | None = None, theta: float | None = None) -> None:
        """Back to the initial hybrid state: mode 0 (warped/smooth), the grid angle nearest 0 (paper/auxiliary).

        The auxiliary θ starts at 0 (the minimum of its penalty) unless given.
        """
        if self._variant in ('auxiliary', 'paper'):
            self._mode = self._home if mode is None else int(mode)
        else:
            self._mode = 0 if mode is None else int(mode)
        if self._variant == 'auxiliary':
            self._theta = 0.0 if theta is None else float(theta)
        elif self._variant == 'paper':
            self._theta = float(self._angles[self._mode])
        else:
            self._theta = 0.0

    @property
    def mode(self) -> int:
        return self._mode

    @property
    def theta(self) -> float:
        """Auxiliary θ (continuous state); paper: θ_h of the current mode; otherwise 0."""
        return self._theta

    @property
    def axis(self) -> FloatArray:
        """u in the frame of X_e (after the eigen-basis mapping)."""
        return self._ev.u.copy()

    def step(
        self,
        R: FloatArray,
        p: FloatArray,
        z: FloatArray,
        R_d: FloatArray,
        p_d: FloatArray,
        z_d: FloatArray,
        zd_dot: FloatArray,
        dt: float,
    ) -> LawOutput:
        """One control step (spec §7.5): errors, jump test first, then a_cmd; auxiliary θ flows over dt
        (kernels.law_step)."""
        a_cmd, r_e, p_e, z_e = np.empty(6), np.empty((3, 3)), np.empty(3), np.empty(6)
        pot, mode, jumped, th, theta = kernels.law_step(self._c, self._st, R, p, z, R_d, p_d, z_d, zd_dot, float(dt),
                                                        self._mode, self._theta, a_cmd, r_e, p_e, z_e)
        self._mode, self._theta = mode, theta
        return LawOutput(a_cmd, pot, mode, jumped, r_e, p_e, z_e, th)


__all__ = [
    'DEFAULT_DELTA',
    'LawConfig',
    'LawOutput',
    'TaskSpaceLaw',
    'VARIANTS',
    'auxiliary_gradient',
    'auxiliary_potential',
    'axis_in_world',
    'design_report',
    'law_config_for',
    'paper_gradient',
    'paper_potential',
    'potential_se3',
    'gradient_se3',
    'validate_law_config',
    'warped_gradient',
    'warped_potential',
]
