"""landmark_node: the end-effector camera. Turns the true pose into body-frame landmark measurements.

On camera steps (every control_rate/camera_rate steps) it measures the landmarks at the pose stamped t_k and
publishes them stamped t_k, with float64 x, y, z and int32 ids. A frame in which nothing is seen is published
empty, so that a lockstep observer knows the frame happened. With injected latency (``latency_s``,
``latency_jitter_s``) the frame keeps its stamp t_k and is published when the pose of its delivery step arrives
(sensors.MeasurementDelay), in order.
"""

from __future__ import annotations

import sys
from collections import deque

from ..simulation import build_landmark_sensor, build_measurement_delay
from . import messages as m
from .node_common import PipelineNode, StepClock, declare_scenario, run_node


class LandmarkNode(PipelineNode):
    NODE_NAME = 'landmark_node'

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.scn, self.mode = declare_scenario(self, 'landmark_node')
        self.camera = build_landmark_sensor(self.scn)
        self.steps = StepClock(self.scn)
        self.camera_frame = self.scn.sections['/**']['camera_frame']
        self.base_frame = self.scn.sections['/**']['base_frame']
        self.delay = build_measurement_delay(self.scn)
        self.in_flight: deque = deque()      # (stamp step, delivery step, ids, points)
        self.last_k = -1
        self.pub = self.counted_publisher(m.msg_class('PointCloud2'), '/landmarks')
        self.subscribe(m.msg_class('PoseStamped'), '/ground_truth/ee_pose', self._on_pose)
        # The true world, once, for evaluation (transient-local: a recorder that joins later still gets it).
        self.pub_truth = self.counted_publisher(m.msg_class('PointCloud2'), '/ground_truth/landmarks')
        self.pub_truth.publish(m.make_point_cloud(0, self.scn.sections['/**']['base_frame'], self.camera.ids,
                                                  self.camera.positions))

    def _on_pose(self, msg) -> None:
        topic = '/ground_truth/ee_pose'
        ns = self.gate.header(topic, msg.header, self.base_frame)
        if ns is None:
            return
        k = self.steps.step(ns)
        if k <= self.last_k:
            return
        self.last_k = k
        if self.steps.is_camera_step(k):
            # The pose is read only on camera steps (one in camera_every): the others only pace the delivery.
            try:
                R, p = m.pose_to_arrays(msg.pose)
            except m.MessageError as exc:
                self.gate.drop(topic, 'malformed', str(exc))
                return
            ids, pts = self.camera.measure(R, p, k * self.steps.dt)
            self.in_flight.append((k, self.delay.arrival(k), ids, pts))
        while self.in_flight and self.in_flight[0][1] <= k:
            j, _, ids, pts = self.in_flight.popleft()
            self.pub.publish(m.make_point_cloud(self.steps.ns(j), self.camera_frame, ids, pts))


def main(args: list[str] | None = None) -> int:
    return run_node('landmark_node', LandmarkNode, args)


if __name__ == '__main__':
    sys.exit(main())
