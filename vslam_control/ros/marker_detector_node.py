"""marker_detector_node: the vision front end. Images in, landmarks out; it never reads ground truth.

Subscribes to an image topic and its camera_info (``/camera/image_raw``, ``/camera/camera_info``; remap them onto
any camera driver's, e.g. ``-r /camera/image_raw:=/my_cam/image_raw``), detects the markers of the configured
family and ids, and publishes ``/landmarks`` (PointCloud2, float64 x y z + int32 id, camera frame, the image's
stamp) in the contract the observer reads: marker centres, or their corners (``landmarks_per_marker``).

The calibration latches at the first valid camera_info (K, plumb_bob D, size); images that arrive before it are
held (a few frames: image and camera_info travel on separate topics) and then processed. Every input problem
is dropped, counted by ``topic:reason`` and warned about (throttled): wrong encoding, size or step, truncated
data, a camera_info with a zero or non-finite focal length, a camera_info that differs from the latched one, a
blank (all black / saturated) image, and, per marker, unknown ids, ids seen twice, markers cut by the border,
grazing angles and poor reprojection (perception/detector.py). A frame whose image is unusable but whose header
is valid is answered with an empty /landmarks, so a lockstep observer knows the frame happened.
/detector/status (every frame) carries detections, candidates, drops by reason and the time per frame;
/camera/detections (bgr8, every ``debug_image_every`` frames) shows what was kept.
"""

from __future__ import annotations

import sys
import time
from collections import deque

import numpy as np
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from vslam_control.contract import messages as m
from vslam_control.contract.topics import DETECTOR_STATUS
from vslam_control.perception.detector import ImageError, MarkerDetector
from vslam_control.ros.input_gate import HOLD_STEPS, WallBound
from vslam_control.ros.pipeline_node import PipelineNode
from vslam_control.ros.spinning import run_node
from vslam_control.ros.step_clock import StepClock
from vslam_control.scenario.components import build_marker_detector

HELD_IMAGES = 10          # images kept while no camera_info has arrived yet


