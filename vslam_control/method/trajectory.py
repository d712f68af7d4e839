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


def _calibration_axes() -> np.ndarray:
    """Unit rotation axes in the camera frame, well spread: each camera axis both ways, then the two-axis and the
    three-axis diagonals (26 in all), ordered so that consecutive ones are at most 2 amplitudes apart."""
    single = [(1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1)]
    double = [(1, 1, 0), (-1, -1, 0), (1, -1, 0), (-1, 1, 0), (1, 0, 1), (-1, 0, -1), (1, 0, -1), (-1, 0, 1),
              (0, 1, 1), (0, -1, -1), (0, 1, -1), (0, -1, 1)]
    triple = [(1, 1, 1), (-1, -1, -1), (1, -1, 1), (-1, 1, -1), (1, 1, -1), (-1, -1, 1), (-1, 1, 1), (1, -1, -1)]
    a = np.array(single + double + triple, dtype=float)
    return a / np.linalg.norm(a, axis=1, keepdims=True)


#: the translation of each calibration pose in the start camera frame, as a fraction of the translation amplitude
#: (cycled): sideways, up and down, towards and away from the scene
_CALIBRATION_SHIFTS = np.array([(1, 0, 0), (0, 1, 0), (0, 0, 1), (-1, 0, 0), (0, -1, 0), (0, 0, -1),
                                (0.6, 0.6, 0.5), (-0.6, -0.6, -0.5)], dtype=float)

#: most poses of a calibration motion (the distinct rotation axes)
CALIBRATION_MAX_POSES = 26


class CalibrationTrajectory:
    """The calibration motion (issue 27): hold the start pose (R0, p0), then visit ``n_poses`` poses turned by
    ``rotation`` [rad] about well-spread axes of the camera frame (each camera axis both ways, then the diagonals:
    :func:`_calibration_axes`) and shifted by up to ``translation`` [m] in the start camera frame, and come back.

    Each move takes ``move_duration`` with the quintic time law of the square (zero velocity and acceleration at
    both ends) along the geodesic R(σ) = R_a Exp(σ log(R_aᵀR_b)), p(σ) = p_a + σ(p_b − p_a); each pose is then
    held for ``dwell`` (sharp images, a settled arm). Body twist z = [σ̇φ; σ̇RᵀΔp], ż = [σ̈φ; σ̈RᵀΔp − ω×v].
    """

    def __init__(self, R0: np.ndarray, p0: np.ndarray, n_poses: int, rotation: float, translation: float,
                 t_start: float, move_duration: float, dwell: float):
        from vslam_control.method.lie import exp_so3, log_so3

        if not 1 <= int(n_poses) <= CALIBRATION_MAX_POSES:
            raise ValueError(f'n_poses must be 1..{CALIBRATION_MAX_POSES} (got {n_poses})')
        self._exp = exp_so3
        R0, p0 = np.array(R0, dtype=float), np.array(p0, dtype=float)
        axes = _calibration_axes()[:int(n_poses)]
        shifts = _CALIBRATION_SHIFTS[np.arange(int(n_poses)) % len(_CALIBRATION_SHIFTS)]
        rs = [R0] + [R0 @ exp_so3(float(rotation) * u) for u in axes] + [R0]
        ps = [p0] + [p0 + R0 @ (float(translation) * d) for d in shifts] + [p0]
        self.rotations, self.positions = np.array(rs), np.array(ps)       # the poses, start and end included
        self._phi = np.array([log_so3(a.T @ b) for a, b in zip(rs[:-1], rs[1:])])
        self._dp = np.diff(self.positions, axis=0)
        self.t_start = float(t_start)
        self.move_duration = float(move_duration)
        self.dwell = float(dwell)
        self._period = self.move_duration + self.dwell
        self._zero = np.zeros(6)

    @property
    def moves(self) -> int:
        return len(self._phi)

    @property
    def window(self) -> tuple[float, float]:
        """The interval of the motion (the last dwell at the start pose included)."""
        return self.t_start, self.t_start + self.moves * self._period

    def pose_times(self) -> np.ndarray:
        """(start, end) of the dwell at each pose of the motion (the poses after the start, the last the start)."""
        t0 = self.t_start + np.arange(self.moves) * self._period + self.move_duration
        return np.stack((t0, t0 + self.dwell), axis=1)

    def sample(self, t: float) -> Reference:
        s = t - self.t_start
        if s <= 0.0:
            return Reference(self.rotations[0], self.positions[0], self._zero, self._zero)
        j = int(s // self._period)
        if j >= self.moves:
            return Reference(self.rotations[-1], self.positions[-1], self._zero, self._zero)
        local = s - j * self._period
        if local >= self.move_duration:
            return Reference(self.rotations[j + 1], self.positions[j + 1], self._zero, self._zero)
        T = self.move_duration
        x = local / T
        sig = x * x * x * (10.0 - 15.0 * x + 6.0 * x * x)
        dsig = 30.0 * x * x * (1.0 - x) ** 2 / T
        ddsig = 60.0 * x * (1.0 - x) * (1.0 - 2.0 * x) / (T * T)
        phi, dp = self._phi[j], self._dp[j]
        R = self.rotations[j] @ self._exp(sig * phi)
        p = self.positions[j] + sig * dp
        w = dsig * phi
        body_dp = R.T @ dp
        v = dsig * body_dp
        z = np.concatenate((w, v))
        z_dot = np.concatenate((ddsig * phi, ddsig * body_dp - np.cross(w, v)))
        return Reference(R, p, z, z_dot)
