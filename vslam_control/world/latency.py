"""Late camera frames applied exactly at their stamp (spec §12, "Time alignment").

A frame describes the pose at its stamp t_s, but reaches the observer at a later control step. Every correction
of the observer acts on the *left* of X̂ (the flow steps X̂ ← exp(−hΔ)X̂ of §4, the jumps X̂ ← X_j⁻¹X̂ of §6, the
shift to the correction frame), propagation acts on the *right* (X̂ ← X̂ exp(dt V(ω, v, 0))), and propagation
does not move the map. So with X̂_now = X̂_s P, where P is the propagation since the stamp, correcting X̂_s into
X̂_s⁺ = C X̂_s and re-propagating gives X̂_now⁺ = C X̂_s P = C X̂_now. The exact "correct at the stamp and
re-propagate the buffered twists" therefore needs only the pose at the stamp: run the correction there, read C
off the result and carry it to now. No twist is integrated twice.

Works for any estimator with ``pose``, ``set_pose``, ``correct``, ``propagate``, ``snapshot``/``restore`` and
``is_finite`` whose corrections are left multiplications (the observers of this package; for a filter with a
covariance the mean is handled exactly and the covariance update is the one at arrival).
"""

from __future__ import annotations

import time
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np

from vslam_control.method import kernels_observer


@dataclass
class Delivery:
    """What the frames delivered at one control step did (one observer status per delivery step)."""

    report: Any                  # the latest accepted frame's CorrectionReport (None: every frame rejected)
    stamp_step: int              # that frame's stamp
    measurements: int            # its number of measurements
    jumped: bool                 # any frame of the delivery jumped
    rejected: int                # frames whose result was not finite
    last_measured_step: int | None   # latest stamp of a frame with measurements


