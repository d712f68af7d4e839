"""MuJoCo's camera: the marker wall rendered by MuJoCo's OpenGL renderer, behind the interface of
:class:`~vslam_control.perception.render.MarkerRenderer` (issue 26, ``camera_node.renderer: mujoco``).

The detector then sees images the package did not draw. The scene is built in code with ``mujoco.MjSpec``:

* each marker is a plane geom the size of its printed square with the quiet zone, textured with
  ``marker_pattern`` of its family and id (grey levels BLACK and WHITE of ``perception/markers.py``), centred and
  turned as the layout says (the plane's frame is the marker frame: x right, y up, z towards the viewer);
* the background is a flat skybox of ``background_level``: every ray that meets no marker sees it, as the
  package's canvas is filled with it;
* the only light is the headlight, ambient 1, diffuse and specular 0; materials have no specular, shininess or
  reflectance: a texel is rendered at its own grey level, whatever the angle (no shading, no shadows, no haze);
* the camera is on a mocap body set to the true camera pose each frame. The optical frame (x right, y down,
  z forward) is MuJoCo's camera frame (x right, y up, looking along -z) turned by pi about x. Its intrinsics are
  the package's: sensor size = canvas size in pixels, focal length (fx, fy), principal offset
  ((w - 1)/2 - cx, (h - 1)/2 - cy) from the centre (measured: with this sign and origin the detected marker corners
  agree with cv2.projectPoints to a fraction of a pixel, no mean offset; test/test_mujoco_camera.py).

What the package's renderer does after drawing is reused, not copied: MuJoCo renders the ideal (undistorted)
canvas of :class:`MarkerRenderer` (its ``canvas_K`` and ``canvas_size``), and that renderer's ``finish``
distorts it (plumb_bob, one remap), adds the pixel noise seeded by (seed, frame step) and quantises to mono8;
``blank`` (an occluded view) is the package's. Motion blur averages the frames rendered at the exposure's poses.
MuJoCo renders 8-bit RGB with 4x multisampling (``visual.quality.offsamples``) and mip-mapped textures: the
canvas is quantised to whole grey levels before the noise, where the package's is float.

Offscreen rendering needs an OpenGL context from ``MUJOCO_GL`` (read once, when mujoco is imported): egl (Mesa
EGL, headless; the package's default on Linux, ``world/__init__.py``) or osmesa. Where the context cannot be made,
building the renderer raises a ConfigError of one line naming MUJOCO_GL; nothing falls back to the package's
renderer. Frames are a pure function of the poses and the step as with the package's renderer, on one machine
and driver (OpenGL rasterisation is not specified to the bit across drivers).
"""

from __future__ import annotations

import os
import time
import warnings

import cv2
import mujoco
import numpy as np

from vslam_control.errors import ConfigError, first_line
from vslam_control.perception.camera_model import CameraIntrinsics
from vslam_control.perception.markers import BLACK, WHITE, MarkerLayout, cells, marker_pattern
from vslam_control.perception.render import NEAR_M, MarkerRenderer

#: texture resolution of a marker pattern: pixels per cell (0.30 m markers are 50-100 px wide in the 1280x960
#: image: 320-px textures are minified, mip-mapped, or magnified when the camera comes within a metre)
TEXTURE_PPC = 32
#: far clipping distance [m]
FAR_M = 100.0
WHERE = 'camera_node.renderer'


def optical_to_mujoco(R: np.ndarray) -> np.ndarray:
    """base ← MuJoCo camera frame (y up, looking along -z) of the optical frame base ← optical (y down, z ahead)."""
    return np.asarray(R, dtype=float) * np.array([1.0, -1.0, -1.0])


def build_scene(layout: MarkerLayout, canvas_K: np.ndarray, canvas_size: tuple[int, int],
                background: float) -> mujoco.MjModel:
    """The marker wall and the camera (a mocap body) as a compiled MuJoCo model."""
    w, h = canvas_size
    spec = mujoco.MjSpec()
    spec.modelname = 'marker_wall'
    vis = spec.visual
    vis.global_.offwidth, vis.global_.offheight = int(w), int(h)
    vis.headlight.active = 1
    vis.headlight.ambient = [1.0, 1.0, 1.0]
    vis.headlight.diffuse = [0.0, 0.0, 0.0]
    vis.headlight.specular = [0.0, 0.0, 0.0]
    vis.map.haze = 0.0
    spec.stat.extent = 1.0                                  # znear and zfar are in units of the extent
    spec.stat.center = [0.0, 0.0, 0.0]
    vis.map.znear, vis.map.zfar = NEAR_M, FAR_M
    grey = float(np.clip(background, 0.0, 255.0)) / 255.0
    spec.add_texture(name='background', type=mujoco.mjtTexture.mjTEXTURE_SKYBOX,
                     builtin=mujoco.mjtBuiltin.mjBUILTIN_FLAT, rgb1=[grey] * 3, rgb2=[grey] * 3, width=8, height=8)
    n_cells = cells(layout.family) + 2                      # black square + quiet zone
    for i, marker_id in enumerate(int(v) for v in layout.ids):
        pattern = marker_pattern(layout.family, marker_id, TEXTURE_PPC).astype(np.float64)
        level = np.rint(BLACK + (WHITE - BLACK) * pattern / 255.0).astype(np.uint8)
        n = level.shape[0]
        name = f'marker_{marker_id}'
        tex = spec.add_texture(name=name, type=mujoco.mjtTexture.mjTEXTURE_2D, width=n, height=n, nchannel=3)
        tex.data = np.repeat(level[:, :, None], 3, axis=2).tobytes()
        mat = spec.add_material(name=name, specular=0.0, shininess=0.0, reflectance=0.0, rgba=[1.0, 1.0, 1.0, 1.0])
        mat.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = name
        half = 0.5 * float(layout.sizes[i]) * n_cells / (n_cells - 2)
        quat = np.zeros(4)
        mujoco.mju_mat2Quat(quat, np.ascontiguousarray(layout.rotations[i], dtype=float).ravel())
        spec.worldbody.add_geom(name=name, type=mujoco.mjtGeom.mjGEOM_PLANE, size=[half, half, 0.01],
                                pos=layout.centres[i], quat=quat, material=name, contype=0, conaffinity=0)
    body = spec.worldbody.add_body(name='camera', mocap=True)
    cam = body.add_camera(name='camera')
    cam.resolution = [int(w), int(h)]
    cam.sensor_size = [float(w), float(h)]                  # one length unit per pixel
    cam.focal_length = [float(canvas_K[0, 0]), float(canvas_K[1, 1])]
    cam.principal_length = [(w - 1) / 2.0 - float(canvas_K[0, 2]), (h - 1) / 2.0 - float(canvas_K[1, 2])]
    # MuJoCo's callbacks are global: the compiler evaluates the passive forces of a model Python cannot see, which
    # a Python passive callback (the MuJoCo plant's Coulomb friction) cannot take; it is put back after.
    passive = mujoco.get_mjcb_passive()
    mujoco.set_mjcb_passive(None)
    try:
        return spec.compile()
    finally:
        mujoco.set_mjcb_passive(passive)


