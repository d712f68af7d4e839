"""Desired camera-pose trajectories X_d(t) with body twist z_d and its derivative ż_d (spec §7.1-§7.2)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

_AXES = {'x': 0, 'y': 1, 'z': 2}


def quintic(s: np.ndarray | float):
    """Minimum-jerk time law σ(s) = 10s³ − 15s⁴ + 6s⁵ on [0, 1] and its first two derivatives.

    Zero velocity and acceleration at both ends, so each corner of the square is a rest point.
    """
    s = np.clip(s, 0.0, 1.0)
    return (10 * s**3 - 15 * s**4 + 6 * s**5, 30 * s**2 - 60 * s**3 + 30 * s**4, 60 * s - 180 * s**2 + 120 * s**3)


@dataclass(frozen=True)
class Reference:
    R: np.ndarray
    p: np.ndarray
    z: np.ndarray        # body twist [ω; v] of X_d
    z_dot: np.ndarray    # its time derivative


class SquareTrajectory:
    """Hold the start pose, then draw a square of side ``side`` at constant orientation (the paper's task).

    The square lies in the plane of two base axes; the first side runs along the
    first axis. Each side takes ``side_duration`` seconds with a quintic time law.
    """

    def __init__(self, R0: np.ndarray, p0: np.ndarray, side: float, axes: str, t_start: float,
                 side_duration: float):
        self.R = np.array(R0, dtype=float)
        self.p0 = np.array(p0, dtype=float)
        self.side = float(side)
        a, b = np.zeros(3), np.zeros(3)
        a[_AXES[axes[0]]] = 1.0
        b[_AXES[axes[1]]] = 1.0
        self.directions = np.stack((a, b, -a, -b))
        self.corners = self.p0 + np.cumsum(np.vstack((np.zeros(3), self.directions * self.side)), axis=0)
        self.t_start = float(t_start)
        self.side_duration = float(side_duration)
        self._body_directions = self.directions @ self.R      # rows R_dᵀ d
        self._zero = np.zeros(6)

    @property
    def window(self) -> tuple[float, float]:
        """The interval in which the square is drawn."""
        return self.t_start, self.t_start + 4 * self.side_duration

    def sample(self, t: float) -> Reference:
        tau = (t - self.t_start) / self.side_duration
        if tau <= 0.0:
            return Reference(self.R, self.p0, self._zero, self._zero)
        if tau >= 4.0:
            return Reference(self.R, self.corners[4], self._zero, self._zero)
        k = min(int(tau), 3)
        # quintic() on a Python float: this runs at the control rate, scalar arithmetic beats numpy here
        x = tau - k
        x2 = x * x
        s = x2 * x * (10.0 - 15.0 * x + 6.0 * x2)
        ds = 30.0 * x2 * (1.0 - 2.0 * x + x2)
        dds = 60.0 * x * (1.0 - 3.0 * x + 2.0 * x2)
        d = self.directions[k]
        body_d = self._body_directions[k]
        p = self.corners[k] + (self.side * s) * d
        # constant orientation: ω_d = 0, body linear velocity R_dᵀṗ_d, its derivative R_dᵀp̈_d
        z = np.zeros(6)
        z[3:6] = (self.side * ds / self.side_duration) * body_d
        z_dot = np.zeros(6)
        z_dot[3:6] = (self.side * dds / self.side_duration**2) * body_d
        return Reference(self.R, p, z, z_dot)
