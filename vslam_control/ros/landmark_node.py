"""landmark_node: the end-effector camera. Turns the true pose into body-frame landmark measurements.

On camera steps (every control_rate/camera_rate steps) it measures the landmarks at the pose stamped t_k and
publishes them stamped t_k, with float64 x, y, z and int32 ids. A frame in which nothing is seen is published
empty, so that a lockstep observer knows the frame happened. With injected latency (``latency_s``,
``latency_jitter_s``) the frame keeps its stamp t_k and is published when the pose of its delivery step arrives
(sensors.MeasurementDelay), in order.
"""

from __future__ import annotations

import sys

from vslam_control.contract import messages as m
from vslam_control.ros.frame_sensor import FrameSensorNode
from vslam_control.ros.spinning import run_node
from vslam_control.scenario.components import build_landmark_sensor


class LandmarkNode(FrameSensorNode):
    NODE_NAME = 'landmark_node'

    def setup(self) -> None:
        self.scn, self.mode = self.load_parameters('landmark_node')
        self.camera = build_landmark_sensor(self.scn)
        self.pub = self.counted_publisher(m.msg_class('PointCloud2'), '/landmarks')
        # The true world, once, for evaluation (transient-local: a recorder that joins later still gets it).
        self.pub_truth = self.counted_publisher(m.msg_class('PointCloud2'), '/ground_truth/landmarks')
        self.start_frames()

    def activate(self) -> None:
        self.pub_truth.publish(m.make_point_cloud(0, self.scn.sections['/**']['base_frame'], self.camera.ids,
                                                  self.camera.positions))

    # The pose is read only on camera steps (one in camera_every): the others only pace the delivery.
    def take_frame(self, k: int, R, p):
        return self.camera.measure(R, p, k * self.steps.dt)

    def publish_frame(self, ns: int, frame) -> None:
        ids, pts = frame
        self.pub.publish(m.make_point_cloud(ns, self.camera_frame, ids, pts))
        self.report_health(ns, {'landmarks': len(ids), **self.input_status()})


def main(args: list[str] | None = None) -> int:
    return run_node('landmark_node', LandmarkNode, args)


if __name__ == '__main__':
    sys.exit(main())
