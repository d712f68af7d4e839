"""Hybrid geometric VSLAM observer on SLAM_n(3) (math spec §2-§6).

The state is X̂ = Ψ(R̂, p̂, η̂): camera pose and the positions of the map
landmarks seen so far. Three kinds of measurement enter (spec §2):

* map landmarks: body-frame positions y_i = Rᵀ(η_i − p) of landmarks whose
  positions are unknown and estimated;
* anchors: body-frame positions of fiducials with calibrated base-frame
  positions a_j (not in the state). They fix the gauge of §5 (fix F1);
* known directions d_l (e.g. gravity from an IMU on the end effector).

Variants (``ObserverConfig.variant``):

* ``hybrid`` (default): flow of §4 plus the jump of §6 about the anchor centroid;
* ``continuous``: the same flow, never jumps (stalls at the critical points of §6);
* ``paper``: the paper's eq. (20) as printed but with a scalar gain (C4):
  every landmark is a map landmark, anchors are ignored, and the jump
  candidates rotate the estimate about the origin. It shows the gauge problem
  of §5.2: R̃ stays constant and no jump is ever taken (C1, C2).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from vslam_control.errors import ConfigError
from vslam_control.method import kernels_observer
from vslam_control.method.estimator import SlamEstimator
from vslam_control.method.lie import SlamState, hat, rot

VARIANTS = ('hybrid', 'continuous', 'paper')
FRAME_ORIGINS = ('anchor_centroid', 'base')
_SECTION = 'observer_node'


@dataclass(frozen=True)
class ObserverConfig:
    """Observer gains and calibration; spec §4, §6, §9 give the defaults."""

    variant: str = 'hybrid'
    k_o: float = 2.0                 # scalar observer gain (C4)
    k_map: float = 2.0               # total map-landmark weight k̄, split over the visible ones (§4, §9)
    normalise_map_weights: bool = True
    k_anchor: float = 1.0            # weight of each anchor (§12: anchors carry all rotational information)
    k_direction: float = 1.0
    anchor_ids: tuple[int, ...] = ()
    anchor_positions: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))   # (m,3), base frame
    directions: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))         # (l,3), base frame, unit
    theta_o: float = 2.0 * math.pi / 3.0
    delta_fraction: float = 0.5      # δ_o = fraction · (1 − cos θ_o)(λ₁ + λ₂)  (§6)
    jump_dwell_s: float = 0.1        # after the visible anchor set changes, no jump until it has been stable this long
    stability_margin: float = 1.0    # enforce h·k_o·ρ < margin per exact step (§4 says < 2, use < 1)
    flow_step_target: float = 0.5    # h·k_o·ρ aimed for per sub-step: the flow over one frame is split this finely
    max_substeps: int = 50
    frame_origin: str = 'anchor_centroid'   # 'anchor_centroid' | 'base': where the correction's frame origin sits
    camera_period: float = 0.02      # nominal correction period, for the build-time check of §4
    paper_jump_angle: float = math.pi / 2.0   # θ of the paper's candidates Rot(qθ, ℓ)
    paper_jump_axis: tuple[float, float, float] = (0.0, 0.0, 1.0)
    paper_jump_count: int = 3
    paper_delta: float = 1.0


@dataclass
class CorrectionReport:
    """What one camera correction did; the observer status topic publishes these fields."""

    potential: float          # U(X̃) from measurements after any jump, before the flow step (§3, C3)
    potential_before_jump: float
    jumped: bool
    visible_map: int
    visible_anchors: int
    new_landmarks: int
    jump_enabled: bool
    gain_scale: float         # < 1 when the §4 stability bound clamped the gain
    substeps: int = 1         # exact flow steps this frame was integrated in


@dataclass(frozen=True)
class _AnchorGeometry:
    """Design constants of §6 for one set of visible anchors and directions."""

    c: np.ndarray
    eigenvalues: np.ndarray
    candidates_R: np.ndarray   # (3,3,3) R_j
    candidates_t: np.ndarray   # (3,3) t_j = (I − R_j)c
    delta_o: float
    gap: float                 # worst numerically evaluated decrease at the undesired critical points
    jump_enabled: bool
    rho: float                 # spectral radius of W⁻¹H for the anchor/direction part (§4 bound)


def anchor_geometry(a: np.ndarray, k_a: np.ndarray, d: np.ndarray, k_d: np.ndarray, theta_o: float,
                    delta_fraction: float) -> _AnchorGeometry:
    """Q, its eigenvectors, jump candidates and gaps for anchors a (m,3) and directions d (l,3) (spec §6)."""
    a1 = (a.T * k_a) @ a + (d.T * k_d) @ d
    b = k_a @ a if len(a) else np.zeros(3)
    dsum = float(np.sum(k_a))
    c = b / dsum if dsum > 0 else np.zeros(3)
    q = a1 - np.outer(b, b) / dsum if dsum > 0 else a1
    lam, vecs = np.linalg.eigh(q)
    bound = (1.0 - math.cos(theta_o)) * (lam[0] + lam[1])
    delta_o = delta_fraction * bound
    cand_r = np.stack([rot(theta_o, vecs[:, j]) for j in range(3)])
    cand_t = np.stack([(np.eye(3) - cand_r[j]) @ c for j in range(3)])
    # Rank test for λ₂ > 0 (§6) against the size of the weighted second moment A₁ plus the weights (1 m as the unit
    # length), not against tr Q: with one visible anchor Q is zero up to rounding, so a test relative to tr Q
    # passed on rounding noise, δ_o came out ~1e-15, and the observer jumped on every frame (issue 14: the 5 lost
    # estimates of the study, up to 73 jumps, were all a single anchor left in view).
    scale = float(np.trace(a1)) + dsum + float(np.sum(k_d))
    enabled = bool(lam[1] > 1e-9 * scale)
    # Re-evaluate the gap numerically at each undesired critical point X̃* = (Rot(π,v_k), (I−R*)c) (§6).
    gap = math.inf
    for k in range(3):
        rs = rot(math.pi, vecs[:, k])
        ps = (np.eye(3) - rs) @ c
        u0 = _error_potential(rs, ps, a, k_a, d, k_d)
        uj = min(_error_potential(rs @ cand_r[j], rs @ cand_t[j] + ps, a, k_a, d, k_d) for j in range(3))
        gap = min(gap, u0 - uj)
    # Stiffest mode of the linearised correction, W⁻¹H with W = diag(2I, I) (Frobenius metric on se(3)), §4.
    h = np.zeros((6, 6))
    for aj, kj in zip(a, k_a):
        bj = np.hstack((-hat(aj), np.eye(3)))
        h += kj * bj.T @ bj
    for dl, kl in zip(d, k_d):
        bl = np.hstack((-hat(dl), np.zeros((3, 3))))
        h += kl * bl.T @ bl
    w_isqrt = np.diag([1 / math.sqrt(2.0)] * 3 + [1.0] * 3)
    rho = float(np.linalg.eigvalsh(w_isqrt @ h @ w_isqrt)[-1]) if (len(a) or len(d)) else 0.0
    # The synergy guarantee of §6 holds for this set only if the numerically evaluated gap exceeds δ_o > 0:
    # a set that fails it (rank-deficient or nearly so) flows and never jumps.
    enabled = enabled and delta_o > 0 and gap > delta_o
    return _AnchorGeometry(c, lam, cand_r, cand_t, delta_o, gap, enabled, rho)


def _error_potential(r_e: np.ndarray, p_e: np.ndarray, a: np.ndarray, k_a: np.ndarray, d: np.ndarray,
                     k_d: np.ndarray) -> float:
    """U(X̃) = ½ tr((I−X̃)A(I−X̃)ᵀ) restricted to anchors and directions (spec §3)."""
    ra = a - a @ r_e.T - p_e
    rd = d - d @ r_e.T
    return 0.5 * float(np.sum(k_a * np.sum(ra * ra, axis=1)) + np.sum(k_d * np.sum(rd * rd, axis=1)))


def validate_observer_config(cfg: ObserverConfig) -> _AnchorGeometry | None:
    """Check gains and anchor geometry once, at build time; return the all-visible geometry."""
    if cfg.variant not in VARIANTS:
        raise ConfigError(f'{_SECTION}.variant',
                          f"unknown variant '{cfg.variant}' (choose one of {', '.join(VARIANTS)})")
    for key in ('k_o', 'k_map', 'k_anchor', 'k_direction', 'camera_period', 'stability_margin', 'paper_delta',
                'flow_step_target'):
        value = getattr(cfg, key)
        if not (math.isfinite(value) and value > 0):
            raise ConfigError(f'{_SECTION}.{key}', f'must be a finite number > 0 (got {value})')
    if cfg.flow_step_target > cfg.stability_margin:
        raise ConfigError(f'{_SECTION}.flow_step_target', f'must not exceed stability_margin ({cfg.stability_margin})')
    if not (isinstance(cfg.max_substeps, int) and 1 <= cfg.max_substeps <= 10000):
        raise ConfigError(f'{_SECTION}.max_substeps', f'must be an integer in [1, 10000] (got {cfg.max_substeps})')
    if not 0.0 < cfg.theta_o <= math.pi:
        raise ConfigError(f'{_SECTION}.theta_o', f'must be in (0, π] (got {cfg.theta_o})')
    if not (math.isfinite(cfg.jump_dwell_s) and cfg.jump_dwell_s >= 0):
        raise ConfigError(f'{_SECTION}.jump_dwell_s', f'must be a finite number >= 0 (got {cfg.jump_dwell_s})')
    if not 0.0 < cfg.delta_fraction < 1.0:
        raise ConfigError(f'{_SECTION}.delta_fraction', f'must be in (0, 1) (got {cfg.delta_fraction})')
    a = np.asarray(cfg.anchor_positions, dtype=float).reshape(-1, 3)
    if len(a) != len(cfg.anchor_ids):
        raise ConfigError(f'{_SECTION}.anchor_positions',
                          f'{len(a)} positions for {len(cfg.anchor_ids)} anchor ids')
    if len(set(cfg.anchor_ids)) != len(cfg.anchor_ids):
        raise ConfigError(f'{_SECTION}.anchor_ids', 'duplicate anchor ids')
    d = np.asarray(cfg.directions, dtype=float).reshape(-1, 3)
    if np.any(~np.isfinite(a)) or np.any(~np.isfinite(d)):
        raise ConfigError(f'{_SECTION}.anchor_positions', 'non-finite anchor position or direction')
    if cfg.frame_origin not in FRAME_ORIGINS:
        raise ConfigError(f'{_SECTION}.frame_origin',
                          f"unknown frame origin '{cfg.frame_origin}' (choose one of {', '.join(FRAME_ORIGINS)})")
    if cfg.variant == 'paper':
        rho = _map_rho(cfg, 1)
        _check_stability(cfg, rho)
        return None
    a = a - correction_origin(cfg)
    geom = anchor_geometry(a, np.full(len(a), cfg.k_anchor), d, np.full(len(d), cfg.k_direction),
                           cfg.theta_o, cfg.delta_fraction)
    if not geom.jump_enabled or not geom.delta_o > 0 or not geom.gap > geom.delta_o:
        raise ConfigError(f'{_SECTION}.anchor_positions',
                          f'anchors too few or collinear: synergy gap (1−cos θ_o)(λ₁+λ₂) = '
                          f'{(1 - math.cos(cfg.theta_o)) * (geom.eigenvalues[0] + geom.eigenvalues[1]):.3g} is not '
                          'positive; need ≥ 3 non-collinear anchors, or 2 anchors + 1 direction (spec §5.3, §6)')
    _check_stability(cfg, _map_rho(cfg, 1) + geom.rho)
    return geom


def measurement_potential(s: SlamState, cols, y, k_i, a, b_anchor, k_a, d, b_dir, k_d) -> float:
    """U = ½ Σ k ‖r − X̂b‖² from measurements only (spec §3, C3).

    ``cols``: state columns (integers) of the visible map landmarks, ``y`` (3,k) their body-frame measurements,
    weight k_i each; anchors ``a`` (m,3) seen as ``b_anchor`` (m,3), weights ``k_a``; directions ``d`` seen as
    ``b_dir`` (kernels_observer.measurement_potential).
    """
    return kernels_observer.measurement_potential(s.R, s.p, s.eta, np.asarray(cols, dtype=np.int64), _f64(y),
                                                  float(k_i), _f64(a), _f64(b_anchor), _f64(k_a), _f64(d), _f64(b_dir),
                                                  _f64(k_d))


def _f64(x) -> np.ndarray:
    return np.asarray(x, dtype=float)


def correction_origin(cfg: ObserverConfig) -> np.ndarray:
    """Origin of the frame in which the correction is computed.

    The potential U depends only on the inertial residuals ε, which do not change when the inertial
    origin moves, but the Frobenius metric of the correction Δ does: with the base origin metres away
    from the anchors, the rotation-translation coupling makes the discrete step of §4 stiff (ρ grows
    with ‖c‖²). Computing Δ about the anchor centroid keeps the same U, the same critical points and
    U̇ ≤ 0, and lets the gain be several times larger for the same stability bound.
    """
    a = np.asarray(cfg.anchor_positions, dtype=float).reshape(-1, 3)
    if cfg.variant == 'paper' or cfg.frame_origin == 'base' or len(a) == 0:
        return np.zeros(3)
    return a.mean(axis=0)


def _map_rho(cfg: ObserverConfig, n_visible: int) -> float:
    """Spectral bound of the map-landmark modes, max_i k_i + Σ k_i (spec §4)."""
    if cfg.normalise_map_weights:
        return cfg.k_map / max(n_visible, 1) + cfg.k_map
    return cfg.k_map * (n_visible + 1)


def _check_stability(cfg: ObserverConfig, rho: float) -> None:
    value = cfg.camera_period * cfg.k_o * rho / cfg.max_substeps
    if value >= cfg.stability_margin:
        raise ConfigError(f'{_SECTION}.k_o',
                          f'discrete stability bound violated: camera_period·k_o·ρ/max_substeps = {value:.3g} ≥ '
                          f'{cfg.stability_margin} (spec §4); lower k_o or the weights, or raise max_substeps')


class VslamObserver(SlamEstimator):
    """The observer of spec §4-§6 with landmarks that come and go.

    Usage per control step: :meth:`propagate` with the measured body twist; on
    camera steps first :meth:`correct` with that frame's measurements.
    """

    def __init__(self, cfg: ObserverConfig, R0: np.ndarray, p0: np.ndarray):
        self._geometry_all = validate_observer_config(cfg)
        self.cfg = cfg
        self._origin = correction_origin(cfg)
        anchor_pos = {int(i): np.asarray(a, dtype=float) - self._origin
                      for i, a in zip(cfg.anchor_ids, np.asarray(cfg.anchor_positions).reshape(-1, 3))}
        if cfg.variant == 'paper':
            anchor_pos = {}   # the paper's observer has landmark-only measurements (C1)
        super().__init__(R0, p0, anchor_pos, cfg.directions)
        self._geometry_cache: dict[tuple[tuple[int, ...], int], _AnchorGeometry] = {}
        axis = np.asarray(cfg.paper_jump_axis, dtype=float)
        self._paper_candidates = np.array([rot(q * cfg.paper_jump_angle, axis / np.linalg.norm(axis))
                                           for q in range(1, cfg.paper_jump_count + 1)]).reshape(-1, 3, 3)
        self._t_last: float | None = None
        self._jump_set: tuple | None = None       # the visible anchor ids and direction count of the last frame
        self._jump_set_since = -math.inf          # when that set appeared (-inf: the first set needs no dwell)
        self.jumps = 0
        self.gain_clamps = 0
        self.last_report: CorrectionReport | None = None

    # ------------------------------------------------------------------ accessors
    def reconfigure(self, cfg: ObserverConfig) -> None:
        """New gains for a running observer; raises ConfigError (and keeps the old ones) if they are invalid."""
        if cfg.variant != self.cfg.variant or cfg.anchor_ids != self.cfg.anchor_ids:
            raise ConfigError(f'{_SECTION}.variant', 'variant and anchors cannot change while running')
        geometry = validate_observer_config(cfg)
        self.cfg, self._geometry_all = cfg, geometry
        self._geometry_cache.clear()

    def snapshot(self) -> tuple:
        """Everything :meth:`correct` may change, for :meth:`restore`."""
        return (self.state.copy(), dict(self._columns), list(self._landmark_ids), self._t_last, self.jumps,
                self._jump_set, self._jump_set_since)

    def restore(self, snap: tuple) -> None:
        state, columns, ids, t_last, jumps, jump_set, since = snap
        self.state, self._columns, self._landmark_ids, self._t_last, self.jumps = state, columns, ids, t_last, jumps
        self._jump_set, self._jump_set_since = jump_set, since

    def design_geometry(self) -> _AnchorGeometry | None:
        """The §6 constants for the full anchor set (None for the paper variant)."""
        return self._geometry_all

    # ------------------------------------------------------------------ flow
    def propagate(self, z: np.ndarray, dt: float) -> None:
        """X̂ ← X̂ exp(dt V(ω, v, 0)): exact for a body twist held over dt (spec §4;
        kernels_observer.observer_propagate)."""
        s = self.state
        r, p = np.empty((3, 3)), np.empty(3)
        kernels_observer.observer_propagate(s.R, s.p, z, float(dt), r, p)
        s.R, s.p = r, p

    def correct(self, t: float, ids: np.ndarray, points: np.ndarray,
                directions: np.ndarray | None = None) -> CorrectionReport:
        """Apply one camera frame: ids (k,), body-frame points (k,3), measured directions (l,3) (spec §4, §6)."""
        cfg = self.cfg
        fr = self._split(ids, points, directions)
        dt = cfg.camera_period if self._t_last is None else max(t - self._t_last, 0.0)
        self._t_last = t
        s = self.state
        origin = self._origin
        s.p = s.p - origin                 # work in the correction frame (see correction_origin)
        s.eta = s.eta - origin[:, None]

        map_ids, y, anchor_ids = fr.map_ids, fr.y.T, fr.anchor_ids      # y: (3, k_map)
        a, b_anchor, d, b_dir = fr.a, fr.b_anchor, fr.d, fr.b_dir

        # First sighting: initialise from the current estimate, η̂_i = p̂ + R̂y_i (spec §5.3, F2).
        cols = self._lookup(map_ids)
        new = np.flatnonzero(cols < 0)
        if len(new):
            cols[new] = self._append_landmarks(map_ids[new])
            init = s.p[:, None] + s.R @ y[:, new]
            s.eta = np.hstack((s.eta, init))
        n_vis = len(cols)
        k_i = (cfg.k_map / n_vis if cfg.normalise_map_weights else cfg.k_map) if n_vis else 0.0
        k_a = np.full(len(a), cfg.k_anchor)
        k_d = np.full(len(d), cfg.k_direction)

        anchor_list = anchor_ids.tolist()
        set_key = (tuple(sorted(anchor_list)), len(d))       # the visible anchor set and the direction count
        geom = None
        if cfg.variant != 'paper' and (len(a) or len(d)):
            geom = self._geometry(set_key, anchor_list, a, k_a, d, k_d)

        u_before = self._potential(s, cols, y, k_i, a, b_anchor, k_a, d, b_dir, k_d)
        jumped = False
        # Dwell on the set the jump test uses (issue 14): for a fixed set S, flows do not raise U_S and a jump
        # lowers it by at least δ_o(S) (its gap is verified in anchor_geometry), so at most U_S/δ_o(S) jumps happen
        # per set. An anchor flickering at the edge of the view would restart that count on every frame; requiring
        # the set to be unchanged for jump_dwell_s bounds the jumps by the number of set epochs that last that long.
        if set_key != self._jump_set:
            if self._jump_set is not None:
                self._jump_set_since = t
            self._jump_set = set_key
        settled = t - self._jump_set_since >= cfg.jump_dwell_s - 1e-9      # frame stamps: 0.12 − 0.02 < 0.1
        if cfg.variant == 'hybrid' and geom is not None and geom.jump_enabled and settled:
            jumped = self._hybrid_jump(u_before, geom, cols, y, k_i, a, b_anchor, k_a, d, b_dir, k_d)
        elif cfg.variant == 'paper' and n_vis:
            jumped = self._paper_jump(u_before, cols, y, k_i)
        s = self.state
        u_now = u_before if not jumped else self._potential(s, cols, y, k_i, a, b_anchor, k_a, d, b_dir, k_d)

        # Integrate the flow X̃̇ = X̃Δ(X̃) over dt in exact steps of §4. Between frames X̃ is constant
        # (propagation is exact), so re-evaluating the residuals of this frame after each sub-step integrates
        # the continuous flow; each sub-step keeps h·k_o·ρ below the discrete stability bound.
        rho = (_map_rho(cfg, n_vis) if n_vis else 0.0) + (geom.rho if geom is not None else 0.0)
        k_o, gain_scale, n_sub = cfg.k_o, 1.0, 1
        if rho > 0 and dt > 0:
            n_sub = max(1, math.ceil(dt * k_o * rho / cfg.flow_step_target))
            if n_sub > cfg.max_substeps:
                n_sub = cfg.max_substeps
                if dt / n_sub * k_o * rho >= cfg.stability_margin:
                    gain_scale = 0.999 * cfg.stability_margin * n_sub / (dt * k_o * rho)
                    k_o *= gain_scale
                    self.gain_clamps += 1
        if dt > 0:
            s.R = s.R.copy()                       # the flow updates R̂, p̂ and η̂ in place (p̂, η̂ are this frame's)
            kernels_observer.observer_flow(s.R, s.p, s.eta, cols, y, float(k_i), a, b_anchor, k_a, d, b_dir, k_d,
                                           dt / n_sub, float(k_o), n_sub)

        s.p = s.p + origin
        s.eta = s.eta + origin[:, None]
        report = CorrectionReport(potential=u_now, potential_before_jump=u_before, jumped=jumped,
                                  visible_map=n_vis, visible_anchors=len(a), new_landmarks=len(new),
                                  jump_enabled=bool(geom is not None and geom.jump_enabled),
                                  gain_scale=gain_scale, substeps=n_sub)
        self.last_report = report
        return report

    # ------------------------------------------------------------------ internals
    def _geometry(self, key: tuple, key_ids: list[int], a, k_a, d, k_d) -> _AnchorGeometry:
        """§6 constants for the visible anchor set (``key``: its sorted ids and the direction count; ``key_ids``: the
        ids in the order of ``a``), cached by set (spec §12)."""
        geom = self._geometry_cache.get(key)
        if geom is None:
            order = np.argsort(key_ids)
            geom = anchor_geometry(a[order], k_a[order], d, k_d, self.cfg.theta_o, self.cfg.delta_fraction)
            self._geometry_cache[key] = geom
        return geom

    @staticmethod
    def _potential(s: SlamState, cols, y, k_i, a, b_anchor, k_a, d, b_dir, k_d) -> float:
        return kernels_observer.measurement_potential(s.R, s.p, s.eta, cols, y, k_i, a, b_anchor, k_a, d, b_dir, k_d)

    def _hybrid_jump(self, u0, geom: _AnchorGeometry, cols, y, k_i, a, b_anchor, k_a, d, b_dir, k_d) -> bool:
        """Jump to the best rigid rotation of the whole estimated scene about c if it lowers U by δ_o (§6)."""
        s = self.state
        # The candidates R̂_j = R_jᵀR̂, p̂_j = R_jᵀ(p̂ − t_j), evaluated together (kernels_observer.jump_potentials).
        u_j = np.empty(len(geom.candidates_R))
        u_map = kernels_observer.jump_potentials(s.R, s.p, s.eta, cols, y, k_i, a, b_anchor, k_a, d, b_dir, k_d,
                                                 geom.candidates_R, geom.candidates_t, u_j)
        best_j = int(np.argmin(u_j))
        if u0 - (u_map + float(u_j[best_j])) < geom.delta_o:
            return False
        rj, tj = geom.candidates_R[best_j], geom.candidates_t[best_j]
        # X̂⁺ = X_j⁻¹ X̂ = Ψ(R_jᵀR̂, R_jᵀ(p̂ − t_j), R_jᵀ(η̂_i − t_j))  (spec §6)
        r, p, eta = np.empty((3, 3)), np.empty(3), np.empty_like(s.eta)
        kernels_observer.rigid_inverse_apply(rj, tj, s.R, s.p, r, p)
        kernels_observer.rigid_inverse_apply_map(rj, tj, s.eta, eta)
        s.R, s.p, s.eta = r, p, eta
        self.jumps += 1
        return True

    def _paper_jump(self, u0, cols, y, k_i) -> bool:
        """The paper's eq. (20) jump: X̂⁺ = Ψ(Rot(qθ, ℓ), 0, 0) X̂ when U − min_q U_q ≥ δ.

        With landmark-only measurements U_q = U for every q, so this never fires (spec §5.2, C2).
        """
        s = self.state
        u_q = np.empty(len(self._paper_candidates))
        kernels_observer.paper_jump_potentials(s.R, s.p, s.eta, cols, y, k_i, self._paper_candidates, u_q)
        best_u, best_r = math.inf, None
        for rq, uq in zip(self._paper_candidates, u_q.tolist()):
            if uq < best_u:
                best_u, best_r = uq, rq
        if best_r is None or u0 - best_u < self.cfg.paper_delta:
            return False
        s.R, s.p, s.eta = best_r @ s.R, best_r @ s.p, best_r @ s.eta
        self.jumps += 1
        return True
