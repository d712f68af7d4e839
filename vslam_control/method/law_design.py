"""The design checks of the hybrid task-space laws (spec §7.3 (i), (ii); §7.4): the warping's condition (i), the
undesired critical points of the potentials and the synergy gaps at them, as numbers for tools
(:func:`design_report`) and as the check that a configuration works as designed (:func:`validate_law_config`)."""

from __future__ import annotations

import math

import numpy as np

from vslam_control.errors import ConfigError
from vslam_control.method.law_config import _PARAM, LawConfig, _validate_basic
from vslam_control.method.law_potentials import _RotatedPhi, _warped_gradient
from vslam_control.method.lie import rot, rotation_angle

FloatArray = np.ndarray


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


__all__ = [
    'design_report',
    'validate_law_config',
]
