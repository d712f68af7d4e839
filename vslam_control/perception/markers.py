"""Square fiducial markers: families, the layout on the wall, landmark points per marker, printable images.

Marker frame (OpenCV's convention for ``SOLVEPNP_IPPE_SQUARE``): origin at the centre of the black square,
x to the right and y up as a viewer in front of the marker sees it, z out of the marker towards the viewer. The
side length ``size`` is the outer side of the black square; the printed marker also has a white quiet zone of
one cell around it, which the detector needs and which is not part of ``size``.

Corners are numbered as ``cv2.aruco`` returns them: 0 top-left, 1 top-right, 2 bottom-right, 3 bottom-left.
With ``landmarks_per_marker = corners`` corner c of marker ``id`` is the landmark ``4·id + c``.
"""

from __future__ import annotations

import functools
import operator
from dataclasses import dataclass

import cv2
import numpy as np

#: configured family name → OpenCV predefined dictionary
FAMILIES: dict[str, int] = {
    'apriltag_36h11': cv2.aruco.DICT_APRILTAG_36h11,
    'apriltag_25h9': cv2.aruco.DICT_APRILTAG_25h9,
    'apriltag_16h5': cv2.aruco.DICT_APRILTAG_16h5,
    'aruco_4x4_1000': cv2.aruco.DICT_4X4_1000,
    'aruco_5x5_1000': cv2.aruco.DICT_5X5_1000,
    'aruco_6x6_1000': cv2.aruco.DICT_6X6_1000,
    'aruco_original': cv2.aruco.DICT_ARUCO_ORIGINAL,
}

LANDMARKS_PER_MARKER = ('centre', 'corners')

#: marker-frame corners of a unit square, in cv2.aruco order (top-left, top-right, bottom-right, bottom-left)
UNIT_CORNERS = np.array([[-0.5, 0.5, 0.0], [0.5, 0.5, 0.0], [0.5, -0.5, 0.0], [-0.5, -0.5, 0.0]])

# Printed grey levels: paper white and toner black as a camera sees them (neither saturates the sensor).
WHITE = 220.0
BLACK = 30.0


@functools.cache
def dictionary(family: str) -> cv2.aruco.Dictionary:
    if family not in FAMILIES:
        raise ValueError(f"unknown marker family '{family}' (known: {', '.join(FAMILIES)})")
    return cv2.aruco.getPredefinedDictionary(FAMILIES[family])


def family_size(family: str) -> int:
    """Number of ids in the family."""
    return int(dictionary(family).bytesList.shape[0])


def cells(family: str) -> int:
    """Cells along one side of the black square (data bits + the one-cell black border on each side)."""
    return int(dictionary(family).markerSize) + 2


def marker_pattern(family: str, marker_id: int, pixels_per_cell: int, quiet_zone: bool = True) -> np.ndarray:
    """The marker as a uint8 image (0 black, 255 white), ``pixels_per_cell`` pixels per cell, with a white quiet
    zone of one cell on every side unless ``quiet_zone`` is false."""
    d = dictionary(family)
    n = int(d.markerSize) + 2
    marker_id = operator.index(marker_id)           # an int, never a float silently truncated
    pixels_per_cell = operator.index(pixels_per_cell)
    if pixels_per_cell < 1:
        raise ValueError(f'pixels_per_cell must be >= 1 (got {pixels_per_cell})')
    if not 0 <= marker_id < d.bytesList.shape[0]:
        raise ValueError(f'id {marker_id} is not in {family} (0..{d.bytesList.shape[0] - 1})')
    img = cv2.aruco.generateImageMarker(d, int(marker_id), n * pixels_per_cell, borderBits=1)
    if quiet_zone:
        img = cv2.copyMakeBorder(img, pixels_per_cell, pixels_per_cell, pixels_per_cell, pixels_per_cell,
                                 cv2.BORDER_CONSTANT, value=255)
    return img


def wall_rotation(normal: np.ndarray) -> np.ndarray:
    """Rotation base ← marker for a marker whose face points along ``normal``: z = normal, y = "up" (the base +z
    axis projected on the marker plane; base +x for a marker on the floor or ceiling), x = y × z."""
    z = np.asarray(normal, dtype=float)
    z = z / np.linalg.norm(z)
    up = np.array([0.0, 0.0, 1.0]) if abs(z[2]) < 0.95 else np.array([1.0, 0.0, 0.0])
    y = up - (up @ z) * z
    y /= np.linalg.norm(y)
    return np.column_stack((np.cross(y, z), y, z))


@dataclass(frozen=True)
class MarkerLayout:
    """The markers of a scenario: ids, centres, orientations (base ← marker) and black-square sides."""

    family: str
    ids: np.ndarray           # (n,) int64
    centres: np.ndarray       # (n,3) base frame [m]
    rotations: np.ndarray     # (n,3,3) base ← marker
    sizes: np.ndarray         # (n,) [m]

    @staticmethod
    def facing(family: str, ids, centres, sizes, normals=None, facing_point=(0.0, 0.0, 1.0)) -> MarkerLayout:
        """Markers at ``centres`` whose faces point along ``normals`` (rows) or, without them, towards
        ``facing_point`` (a board hung to face the robot)."""
        ids = np.asarray(ids, dtype=np.int64).reshape(-1)
        centres = np.asarray(centres, dtype=float).reshape(-1, 3)
        sizes = np.broadcast_to(np.asarray(sizes, dtype=float), ids.shape).copy()
        if normals is None or len(normals) == 0:
            normals = np.asarray(facing_point, dtype=float) - centres
        normals = np.asarray(normals, dtype=float).reshape(-1, 3)
        if len(normals) != len(ids):
            raise ValueError(f'{len(normals)} normals for {len(ids)} markers')
        if np.any(np.linalg.norm(normals, axis=1) < 1e-9):
            raise ValueError('a marker normal is zero (a marker at the facing point?)')
        rotations = np.array([wall_rotation(nv) for nv in normals]).reshape(-1, 3, 3)
        return MarkerLayout(family, ids, centres, rotations, sizes)

    def __len__(self) -> int:
        return len(self.ids)

    def corners(self) -> np.ndarray:
        """(n,4,3) base-frame corners of the black squares, in cv2.aruco order."""
        local = UNIT_CORNERS[None, :, :] * self.sizes[:, None, None]
        return self.centres[:, None, :] + np.einsum('nij,ncj->nci', self.rotations, local)

    def landmark_points(self, per_marker: str) -> tuple[np.ndarray, np.ndarray]:
        """Landmark ids and base-frame positions measured from these markers: the centres, or the four corners
        with ids 4·id + c."""
        if per_marker == 'centre':
            return self.ids.copy(), self.centres.copy()
        if per_marker == 'corners':
            return corner_ids(self.ids).reshape(-1), self.corners().reshape(-1, 3)
        raise ValueError(f"landmarks_per_marker must be one of {LANDMARKS_PER_MARKER} (got '{per_marker}')")


def corner_ids(marker_ids: np.ndarray) -> np.ndarray:
    """(n,4) landmark ids of the corners of markers ``marker_ids``."""
    return 4 * np.asarray(marker_ids, dtype=np.int64)[:, None] + np.arange(4)