class MarkerDetectorNode(PipelineNode):
    NODE_NAME = 'marker_detector_node'
    STATUS_NAME = DETECTOR_STATUS

    def setup(self) -> None:
        self.scn, self.mode = self.load_parameters('marker_detector_node')
        self.detector: MarkerDetector = build_marker_detector(self.scn)
        self.steps = StepClock(self.scn)
        self.camera_frame = self.scn.sections['/**']['camera_frame']
        params = self.scn.sections['marker_detector_node']
        self.debug_every = int(params['debug_image_every'])
        self.intrinsics = None
        self.held: deque = deque()
        self.frames = 0
        self.detections_total = 0
        self.seconds_total = 0.0
        self.last = {'markers': 0, 'candidates': 0, 'ms': 0.0}
        self.marker_drops: dict[str, int] = {}        # detections dropped inside usable images, by reason
        self.received = {'images': 0, 'camera_info': 0}  # every message that reached a callback
        # Image stamps: lockstep, the simulated camera's steps, one frame every camera_every steps, in order;
        # realtime, a driver's own clock (nanoseconds, newer than the last and not ahead of the wall clock).
        self.on_grid = self.mode == 'lockstep'
        self.last_image = -1
        self.wall = WallBound(self.steps.dt if self.on_grid else 1e-9)
        self.pub_landmarks = self.counted_publisher(m.msg_class('PointCloud2'), '/landmarks')
        self.pub_status = self.counted_publisher(m.msg_class('DiagnosticArray'), '/detector/status')
        self.pub_debug = self.counted_publisher(m.msg_class('Image'), '/camera/detections')
        best_effort = params['input_reliability'] == 'best_effort'
        for cls, topic, cb in ((m.msg_class('CameraInfo'), '/camera/camera_info', self._on_info),
                               (m.msg_class('Image'), '/camera/image_raw', self._on_image)):
            if best_effort and self.bus is None:
                # Matches publishers of either reliability (camera drivers publish with sensor-data QoS).
                depth = 1 if self.mode == 'realtime' else 10
                self.watch(topic, self.create_subscription(cls, topic, cb, QoSProfile(
                    history=HistoryPolicy.KEEP_LAST, depth=depth, reliability=ReliabilityPolicy.BEST_EFFORT,
                    durability=DurabilityPolicy.VOLATILE)))
            else:
                self.subscribe(cls, topic, cb, latest_only=self.mode == 'realtime')

    # ------------------------------------------------------------------ inputs
    def _on_info(self, msg) -> None:
        self.received['camera_info'] += 1
        self._take_info(msg)
        self._publish_status(m.ns_from_stamp(msg.header.stamp))

    def _take_info(self, msg) -> None:
        topic = '/camera/camera_info'
        if not self.source_ok(topic) or not self.gate.frame(topic, msg.header.frame_id, self.camera_frame):
            return
        try:
            cam = m.camera_info_to_intrinsics(msg)
        except m.MessageError as exc:
            self.gate.drop(topic, exc.reason, str(exc))
            return
        if self.intrinsics is None:
            self.intrinsics = cam
            self.get_logger().info(f'calibration: {cam.width}x{cam.height}, fx={cam.fx:g}, fy={cam.fy:g}, '
                                   f'cx={cam.cx:g}, cy={cam.cy:g}, D={list(cam.D)}')
            while self.held:
                self._process(*self.held.popleft())
        elif cam != self.intrinsics:
            self.gate.drop(topic, 'camera_info_changed', 'differs from the calibration in use (restart the node '
                           'to recalibrate)')

    def _on_image(self, msg) -> None:
        topic = '/camera/image_raw'
        self.received['images'] += 1
        gate = self.gate
        key = gate.step_of(topic, msg.header, self.camera_frame, grid=self.on_grid)
        if key is None or not self.source_ok(topic):
            return
        # lockstep: newer than the last image, held at most HOLD_STEPS ahead (any before the first); realtime:
        # newer, not ahead of the wall clock
        lo = self.last_image + 1
        if self.on_grid:
            hi = self.last_image + HOLD_STEPS if self.last_image >= 0 else 2 ** 62
        else:
            hi = self.wall.hi()
        if not gate.admit(topic, key, lo, hi):
            return
        # the digest samples every 997th byte: hashing every byte of a 1.2 MB image would cost ~0.6 ms
        data = msg.data
        if not gate.accept(topic, key, lo, hi, hash((msg.height, msg.width, msg.encoding, msg.step, len(data),
                                                     bytes(data[::997])))):
            return
        self.last_image = key
        self.wall.seen(key)
        ns = key * gate.dt_ns if self.on_grid else key
        if self.intrinsics is None:
            self.held.append((ns, msg))
            if len(self.held) > HELD_IMAGES:
                self.held.popleft()
                self.gate.drop(topic, 'no_camera_info', 'no valid camera_info yet')
            self._publish_status(ns)
            return
        self._process(ns, msg)

    def _process(self, ns: int, msg) -> None:
        topic = '/camera/image_raw'
        t0 = time.perf_counter()
        self.frames += 1
        det = None
        try:
            image = m.image_to_array(msg)
            det = self.detector.detect(image, self.intrinsics)
        except m.MessageError as exc:
            self.gate.drop(topic, exc.reason, str(exc))
        except ImageError as exc:
            self.gate.drop(topic, exc.reason, str(exc))
        if det is None:
            ids, pts = np.zeros(0, dtype=np.int64), np.zeros((0, 3))
        else:
            for reason, n in det.drops.items():
                self.marker_drops[reason] = self.marker_drops.get(reason, 0) + n
            ids, pts = det.ids, det.points
        self.pub_landmarks.publish(m.make_point_cloud(ns, self.camera_frame, ids, pts))
        dt = time.perf_counter() - t0
        self.seconds_total += dt
        markers = 0 if det is None else len(det.marker_ids)
        self.detections_total += markers
        self.last = {'markers': markers, 'candidates': 0 if det is None else det.candidates, 'ms': 1e3 * dt}
        if det is not None and self.debug_every and self.frames % self.debug_every == 0:
            self.pub_debug.publish(m.make_image(ns, self.camera_frame, self.detector.draw(image, det), 'bgr8'))
        self._publish_status(ns)

    def _publish_status(self, ns: int) -> None:
        vals = {'images_received': self.received['images'], 'camera_info_received': self.received['camera_info'],
                'frames': self.frames, 'markers': self.last['markers'], 'candidates': self.last['candidates'],
                'markers_per_frame_mean': self.detections_total / max(self.frames, 1),
                'frame_ms': self.last['ms'], 'frame_ms_mean': 1e3 * self.seconds_total / max(self.frames, 1),
                'edge_fit_fallbacks': self.detector.edge_fallbacks, 'calibrated': self.intrinsics is not None,
                **self.input_status(),
                'dropped_markers': sum(self.marker_drops.values()),
                'marker_drops': ';'.join(f'{k}={v}' for k, v in sorted(self.marker_drops.items()))}
        self.pub_status.publish(m.make_status(ns, DETECTOR_STATUS, vals))
        self.report_health(ns, vals)


def main(args: list[str] | None = None) -> int:
    return run_node('marker_detector_node', MarkerDetectorNode, args)


if __name__ == '__main__':
    sys.exit(main())
