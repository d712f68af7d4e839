"""The front end: markers in a mono8 image → landmark points in the camera frame (never reads ground truth).

Per frame: ``cv2.aruco`` detection with sub-pixel corner refinement; then, per marker, the pose from its four
corners with the calibrated K and D (``solvePnP``, IPPE square: the exact planar-square solution, both
ambiguous poses compared, the better kept). A detection is dropped and counted, by reason, when its id is not
one the detector was told about (``unknown_id``), when the same id appears twice in the frame
(``duplicate_id``, both dropped: one of them is not the marker we think), when a corner is within
``border_margin_px`` of the image border (``cut_by_border``: the marker may be cut), when the viewing angle
exceeds ``max_view_angle_deg`` (``grazing_angle``: the pose of a foreshortened square is ill-conditioned), and
when the reprojection error of its pose exceeds ``max_reprojection_px`` (``reprojection``).

The landmark of a marker is its centre (``centre``, the pose's translation) or its four corners (``corners``,
ids 4·id + c, the pose applied to the model corners).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import cv2
import numpy as np

from vslam_control.perception.camera_model import CameraIntrinsics
from vslam_control.perception.markers import LANDMARKS_PER_MARKER, UNIT_CORNERS, corner_ids, dictionary

DROP_REASONS = ('unknown_id', 'duplicate_id', 'cut_by_border', 'grazing_angle', 'reprojection', 'pose_failed',
                'non_finite')


class ImageError(ValueError):
    """An image that cannot be used at all (wrong size, type, blank); ``reason`` is the counter key."""

    def __init__(self, reason: str, detail: str):
        super().__init__(detail)
        self.reason = reason


@dataclass(frozen=True)
class DetectorConfig:
    family: str = 'apriltag_36h11'
    marker_sizes: dict[int, float] = field(default_factory=dict)      # known id → black-square side [m]
    landmarks_per_marker: str = 'centre'
    max_reprojection_px: float = 1.0
    border_margin_px: float = 2.0
    max_view_angle_deg: float = 75.0
    min_contrast: float = 8.0          # grey-level range below which an image is blank (all black, saturated)


@dataclass
class Detections:
    """One frame's result: landmark ids and camera-frame points, and what was seen and dropped."""

    ids: np.ndarray                     # (m,) int64 landmark ids
    points: np.ndarray                  # (m,3) camera frame [m]
    marker_ids: np.ndarray              # (j,) ids of the markers kept
    corners_px: np.ndarray              # (j,4,2) their corners as cv2.aruco found them (drawing, not poses)
    reprojection_px: np.ndarray         # (j,) RMS reprojection error of their poses
    candidates: int = 0                 # markers the detector found, before the checks
    drops: dict[str, int] = field(default_factory=dict)
    seconds: float = 0.0


PROFILE_SAMPLES = 25        # samples across an edge (0.25 px apart at the widest profile)
EDGE_SAMPLES = 12           # profiles along each side


