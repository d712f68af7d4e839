"""Computed-torque task-space controller: the hybrid law of spec §7 mapped to joint torques (spec §8).

τ = M(q) q̈* + C(q, q̇)q̇ + g(q) + F̂(q̇) with q̈* = J⁺(a_cmd − J̇q̇), evaluated as one RNEA call. J⁺ is a damped
least-squares inverse that is exact away from singularities. For an arm with more than 6 joints a joint posture
task acts in the null space of J (q̈* += N q̈₀, spec §8); with 6 joints it is skipped. The pose used by the law is
the observer's estimate; the twist is z = J(q)q̇ from the encoders (spec §12). Before the observer has converged
the controller can hold the start pose in joint space (start-up hold), so that an unconverged estimate cannot
swing the camera away from the landmarks.

Non-finite values are counted where they arise, on the raw computed torque of every branch (law, hold, safe
mode) before anything is sanitised; a non-finite law output a_cmd or q̈* always reaches that torque. Such a step
sends the fallback instead (gravity compensation plus joint damping; zeros only when q itself is not finite), so
no non-finite torque ever leaves :meth:`TaskSpaceController.step`, and ``raw_nonfinite_count`` says how often
that was needed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from vslam_control.method import kernels_control
from vslam_control.method.control_laws import TaskSpaceLaw
from vslam_control.method.law_config import LawConfig
from vslam_control.method.robot import Friction, Kinematics, RobotModel
from vslam_control.method.trajectory import SquareTrajectory


def safe_hold_torque(robot, q: np.ndarray, dq: np.ndarray, bandwidth: float) -> np.ndarray:
    """Gravity compensation plus joint damping, the torque that holds the arm safely without any estimate.

    τ = rnea(q, q̇, −ω q̇) (ω = ``bandwidth``). A joint velocity that is not finite is taken as 0 (gravity
    compensation still holds the arm); with a non-finite q nothing sensible exists and zeros are returned. The
    controller sends it in safe mode and as its fallback; a realtime simulator applies it itself when its command
    topic cannot be trusted (an intrusion).
    """
    if not np.isfinite(q).all():
        return np.zeros_like(q)
    if not np.isfinite(dq).all():
        dq = np.where(np.isfinite(dq), dq, 0.0)
    return robot.rnea(q, dq, -bandwidth * dq)


@dataclass(frozen=True)
class ControllerConfig:
    law: LawConfig
    dls_threshold: float = 0.05
    dls_lambda_max: float = 0.05
    startup_hold: bool = True
    hold_release_potential: float = 1e-6
    hold_max_s: float = 15.0
    hold_bandwidth: float = 5.0
    estimate_timeout_s: float = 0.05
    rehold_potential: float = 0.1
    # Null-space posture task of redundant arms (nv > 6; spec §8): q̈₀ = k_p(q_posture − q) − k_d q̇.
    nullspace_stiffness: float = 25.0
    nullspace_damping: float = -1.0          # negative: 2√k_p (critical damping)
    nullspace_posture: str = 'start'         # 'start': q at the first step; 'centre': the middle of the limits
    nullspace_projector: str = 'damped'      # 'damped': N = I − J⁺J; 'dynamic': N = I − J̄J, J̄ = M⁻¹Jᵀ(JM⁻¹Jᵀ)⁻¹


@dataclass(slots=True)
class ControlOutput:
    tau: np.ndarray
    saturated: bool
    potential: float
    mode: int
    jumped: bool
    holding: bool
    reference_R: np.ndarray
    reference_p: np.ndarray
    nonfinite: bool          # a raw value (the law's a_cmd or the computed τ) was NaN/Inf: the fallback was sent
    safe_mode: bool = False  # the estimate was stale: gravity compensation + joint damping
    applied: str = 'law'     # what τ is: 'law', 'hold', 'safe', or, after a non-finite raw value, 'fallback'/'zeros'


def damped_pinv_solve(J: np.ndarray, b: np.ndarray, threshold: float, lambda_max: float) -> tuple[np.ndarray, float]:
    """x = Jᵀ(JJᵀ + λ²I)⁻¹b with λ rising smoothly as σ_min falls below ``threshold`` (Nakamura-Hanafusa).

    Returns x and a lower bound of σ_min that is exact whenever λ > 0. Away from singularities λ = 0 and
    x = J⁻¹b exactly (the law stays exact). The common case costs one 6×6 inverse: σ_min = 1/‖J⁻¹‖₂ ≥ 1/‖J⁻¹‖_F,
    so 1/‖J⁻¹‖_F ≥ threshold proves λ = 0. Otherwise σ_min² is the smallest eigenvalue of JJᵀ (cheaper than an SVD).
    """
    square = J.shape[0] == J.shape[1]
    if square:
        x = np.empty(J.shape[0])
        bound_sq = kernels_control.inverse_solve(J, b, x)      # ‖J⁻¹‖_F² (inf: singular), so σ_min ≥ 1/sqrt(bound_sq)
        if bound_sq * threshold * threshold <= 1.0:
            return x, 1.0 / math.sqrt(bound_sq)
    jjt = J @ J.T
    s2_min = max(float(np.linalg.eigvalsh(jjt)[0]), 0.0)
    s_min = math.sqrt(s2_min)
    if s_min >= threshold and square:
        return np.linalg.solve(J, b), s_min
    lam2 = lambda_max**2 * (1.0 - (s_min / threshold) ** 2) if s_min < threshold else 0.0
    return J.T @ np.linalg.solve(jjt + lam2 * np.eye(J.shape[0]), b), s_min


class TaskSpaceController:
    """One controller step per control period: reference, hybrid law, computed torque, limits."""

    def __init__(self, robot: RobotModel, law: TaskSpaceLaw, trajectory: SquareTrajectory,
                 cfg: ControllerConfig, friction: Friction):
        self.robot = robot
        self.law = law
        self.trajectory = trajectory
        self.cfg = cfg
        self.friction = friction
        self.tau_max = robot.tau_max
        self._fc = np.vstack((friction.viscous, friction.coulomb, robot.tau_max))    # kernels_control.computed_torque
        self.q_hold: np.ndarray | None = None
        self.holding = cfg.startup_hold
        self.hold_started: float | None = None     # set at the first step: the start-up hold begins there
        self.reholds = 0
        self.converged_once = False
        self.hold_release_time: float | None = None if cfg.startup_hold else 0.0
        self.jumps = 0
        self.nonfinite_count = 0          # steps whose torque was replaced because it was not finite
        self.raw_nonfinite_count = 0      # steps with a non-finite raw value (a_cmd or τ, before sanitising)
        self.zero_torque_count = 0        # of those, steps with no finite fallback either (q not finite): zeros sent
        self.saturated_steps = 0
        self.observer_potential: float | None = None
        # Null-space posture task (spec §8). Only an arm with more joints than the 6 task dimensions has a null
        # space: for nv ≤ 6 the task is not evaluated at all (rather than multiplied by a projector that is zero
        # only up to rounding), so a 6-joint arm's torques are bit-identical with or without these parameters.
        kp = cfg.nullspace_stiffness
        kd = cfg.nullspace_damping if cfg.nullspace_damping >= 0 else 2.0 * math.sqrt(kp)
        self.nullspace_gains: tuple[float, float] | None = (kp, kd) if robot.nv > 6 and (kp > 0 or kd > 0) else None
        self.q_posture: np.ndarray | None = (robot.q_centre.copy() if cfg.nullspace_posture == 'centre' else None)

    def note_observer_report(self, potential: float, n_measurements: int) -> None:
        """Record the observer's potential U; a frame without measurements says nothing about convergence."""
        if n_measurements > 0:
            self.observer_potential = potential

    def _fallback(self, q: np.ndarray, dq: np.ndarray) -> np.ndarray:
        """What is sent when the law cannot give a finite torque: :func:`safe_hold_torque`."""
        return safe_hold_torque(self.robot, q, dq, self.cfg.hold_bandwidth)

    def _nullspace_acceleration(self, q: np.ndarray, dq: np.ndarray, J: np.ndarray, s_min: float) -> np.ndarray:
        """N q̈₀ for a redundant arm (spec §8): the posture task q̈₀ = k_p(q_posture − q) − k_d q̇ projected onto
        the null space of J, so that J N q̈₀ = 0 and the camera's commanded acceleration a_cmd is unchanged.

        Without it the minimum-norm q̈* = J⁺(a − J̇q̇) leaves the null-space motion uncontrolled: the joints drift
        (the self-motion is neither damped nor pulled back) while the camera tracks perfectly.

        ``damped`` (default): N = I − J⁺J with the same damped least-squares J⁺ as the task: N q̈₀ is the
        null-space acceleration closest to q̈₀ in the Euclidean metric, and at rest the posture settles where
        q − q_posture is orthogonal to the self-motion (the closest configuration along it).
        ``dynamic``: N = I − J̄J with J̄ = M⁻¹Jᵀ(JM⁻¹Jᵀ)⁻¹, the inertia-weighted pseudo-inverse; the torque of
        the posture task, M N q̈₀ = (I − JᵀJ̄ᵀ) M q̈₀, is Khatib's dynamically consistent null-space torque.
        Why it is not the default: with computed torque on an exact model every N with JN = 0 leaves the camera
        acceleration unchanged, so the projector only chooses which null-space acceleration is taken, and the
        dynamic one takes the closest in the metric ‖·‖_M. The posture then settles where nᵀM(q − q_posture) = 0
        (n: the self-motion). On long_arm_7dof nᵀMn = 0.42 kg m² but nᵀM has 33 kg m² on the slew: the settling
        point moves 80 rad along n per rad of slew, and the 0.18 rad of slew along the square drove the rotator to
        its 1.6 rad limit, with joint speeds up to 1.8 rad/s (velocity and position limits hit: 6.9 mm RMS
        tracking against 6 µm with ``damped``; README, Redundant arms).
        Near a singularity (σ_min < dls_threshold) JM⁻¹Jᵀ is regularised like JJᵀ in the task solve, with λ²
        scaled by tr(JM⁻¹Jᵀ)/tr(JJᵀ) to its units; N is then only approximately a null-space projector, as the
        damped task solve is only approximately exact.
        """
        cfg = self.cfg
        kp, kd = self.nullspace_gains
        ddq0 = kp * (self.q_posture - q) - kd * dq
        task = J @ ddq0
        if cfg.nullspace_projector == 'damped':
            back, _ = damped_pinv_solve(J, task, cfg.dls_threshold, cfg.dls_lambda_max)
            return ddq0 - back                                    # (I − J⁺J) q̈₀
        minv_jt = np.linalg.solve(self.robot.mass_matrix(q), J.T)   # M⁻¹Jᵀ
        lam_inv = J @ minv_jt                                     # JM⁻¹Jᵀ = Λ⁻¹, the inverse task-space inertia
        if s_min < cfg.dls_threshold:
            lam2 = cfg.dls_lambda_max**2 * (1.0 - (s_min / cfg.dls_threshold) ** 2)
            lam_inv = lam_inv + (lam2 * np.trace(lam_inv) / np.sum(J * J)) * np.eye(J.shape[0])
        return ddq0 - minv_jt @ np.linalg.solve(lam_inv, task)    # (I − J̄J) q̈₀

    def step(self, t: float, q: np.ndarray, dq: np.ndarray, R_hat: np.ndarray, p_hat: np.ndarray,
             dt: float, kin: Kinematics | None = None, estimate_age_s: float = 0.0,
             force_safe: bool = False) -> ControlOutput:
        """τ for the state (q, q̇) at time t. ``kin`` may pass the camera kinematics at (q, q̇) if already known.

        An estimate older than ``estimate_timeout_s`` is not acted on: safe mode (gravity compensation and
        joint damping) until a fresh one arrives. ``force_safe``: safe mode regardless (an intrusion).
        """
        cfg = self.cfg
        if self.q_hold is None:
            self.q_hold = np.array(q, dtype=float)
        if self.q_posture is None:
            self.q_posture = np.array(q, dtype=float)     # nullspace_posture = start: the first step's q
        if self.hold_started is None:
            self.hold_started = t          # hold_max_s counts from the first step, not from t = 0 (mid-run start)
        ref = self.trajectory.sample(t)
        u = self.observer_potential
        if u is not None and u <= cfg.hold_release_potential:
            self.converged_once = True
        if (not self.holding and self.converged_once and cfg.rehold_potential > 0 and u is not None
                and u > cfg.rehold_potential):
            # The estimate has diverged (e.g. a restarted observer): hold where the arm is until it re-converges.
            self.holding, self.q_hold, self.hold_started = True, np.array(q, dtype=float), t
            self.reholds += 1
        if self.holding:
            converged = u is not None and u <= cfg.hold_release_potential
            if converged or t - self.hold_started >= cfg.hold_max_s:
                self.holding = False
                if self.hold_release_time is None:
                    self.hold_release_time = t
        safe = force_safe or estimate_age_s > cfg.estimate_timeout_s
        law_state = None                   # (mode, θ) before the law's step, to undo it if its torque is unusable
        tau = np.empty(len(q))
        if safe:
            within = kernels_control.computed_torque(self._fallback(q, dq), dq, self._fc, self.friction.velocity_scale,
                                                     tau)
            potential, mode, jumped, applied = math.nan, self.law.mode, False, 'safe'
        elif self.holding:
            # Joint-space hold with gravity compensation: q̈* = ω²(q_hold − q) − 2ωq̇ (critically damped).
            w = cfg.hold_bandwidth
            ddq = w * w * (self.q_hold - q) - 2.0 * w * dq
            within = kernels_control.computed_torque(self.robot.rnea(q, dq, ddq), dq, self._fc,
                                                     self.friction.velocity_scale, tau)
            potential, mode, jumped, applied = math.nan, self.law.mode, False, 'hold'
        else:
            if kin is None:
                kin = self.robot.kinematics(q, dq)
            law = self.law
            law_state = (law.mode, law.theta)
            out = law.step(R_hat, p_hat, kin.z, ref.R, ref.p, ref.z, ref.z_dot, dt)
            try:
                ddq, s_min = damped_pinv_solve(kin.J, out.a_cmd - kin.jdot_dq, cfg.dls_threshold,
                                               cfg.dls_lambda_max)
                if self.nullspace_gains is not None:
                    ddq = ddq + self._nullspace_acceleration(q, dq, kin.J, s_min)
            except np.linalg.LinAlgError:  # a non-finite J (q not finite): the eigenvalues do not converge
                ddq = np.full(len(q), math.nan)
            # A non-finite a_cmd or q̈* reaches τ (0·NaN = NaN in every product): τ is the one value to check.
            within = kernels_control.computed_torque(self.robot.rnea(q, dq, ddq), dq, self._fc,   # spec §8
                                                     self.friction.velocity_scale, tau)
            potential, mode, jumped, applied = out.potential, out.mode, out.jumped, 'law'
        nonfinite = saturated = False
        if not within:                                    # |τ| ≤ τ_max fails for NaN too: one test for the common case
            nonfinite = not np.isfinite(tau).all()
            if nonfinite:                  # counted on the raw torque, before it is replaced or clipped
                self.raw_nonfinite_count += 1
                self.nonfinite_count += 1
                if law_state is not None:
                    # A non-finite input must not poison the hybrid state (the auxiliary θ would stay NaN for good).
                    self.law.reset(mode=law_state[0], theta=law_state[1])
                    potential, mode, jumped = math.nan, law_state[0], False
                tau, applied = self._fallback(q, dq), 'fallback'
                if not (np.isfinite(q).all() and np.isfinite(tau).all()):
                    tau, applied = np.zeros(len(q)), 'zeros'
                    self.zero_torque_count += 1
            clipped = np.minimum(np.maximum(tau, -self.tau_max), self.tau_max)
            saturated = bool((clipped != tau).any())
            tau = clipped
        self.jumps += int(jumped)
        self.saturated_steps += saturated
        return ControlOutput(tau, saturated, potential, mode, jumped, self.holding, ref.R, ref.p, nonfinite, safe,
                             applied)
