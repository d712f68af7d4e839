"""Sensor models: the end-effector camera's landmark measurements and the body-velocity sensor (spec §2).

Both are deterministic given their seed, so the offline simulation and the ROS
nodes (which build the same objects) draw the same noise in the same order.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from vslam_control.method import kernels_sensors


@dataclass(frozen=True)
class LandmarkSensorConfig:
    fov_deg: float = 90.0
    min_range_m: float = 0.1
    max_range_m: float = 10.0
    range_noise_m: float = 0.0
    range_noise_rel: float = 0.0
    bearing_noise_rad: float = 0.0
    dropout_probability: float = 0.0
    frame_dropout_probability: float = 0.0
    occluder_direction: tuple[float, float, float] = (0.0, 0.0, 1.0)
    occluder_half_angle_deg: float = 0.0
    occlusion_windows: tuple[float, ...] = ()
    seed: int = 2


class LandmarkSensor:
    """Range × bearing measurements y = Rᵀ(η − p) of the landmarks inside the camera's field of view.

    The camera looks along its +z axis (optical frame). Landmarks outside the
    view cone, out of range, inside the occluder cone or dropped are not
    reported; inside an occlusion window nothing is.
    """

    def __init__(self, cfg: LandmarkSensorConfig, ids: np.ndarray, positions: np.ndarray):
        self.cfg = cfg
        self.ids = np.asarray(ids, dtype=np.int64)
        self.positions = np.asarray(positions, dtype=float).reshape(-1, 3)
        self.rng = np.random.default_rng(cfg.seed)
        self._cos_fov = math.cos(math.radians(min(cfg.fov_deg, 360.0)) / 2.0)
        occ = np.asarray(cfg.occluder_direction, dtype=float)
        self._occ_axis = occ / np.linalg.norm(occ)
        self._cos_occ = math.cos(math.radians(cfg.occluder_half_angle_deg))
        w = np.asarray(cfg.occlusion_windows, dtype=float).reshape(-1, 2)
        self._windows = w

    def occluded(self, t: float) -> bool:
        return bool(np.any((self._windows[:, 0] <= t) & (t < self._windows[:, 1])))

    def measure(self, R: np.ndarray, p: np.ndarray, t: float) -> tuple[np.ndarray, np.ndarray]:
        """ids (k,) and body-frame points (k,3) of one camera frame taken at pose (R, p)."""
        cfg = self.cfg
        n = len(self.ids)
        y, rng_, visible = np.empty((n, 3)), np.empty(n), np.empty(n, dtype=np.bool_)   # rows Rᵀ(η − p)
        kernels_sensors.landmark_view(self.positions, R, p, self._cos_fov, cfg.min_range_m, cfg.max_range_m,
                              cfg.occluder_half_angle_deg > 0, self._occ_axis, self._cos_occ, y, rng_, visible)
        # Noise and dropouts are drawn for every landmark on every frame, visible or not, so the random
        # stream does not depend on the geometry (runs with the same seed stay comparable).
        frame_lost = self.rng.random() < cfg.frame_dropout_probability
        kept = self.rng.random(n) >= cfg.dropout_probability
        dr = self.rng.normal(size=n)
        db = self.rng.normal(size=(n, 3))
        if frame_lost or self.occluded(t):
            return self.ids[:0], np.zeros((0, 3))
        visible &= kept
        y = y[visible]
        if cfg.range_noise_m > 0 or cfg.range_noise_rel > 0 or cfg.bearing_noise_rad > 0:
            noisy = np.empty_like(y)
            kernels_sensors.landmark_noise(y, rng_[visible], dr[visible], db[visible], float(cfg.bearing_noise_rad),
                                   float(cfg.range_noise_m), float(cfg.range_noise_rel), noisy)
            y = noisy
        return self.ids[visible], y


@dataclass(frozen=True)
class TwistSensorConfig:
    noise_angular: float = 0.0
    noise_linear: float = 0.0
    bias_angular: tuple[float, float, float] = (0.0, 0.0, 0.0)
    bias_linear: tuple[float, float, float] = (0.0, 0.0, 0.0)
    seed: int = 1


class TwistSensor:
    """Measured camera body twist [ω; v] = true twist + constant bias + white noise."""

    def __init__(self, cfg: TwistSensorConfig):
        self.cfg = cfg
        self.rng = np.random.default_rng(cfg.seed)
        self.bias = np.concatenate((cfg.bias_angular, cfg.bias_linear)).astype(float)
        self.sigma = np.array([cfg.noise_angular] * 3 + [cfg.noise_linear] * 3)
        self._noisy = bool(np.any(self.sigma > 0))

    def measure(self, z: np.ndarray) -> np.ndarray:
        out = z + self.bias
        if self._noisy:
            out = out + self.sigma * self.rng.normal(size=6)
        return out


class DirectionSensor:
    """Known base-frame directions d_l (e.g. gravity from an IMU on the end effector) seen as b_l = Rᵀd_l (spec §2)."""

    def __init__(self, directions: np.ndarray, noise_rad: float = 0.0, seed: int = 3):
        d = np.asarray(directions, dtype=float).reshape(-1, 3)
        self.directions = d / np.linalg.norm(d, axis=1, keepdims=True) if len(d) else d
        self.noise_rad = float(noise_rad)
        self.rng = np.random.default_rng(seed)

    def measure(self, R: np.ndarray) -> np.ndarray:
        b = self.directions @ R                              # rows Rᵀd_l
        if self.noise_rad > 0 and len(b):
            turned = np.empty_like(b)
            kernels_sensors.rotate_by_noise(b, self.rng.normal(size=b.shape), self.noise_rad, turned)
            b = turned
        return b


class MeasurementDelay:
    """When each camera frame reaches the observer: latency plus uniform jitter, rounded to control steps.

    The delay of frame k is a pure function of (seed, k), so every process that builds this object (the landmark
    node that injects the delay, a lockstep observer that must wait for the frame, a restarted node, the offline
    loop) agrees on the schedule. Frames keep their order, as a camera driver delivers them: a frame is never
    delivered before an earlier one.
    """

    def __init__(self, latency_s: float, jitter_s: float, seed: int, dt: float, camera_every: int):
        self.dt = float(dt)
        self.every = int(camera_every)
        self.seed = int(seed)
        self._base = float(latency_s) / self.dt
        self._spread = float(jitter_s) / self.dt
        self.max_delay_steps = int(math.floor(self._base + self._spread + 0.5))
        self._delay: dict[int, int] = {}

    @property
    def active(self) -> bool:
        return self.max_delay_steps > 0

    def delay_steps(self, k: int) -> int:
        """Latency of the frame stamped at step k alone, in control steps."""
        d = self._delay.get(k)
        if d is None:
            u = np.random.default_rng((self.seed, k)).random() if self._spread > 0 else 0.0
            d = min(int(math.floor(self._base + u * self._spread + 0.5)), self.max_delay_steps)
            if len(self._delay) > 4096:
                self._delay.clear()
            self._delay[k] = d
        return d

    def _recent_frames(self, k: int) -> range:
        """Camera steps j ≤ k within max_delay_steps of k: the only frames that can still be in flight at k."""
        first = max(0, k - self.max_delay_steps)
        return range(first + (-first) % self.every, k + 1, self.every)

    def arrival(self, k: int) -> int:
        """Control step at which the frame stamped at step k (a camera step) is delivered."""
        if not self.active:
            return k
        # In order: frame k waits for every earlier frame; only those within max_delay_steps can be later than k.
        return max(j + self.delay_steps(j) for j in self._recent_frames(k))

    def frames_arriving(self, k: int) -> list[int]:
        """Stamps (camera steps) of the frames delivered at control step k, oldest first."""
        if not self.active:
            return [k] if k % self.every == 0 else []
        return [j for j in self._recent_frames(k) if self.arrival(j) == k]


class CameraClockDelay:
    """The simulated camera's clock ``steps`` control steps ahead of the arm's (/**.camera_clock_offset_s in
    lockstep and offline runs): the frame stamped at step k shows the world of step k − steps.

    ``push(k, R, p)`` the true pose of every step, in order; ``pose(k)`` is the one ``steps`` earlier (before the
    first pushed: the first, the arm at rest at its start pose before t = 0). With ``steps`` 0 the pose pushed is the
    pose returned, unchanged. The offline loop and the frame-sensor nodes (ros/frame_sensor.py) hold one each.
    """

    def __init__(self, steps: int):
        self.steps = int(steps)
        self._poses: deque = deque(maxlen=self.steps + 1)

    def push(self, k: int, R: np.ndarray, p: np.ndarray) -> None:
        self._poses.append((int(k), R, p))

    def pose(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """The pose of step k − steps (the oldest kept if that is before the first pushed)."""
        want = k - self.steps
        for j, R, p in self._poses:
            if j >= want:
                return R, p
        raise ValueError(f'no pose pushed for step {want}')
