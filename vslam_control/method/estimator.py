"""What every estimator of X = Ψ(R, p, η) ∈ SLAM_n(3) shares: the state, its map bookkeeping, the frame split.

The estimators (observer.VslamObserver, inekf.InvariantEKF) add ``propagate(z, dt)``, ``correct(t, ids, points,
directions) -> CorrectionReport``, ``snapshot``/``restore`` and ``reconfigure``; the offline loop, the observer
node and latency.DelayedCorrection use only this interface.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vslam_control.method import kernels_observer
from vslam_control.method.lie import SlamState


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
        # The same anchors as sorted arrays, so that a frame is split with one searchsorted (no per-id dict lookups).
        order = sorted(anchor_pos)
        self._anchor_sorted_ids = np.asarray(order, dtype=np.int64)
        self._anchor_sorted_pos = np.asarray([anchor_pos[i] for i in order], dtype=float).reshape(-1, 3)
        self._directions = np.asarray(directions, dtype=float).reshape(-1, 3)
        self._lookup_cache: tuple | None = None     # (list object, sorted ids, their columns)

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
        return kernels_observer.all_finite(s.R, s.p, s.eta)

    def _split(self, ids: np.ndarray, points: np.ndarray, directions: np.ndarray | None) -> Frame:
        ids = np.ascontiguousarray(ids, dtype=np.int64).reshape(-1)
        # contiguous: one compiled signature of the frame kernels, whatever view a sensor hands over
        points = np.ascontiguousarray(points, dtype=float).reshape(-1, 3)
        b_dir = np.zeros((0, 3)) if directions is None else np.asarray(directions, dtype=float).reshape(-1, 3)
        d = self._directions[: len(b_dir)] if len(b_dir) else np.zeros((0, 3))
        known = self._anchor_sorted_ids
        if not len(known):
            return Frame(map_ids=ids, y=points, anchor_ids=ids[:0], a=np.zeros((0, 3)), b_anchor=points[:0],
                         d=d, b_dir=b_dir)
        # the split keeps the frame's order (kernels_observer.split_frame: one binary search per point)
        n = len(ids)
        map_ids, y, anchor_ids, a, b_anchor = (np.empty(n, dtype=np.int64), np.empty((n, 3)),
                                               np.empty(n, dtype=np.int64), np.empty((n, 3)), np.empty((n, 3)))
        n_map, n_anc = kernels_observer.split_frame(ids, points, known, self._anchor_sorted_pos, map_ids, y, anchor_ids,
                                                    a, b_anchor)
        return Frame(map_ids=map_ids[:n_map], y=y[:n_map], anchor_ids=anchor_ids[:n_anc], a=a[:n_anc],
                     b_anchor=b_anchor[:n_anc], d=d, b_dir=b_dir)

    def _lookup(self, ids: np.ndarray) -> np.ndarray:
        """State columns of ``ids`` (-1 for ids not in the map): one binary search per id in the sorted known ids
        (kernels_observer.lookup_columns), so a frame of a thousand landmarks costs no thousand dict lookups."""
        ids = np.asarray(ids, dtype=np.int64)
        if not self._landmark_ids:
            return np.full(len(ids), -1, dtype=np.int64)
        cache = self._lookup_cache
        if cache is None or cache[0] is not self._landmark_ids or len(cache[1]) != len(self._landmark_ids):
            known = np.asarray(self._landmark_ids, dtype=np.int64)
            order = np.argsort(known, kind='stable')
            cache = self._lookup_cache = (self._landmark_ids, known[order], order)
        out = np.empty(len(ids), dtype=np.int64)
        kernels_observer.lookup_columns(cache[1], cache[2], ids, out)
        return out

    def _append_landmarks(self, ids: np.ndarray) -> np.ndarray:
        """Give new landmark ids the next state columns, in the order given; returns those columns."""
        if len(np.unique(ids)) != len(ids):
            raise ValueError('a frame lists a landmark id twice')   # the nodes drop such frames before
        start = len(self._landmark_ids)
        for offset, lid in enumerate(ids):
            self._columns[int(lid)] = start + offset
            self._landmark_ids.append(int(lid))
        self._lookup_cache = None
        return np.arange(start, start + len(ids), dtype=np.int64)


def column_index(cols: np.ndarray):
    """``cols`` as a slice when it is a run of consecutive columns (a view instead of a gathered copy), else itself."""
    if len(cols) and cols[-1] - cols[0] == len(cols) - 1 and np.all(np.diff(cols) == 1):
        return slice(int(cols[0]), int(cols[-1]) + 1)
    return cols
