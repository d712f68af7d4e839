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
    """An estimator plus the poses of the last ``horizon_steps`` control steps, keyed by integer step."""

    def __init__(self, estimator: Any, horizon_steps: int, enabled: bool = True):
        self.estimator = estimator
        self.enabled = bool(enabled)
        n = max(int(horizon_steps), 0) + 1
        self._steps = np.full(n, -1, dtype=np.int64)
        self._R = np.zeros((n, 3, 3))
        self._p = np.zeros((n, 3))
        self.step: int | None = None         # the control step the current estimate refers to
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

    def propagate(self, z: np.ndarray, dt: float, step: int) -> None:
        """Propagate over dt with the body twist z; the result is the estimate at ``step``."""
        self.estimator.propagate(z, dt)
        self._record(step)

    def correct_frames(self, frames: Iterable[tuple], dt: float) -> Delivery | None:
        """Apply the frames delivered at one step, oldest first: (stamp_step, ids, points[, directions])."""
        out = None
        for stamp, ids, points, *dirs in frames:
            rep = self.correct(stamp, stamp * dt, ids, points, dirs[0] if dirs else None)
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

    def correct(self, stamp_step: int, t_stamp: float, ids: np.ndarray, points: np.ndarray,
                directions: np.ndarray | None = None):
        """Apply the frame stamped at ``stamp_step``; returns the estimator's report, or None if it was rejected."""
        est = self.estimator
        backup = est.snapshot()
        delay = 0 if self.step is None else self.step - stamp_step
        self.last_delay_steps = max(delay, 0)
        slot = stamp_step % len(self._steps)
        at_stamp = delay > 0 and self.enabled and self._steps[slot] == stamp_step
        if delay > 0 and not at_stamp:
            self.uncompensated += 1
        c0 = time.perf_counter()
        if at_stamp:
            r_now, p_now = (a.copy() for a in est.pose)
            r_s, p_s = self._R[slot].copy(), self._p[slot].copy()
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
        if at_stamp:
            self.compensated += 1
            kept = (self._steps >= stamp_step) & (self._steps <= self.step)
            self._R[kept] = r_c @ self._R[kept]
            self._p[kept] = self._p[kept] @ r_c.T + p_c
        elif self.step is not None:
            self._record(self.step)
        return report

    def _record(self, step: int) -> None:
        slot = step % len(self._steps)
        r, p = self.estimator.pose
        self._steps[slot] = step
        self._R[slot] = r
        self._p[slot] = p
        self.step = step
