"""The simulated camera: a pinhole image of the markers seen from the true camera pose (reads the truth).

Each marker is drawn by one perspective warp of its printed pattern into its bounding box only, farthest first
so that nearer markers occlude farther ones (painter's order; markers do not intersect). Markers with a corner
behind the near plane, or showing the camera their back, are not drawn. The pattern is taken at the resolution
just below its size in the image (a mip level), so that it is only ever magnified: bilinear sampling then
draws smooth edges where they project, instead of aliased ones. Distortion is applied by one remap of an ideal
(undistorted) canvas large enough to hold the distorted field of view. Pixel noise is drawn from a generator
seeded by (seed, frame step), so an image is a pure function of the poses, the scene and the step: a restarted
node or the offline loop renders it bit for bit the same (lockstep stays exact).
"""

from __future__ import annotations

import math
from collections import deque

import cv2
import numpy as np

from vslam_control.perception.camera_model import CameraIntrinsics
from vslam_control.perception.markers import BLACK, UNIT_CORNERS, WHITE, MarkerLayout, cells, marker_pattern

#: pixels per cell of the mip levels of a marker pattern
MIP_LEVELS = (1, 2, 4, 8, 16, 32)
NEAR_M = 0.05


class MarkerRenderer:
    """Renders ``layout`` as seen by a camera with intrinsics ``cam``."""

    def __init__(self, layout: MarkerLayout, cam: CameraIntrinsics, background: float = 110.0,
                 pixel_noise_std: float = 0.0, seed: int = 0):
        self.layout = layout
        self.cam = cam
        self.background = float(background)
        self.pixel_noise_std = float(pixel_noise_std)
        self.seed = int(seed)
        n_cells = cells(layout.family) + 2                       # black square + quiet zone
        self._n_cells = n_cells
        # Corners of the printed square with its quiet zone, in the marker frame (cv2.aruco corner order).
        ext = layout.sizes * n_cells / (n_cells - 2)
        local = UNIT_CORNERS[None, :, :] * ext[:, None, None]
        self._outer = layout.centres[:, None, :] + np.einsum('nij,ncj->nci', layout.rotations, local)   # (n,4,3)
        self._normals = layout.rotations[:, :, 2]
        self._mips: dict[tuple[int, int], np.ndarray] = {}
        self._canvas_K, self._canvas_size, self._maps = self._distortion_maps(cam)

    @property
    def canvas_K(self) -> np.ndarray:
        """Intrinsics of the ideal (undistorted) canvas: K, its principal point moved by the distortion margin."""
        return self._canvas_K.copy()

    @property
    def canvas_size(self) -> tuple[int, int]:
        """(width, height) of the ideal canvas that ``finish`` distorts into the image (the image's own size
        without distortion)."""
        return self._canvas_size

    # ------------------------------------------------------------------ set-up
    @staticmethod
    def _distortion_maps(cam: CameraIntrinsics):
        """The ideal canvas (its K and size) and the remap from it to the distorted image (None: no distortion)."""
        if not cam.distorted:
            return cam.K, (cam.width, cam.height), None
        u, v = np.meshgrid(np.arange(cam.width, dtype=np.float64), np.arange(cam.height, dtype=np.float64))
        ideal = cam.ideal_pixels(np.stack((u.ravel(), v.ravel()), axis=1))
        ui, vi = ideal[:, 0], ideal[:, 1]
        # The canvas holds every ideal pixel a distorted pixel samples (capped: strong barrel distortion near the
        # corners would otherwise ask for a huge canvas), plus a margin for bilinear interpolation.
        lo_u = max(float(ui.min()), -1.5 * cam.width)
        lo_v = max(float(vi.min()), -1.5 * cam.height)
        hi_u = min(float(ui.max()), 2.5 * cam.width)
        hi_v = min(float(vi.max()), 2.5 * cam.height)
        ox, oy = math.ceil(max(0.0, -lo_u)) + 2, math.ceil(max(0.0, -lo_v)) + 2
        size = (int(math.ceil(hi_u)) + ox + 3, int(math.ceil(hi_v)) + oy + 3)
        K = cam.K.copy()
        K[0, 2] += ox
        K[1, 2] += oy
        map_x = (ui + ox).astype(np.float32).reshape(cam.height, cam.width)
        map_y = (vi + oy).astype(np.float32).reshape(cam.height, cam.width)
        return K, size, (map_x, map_y)

    def _mip(self, index: int, ppc: int) -> np.ndarray:
        """Pattern of marker ``index`` at ``ppc`` pixels per cell as premultiplied (grey, coverage) float32."""
        key = (index, ppc)
        tex = self._mips.get(key)
        if tex is None:
            pattern = marker_pattern(self.layout.family, int(self.layout.ids[index]), ppc).astype(np.float32)
            grey = BLACK + (WHITE - BLACK) * (pattern / 255.0)
            tex = np.dstack((grey, np.ones_like(grey))).astype(np.float32)
            self._mips[key] = tex
        return tex

    # ------------------------------------------------------------------ rendering
    def canvas(self, R: np.ndarray, p: np.ndarray) -> np.ndarray:
        """The noise-free ideal canvas (float32) at camera pose (R, p): base ← camera optical frame."""
        K = self._canvas_K
        w, h = self._canvas_size
        img = np.full((h, w), self.background, dtype=np.float32)
        outer = (self._outer - p) @ R                      # (n,4,3) camera frame
        centre_cam = outer.mean(axis=1)
        normals_cam = self._normals @ R
        front = np.all(outer[:, :, 2] > NEAR_M, axis=1)
        facing = np.einsum('ni,ni->n', normals_cam, centre_cam) < 0.0
        shown = np.flatnonzero(front & facing)
        if not len(shown):
            return img
        quad = outer[shown]
        u = K[0, 0] * quad[:, :, 0] / quad[:, :, 2] + K[0, 2]
        v = K[1, 1] * quad[:, :, 1] / quad[:, :, 2] + K[1, 2]
        depth = np.linalg.norm(centre_cam[shown], axis=1)
        for j in np.argsort(-depth, kind='stable'):           # farthest first: nearer markers paint over
            self._draw(img, int(shown[j]), u[j], v[j], w, h)
        return img

    def _draw(self, img: np.ndarray, index: int, u: np.ndarray, v: np.ndarray, w: int, h: int) -> None:
        x0, x1 = max(int(math.floor(u.min())), 0), min(int(math.ceil(u.max())) + 1, w)
        y0, y1 = max(int(math.floor(v.min())), 0), min(int(math.ceil(v.max())) + 1, h)
        if x1 <= x0 or y1 <= y0:
            return
        # The largest level no bigger than the shortest side on screen: the pattern is magnified, never
        # minified, so bilinear sampling cannot alias its edges (minified 1-2x, they moved by up to 0.34 px).
        side_px = min(math.hypot(u[i] - u[i - 1], v[i] - v[i - 1]) for i in range(4))
        ppc = next((c for c in reversed(MIP_LEVELS) if c * self._n_cells <= side_px), MIP_LEVELS[0])
        tex = self._mip(index, ppc)
        n = tex.shape[0]
        # Pixel centres are at integer coordinates: the pattern's outer edges are at -0.5 and n - 0.5.
        src = np.array([[-0.5, -0.5], [n - 0.5, -0.5], [n - 0.5, n - 0.5], [-0.5, n - 0.5]], dtype=np.float32)
        dst = np.stack((u - x0, v - y0), axis=1).astype(np.float32)
        H = cv2.getPerspectiveTransform(src, dst)
        warped = cv2.warpPerspective(tex, H, (x1 - x0, y1 - y0), flags=cv2.INTER_LINEAR,
                                     borderMode=cv2.BORDER_CONSTANT, borderValue=(0.0, 0.0, 0.0, 0.0))
        roi = img[y0:y1, x0:x1]
        roi *= 1.0 - warped[:, :, 1]
        roi += warped[:, :, 0]

    def finish(self, canvas: np.ndarray, k: int) -> np.ndarray:
        """Distort, add the pixel noise of frame ``k``, quantise to mono8."""
        img = canvas
        if self._maps is not None:
            img = cv2.remap(img, self._maps[0], self._maps[1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        if self.pixel_noise_std > 0.0:
            rng = np.random.default_rng((self.seed, int(k)))
            img = img + self.pixel_noise_std * rng.standard_normal(img.shape, dtype=np.float32)
        return np.clip(np.rint(img), 0, 255).astype(np.uint8)

    def blank(self, k: int) -> np.ndarray:
        """What the camera sees when something covers the whole view: the background, with noise."""
        w, h = self._canvas_size
        return self.finish(np.full((h, w), self.background, dtype=np.float32), k)

    def render(self, poses: list[tuple[np.ndarray, np.ndarray]], k: int) -> np.ndarray:
        """mono8 image of frame ``k``: the mean of the canvases at ``poses`` (one pose: no motion blur)."""
        acc = self.canvas(*poses[0])
        for R, p in poses[1:]:
            acc += self.canvas(R, p)
        if len(poses) > 1:
            acc *= 1.0 / len(poses)
        return self.finish(acc, k)


class SimulatedCamera:
    """The camera on the end effector: the pose history of the exposure, occlusion windows, one image per frame.

    ``observe(k, R, p)`` is called with the true pose of every control step (the offline loop and camera_node
    alike, with the rotation as it crosses the wire); ``image(k)`` renders the frame stamped at step k, exposed
    over the ``exposure_steps`` steps before it (motion blur, ``blur_samples`` poses averaged).
    """

    def __init__(self, renderer: MarkerRenderer, dt: float, exposure_steps: int = 0, blur_samples: int = 1,
                 occlusion_windows: tuple[float, ...] = ()):
        self.renderer = renderer
        self.dt = float(dt)
        self.exposure_steps = int(exposure_steps)
        self.blur_samples = max(int(blur_samples), 1) if self.exposure_steps > 0 else 1
        self._poses: deque = deque(maxlen=self.exposure_steps + 1)
        self._windows = np.asarray(occlusion_windows, dtype=float).reshape(-1, 2)

    def observe(self, k: int, R: np.ndarray, p: np.ndarray) -> None:
        if self._poses and self._poses[-1][0] >= k:
            return
        self._poses.append((int(k), np.array(R, dtype=float), np.array(p, dtype=float)))

    def occluded(self, t: float) -> bool:
        return bool(np.any((self._windows[:, 0] <= t) & (t < self._windows[:, 1])))

    def exposure(self, k: int) -> list[tuple[np.ndarray, np.ndarray]]:
        """The poses averaged into frame k: evenly spaced over [k - exposure_steps, k] (those observed)."""
        have = {j: (R, p) for j, R, p in self._poses if k - self.exposure_steps <= j <= k}
        if k not in have:
            raise ValueError(f'no pose observed for frame step {k}')
        if self.blur_samples == 1:
            return [have[k]]
        steps = np.unique(np.rint(np.linspace(k - self.exposure_steps, k, self.blur_samples)).astype(int))
        return [have[j] for j in steps if j in have]

    def image(self, k: int) -> np.ndarray:
        if self.occluded(k * self.dt):
            return self.renderer.blank(k)
        return self.renderer.render(self.exposure(k), k)
