"""A ros2_control arm's time and joint-state layout, for rehearsing a real arm (issue 25): the update times of its
controller manager (a period with jitter and occasional late updates) and the joint list joint_state_broadcaster
publishes (its own order, extra joints such as a gripper, NaN for joints without an effort interface)."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np


class UpdateSchedule:
    """The times of a controller manager's updates, in seconds from its start: update k is due at k·period plus a
    normal jitter (std ``jitter_s``, cut at ±period/2 so that updates never swap), and a fraction
    ``late_fraction`` of them come ``late_s`` later still (an update loop preempted once). Strictly increasing; a
    pure function of (seed, k), so a restarted run repeats it."""

    def __init__(self, period_s: float, jitter_s: float = 0.0, late_fraction: float = 0.0, late_s: float = 0.0,
                 seed: int = 0):
        if not period_s > 0:
            raise ValueError(f'the update period must be positive, got {period_s}')
        self.period_s = float(period_s)
        self.jitter_s = float(jitter_s)
        self.late_fraction = float(late_fraction)
        self.late_s = float(late_s)
        self._rng = np.random.default_rng(seed)
        self.k = 0
        self.late_updates = 0
        self._last = -math.inf

    def next(self) -> float:
        """The time of the next update."""
        k, T = self.k, self.period_s
        self.k += 1
        e = 0.0
        if self.jitter_s > 0:
            e = float(np.clip(self._rng.normal(0.0, self.jitter_s), -0.5 * T, 0.5 * T))
        late = self.late_fraction > 0 and self._rng.random() < self.late_fraction
        if late:
            self.late_updates += 1
            e += self.late_s
        t = max(k * T + e, self._last + 1e-6)
        self._last = t
        return t


class JointStateLayout:
    """What joint_state_broadcaster lists: the model's joints in its own order (``shuffle``: a seeded permutation,
    the order of the URDF's or the hardware's interfaces rather than the model's) plus ``extra`` joints (a gripper;
    position and velocity 0), with NaN effort for the extra joints and, with ``nan_efforts``, for every joint (no
    effort state interface)."""

    def __init__(self, joints: Sequence[str], extra: Sequence[str] = (), shuffle: bool = False,
                 nan_efforts: bool = False, seed: int = 0):
        names = list(joints) + list(extra)
        if len(set(names)) != len(names):
            raise ValueError(f'an extra joint has the name of a model joint: {sorted(set(extra) & set(joints))}')
        order = np.arange(len(names))
        if shuffle:
            order = np.random.default_rng(seed).permutation(len(names))
        self.names = [names[i] for i in order]
        self._order = order
        self._n = len(joints)
        self._extra = len(extra)
        self.nan_efforts = bool(nan_efforts)

    def arrays(self, q: np.ndarray, dq: np.ndarray, effort: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(position, velocity, effort) in the order of :attr:`names`."""
        pad = np.zeros(self._extra)
        eff = np.full(self._n, math.nan) if self.nan_efforts else np.asarray(effort, dtype=float)
        pos = np.concatenate([np.asarray(q, dtype=float), pad])[self._order]
        vel = np.concatenate([np.asarray(dq, dtype=float), pad])[self._order]
        return pos, vel, np.concatenate([eff, np.full(self._extra, math.nan)])[self._order]