class DelayedCorrection:
    """An estimator plus its poses over the last ``horizon_steps`` updates, keyed by stamp.

    Stamps are integers in units of ``tick_s`` seconds: control steps in lockstep and offline (tick_s = dt, one
    record per step, so a frame's stamp is always a recorded one), nanoseconds on the arm's own clock in realtime
    (tick_s = 1e-9: records at the twists' stamps, frames anywhere between them). A frame between two records is
    applied at the pose the estimate had at its stamp: the older record propagated by the twist held after it
    (the zero-order hold the estimate itself was propagated with); a frame newer than the newest record, at that
    record propagated by the twist held now (:meth:`hold`).
    """

    def __init__(self, estimator: Any, horizon_steps: int, enabled: bool = True, tick_s: float = 1.0):
        self.estimator = estimator
        self.enabled = bool(enabled)
        self.tick_s = float(tick_s)
        n = max(int(horizon_steps), 0) + 1
        self._keys = np.full(n, -1, dtype=np.int64)     # a ring, newest at _head; -1: empty
        self._R = np.zeros((n, 3, 3))
        self._p = np.zeros((n, 3))
        self._z = np.full((n, 6), np.nan)                # the twist held after each record (NaN: not yet known)
        self._head = -1
        self.held: np.ndarray | None = None  # the twist held since the newest record (realtime)
        self.step: int | None = None         # the stamp the current estimate refers to
        self.compensated = 0                 # late frames applied at their stamp
        self.uncompensated = 0               # late frames applied to the current estimate (off, or too old)
        self.rejected = 0                    # frames whose result was not finite (estimate restored)
        self.last_delay_steps = 0
        self.correct_seconds = 0.0           # wall time inside the estimator's correct(), for cost reports
        self.corrections = 0

    @property
    def pose(self) -> tuple[np.ndarray, np.ndarray]:
        return self.estimator.pose

    def start(self, step: int) -> None:
        """The current estimate is the one at ``step`` (at start-up, or on joining a run)."""
        self._record(step)

    def restart(self, step: int) -> None:
        """Forget the history (the source clock jumped): the current estimate is the one at ``step``."""
        self._keys[:] = -1
        self._head, self.step, self.held = -1, None, None
        self._record(step)

    def propagate(self, z: np.ndarray, dt: float, step: int) -> None:
        """Propagate over dt with the body twist z; the result is the estimate at ``step``."""
        self.estimator.propagate(z, dt)
        if self._head >= 0:
            self._z[self._head] = z
        self._record(step)

    def hold(self, z: np.ndarray) -> None:
        """The twist the estimate will be propagated with from its current stamp on (realtime: the newest)."""
        self.held = np.array(z, dtype=float)

    def correct_frames(self, frames: Iterable[tuple], dt: float, origin: int = 0) -> Delivery | None:
        """Apply the frames delivered at one step, oldest first: (stamp_step, ids, points[, directions]); the
        estimator's time of a stamp is (stamp − origin)·dt."""
        out = None
        for stamp, ids, points, *dirs in frames:
            rep = self.correct(stamp, (stamp - origin) * dt, ids, points, dirs[0] if dirs else None)
            if out is None:
                out = Delivery(None, stamp, 0, False, 0, None)
            if rep is None:
                out.rejected += 1
                continue
            out.report, out.stamp_step, out.measurements = rep, stamp, len(ids)
            out.jumped = out.jumped or rep.jumped
            if len(ids):
                out.last_measured_step = stamp
        return out

    def pose_at(self, stamp: int) -> tuple[np.ndarray, np.ndarray] | None:
        """The estimate's pose at ``stamp`` from the history (None: older than it, or no twist known to carry a
        record to it)."""
        keys = self._keys
        usable = (keys >= 0) & (keys <= stamp)
        if not usable.any():
            return None
        i = int(np.argmax(np.where(usable, keys, -1)))
        gap = int(stamp - keys[i])
        if gap == 0:
            return self._R[i].copy(), self._p[i].copy()
        z = self.held if i == self._head else self._z[i]
        if z is None or not np.all(np.isfinite(z)):
            return None
        r, p = np.empty((3, 3)), np.empty(3)
        kernels_observer.observer_propagate(self._R[i], self._p[i], np.asarray(z, dtype=float), gap * self.tick_s,
                                            r, p)
        return r, p

    def correct(self, stamp_step: int, t_stamp: float, ids: np.ndarray, points: np.ndarray,
                directions: np.ndarray | None = None):
        """Apply the frame stamped at ``stamp_step``; returns the estimator's report, or None if it was rejected."""
        est = self.estimator
        backup = est.snapshot()
        delay = 0 if self.step is None else self.step - stamp_step
        self.last_delay_steps = max(delay, 0)
        # realtime: a frame stamped after the newest twist is applied at its own stamp too (carried there with the
        # twist held now); lockstep frames are never ahead of the estimate (delay 0: the current estimate)
        at = self.pose_at(stamp_step) if self.enabled and delay != 0 and self.step is not None else None
        if delay > 0 and at is None:
            self.uncompensated += 1
        c0 = time.perf_counter()
        if at is not None:
            r_now, p_now = (a.copy() for a in est.pose)
            r_s, p_s = at
            est.set_pose(r_s, p_s)
            report = est.correct(t_stamp, ids, points, directions)
            r_s1, p_s1 = est.pose
            # C = X̂_s⁺ X̂_s⁻¹, pose part. The inverse, not the transpose: R̂ is orthogonal only to rounding, and
            # R̂_s⁺R̂_sᵀ would feed that rounding back into every later correction (it grows ×3 per frame).
            r_c = r_s1 @ np.linalg.inv(r_s)
            p_c = p_s1 - r_c @ p_s
            est.set_pose(r_c @ r_now, r_c @ p_now + p_c)
        else:
            report = est.correct(t_stamp, ids, points, directions)
        self.correct_seconds += time.perf_counter() - c0
        self.corrections += 1
        if not est.is_finite():
            est.restore(backup)                      # a bad frame never poisons the estimate
            self.rejected += 1
            return None
        if at is not None:
            self.compensated += delay > 0
            kept = (self._keys >= stamp_step) & (self._keys <= self.step)
            self._R[kept] = r_c @ self._R[kept]
            self._p[kept] = self._p[kept] @ r_c.T + p_c
            if delay < 0:
                self._record(self.step)
        elif self.step is not None:
            self._record(self.step)
        return report

    def _record(self, step: int) -> None:
        n = len(self._keys)
        if self._head < 0 or self._keys[self._head] != step:
            self._head = (self._head + 1) % n
            self._z[self._head] = np.nan
        i = self._head
        r, p = self.estimator.pose
        self._keys[i] = step
        self._R[i] = r
        self._p[i] = p
        self.step = step
