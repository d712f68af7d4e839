"""The pinhole camera with radial-tangential (plumb_bob) distortion, as sensor_msgs/CameraInfo describes it.

Optical frame: x right, y down, z forward (REP-103 ``_optical``). Distortion D = (k1, k2, p1, p2, k3), OpenCV's
model, which is what ROS calls ``plumb_bob``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np

PLUMB_BOB = 'plumb_bob'


class CameraModelError(ValueError):
    """Intrinsics that cannot describe a camera (zero or non-finite focal length, wrong sizes, ...)."""


@dataclass(frozen=True)
class CameraIntrinsics:
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    distortion: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0)
    K: np.ndarray = field(init=False, repr=False, compare=False)
    D: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if not (isinstance(self.width, (int, np.integer)) and isinstance(self.height, (int, np.integer))) \
                or not (8 <= self.width <= 16384 and 8 <= self.height <= 16384):
            raise CameraModelError(f'image size {self.width}x{self.height} is not 8..16384 pixels per side')
        vals = (self.fx, self.fy, self.cx, self.cy, *self.distortion)
        if not all(isinstance(v, (int, float, np.floating, np.integer)) and math.isfinite(v) for v in vals):
            raise CameraModelError('intrinsics or distortion not finite')
        if self.fx <= 0 or self.fy <= 0:
            raise CameraModelError(f'focal length must be positive (fx={self.fx}, fy={self.fy})')
        if len(self.distortion) not in (0, 4, 5, 8):
            raise CameraModelError(f'plumb_bob distortion needs 5 values (got {len(self.distortion)})')
        if len(self.distortion) < 5:
            object.__setattr__(self, 'distortion', tuple(self.distortion) + (0.0,) * (5 - len(self.distortion)))
        object.__setattr__(self, 'K', np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy],
                                                [0.0, 0.0, 1.0]]))
        object.__setattr__(self, 'D', np.asarray(self.distortion, dtype=float))

    @staticmethod
    def from_matrix(width: int, height: int, K, D=()) -> CameraIntrinsics:
        """From a row-major 3×3 K (CameraInfo.k) and D (CameraInfo.d)."""
        k = np.asarray(K, dtype=float).reshape(-1)
        if k.size != 9:
            raise CameraModelError(f'K needs 9 values (got {k.size})')
        if not np.all(np.isfinite(k)):
            raise CameraModelError('K is not finite')
        if k[1] != 0.0 or k[3] != 0.0 or k[6] != 0.0 or k[7] != 0.0 or k[8] != 1.0:
            raise CameraModelError('K is not an upper-triangular pinhole matrix with K[2,2] = 1')
        return CameraIntrinsics(int(width), int(height), float(k[0]), float(k[4]), float(k[2]), float(k[5]),
                                tuple(float(v) for v in np.asarray(D, dtype=float).reshape(-1)))

    @property
    def distorted(self) -> bool:
        return bool(np.any(self.D != 0.0))

    def horizontal_fov_deg(self) -> float:
        return math.degrees(2.0 * math.atan(0.5 * self.width / self.fx))

    def ideal_pixels(self, px: np.ndarray) -> np.ndarray:
        """Undistorted (ideal pinhole) pixel coordinates (m,2) of distorted pixels (m,2); iterated to 1e-10 px,
        not OpenCV's fixed five iterations, which leave visible errors towards the corners of a wide lens."""
        px = np.asarray(px, dtype=np.float64).reshape(-1, 2)
        if not self.distorted or not len(px):
            return px.copy()
        norm = cv2.undistortPoints(px.reshape(-1, 1, 2), self.K, self.D, None, None, None,
                                   (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-10)).reshape(-1, 2)
        return np.column_stack((self.fx * norm[:, 0] + self.cx, self.fy * norm[:, 1] + self.cy))

    def project(self, points_cam: np.ndarray) -> np.ndarray:
        """Pixel coordinates (m,2) of camera-frame points (m,3) with z > 0, distortion included."""
        pts = np.asarray(points_cam, dtype=float).reshape(-1, 3)
        x = pts[:, 0] / pts[:, 2]
        y = pts[:, 1] / pts[:, 2]
        k1, k2, p1, p2, k3 = self.D[:5]
        k4, k5, k6 = self.D[5:8] if len(self.D) >= 8 else (0.0, 0.0, 0.0)
        r2 = x * x + y * y
        radial = (1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))) / (1.0 + r2 * (k4 + r2 * (k5 + r2 * k6)))
        xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
        yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
        return np.column_stack((self.fx * xd + self.cx, self.fy * yd + self.cy))
