"""The camera's intrinsics from views of a marker board: K and the distortion, with OpenCV.

1. Each view: the board's markers found by ``cv2.aruco.ArucoDetector`` (the family's dictionary, sub-pixel
   corners), matched to the board's corners (``board.matchImagePoints``). A view is rejected, with its reason,
   when it cannot be read, has another size than the first, shows fewer than ``min_markers`` markers of the
   board, or its corners span less than ``min_span`` of the image's width or height (a board far away pins
   nothing down).
2. A first ``cv2.calibrateCamera`` on the corners as cv2.aruco found them. Its corners sit 0.1-0.2 px inside the
   markers' true edges (perception/detector.py measured it), so each is then found again from straight-line fits
   to the marker's edges in the undistorted image (the detector's ``refine_corners_twice``, with the first
   calibration's K and D), distorted back, and the camera calibrated again: the RMS falls from about 0.45 to
   0.14 px on the package's rendered views, the focal length error from 0.4-0.5 to about 0.1 px.
3. Views whose RMS exceeds ``outlier_factor`` times the median (and ``min_outlier_px``) are rejected and the
   camera calibrated once more, until none is.

Distortion models: ``plumb_bob`` (k1 k2 p1 p2 k3, ROS's name for OpenCV's five coefficients) or ``rational``
(``CALIB_RATIONAL_MODEL``: k1 k2 p1 p2 k3 k4 k5 k6, ROS's ``rational_polynomial``). The coverage is the fraction
of the cells of an 8x6 grid over the image that hold a corner of a view used; the standard deviations of fx, fy,
cx, cy and D are OpenCV's (``calibrateCameraExtended``), from the residuals.

Written as (1) a camera_info YAML in the format of ROS's camera_calibration_parsers (what a camera driver loads
from ``camera_info_url``; P = [K | 0], R = I: a monocular camera, the raw image), (2) the ``camera_node``
section of a scenario (image size, fx fy cx cy, plumb_bob distortion), which ``camera_node`` and the offline loop
read to simulate this camera (plumb_bob only: the section holds five coefficients).
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass, field

import cv2
import numpy as np
import yaml

from vslam_control.calibration.board import MarkerBoard
from vslam_control.errors import ConfigError
from vslam_control.perception.camera_model import CameraIntrinsics
from vslam_control.perception.detector import refine_corners_twice
from vslam_control.perception.markers import dictionary

MODELS = {'plumb_bob': ('plumb_bob', 0, 5), 'rational': ('rational_polynomial', cv2.CALIB_RATIONAL_MODEL, 8)}
MIN_MARKERS = 4
MIN_SPAN = 0.2              # of the image's width or height
MIN_VIEWS = 4
OUTLIER_FACTOR = 3.0
MIN_OUTLIER_PX = 0.2
COVERAGE_GRID = (8, 6)      # cells across, down
MAX_ROUNDS = 5


@dataclass(frozen=True)
class View:
    """The board's corners found in one view."""

    name: str
    ids: np.ndarray             # (m,) marker ids
    corners: np.ndarray         # (m,4,2) image pixels, cv2.aruco order
    image: np.ndarray = field(repr=False)


@dataclass(frozen=True)
class Rejected:
    name: str
    reason: str


@dataclass
class IntrinsicsResult:
    width: int
    height: int
    model: str                  # 'plumb_bob' or 'rational'
    K: np.ndarray               # (3,3)
    D: np.ndarray               # (5,) or (8,)
    rms_px: float
    view_rms_px: dict[str, float]
    used: list[str]
    rejected: list[Rejected]
    coverage: float
    std_K: np.ndarray           # (4,) fx fy cx cy
    std_D: np.ndarray
    corners: int                # corners in the final calibration

    @property
    def distortion_model(self) -> str:
        return MODELS[self.model][0]

    @property
    def camera(self) -> CameraIntrinsics:
        return CameraIntrinsics.from_matrix(self.width, self.height, self.K, self.D)

    def report(self) -> str:
        fx, fy, cx, cy = self.K[0, 0], self.K[1, 1], self.K[0, 2], self.K[1, 2]
        sfx, sfy, scx, scy = self.std_K
        lines = [f'reprojection RMS {self.rms_px:.3f} px over {self.corners} corners',
                 f'views: {len(self.used)} used, {len(self.rejected)} rejected',
                 *(f'  rejected {r.name}: {r.reason}' for r in self.rejected),
                 f'coverage: {100.0 * self.coverage:.0f} % of a {COVERAGE_GRID[0]}x{COVERAGE_GRID[1]} grid of the '
                 f'{self.width}x{self.height} image',
                 f'fx {fx:.3f} ± {sfx:.3f}  fy {fy:.3f} ± {sfy:.3f}  cx {cx:.3f} ± {scx:.3f}  cy {cy:.3f} ± '
                 f'{scy:.3f} px',
                 f'{self.distortion_model} D ' + ' '.join(f'{d:.5f} ± {s:.5f}' for d, s in zip(self.D, self.std_D))]
        return '\n'.join(lines)


