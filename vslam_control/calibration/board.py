"""The calibration board: a grid of markers of one of the package's families (``cv2.aruco.GridBoard``).

Board frame (OpenCV's, ``board.getObjPoints()``): origin at the top-left corner of the top-left marker's black
square, x to the right along a row, y down along a column, z into the board (away from a viewer in front of
it). Markers are numbered row by row from ``first_id``. ``marker_m`` is the side of each black square and
``gap_m`` the space between neighbouring black squares, as printed; the pitch is ``marker_m + gap_m``. Each marker
keeps its white quiet zone of one cell inside the gap, so the gap must be at least two cells.

The default first id, 200, keeps the board's ids clear of the scenarios' landmarks (0-19) and anchors (100-103),
so that a board seen during a run is never taken for a landmark.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import cv2
import numpy as np

from vslam_control.errors import ConfigError
from vslam_control.perception.markers import FAMILIES, MarkerLayout, cells, dictionary, family_size

DEFAULT_FIRST_ID = 200
DEFAULT_FAMILY = 'apriltag_36h11'


def parse_grid(text: str, param: str = '--board') -> tuple[int, int]:
    """``'6x8'`` → (rows, cols)."""
    m = re.fullmatch(r'\s*([0-9]+)\s*[xX]\s*([0-9]+)\s*', str(text))
    if m is None:
        raise ConfigError(param, f"'{text}' is not ROWSxCOLS (e.g. 6x8)")
    return int(m[1]), int(m[2])


@dataclass(frozen=True)
class MarkerBoard:
    """rows x cols markers of ``family``, black squares ``marker_m`` wide, ``gap_m`` apart, ids from ``first_id``."""

    rows: int
    cols: int
    marker_m: float
    gap_m: float
    first_id: int = DEFAULT_FIRST_ID
    family: str = DEFAULT_FAMILY

    def __post_init__(self) -> None:
        if self.family not in FAMILIES:
            raise ConfigError('--family', f"unknown marker family '{self.family}' (known: {', '.join(FAMILIES)})")
        if not (1 <= self.rows <= 100 and 1 <= self.cols <= 100) or self.rows * self.cols < 2:
            raise ConfigError('--board', f'{self.rows}x{self.cols}: rows and columns must be 1..100, at least two '
                              'markers')
        if not (np.isfinite(self.marker_m) and self.marker_m > 0.0):
            raise ConfigError('--size-mm', f'the marker side must be positive (got {self.marker_m * 1e3:g} mm)')
        quiet = 2.0 * self.marker_m / cells(self.family)
        if not (np.isfinite(self.gap_m) and self.gap_m >= quiet - 1e-12):
            raise ConfigError('--gap-mm', f'the gap must hold the quiet zones of both neighbours, two cells of '
                              f'{self.family}: at least {quiet * 1e3:.3g} mm for {self.marker_m * 1e3:g} mm markers '
                              f'(got {self.gap_m * 1e3:g} mm)')
        n = family_size(self.family)
        if self.first_id < 0 or self.first_id + self.rows * self.cols > n:
            raise ConfigError('--first-id', f'ids {self.first_id}..{self.first_id + self.rows * self.cols - 1} of '
                              f'a {self.rows}x{self.cols} board are not all in {self.family}, which has ids '
                              f'0..{n - 1}')

    @property
    def ids(self) -> np.ndarray:
        """(rows·cols,) marker ids, row by row."""
        return np.arange(self.first_id, self.first_id + self.rows * self.cols, dtype=np.int64)

    @property
    def pitch_m(self) -> float:
        return self.marker_m + self.gap_m

    @property
    def size_m(self) -> tuple[float, float]:
        """(width, height) of the black squares' extent [m] (without the outer quiet zone)."""
        return self.cols * self.pitch_m - self.gap_m, self.rows * self.pitch_m - self.gap_m

    def cv_board(self) -> cv2.aruco.GridBoard:
        """OpenCV's board, for ``matchImagePoints``."""
        return cv2.aruco.GridBoard((self.cols, self.rows), float(self.marker_m), float(self.gap_m),
                                   dictionary(self.family), self.ids.astype(np.int32))

    def object_corners(self) -> np.ndarray:
        """(n,4,3) corners of each black square in the board frame, in cv2.aruco order (TL, TR, BR, BL)."""
        r, c = np.divmod(np.arange(self.rows * self.cols), self.cols)
        x0, y0 = c * self.pitch_m, r * self.pitch_m
        s = self.marker_m
        local = np.array([[0.0, 0.0], [s, 0.0], [s, s], [0.0, s]])
        xy = np.stack((x0, y0), axis=1)[:, None, :] + local[None, :, :]
        return np.concatenate((xy, np.zeros(xy.shape[:2] + (1,))), axis=2)

    def layout(self, R: np.ndarray | None = None, p: np.ndarray | None = None) -> MarkerLayout:
        """The board as a MarkerLayout, the board frame at pose (R, p) in the world (world ← board).

        The marker frame (x right, y up, z towards the viewer) is the board frame turned by pi about x."""
        R = np.eye(3) if R is None else np.asarray(R, dtype=float)
        p = np.zeros(3) if p is None else np.asarray(p, dtype=float).reshape(3)
        board_marker = np.diag([1.0, -1.0, -1.0])                 # board ← marker
        n = self.rows * self.cols
        centres = self.object_corners().mean(axis=1) @ R.T + p
        rotations = np.broadcast_to(R @ board_marker, (n, 3, 3)).copy()
        return MarkerLayout(self.family, self.ids, centres, rotations, np.full(n, float(self.marker_m)))

    def describe(self) -> str:
        """One line: what is printed on the board."""
        return (f'{self.rows}x{self.cols} {self.family} markers, ids {self.first_id}-{self.ids[-1]}, black square '
                f'{self.marker_m * 1e3:g} mm, gap {self.gap_m * 1e3:g} mm')