def refine_corners_batch(image: np.ndarray, corners: np.ndarray, cam: CameraIntrinsics
                         ) -> tuple[np.ndarray, np.ndarray]:
    """Corners of m markers from straight-line fits to their outer edges, in ideal (undistorted) pixels.

    The corner detector of cv2.aruco (contour + cornerSubPix) leaves the corners of small markers biased
    inwards by 0.1-0.2 px (measured on rendered markers of 40-70 px), which scales every marker's depth by
    0.3-0.5 %. An edge is located instead where the grey level crosses halfway between the black border and
    the white quiet zone (unbiased for a symmetric blur once the window reaches both plateaus: see
    :func:`refine_corners_twice`), sampled along each side away from the corners,
    undistorted, fitted with a line; adjacent lines intersect at the corners. The profile stays within 0.45 of
    a cell of the edge, so it never reaches the data bits inside or the background outside the quiet zone.
    Vectorised over markers, sides and samples: one remap and one undistortion per frame.

    ``image`` float32 (h,w), ``corners`` (m,4,2) in cv2.aruco order. Returns (m,4,2) ideal pixel corners and a
    (m,) mask of the markers whose four edges had enough clean crossings (the others are left as they came,
    undistorted).
    """
    c = np.asarray(corners, dtype=np.float64).reshape(-1, 4, 2)
    m = len(c)
    fallback = cam.ideal_pixels(c.reshape(-1, 2)).reshape(m, 4, 2)
    if not m:
        return fallback, np.zeros(0, dtype=bool)
    side = np.roll(c, -1, axis=1) - c                                    # (m,4,2): side i from corner i to i+1
    length = np.linalg.norm(side, axis=2)
    t = side / np.maximum(length, 1e-9)[:, :, None]
    nrm = np.stack((t[:, :, 1], -t[:, :, 0]), axis=2)
    outward = np.sign(np.einsum('msi,msi->ms', nrm, c - c.mean(axis=1, keepdims=True)))
    nrm *= np.where(outward == 0, 1.0, outward)[:, :, None]
    half = np.clip(0.45 * length.mean(axis=1) / 8.0, 1.0, 3.0)             # (m,) 0.45 of a cell
    u = np.linspace(-1.0, 1.0, PROFILE_SAMPLES)
    s = np.linspace(0.15, 0.85, EDGE_SAMPLES)
    base = c[:, :, None, :] + s[None, None, :, None] * side[:, :, None, :]            # (m,4,ns,2)
    offsets = half[:, None] * u[None, :]                                             # (m,no)
    pts = base[:, :, :, None, :] + offsets[:, None, None, :, None] * nrm[:, :, None, None, :]
    flat = pts.reshape(-1, PROFILE_SAMPLES, 2).astype(np.float32)                    # (m·4·ns, no)
    prof = cv2.remap(image, flat[..., 0], flat[..., 1], cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_REPLICATE).astype(np.float64)
    rows = np.arange(len(prof))
    lo = prof[:, :2].mean(axis=1)
    hi = prof[:, -2:].mean(axis=1)
    mid = 0.5 * (lo + hi)
    above = prof >= mid[:, None]
    j = np.argmax(above, axis=1)                                          # first sample at or above half
    ok = (hi - lo > 20.0) & (j > 0) & above[rows, j]
    j = np.maximum(j, 1)
    p0, p1 = prof[rows, j - 1], prof[rows, j]
    frac = np.where(p1 > p0, (mid - p0) / np.where(p1 > p0, p1 - p0, 1.0), 0.5)
    step = np.repeat(2.0 * half / (PROFILE_SAMPLES - 1), 4 * EDGE_SAMPLES)
    x = np.repeat(offsets, 4 * EDGE_SAMPLES, axis=0)[rows, j - 1] + frac * step
    edge = base.reshape(-1, 2) + x[:, None] * np.repeat(nrm.reshape(-1, 2), EDGE_SAMPLES, axis=0)
    ideal = cam.ideal_pixels(edge).reshape(m, 4, EDGE_SAMPLES, 2)
    w = ok.reshape(m, 4, EDGE_SAMPLES).astype(np.float64)
    n_ok = w.sum(axis=2)                                                    # (m,4)
    # Total least squares line per side: through the weighted mean, along the principal axis.
    mean = np.einsum('msk,mski->msi', w, ideal) / np.maximum(n_ok, 1.0)[:, :, None]
    d = (ideal - mean[:, :, None, :]) * w[:, :, :, None]
    sxx = np.einsum('mski,mski->ms', d[..., :1], d[..., :1])
    syy = np.einsum('mski,mski->ms', d[..., 1:], d[..., 1:])
    sxy = np.einsum('msk,msk->ms', d[..., 0], d[..., 1])
    theta = 0.5 * np.arctan2(2.0 * sxy, sxx - syy)                          # direction of the edge
    a, b = -np.sin(theta), np.cos(theta)                                    # its normal
    lines = np.stack((a, b, -(a * mean[:, :, 0] + b * mean[:, :, 1])), axis=2)     # (m,4,3): a x + b y + c = 0
    h = np.cross(np.roll(lines, 1, axis=1), lines)                          # corner i: sides i-1 and i
    with np.errstate(divide='ignore', invalid='ignore'):
        out = h[:, :, :2] / h[:, :, 2:]
    good = (np.all(n_ok >= 4, axis=1) & np.all(length >= 8.0, axis=1) & np.all(np.isfinite(out), axis=(1, 2))
            & np.all(np.abs(h[:, :, 2]) > 1e-12, axis=1))
    good &= np.max(np.abs(np.where(np.isfinite(out), out, 1e9) - fallback), axis=(1, 2)) <= 2.0
    return np.where(good[:, None, None], out, fallback), good