class BoardDetector:
    """The board's markers in an image: ids and sub-pixel corners."""

    def __init__(self, board: MarkerBoard):
        self.board = board
        params = cv2.aruco.DetectorParameters()
        params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
        params.cornerRefinementMinAccuracy = 0.01
        params.cornerRefinementMaxIterations = 50
        self._aruco = cv2.aruco.ArucoDetector(dictionary(board.family), params)
        self._ids = set(int(i) for i in board.ids)

    def detect(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        corners, ids, _ = self._aruco.detectMarkers(image)
        if ids is None:
            return np.zeros(0, dtype=np.int64), np.zeros((0, 4, 2))
        ids = ids.ravel().astype(np.int64)
        c = np.asarray(corners, dtype=np.float64).reshape(-1, 4, 2)
        keep = np.array([i in self._ids for i in ids], dtype=bool)
        ids, c = ids[keep], c[keep]
        unique, counts = np.unique(ids, return_counts=True)
        once = np.isin(ids, unique[counts == 1])            # an id seen twice is not the board's (a reflection?)
        return ids[once], c[once]


def find_views(images: Iterable[tuple[str, np.ndarray | None, str]], board: MarkerBoard,
               min_markers: int = MIN_MARKERS, min_span: float = MIN_SPAN
               ) -> tuple[list[View], list[Rejected], tuple[int, int] | None]:
    """Usable views of ``(name, grey image or None, why it is None)``, the rejected ones, the image size."""
    det = BoardDetector(board)
    views, rejected = [], []
    size = None
    for name, image, why in images:
        if image is None:
            rejected.append(Rejected(name, why or 'cannot be read'))
            continue
        h, w = image.shape[:2]
        if size is None:
            size = (w, h)
        elif (w, h) != size:
            rejected.append(Rejected(name, f'{w}x{h} px, not the {size[0]}x{size[1]} of the first view'))
            continue
        ids, corners = det.detect(image)
        if len(ids) < min_markers:
            rejected.append(Rejected(name, f'{len(ids)} marker{"s" * (len(ids) != 1)} of the board found (at '
                                           f'least {min_markers})'))
            continue
        pts = corners.reshape(-1, 2)
        span = max(np.ptp(pts[:, 0]) / w, np.ptp(pts[:, 1]) / h)
        if span < min_span:
            rejected.append(Rejected(name, f'the board spans {100 * span:.0f} % of the image (at least '
                                           f'{100 * min_span:.0f} %): too far away'))
            continue
        views.append(View(name, ids, corners, image))
    return views, rejected, size


def _points(board: MarkerBoard, views: list[View]):
    obj = board.object_corners()
    index = {int(i): k for k, i in enumerate(board.ids)}
    o = [obj[[index[int(i)] for i in v.ids]].reshape(-1, 1, 3).astype(np.float32) for v in views]
    p = [v.corners.reshape(-1, 1, 2).astype(np.float32) for v in views]
    return o, p


def _calibrate(board: MarkerBoard, views: list[View], size: tuple[int, int], model: str):
    o, p = _points(board, views)
    flags = MODELS[model][1]
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    rms, K, D, _, _, std_i, _, per_view = cv2.calibrateCameraExtended(o, p, size, None, None, flags=flags,
                                                                      criteria=criteria)
    n = MODELS[model][2]
    return float(rms), K, D.ravel()[:n], std_i.ravel(), per_view.ravel()


def _refined(view: View, cam: CameraIntrinsics) -> View:
    """The view's corners from edge fits in the undistorted image, distorted back into the image (the markers
    whose edges failed are dropped)."""
    ideal, good = refine_corners_twice(view.image.astype(np.float32), view.corners, cam)
    norm = (ideal.reshape(-1, 2) - (cam.cx, cam.cy)) / (cam.fx, cam.fy)
    px = cam.project(np.column_stack((norm, np.ones(len(norm))))).reshape(-1, 4, 2)
    return View(view.name, view.ids[good], px[good], view.image)


def coverage(views: list[View], size: tuple[int, int], grid: tuple[int, int] = COVERAGE_GRID) -> float:
    """Fraction of the cells of a ``grid`` (across, down) over the image that hold a corner of a view."""
    w, h = size
    hit = np.zeros(grid[::-1], dtype=bool)
    for v in views:
        pts = v.corners.reshape(-1, 2)
        c = np.clip((pts[:, 0] / w * grid[0]).astype(int), 0, grid[0] - 1)
        r = np.clip((pts[:, 1] / h * grid[1]).astype(int), 0, grid[1] - 1)
        hit[r, c] = True
    return float(hit.mean())


def calibrate_intrinsics(images: Iterable[tuple[str, np.ndarray | None, str]], board: MarkerBoard,
                         model: str = 'plumb_bob', min_markers: int = MIN_MARKERS, min_span: float = MIN_SPAN,
                         outlier_factor: float = OUTLIER_FACTOR, refine: bool = True) -> IntrinsicsResult:
    """K and D from the views; ConfigError (naming the source) when too few views are usable."""
    if model not in MODELS:
        raise ConfigError('--model', f"unknown distortion model '{model}' (known: {', '.join(MODELS)})")
    views, rejected, size = find_views(images, board, min_markers, min_span)
    seen = len(views) + len(rejected)
    if seen == 0:
        raise ConfigError('SOURCE', 'no images')
    if len(views) < MIN_VIEWS:
        reasons = sorted({r.reason.split(' (')[0] for r in rejected})
        raise ConfigError('--board', f'{len(views)} of {seen} views show the board ({board.describe()}) well '
                          f'enough, at least {MIN_VIEWS} needed; the others: {"; ".join(reasons[:3])}')
    rms, K, D, std, per_view = _calibrate(board, views, size, model)
    if refine:
        cam = CameraIntrinsics.from_matrix(size[0], size[1], K, D)
        views = [v for v in (_refined(v, cam) for v in views) if len(v.ids) >= min_markers]
        rms, K, D, std, per_view = _calibrate(board, views, size, model)
    for _ in range(MAX_ROUNDS):
        limit = max(outlier_factor * float(np.median(per_view)), MIN_OUTLIER_PX)
        bad = per_view > limit
        if not np.any(bad) or len(views) - int(bad.sum()) < MIN_VIEWS:
            break
        rejected += [Rejected(v.name, f'reprojection RMS {e:.2f} px, over {limit:.2f} px ({outlier_factor:g}x '
                                      'the median view)') for v, e, b in zip(views, per_view, bad) if b]
        views = [v for v, b in zip(views, bad) if not b]
        rms, K, D, std, per_view = _calibrate(board, views, size, model)
    n = MODELS[model][2]
    return IntrinsicsResult(size[0], size[1], model, K, D, rms, {v.name: float(e) for v, e in zip(views, per_view)},
                            [v.name for v in views], rejected, coverage(views, size), std[:4], std[4:4 + n],
                            sum(4 * len(v.ids) for v in views))


# ---------------------------------------------------------------------------------------------- writers

def _matrix(rows: int, cols: int, data) -> dict:
    return {'rows': rows, 'cols': cols, 'data': [float(v) for v in np.asarray(data, dtype=float).ravel()]}


def camera_info_yaml(result: IntrinsicsResult, camera_name: str = 'camera') -> str:
    """The calibration in the format of ROS's camera_calibration_parsers (a driver's ``camera_info_url``)."""
    P = np.hstack((result.K, np.zeros((3, 1))))
    data = {'image_width': int(result.width), 'image_height': int(result.height), 'camera_name': camera_name,
            'camera_matrix': _matrix(3, 3, result.K),
            'distortion_model': result.distortion_model,
            'distortion_coefficients': _matrix(1, len(result.D), result.D),
            'rectification_matrix': _matrix(3, 3, np.eye(3)),
            'projection_matrix': _matrix(3, 4, P)}
    head = (f'# vslam_calibrate intrinsics: reprojection RMS {result.rms_px:.3f} px, {len(result.used)} views, '
            f'coverage {100 * result.coverage:.0f} %\n')
    return head + yaml.safe_dump(data, sort_keys=False, default_flow_style=None, width=1000)


def read_camera_info(text: str) -> CameraIntrinsics:
    """A camera_info YAML (camera_calibration_parsers' format) back as intrinsics."""
    data = yaml.safe_load(text)
    K = data['camera_matrix']['data']
    return CameraIntrinsics.from_matrix(data['image_width'], data['image_height'], K,
                                        data['distortion_coefficients']['data'])


def camera_node_params(result: IntrinsicsResult) -> dict:
    """The ``camera_node`` keys of a scenario for this camera (plumb_bob only)."""
    if result.model != 'plumb_bob':
        raise ConfigError('--model', f'the camera_node section holds plumb_bob distortion (5 values), not '
                          f'{result.distortion_model} ({len(result.D)})')
    K = result.K
    return {'image_width': int(result.width), 'image_height': int(result.height), 'fx': float(K[0, 0]),
            'fy': float(K[1, 1]), 'cx': float(K[0, 2]), 'cy': float(K[1, 2]),
            'distortion': [float(v) for v in result.D]}


def overlay_yaml(result: IntrinsicsResult) -> str:
    """The ``camera_node`` section as a ROS 2 parameter file (a second ``--params-file`` after the scenario's)."""
    head = ('# vslam_calibrate intrinsics: the camera_node section of a scenario for the calibrated camera.\n'
            '# ROS 2: a second --params-file after the scenario; vslam_run / vslam_sim: --overlay this file.\n')
    body = {'camera_node': {'ros__parameters': camera_node_params(result)}}
    return head + yaml.safe_dump(body, sort_keys=False, default_flow_style=None, width=1000)


def finite(result: IntrinsicsResult) -> bool:
    return all(math.isfinite(v) for v in (*result.K.ravel(), *result.D, result.rms_px))
