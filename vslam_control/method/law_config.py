"""The configuration of the hybrid task-space law (spec §7, §9): :class:`LawConfig`, the variant defaults, G and K_d
from their ROS-parameter form, the axis u from the eigen-basis of G₁, and the checks that need no design analysis
(``_validate_basic``; the design checks are in law_design.py)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from vslam_control.errors import ConfigError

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


# --------------------------------------------------------------------------- the checks before any design analysis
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


__all__ = [
    'DEFAULT_DELTA',
    'LawConfig',
    'VARIANTS',
    'axis_in_world',
    'law_config_for',
]
