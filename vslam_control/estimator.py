"""What every estimator of X = Ψ(R, p, η) ∈ SLAM_n(3) shares: the state, its map bookkeeping, the frame split.

The estimators (observer.VslamObserver, inekf.InvariantEKF) add ``propagate(z, dt)``, ``correct(t, ids, points,
directions) -> CorrectionReport``, ``snapshot``/``restore`` and ``reconfigure``; the offline loop, the observer
node and latency.DelayedCorrection use only this interface.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .lie import SlamState


@dataclass
class Frame:
    """One camera frame split by kind (spec §2): map landmarks, anchors (known a_j), known directions."""

    map_ids: np.ndarray       # (k,) ids of the map landmarks seen
    y: np.ndarray             # (k,3) their body-frame positions
    anchor_ids: np.ndarray    # (m,)
    a: np.ndarray             # (m,3) calibrated anchor positions (in the estimator's frame)
    b_anchor: np.ndarray      # (m,3) their body-frame positions
    d: np.ndarray             # (l,3) known directions
    b_dir: np.ndarray         # (l,3) as measured


class SlamEstimator:
    def __init__(self, R0: np.ndarray, p0: np.ndarray, anchor_pos: dict[int, np.ndarray], directions: np.ndarray):
        self.state = SlamState(np.array(R0, dtype=float), np.array(p0, dtype=float), np.zeros((3, 0)))
        self._columns: dict[int, int] = {}          # landmark id → column of η̂
        self._landmark_ids: list[int] = []
        self._anchor_pos = anchor_pos
        self._directions = np.asarray(directions, dtype=float).reshape(-1, 3)

    @property
    def pose(self) -> tuple[np.ndarray, np.ndarray]:
        return self.state.R, self.state.p

    def set_pose(self, R: np.ndarray, p: np.ndarray) -> None:
        """Replace the pose part of X̂ (the map stays): used to apply a late frame at its stamp (latency.py)."""
        self.state.R = np.array(R, dtype=float)
        self.state.p = np.array(p, dtype=float)

    @property
    def landmark_ids(self) -> list[int]:
        return list(self._landmark_ids)

    def map_positions(self) -> np.ndarray:
        """Estimated map-landmark positions, (n,3), in the order of :attr:`landmark_ids`."""
        return self.state.eta.T.copy()

    def is_finite(self) -> bool:
        s = self.state
        return bool(np.all(np.isfinite(s.R)) and np.all(np.isfinite(s.p)) and np.all(np.isfinite(s.eta)))

    def _split(self, ids: np.ndarray, points: np.ndarray, directions: np.ndarray | None) -> Frame:
        ids = np.asarray(ids, dtype=np.int64).reshape(-1)
        points = np.asarray(points, dtype=float).reshape(-1, 3)
        is_anchor = np.fromiter((int(i) in self._anchor_pos for i in ids), dtype=bool, count=len(ids))
        anchor_ids = ids[is_anchor]
        b_dir = np.zeros((0, 3)) if directions is None else np.asarray(directions, dtype=float).reshape(-1, 3)
        return Frame(map_ids=ids[~is_anchor], y=points[~is_anchor], anchor_ids=anchor_ids,
                     a=np.array([self._anchor_pos[int(i)] for i in anchor_ids]).reshape(-1, 3),
                     b_anchor=points[is_anchor], d=self._directions[: len(b_dir)] if len(b_dir) else np.zeros((0, 3)),
                     b_dir=b_dir)