def refine_corners_twice(image: np.ndarray, corners: np.ndarray, cam: CameraIntrinsics
                         ) -> tuple[np.ndarray, np.ndarray]:
    """:func:`refine_corners_batch`, then again from its own corners (distorted back into the image).

    One pass samples a window centred on cv2.aruco's edges, which sit 0.1-0.37 px inside; where the rendered or
    optical edge is soft the window's outer end misses the white plateau and the halfway level is pulled
    inwards (corners 0.04-0.07 px in: +0.15-0.4 % range beyond 2.8 m at 640x480). Centred on the first pass's
    edges, the second pass leaves about 0.005 px.
    """
    first, good = refine_corners_batch(image, corners, cam)
    if not np.any(good):
        return first, good
    normalised = (first[good] - (cam.cx, cam.cy)) / (cam.fx, cam.fy)
    again = cam.project(np.concatenate((normalised.reshape(-1, 2), np.ones((normalised.size // 2, 1))), axis=1))
    second, good2 = refine_corners_batch(image, again.reshape(-1, 4, 2), cam)
    out = first.copy()
    idx = np.flatnonzero(good)
    out[idx[good2]] = second[good2]
    return out, good


def refine_corners(image: np.ndarray, corners: np.ndarray, cam: CameraIntrinsics) -> np.ndarray | None:
    """:func:`refine_corners_twice` for one marker: (4,2) ideal pixel corners, or None if its edges failed."""
    out, good = refine_corners_twice(image, np.asarray(corners).reshape(1, 4, 2), cam)
    return out[0] if good[0] else None


class MarkerDetector:
    def __init__(self, cfg: DetectorConfig):
        if cfg.landmarks_per_marker not in LANDMARKS_PER_MARKER:
            raise ValueError(f'landmarks_per_marker must be one of {LANDMARKS_PER_MARKER}')
        self.cfg = cfg
        params = cv2.aruco.DetectorParameters()
        params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
        params.cornerRefinementMinAccuracy = 0.01
        params.cornerRefinementMaxIterations = 50
        # OpenCV's own border rule (3 px) would lose markers near the border without a trace; ours is counted.
        params.minDistanceToBorder = 0
        self._aruco = cv2.aruco.ArucoDetector(dictionary(cfg.family), params)
        self._known = np.array(sorted(cfg.marker_sizes), dtype=np.int64)
        self._sizes = np.array([cfg.marker_sizes[i] for i in self._known], dtype=float)
        self._cos_max = math.cos(math.radians(cfg.max_view_angle_deg))
        self.edge_fallbacks = 0          # markers whose edges could not be fitted (their aruco corners used)

    def check_image(self, image: np.ndarray, cam: CameraIntrinsics) -> None:
        """Raise ImageError unless ``image`` is a usable mono8 frame of ``cam``'s size."""
        if not isinstance(image, np.ndarray) or image.dtype != np.uint8 or image.ndim != 2:
            raise ImageError('bad_image', 'expected a 2-D uint8 (mono8) image')
        if image.shape != (cam.height, cam.width):
            raise ImageError('wrong_size', f'image is {image.shape[1]}x{image.shape[0]}, camera_info says '
                             f'{cam.width}x{cam.height}')
        lo, hi = int(image.min()), int(image.max())
        if hi - lo < self.cfg.min_contrast:
            raise ImageError('blank_image', f'no contrast (grey levels {lo}..{hi}: all black, saturated or '
                             'covered)')

    def detect(self, image: np.ndarray, cam: CameraIntrinsics) -> Detections:
        t0 = time.perf_counter()
        self.check_image(image, cam)
        self._K = cam.K
        cfg = self.cfg
        corners, ids, _ = self._aruco.detectMarkers(image)
        drops: dict[str, int] = {}
        n = 0 if ids is None else len(ids)
        keep_ids, keep_pts, keep_corners, keep_err = [], [], [], []
        if n:
            ids = ids.reshape(-1).astype(np.int64)
            uniq, counts = np.unique(ids, return_counts=True)
            repeated = set(uniq[counts > 1].tolist())
            passed = []
            for c, mid in zip(corners, ids):
                reason = self._check(int(mid), c.reshape(4, 2), cam, repeated)
                if reason is None:
                    passed.append((int(mid), c.reshape(4, 2)))
                else:
                    drops[reason] = drops.get(reason, 0) + 1
            if passed:
                raw = np.array([c for _, c in passed])
                ideal, good = refine_corners_twice(image.astype(np.float32), raw, cam)
                self.edge_fallbacks += int(np.sum(~good))     # no clean edges: the detector's own corners
                for (mid, c), ic in zip(passed, ideal):
                    reason, pts, err = self._pose(mid, ic)
                    if reason is not None:
                        drops[reason] = drops.get(reason, 0) + 1
                        continue
                    keep_ids.append(mid)
                    keep_pts.append(pts)
                    keep_corners.append(c)
                    keep_err.append(err)
        if keep_ids:
            mids = np.asarray(keep_ids, dtype=np.int64)
            order = np.argsort(mids, kind='stable')            # a frame's landmarks in id order
            mids = mids[order]
            pts = np.asarray(keep_pts)[order]
            if cfg.landmarks_per_marker == 'centre':
                lm_ids, points = mids, pts[:, 0, :]
            else:
                lm_ids, points = corner_ids(mids).reshape(-1), pts[:, 1:, :].reshape(-1, 3)
            result = Detections(lm_ids, points, mids, np.asarray(keep_corners)[order],
                                np.asarray(keep_err)[order], n, drops)
        else:
            result = Detections(np.zeros(0, dtype=np.int64), np.zeros((0, 3)), np.zeros(0, dtype=np.int64),
                                np.zeros((0, 4, 2)), np.zeros(0), n, drops)
        result.seconds = time.perf_counter() - t0
        return result

    def _check(self, mid: int, c: np.ndarray, cam: CameraIntrinsics, repeated: set) -> str | None:
        j = np.searchsorted(self._known, mid)
        if j >= len(self._known) or self._known[j] != mid:
            return 'unknown_id'
        if mid in repeated:
            return 'duplicate_id'
        m = self.cfg.border_margin_px
        if c[:, 0].min() < m or c[:, 1].min() < m or c[:, 0].max() > cam.width - 1 - m \
                or c[:, 1].max() > cam.height - 1 - m:
            return 'cut_by_border'
        return None

    def _pose(self, mid: int, c: np.ndarray):
        """(drop reason or None, points (5,3): centre then the four corners, RMS reprojection error), from the
        corners in ideal pixels (distortion already removed)."""
        size = float(self._sizes[np.searchsorted(self._known, mid)])
        obj = UNIT_CORNERS * size
        try:
            # IPPE solves the homography of the square exactly (the better of its two poses); Levenberg-Marquardt
            # on the reprojection error then weighs all four corners (measured: 4-5x smaller error at 1 m).
            ok, rvec, tvec = cv2.solvePnP(obj, c, self._K, None, flags=cv2.SOLVEPNP_IPPE_SQUARE)
            if not ok:
                return 'pose_failed', None, None
            rvec, tvec = cv2.solvePnPRefineLM(obj, c, self._K, None, rvec, tvec)
        except cv2.error:
            return 'pose_failed', None, None
        rvec, tvec = rvec.reshape(3), tvec.reshape(3)
        R, _ = cv2.Rodrigues(rvec)
        pts = np.vstack((tvec, obj @ R.T + tvec))
        if not np.all(np.isfinite(pts)) or np.any(pts[:, 2] <= 0.0):
            return 'non_finite', None, None
        K = self._K
        proj = pts[1:, :2] / pts[1:, 2:] * (K[0, 0], K[1, 1]) + (K[0, 2], K[1, 2])     # ideal pinhole
        err = float(np.sqrt(np.mean(np.sum((proj - c) ** 2, axis=1))))
        # Viewing angle: between the marker's normal and the line of sight to its centre.
        cos_view = -float(R[:, 2] @ tvec) / float(np.linalg.norm(tvec))
        if cos_view < self._cos_max:
            return 'grazing_angle', None, None
        if err > self.cfg.max_reprojection_px:
            return 'reprojection', None, None
        return None, pts, err

    @staticmethod
    def draw(image: np.ndarray, det: Detections) -> np.ndarray:
        """The debug image: the frame (bgr8) with the kept markers' corners and ids drawn."""
        out = cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
        if len(det.marker_ids):
            cv2.aruco.drawDetectedMarkers(out, [c.reshape(1, 4, 2).astype(np.float32) for c in det.corners_px],
                                          det.marker_ids.reshape(-1, 1).astype(np.int32))
        return out
