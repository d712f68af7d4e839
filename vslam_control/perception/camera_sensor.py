"""The landmark sensor of the camera path: render the frame (simulated camera), detect the markers in it (front end).

The offline loop's counterpart of camera_node + marker_detector_node: the very same renderer and detector, called
in the same order on the same poses, so the offline loop, the lockstep pipeline and the replay agree. Poses enter
with their rotation as it crosses the wire (a quaternion), because the image is not a continuous function of the
pose: a 1e-16 difference can move a pixel edge.
"""

from __future__ import annotations

import numpy as np

from vslam_control.method.lie import rotation_as_sent
from vslam_control.perception.camera_model import CameraIntrinsics
from vslam_control.perception.detector import Detections, ImageError, MarkerDetector
from vslam_control.perception.render import SimulatedCamera


class CameraLandmarkSensor:
    """``measure(R, p, t)`` like sensors.LandmarkSensor, through an image."""

    def __init__(self, camera: SimulatedCamera, detector: MarkerDetector, intrinsics: CameraIntrinsics,
                 ids: np.ndarray, positions: np.ndarray):
        self.camera = camera
        self.detector = detector
        self.intrinsics = intrinsics
        self.ids = np.asarray(ids, dtype=np.int64)              # the true landmark points (evaluation only)
        self.positions = np.asarray(positions, dtype=float).reshape(-1, 3)
        self.dt = camera.dt
        self.frames = 0
        self.drops: dict[str, int] = {}
        self.last: Detections | None = None

    @property
    def needs_every_pose(self) -> bool:
        """Motion blur integrates the poses of the exposure: the loop must show the camera every step."""
        return self.camera.exposure_steps > 0

    def observe(self, k: int, R: np.ndarray, p: np.ndarray) -> None:
        self.camera.observe(k, rotation_as_sent(R), p)

    def measure(self, R: np.ndarray, p: np.ndarray, t: float) -> tuple[np.ndarray, np.ndarray]:
        k = int(round(t / self.dt))
        self.observe(k, R, p)
        image = self.camera.image(k)
        self.frames += 1
        try:
            det = self.detector.detect(image, self.intrinsics)
        except ImageError as exc:               # a covered view (occlusion window): nothing measured
            self.drops[exc.reason] = self.drops.get(exc.reason, 0) + 1
            return self.ids[:0], np.zeros((0, 3))
        for reason, n in det.drops.items():
            self.drops[reason] = self.drops.get(reason, 0) + n
        self.last = det
        return det.ids, det.points
