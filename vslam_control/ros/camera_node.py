"""camera_node: the simulated end-effector camera (the world side, beside simulator_node). Reads the true pose.

Every control step it takes the true camera pose from /ground_truth/ee_pose (the exposure's poses, for motion
blur); on camera steps it renders the frame stamped t_k (perception/render.py) and publishes
/camera/camera_info, then /camera/image_raw (mono8), both stamped t_k. With injected latency the frame keeps its
stamp and is published when the pose of its delivery step arrives (sensors.MeasurementDelay), in order, as
landmark_node does. The true landmark points go out once on /ground_truth/landmarks (evaluation only).
"""

from __future__ import annotations

import sys
from collections import deque

from ..simulation import build_measurement_delay, build_simulated_camera
from . import messages as m
from .node_common import PipelineNode, StepClock, declare_scenario, run_node


class CameraNode(PipelineNode):
    NODE_NAME = 'camera_node'

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.scn, self.mode = declare_scenario(self, 'camera_node')
        self.camera = build_simulated_camera(self.scn)
        self.intrinsics = self.camera.renderer.cam
        self.steps = StepClock(self.scn)
        shared = self.scn.sections['/**']
        self.camera_frame, self.base_frame = shared['camera_frame'], shared['base_frame']
        self.delay = build_measurement_delay(self.scn)
        self.in_flight: deque = deque()      # (stamp step, delivery step, image)
        self.last_k = -1
        self.every_pose = self.camera.exposure_steps > 0
        self.pub_info = self.counted_publisher(m.msg_class('CameraInfo'), '/camera/camera_info')
        self.pub_image = self.counted_publisher(m.msg_class('Image'), '/camera/image_raw')
        self.subscribe(m.msg_class('PoseStamped'), '/ground_truth/ee_pose', self._on_pose)
        truth = self.camera.renderer.layout.landmark_points(shared['landmarks_per_marker'])
        self.pub_truth = self.counted_publisher(m.msg_class('PointCloud2'), '/ground_truth/landmarks')
        self.pub_truth.publish(m.make_point_cloud(0, self.base_frame, *truth))

    def _on_pose(self, msg) -> None:
        topic = '/ground_truth/ee_pose'
        ns = self.gate.header(topic, msg.header, self.base_frame)
        if ns is None:
            return
        k = self.steps.step(ns)
        if k <= self.last_k:
            return
        self.last_k = k
        camera_step = self.steps.is_camera_step(k)
        if camera_step or self.every_pose:
            try:
                R, p = m.pose_to_arrays(msg.pose)
            except m.MessageError as exc:
                self.gate.drop(topic, 'malformed', str(exc))
                return
            self.camera.observe(k, R, p)
        if camera_step:
            self.in_flight.append((k, self.delay.arrival(k), self.camera.image(k)))
        while self.in_flight and self.in_flight[0][1] <= k:
            j, _, image = self.in_flight.popleft()
            ns_j = self.steps.ns(j)
            self.pub_info.publish(m.make_camera_info(ns_j, self.camera_frame, self.intrinsics))
            self.pub_image.publish(m.make_image(ns_j, self.camera_frame, image, into=self.pub_image.message()))


def main(args: list[str] | None = None) -> int:
    return run_node('camera_node', CameraNode, args)


if __name__ == '__main__':
    sys.exit(main())
