"""A simulated calibration motion for the mount estimator: the robot model's forward kinematics along a joint
trajectory, a true mount, true anchors and a true time offset, and the anchor corners as a camera with the
scenario's intrinsics (distortion included) would measure them, with pixel noise, undistorted again as the
detector does. Used by the tests and the documented recovery numbers (docs/calibration.md)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vslam_control.calibration.hand_eye import AnchorModel, MountData
from vslam_control.method import lie
from vslam_control.perception.markers import UNIT_CORNERS


@dataclass(frozen=True)
class Truth:
    camera_xyz: np.ndarray
    camera_rpy: np.ndarray
    anchor_positions: np.ndarray        # (na,3)
    time_offset_s: float


def wrist_motion(q0, amplitudes, periods_s, duration_s: float, rate_hz: float) -> tuple[np.ndarray, np.ndarray]:
    """Joint states (t, q) of q0 + a_j sin(2π t / T_j) per joint, at ``rate_hz``."""
    t = np.arange(0.0, duration_s + 1e-12, 1.0 / rate_hz)
    q0, a, T = (np.asarray(v, dtype=float) for v in (q0, amplitudes, periods_s))
    return t, q0 + a * np.sin(2 * np.pi * t[:, None] / T)


def simulate(fk, cam, anchors: AnchorModel, truth: Truth, joint_t: np.ndarray, joint_q: np.ndarray,
             camera_rate_hz: float, noise_px: float, seed: int = 0, border_px: float = 2.0) -> MountData:
    """The anchor corners of every frame (stamp t_i on the camera's clock, the world at t_i − δ) as MountData."""
    rng = np.random.default_rng(seed)
    delta = truth.time_offset_s
    image_t = np.arange(joint_t[0] + max(delta, 0.0), joint_t[-1] + min(delta, 0.0) + 1e-12, 1.0 / camera_rate_hz)
    from vslam_control.calibration.hand_eye import interpolate_q

    Rf, pf = fk(interpolate_q(joint_t, joint_q, image_t - delta))
    Rm = lie.rpy_matrix(truth.camera_rpy)
    Rc, pc = Rf @ Rm, pf + Rf @ np.asarray(truth.camera_xyz)
    C = np.asarray(truth.anchor_positions, dtype=float)
    corners = C[:, None, :] + np.einsum('nij,ncj->nci', anchors.rotations(C),
                                        UNIT_CORNERS[None] * anchors.sizes[:, None, None])
    obs_image, obs_marker, obs_corners = [], [], []
    for i in range(len(image_t)):
        for a, mid in enumerate(anchors.ids):
            Xc = (corners[a] - pc[i]) @ Rc[i]
            if np.any(Xc[:, 2] < 0.1):
                continue
            uv = cam.project(Xc) + rng.normal(0.0, noise_px, (4, 2))
            if np.any(uv < border_px) or np.any(uv[:, 0] > cam.width - 1 - border_px) \
                    or np.any(uv[:, 1] > cam.height - 1 - border_px):
                continue
            obs_image.append(i)
            obs_marker.append(int(mid))
            obs_corners.append(cam.ideal_pixels(uv))
    return MountData(joint_t, joint_q, image_t, np.asarray(obs_image, dtype=np.int64),
                     np.asarray(obs_marker, dtype=np.int64), np.asarray(obs_corners).reshape(-1, 4, 2), cam.K)
