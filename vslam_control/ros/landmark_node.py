"""landmark_node: the end-effector camera. Turns the true pose into body-frame landmark measurements.

On camera steps (every control_rate/camera_rate steps) it measures the landmarks at the pose stamped t_k and
publishes them stamped t_k, with float64 x, y, z and int32 ids. A frame in which nothing is seen is published
empty, so that a lockstep observer knows the frame happened.
"""

from __future__ import annotations

import sys

from ..simulation import build_landmark_sensor
from . import messages as m
from .node_common import PipelineNode, StepClock, declare_scenario, run_node, topic_qos


class LandmarkNode(PipelineNode):
    def __init__(self, **kwargs):
        super().__init__('landmark_node', **kwargs)
        self.scn, self.mode = declare_scenario(self, 'landmark_node')
        self.camera = build_landmark_sensor(self.scn)
        self.steps = StepClock(self.scn)
        self.camera_frame = self.scn.sections['/**']['camera_frame']
        self.base_frame = self.scn.sections['/**']['base_frame']
        self.last_k = -1
        self.pub = self.counted_publisher(m.msg_class('PointCloud2'), '/landmarks')
        self.create_subscription(m.msg_class('PoseStamped'), '/ground_truth/ee_pose', self._on_pose,
                                 topic_qos('/ground_truth/ee_pose'))
        # The true world, once, for evaluation (transient-local: a recorder that joins later still gets it).
        self.pub_truth = self.counted_publisher(m.msg_class('PointCloud2'), '/ground_truth/landmarks')
        self.pub_truth.publish(m.make_point_cloud(0, self.scn.sections['/**']['base_frame'], self.camera.ids,
                                                  self.camera.positions))

    def _on_pose(self, msg) -> None:
        topic = '/ground_truth/ee_pose'
        try:
            R, p = m.pose_to_arrays(msg.pose)
        except m.MessageError as exc:
            self.gate.drop(topic, 'malformed', str(exc))
            return
        ns = self.gate.header(topic, msg.header, self.base_frame)
        if ns is None:
            return
        k = self.steps.step(ns)
        if not self.steps.is_camera_step(k) or k <= self.last_k:
            return
        self.last_k = k
        ids, pts = self.camera.measure(R, p, k * self.steps.dt)
        self.pub.publish(m.make_point_cloud(ns, self.camera_frame, ids, pts))


def main(args: list[str] | None = None) -> int:
    return run_node('landmark_node', LandmarkNode, args)


if __name__ == '__main__':
    sys.exit(main())
