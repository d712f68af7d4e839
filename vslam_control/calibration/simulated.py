"""A simulated calibration recording: camera poses spread in front of the board, and the views a renderer draws.

The board lies at the world origin (world = board frame: x right, y down, z into the board), so the camera looks
along +z from z < 0. Each pose puts the board's centre at a chosen pixel (the nine cells of a 3x3 grid over the
image in turn, so that the corners, where the distortion is largest, see the board too), tilts the optical axis
from the board's normal by 30-45 deg about a direction that turns round the views, rolls the camera by up to
+-20 deg and sets the distance between ``near_m`` and ``far_m``: the spread OpenCV needs to separate the focal
length from the distance and the distortion from the principal point.

The renderer is passed in: anything with ``render([(R, p)], k) -> mono8 image`` for a camera pose (R, p) = world ←
optical, such as :class:`~vslam_control.perception.render.MarkerRenderer` or MuJoCo's
:class:`~vslam_control.world.mujoco_camera.MujocoMarkerRenderer`, built on ``board.layout()`` (this module does not
import the simulated world).
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from vslam_control.calibration.board import MarkerBoard
from vslam_control.perception.camera_model import CameraIntrinsics

#: where the board's centre goes in the image, as fractions of (width, height) from the image centre
TARGETS = ((0.0, 0.0), (-0.28, -0.26), (0.28, -0.26), (0.28, 0.26), (-0.28, 0.26), (0.0, -0.3), (0.3, 0.0),
           (0.0, 0.3), (-0.3, 0.0))


def board_poses(board: MarkerBoard, cam: CameraIntrinsics, n: int, near_m: float | None = None,
                far_m: float | None = None, seed: int = 0) -> list[tuple[np.ndarray, np.ndarray]]:
    """``n`` camera poses (world ← optical) viewing the board at the world origin. Distances default to those at
    which the board spans about 70 % and 40 % of the image width."""
    w_m, h_m = board.size_m
    span = w_m * cam.fx / cam.width
    near = 1.0 / 0.7 * span if near_m is None else near_m
    far = 1.0 / 0.4 * span if far_m is None else far_m
    rng = np.random.default_rng(seed)
    centre = np.array([0.5 * w_m, 0.5 * h_m, 0.0])
    golden = math.pi * (3.0 - math.sqrt(5.0))
    poses = []
    for i in range(int(n)):
        fu, fv = TARGETS[i % len(TARGETS)]
        u = cam.cx + fu * cam.width + rng.uniform(-0.03, 0.03) * cam.width
        v = cam.cy + fv * cam.height + rng.uniform(-0.03, 0.03) * cam.height
        tilt = math.radians(rng.uniform(30.0, 45.0)) if i % len(TARGETS) else math.radians(rng.uniform(0.0, 15.0))
        heading = i * golden
        axis = np.array([math.cos(heading), math.sin(heading), 0.0])
        roll = math.radians(rng.uniform(-20.0, 20.0))
        R = cv2.Rodrigues(tilt * axis)[0] @ cv2.Rodrigues(np.array([0.0, 0.0, roll]))[0]
        ray = np.array([(u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, 1.0])
        ray /= np.linalg.norm(ray)
        d = near + (far - near) * ((i * 0.618034) % 1.0)
        p = centre - d * (R @ ray)
        poses.append((R, p))
    return poses


def render_views(renderer, poses) -> list[np.ndarray]:
    """The mono8 image of each pose (frame k = its index: the pixel noise differs from view to view)."""
    return [renderer.render([(R, p)], k) for k, (R, p) in enumerate(poses)]
