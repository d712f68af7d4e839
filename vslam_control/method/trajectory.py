"""Desired camera-pose trajectories X_d(t) with body twist z_d and its derivative ż_d (spec §7.1-§7.2)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vslam_control.method import kernels_control

_AXES = {'x': 0, 'y': 1, 'z': 2}


@dataclass(slots=True)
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
        # the rows kernels_control.square_reference reads
        self._geom = np.vstack((self.corners, self.directions, self._body_directions))
        self._zero = np.zeros(6)

    @property
    def window(self) -> tuple[float, float]:
        """The interval in which the square is drawn."""
        return self.t_start, self.t_start + 4 * self.side_duration

    def sample(self, t: float) -> Reference:
        """X_d(t), z_d, ż_d: on each side the minimum-jerk time law σ = 10x³ − 15x⁴ + 6x⁵ (zero velocity and
        acceleration at both ends, so each corner is a rest point), in kernels_control.square_reference."""
        tau = (t - self.t_start) / self.side_duration
        if tau <= 0.0:
            return Reference(self.R, self.p0, self._zero, self._zero)
        if tau >= 4.0:
            return Reference(self.R, self.corners[4], self._zero, self._zero)
        p, z, z_dot = np.empty(3), np.empty(6), np.empty(6)
        kernels_control.square_reference(self._geom, tau, self.side, self.side_duration, p, z, z_dot)
        return Reference(self.R, p, z, z_dot)
