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

The law is in this module; its configuration in law_config.py, its potentials in law_potentials.py, the design
checks in law_design.py. The per-step arithmetic (the whole law step) is compiled: ``kernels_control.law_step``; this
module keeps the hybrid state.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from vslam_control.method import kernels_control
from vslam_control.method.law_config import LawConfig, _validate_basic
from vslam_control.method.law_design import validate_law_config
from vslam_control.method.law_potentials import _RotatedPhi

FloatArray = np.ndarray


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
    into one array (kernels_control.L_*) for the compiled step, kernels_control.law_step.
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
        law = np.zeros(kernels_control.L_MODES - kernels_control.L_PHI)
        law[0:6] = kd
        law[6:13] = (float(self._ff), self._delta, self._gamma, self._k_theta, kernels_control.VARIANT_CODES[v],
                     float(self.cfg.paper_printed_gradient), len(self._k_list if v == 'warped' else
                                                                   self._angles if v in ('auxiliary', 'paper') else ()))
        self._c = np.concatenate((self._ev.c, law, modes))
        self._st = np.empty(kernels_control.LOADED_SIZE)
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
        (kernels_control.law_step)."""
        a_cmd, r_e, p_e, z_e = np.empty(6), np.empty((3, 3)), np.empty(3), np.empty(6)
        pot, mode, jumped, th, theta = kernels_control.law_step(self._c, self._st, R, p, z, R_d, p_d, z_d, zd_dot,
                                                                float(dt), self._mode, self._theta, a_cmd, r_e, p_e,
                                                                z_e)
        self._mode, self._theta = mode, theta
        return LawOutput(a_cmd, pot, mode, jumped, r_e, p_e, z_e, th)


__all__ = [
    'LawOutput',
    'TaskSpaceLaw',
]
