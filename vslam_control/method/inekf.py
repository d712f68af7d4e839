"""Right-invariant EKF for the same SLAM problem: the Kalman-type baseline the observer is compared with.

After Barrau & Bonnabel (the right-invariant EKF-SLAM of "An EKF-SLAM algorithm with consistency properties",
2015, and "The invariant extended Kalman filter as a stable observer", IEEE TAC 2017) with the state layout of
Hartley et al.'s contact-aided InEKF: the state is the same X = Ψ(R, p, η) ∈ SLAM_n(3) the observer estimates
(an element of SE_{1+n}(3)), propagated with the same measured body twist and corrected with the same landmark,
anchor and direction measurements, plus a covariance P of the right-invariant error.

Error and linearisation. e = X̂X⁻¹ = exp(ξ), ξ = (ξ_R, ξ_p, ξ_1 … ξ_n) ∈ R^{6+3n}. With Ẋ = X V(ω, v, 0) the
error has no deterministic dynamics (A = 0); twist noise enters through Ad_X̂: ξ̇ = −Ad_X̂ w, so per step
P += σ_ω² dt² S Sᵀ + σ_v² dt² E_p E_pᵀ with S = [I; p̂^∧; η̂_1^∧; …] (R̂ cancels). The innovations of the
body-frame measurements are linear in ξ with state-independent Jacobians:

* map landmark i, y = Rᵀ(η_i − p):  z = R̂y − (η̂_i − p̂) ≈ ξ_p − ξ_i;
* anchor a_j,      b = Rᵀ(a_j − p):  z = R̂b − (a_j − p̂) ≈ −a_j^∧ ξ_R + ξ_p;
* direction d_l,   b = Rᵀd_l:         z = R̂b − d_l ≈ −d_l^∧ ξ_R.

Update: K = P Hᵀ(H P Hᵀ + N)⁻¹, X̂ ← exp(−Kz) X̂ (a left multiplication, as the observer's corrections, so
latency.DelayedCorrection applies to it), P ← (I − KH) P (I − KH)ᵀ + K N Kᵀ. A landmark seen for the first time
is initialised at p̂ + R̂y with ξ_new = ξ_p + R̂v (its cross-covariances copied from ξ_p) and not used again in
that frame. The Joseph form is SPD only in exact arithmetic: when its round-off is not negligible (a huge initial
covariance along a direction no measurement reaches, e.g. the map's gauge without anchors) an indefinite P is
projected back (InvariantEKF._keep_positive_definite; never reached with the defaults).

The process-noise integral is accumulated in O(1) per control step (∫p̂ and ∫p̂p̂ᵀ; η̂ only changes at
corrections) and added to P when a frame arrives, so propagation costs the same as the observer's.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from vslam_control.errors import ConfigError
from vslam_control.method.estimator import SlamEstimator
from vslam_control.method.lie import exp_so3, hat, left_jacobian_so3, se3_exp
from vslam_control.method.observer import CorrectionReport, measurement_potential

_SECTION = 'observer_node'
_EPS = float(np.finfo(float).eps)


@dataclass(frozen=True)
class InekfConfig:
    anchor_ids: tuple[int, ...] = ()
    anchor_positions: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    directions: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    # Defaults = scenario/schema.py's inekf_* (docs/study/inekf_sweep.json, `bench/inekf_sweep.py --runs 12
    # --noisy-runs 15 --confirm-runs 40 --confirm-noisy-runs 15`): the InEKF at its best on the study's draws.
    twist_noise_angular: float = 0.5       # assumed std of the measured ω per control sample [rad/s]
    twist_noise_linear: float = 0.5        # assumed std of the measured v per control sample [m/s]
    landmark_noise_m: float = 0.1          # assumed std per axis of a landmark measurement
    anchor_noise_m: float = 0.003
    direction_noise: float = 0.01
    initial_rotation_std_rad: float = 1.0  # (the sweep: no effect from 0.1 to 10 rad and 0.1 to 10 m)
    initial_position_std_m: float = 1.0
    # weights of the reported measurement potential U (the same U as the observer's, for the controller's hold)
    k_map: float = 20.0
    normalise_map_weights: bool = True
    k_anchor: float = 5.0
    k_direction: float = 1.0


def validate_inekf_config(cfg: InekfConfig) -> None:
    for name in ('landmark_noise_m', 'anchor_noise_m', 'direction_noise', 'initial_rotation_std_rad',
                 'initial_position_std_m'):
        v = getattr(cfg, name)
        if not (math.isfinite(v) and v > 0):
            raise ConfigError(f'{_SECTION}.inekf_{name}', f'must be a positive number (got {v})')
    for name in ('twist_noise_angular', 'twist_noise_linear'):
        v = getattr(cfg, name)
        if not (math.isfinite(v) and v >= 0):
            raise ConfigError(f'{_SECTION}.inekf_{name}', f'must be >= 0 (got {v})')


class InvariantEKF(SlamEstimator):
    """The estimator interface of :class:`~vslam_control.method.observer.VslamObserver`, with a covariance."""

    def __init__(self, cfg: InekfConfig, R0: np.ndarray, p0: np.ndarray):
        validate_inekf_config(cfg)
        self.cfg = cfg
        super().__init__(R0, p0, {int(i): np.asarray(a, dtype=float) for i, a in
                                  zip(cfg.anchor_ids, np.asarray(cfg.anchor_positions).reshape(-1, 3))}, cfg.directions)
        self.P = np.diag(np.array([cfg.initial_rotation_std_rad ** 2] * 3 + [cfg.initial_position_std_m ** 2] * 3,
                                  dtype=float))      # float even for integer stds (P is updated in place)
        self._acc = (0.0, np.zeros(3), np.zeros((3, 3)))     # Σdt², Σdt² p̂, Σdt² p̂p̂ᵀ since the last frame
        self.jumps = 0                     # an EKF never jumps; kept for the common interface
        self.gain_clamps = 0
        self.covariance_repairs = 0        # updates whose round-off made P indefinite (_keep_positive_definite)
        self.last_report: CorrectionReport | None = None

    # ------------------------------------------------------------------ the common estimator interface
    def design_geometry(self):
        return None

    def reconfigure(self, cfg: InekfConfig) -> None:
        """New noise parameters for a running filter (the state and covariance stay)."""
        if cfg.anchor_ids != self.cfg.anchor_ids:
            raise ConfigError(f'{_SECTION}.anchor_ids', 'anchors cannot change while running')
        validate_inekf_config(cfg)
        self.cfg = cfg

    def snapshot(self) -> tuple:
        a = self._acc
        return (self.state.copy(), self.P.copy(), dict(self._columns), list(self._landmark_ids),
                (a[0], a[1].copy(), a[2].copy()))

    def restore(self, snap: tuple) -> None:
        self.state, self.P, self._columns, self._landmark_ids, self._acc = snap

    def is_finite(self) -> bool:
        return super().is_finite() and bool(np.all(np.isfinite(self.P)))

    @property
    def dimension(self) -> int:
        return 6 + 3 * len(self._landmark_ids)

    # ------------------------------------------------------------------ propagation
    def propagate(self, z: np.ndarray, dt: float) -> None:
        """Mean X̂ ← X̂ exp(dt V(ω, v, 0)) (exact for a held twist); the noise integral is accumulated."""
        s = self.state
        w = dt * dt                    # per-sample noise std σ: the integrated error over dt has variance σ²dt²
        t_w, p1, p2 = self._acc
        self._acc = (t_w + w, p1 + w * s.p, p2 + w * np.outer(s.p, s.p))
        dr, dp = se3_exp(dt * z)
        s.p = s.p + s.R @ dp
        s.R = s.R @ dr

    def _add_process_noise(self) -> None:
        """P += σ_ω² ∫S Sᵀ + σ_v² ∫E_p E_pᵀ over the steps since the last frame (module docstring)."""
        t_w, p1, p2 = self._acc
        if t_w == 0.0:
            return
        cfg = self.cfg
        n = len(self._landmark_ids)
        q = np.zeros((6 + 3 * n, 6 + 3 * n))
        q[0:3, 0:3] = t_w * np.eye(3)
        hp1 = hat(p1)
        q[0:3, 3:6] = -hp1
        q[3:6, 0:3] = hp1
        q[3:6, 3:6] = np.trace(p2) * np.eye(3) - p2
        if n:
            s_eta = _hat_rows(self.state.eta.T).reshape(3 * n, 3)      # S's landmark rows: η̂_i^∧ stacked
            q[0:3, 6:] = t_w * s_eta.T                                # ∫ I (η̂_i^∧)ᵀ
            q[3:6, 6:] = hp1 @ s_eta.T                                # ∫ p̂^∧ (η̂_i^∧)ᵀ
            q[6:, 0:3] = q[0:3, 6:].T
            q[6:, 3:6] = q[3:6, 6:].T
            q[6:, 6:] = t_w * (s_eta @ s_eta.T)
        q *= cfg.twist_noise_angular ** 2
        q[3:6, 3:6] += (cfg.twist_noise_linear ** 2 * t_w) * np.eye(3)
        self.P = self.P + q
        self._acc = (0.0, np.zeros(3), np.zeros((3, 3)))

    # ------------------------------------------------------------------ correction
    def correct(self, t: float, ids: np.ndarray, points: np.ndarray,
                directions: np.ndarray | None = None) -> CorrectionReport:
        cfg = self.cfg
        self._add_process_noise()
        s = self.state
        fr = self._split(ids, points, directions)
        map_ids, y, a, b_anchor, d, b_dir = fr.map_ids, fr.y, fr.a, fr.b_anchor, fr.d, fr.b_dir

        all_cols = self._lookup(map_ids)
        known = all_cols >= 0
        cols = all_cols[known]
        n_vis = len(map_ids)
        k_i = (cfg.k_map / n_vis if cfg.normalise_map_weights else cfg.k_map) if n_vis else 0.0
        k_a = np.full(len(a), cfg.k_anchor)
        k_d = np.full(len(d), cfg.k_direction)
        u_before = measurement_potential(s, cols, y[known].T, k_i, a, b_anchor, k_a, d, b_dir, k_d)
        new = len(map_ids) - int(np.count_nonzero(known))

        dim = self.dimension
        m_map, m_anc, m_dir = len(cols), len(a), len(d)
        rows = 3 * (m_map + m_anc + m_dir)
        if rows:
            h = np.zeros((rows, dim))
            z = np.empty(rows)
            noise = np.empty(rows)
            r = 0
            if m_map:
                # z = R̂y − (η̂_i − p̂) ≈ ξ_p − ξ_i
                z[: 3 * m_map] = (y[known] @ s.R.T - (s.eta[:, cols].T - s.p)).reshape(-1)
                blk = np.arange(3 * m_map)
                h[blk, 3 + blk % 3] = 1.0
                h[blk, 6 + 3 * np.repeat(cols, 3) + blk % 3] = -1.0
                noise[: 3 * m_map] = cfg.landmark_noise_m ** 2
                r = 3 * m_map
            if m_anc:
                # z = R̂b − (a − p̂) ≈ −a^∧ ξ_R + ξ_p
                z[r: r + 3 * m_anc] = (b_anchor @ s.R.T - (a - s.p)).reshape(-1)
                h[r: r + 3 * m_anc, 0:3] = -_hat_rows(a).reshape(3 * m_anc, 3)
                h[r: r + 3 * m_anc, 3:6] = np.tile(np.eye(3), (m_anc, 1))
                noise[r: r + 3 * m_anc] = cfg.anchor_noise_m ** 2
                r += 3 * m_anc
            if m_dir:
                # z = R̂b − d ≈ −d^∧ ξ_R
                z[r:] = (b_dir @ s.R.T - d).reshape(-1)
                h[r:, 0:3] = -_hat_rows(d).reshape(3 * m_dir, 3)
                noise[r:] = cfg.direction_noise ** 2
            ph = self.P @ h.T
            innov = h @ ph
            innov[np.diag_indices(rows)] += noise
            gain = np.linalg.solve(innov, ph.T).T                   # K = P Hᵀ S⁻¹ (S symmetric)
            self._apply(-(gain @ z))
            ikh = np.eye(dim) - gain @ h
            roundoff = _EPS * dim * float(np.max(np.abs(self.P)))       # the products' round-off scale
            self.P = ikh @ self.P @ ikh.T + (gain * noise) @ gain.T   # Joseph form: SPD in exact arithmetic
            self.P = 0.5 * (self.P + self.P.T)
            if roundoff > 1e-6 * float(np.min(noise)):
                self._keep_positive_definite(roundoff)

        if new:
            self._add_landmarks(map_ids[~known], y[~known])
        report = CorrectionReport(potential=u_before, potential_before_jump=u_before, jumped=False,
                                  visible_map=n_vis, visible_anchors=len(a), new_landmarks=new, jump_enabled=False,
                                  gain_scale=1.0, substeps=1)
        self.last_report = report
        return report

    def _keep_positive_definite(self, floor: float) -> None:
        """Round-off guard of the update. With a large covariance along directions no measurement reaches (no
        anchors: the map's gauge, ~initial_position_std_m² forever) the Joseph form cancels catastrophically: its
        round-off, ε·dim·max|P|, exceeds the smallest eigenvalues (the well-measured relative directions) and P
        loses definiteness. Checked only when that round-off is not negligible against the measurement noise
        (never with the defaults: P is bit-identical there); an indefinite P is projected back onto the SPD
        cone, its eigenvalues clamped to ``floor``, the round-off scale (conservative: never smaller)."""
        try:
            np.linalg.cholesky(self.P)
            return
        except np.linalg.LinAlgError:
            pass
        w, v = np.linalg.eigh(self.P)
        self.P = (v * np.maximum(w, floor)) @ v.T
        self.P = 0.5 * (self.P + self.P.T)
        self.covariance_repairs += 1

    def _apply(self, xi: np.ndarray) -> None:
        """X̂ ← exp(ξ) X̂ on SE_{1+n}(3): rotation exp(ξ_R), translations J_l(ξ_R)ξ_p and J_l(ξ_R)ξ_i."""
        s = self.state
        r_c = exp_so3(xi[0:3])
        jl = left_jacobian_so3(xi[0:3])
        s.R = r_c @ s.R
        s.p = r_c @ s.p + jl @ xi[3:6]
        if s.eta.shape[1]:
            s.eta = r_c @ s.eta + jl @ xi[6:].reshape(-1, 3).T

    def _add_landmarks(self, ids: np.ndarray, y: np.ndarray) -> None:
        """η̂_new = p̂ + R̂y; ξ_new = ξ_p + R̂v: copy the ξ_p rows and columns, add the measurement noise."""
        s = self.state
        k = len(ids)
        old = self.dimension
        s.eta = np.hstack((s.eta, s.p[:, None] + s.R @ y.T))
        self._append_landmarks(ids)
        sel = np.r_[np.arange(old), np.tile(np.arange(3, 6), k)]     # new block rows are copies of ξ_p
        p_new = self.P[np.ix_(sel, sel)]
        p_new[old:, old:] += self.cfg.landmark_noise_m ** 2 * np.eye(3 * k)
        self.P = p_new


def _hat_rows(v: np.ndarray) -> np.ndarray:
    """(k,3) vectors → (k,3,3) skew matrices, vectorised."""
    out = np.zeros((len(v), 3, 3))
    out[:, 0, 1], out[:, 0, 2], out[:, 1, 2] = -v[:, 2], v[:, 1], -v[:, 0]
    out[:, 1, 0], out[:, 2, 0], out[:, 2, 1] = v[:, 2], -v[:, 1], v[:, 0]
    return out
