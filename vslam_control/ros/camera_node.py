"""camera_node: the simulated end-effector camera (the world side, beside simulator_node). Reads the true pose.

Every control step it takes the true camera pose from /ground_truth/ee_pose (the exposure's poses, for motion
blur); on camera steps it renders the frame stamped t_k (perception/render.py) and publishes
/camera/camera_info, then /camera/image_raw (mono8), both stamped t_k. With injected latency the frame keeps its
stamp and is published when the pose of its delivery step arrives (sensors.MeasurementDelay), in order, as
landmark_node does. The true landmark points go out once on /ground_truth/landmarks (evaluation only).
"""

from __future__ import annotations

import sys

from vslam_control.contract import messages as m
from vslam_control.ros.frame_sensor import FrameSensorNode
from vslam_control.ros.spinning import run_node
from vslam_control.scenario.components import build_simulated_camera


class CameraNode(FrameSensorNode):
    NODE_NAME = 'camera_node'

    def setup(self) -> None:
        self.scn, self.mode = self.load_parameters('camera_node')
        self.camera = build_simulated_camera(self.scn)
        self.intrinsics = self.camera.renderer.cam
        self.every_pose = self.camera.exposure_steps > 0
        self.pub_info = self.counted_publisher(m.msg_class('CameraInfo'), '/camera/camera_info')
        self.pub_image = self.counted_publisher(m.msg_class('Image'), '/camera/image_raw')
        self.pub_truth = self.counted_publisher(m.msg_class('PointCloud2'), '/ground_truth/landmarks')
        self.start_frames()

    def activate(self) -> None:
        shared = self.scn.sections['/**']
        truth = self.camera.renderer.layout.landmark_points(shared['landmarks_per_marker'])
        self.pub_truth.publish(m.make_point_cloud(0, shared['base_frame'], *truth))

    def reads_every_pose(self) -> bool:
        return self.every_pose

    def needs_pose(self, k: int) -> bool:
        return self.every_pose or self.steps.is_camera_step(k)

    def observe(self, k: int, R, p) -> None:
        self.camera.observe(k, R, p)

    def take_frame(self, k: int, R, p):
        return self.camera.image(k)

    def publish_frame(self, ns: int, image) -> None:
        self.pub_info.publish(m.make_camera_info(ns, self.camera_frame, self.intrinsics))
        self.pub_image.publish(m.make_image(ns, self.camera_frame, image, into=self.pub_image.message()))
        self.report_health(ns, self.input_status())


def main(args: list[str] | None = None) -> int:
    return run_node('camera_node', CameraNode, args)


if __name__ == '__main__':
    sys.exit(main())
