"""FrameSensorNode: the base of the nodes that turn the true camera pose into camera frames."""

from __future__ import annotations

from collections import deque

from vslam_control.contract import messages as m
from vslam_control.ros.input_gate import WallBound, digest
from vslam_control.ros.pipeline_node import PipelineNode
from vslam_control.ros.step_clock import StepClock
from vslam_control.scenario.schema import SHARED


class FrameSensorNode(PipelineNode):
    """Base of the nodes that turn the true camera pose into camera frames (landmark_node, camera_node).

    On every /ground_truth/ee_pose (one per control step) the pose is read where the subclass needs it
    (:meth:`needs_pose`: camera steps, or every step for an exposure), a frame is taken on camera steps
    (:meth:`take_frame`), and the frames whose delivery step (sensors.MeasurementDelay: injected latency, in
    order) has come are published with their own stamp (:meth:`publish_frame`).
    """

    def start_frames(self) -> None:
        """Call at the end of the subclass's setup (needs ``self.scn``)."""
        from vslam_control.scenario.components import build_measurement_delay

        self.steps = StepClock(self.scn)
        shared = self.scn.sections[SHARED]
        self.base_frame, self.camera_frame = shared['base_frame'], shared['camera_frame']
        self.delay = build_measurement_delay(self.scn)
        self.in_flight: deque = deque()      # (stamp step, delivery step, frame)
        self.last_k = -1
        self.wall = WallBound(self.steps.dt)
        self.subscribe(m.msg_class('PoseStamped'), '/ground_truth/ee_pose', self._on_pose)

    def needs_pose(self, k: int) -> bool:
        return self.steps.is_camera_step(k)

    def observe(self, k: int, R, p) -> None:
        """Every pose that was read (before the frame of a camera step is taken)."""

    def take_frame(self, k: int, R, p):
        raise NotImplementedError

    def publish_frame(self, k: int, frame) -> None:
        raise NotImplementedError

    def _on_pose(self, msg) -> None:
        topic, gate = '/ground_truth/ee_pose', self.gate
        k = gate.step_of(topic, msg.header, self.base_frame)
        if k is None or not self.source_ok(topic):
            return
        # lockstep: the next step exactly (any, before the first pose); realtime: newer, not ahead of the wall
        lo = self.last_k + 1
        hi = self.wall.hi() if self.mode == 'realtime' else (lo if self.last_k >= 0 else 2 ** 62)
        if not gate.admit(topic, k, lo, hi):
            return
        # The pose is checked on every step, before the ledger (also where the subclass does not need it): a bad
        # one never uses up its step, so the real pose for it is still taken.
        try:
            R, p = m.pose_to_arrays(msg.pose)
        except m.MessageError as exc:
            self.gate.drop(topic, 'malformed', str(exc))
            return
        if not gate.accept(topic, k, lo, hi, digest(R, p)):
            return
        self.last_k = k
        self.wall.seen(k)
        if self.needs_pose(k):
            self.observe(k, R, p)
            if self.steps.is_camera_step(k):
                self.in_flight.append((k, self.delay.arrival(k), self.take_frame(k, R, p)))
        while self.in_flight and self.in_flight[0][1] <= k:
            j, _, frame = self.in_flight.popleft()
            self.publish_frame(j, frame)