class MujocoMarkerRenderer:
    """Renders ``layout`` as seen by a camera with intrinsics ``cam``, with MuJoCo (``MarkerRenderer``'s interface)."""

    def __init__(self, layout: MarkerLayout, cam: CameraIntrinsics, background: float = 110.0,
                 pixel_noise_std: float = 0.0, seed: int = 0):
        self.layout = layout
        self.cam = cam
        self.background = float(background)
        self.pixel_noise_std = float(pixel_noise_std)
        self.seed = int(seed)
        # The package's renderer finishes the image: the canvas geometry, distortion, pixel noise, quantisation.
        self._finisher = MarkerRenderer(layout, cam, background, pixel_noise_std, seed)
        self.canvas_K = self._finisher.canvas_K
        self.canvas_size = self._finisher.canvas_size
        self.model = build_scene(layout, self.canvas_K, self.canvas_size, self.background)
        self.data = mujoco.MjData(self.model)
        self._renderer = _offscreen_renderer(self.model, *self.canvas_size)
        scene = self._renderer.scene
        for flag in (mujoco.mjtRndFlag.mjRND_SHADOW, mujoco.mjtRndFlag.mjRND_REFLECTION, mujoco.mjtRndFlag.mjRND_FOG,
                     mujoco.mjtRndFlag.mjRND_HAZE):
            scene.flags[flag] = 0
        scene.flags[mujoco.mjtRndFlag.mjRND_SKYBOX] = 1
        self._rgb = np.empty((self.canvas_size[1], self.canvas_size[0], 3), dtype=np.uint8)
        self.renders = 0
        self.render_seconds = 0.0

    def canvas(self, R: np.ndarray, p: np.ndarray) -> np.ndarray:
        """The noise-free ideal canvas (float32 grey) at camera pose (R, p): base ← camera optical frame."""
        t0 = time.perf_counter()
        quat = np.zeros(4)
        mujoco.mju_mat2Quat(quat, np.ascontiguousarray(optical_to_mujoco(R)).ravel())
        self.data.mocap_pos[0] = p
        self.data.mocap_quat[0] = quat
        mujoco.mj_kinematics(self.model, self.data)
        mujoco.mj_camlight(self.model, self.data)
        self._renderer.update_scene(self.data, camera=0)
        rgb = self._renderer.render(out=self._rgb)
        grey = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY).astype(np.float32)
        self.renders += 1
        self.render_seconds += time.perf_counter() - t0
        return grey

    def finish(self, canvas: np.ndarray, k: int) -> np.ndarray:
        """Distort, add the pixel noise of frame ``k``, quantise to mono8 (the package's step)."""
        return self._finisher.finish(canvas, k)

    def blank(self, k: int) -> np.ndarray:
        """What the camera sees when something covers the whole view: the background, with noise."""
        return self._finisher.blank(k)

    def render(self, poses: list[tuple[np.ndarray, np.ndarray]], k: int) -> np.ndarray:
        """mono8 image of frame ``k``: the mean of the canvases at ``poses`` (one pose: no motion blur)."""
        acc = self.canvas(*poses[0])
        for R, p in poses[1:]:
            acc += self.canvas(R, p)
        if len(poses) > 1:
            acc *= 1.0 / len(poses)
        return self.finish(acc, k)

    def close(self) -> None:
        self._renderer.close()


def _offscreen_renderer(model: mujoco.MjModel, width: int, height: int) -> mujoco.Renderer:
    """MuJoCo's offscreen renderer, or a ConfigError of one line naming MUJOCO_GL where its context cannot start.
    What the backend warns while it fails (glfw: no DISPLAY) is the first reason given, not more lines."""
    gl = os.environ.get('MUJOCO_GL', '')
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter('always')
        try:
            renderer = mujoco.Renderer(model, height, width)
        except Exception as exc:             # ImportError, RuntimeError, mujoco.FatalError, OpenGL's errors, ...
            reasons = [first_line(w.message) for w in caught[:1]] + [f'{type(exc).__name__}: {first_line(exc)}']
            raise ConfigError(WHERE, f"MuJoCo's offscreen renderer cannot start (MUJOCO_GL={gl or '(unset)'}: "
                              f"{'; '.join(reasons)}); set MUJOCO_GL=egl (Mesa EGL) or osmesa") from None
    for w in caught:
        warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
    return renderer
