"""FrameSensorNode: the base of the nodes that turn the true camera pose into camera frames."""

from __future__ import annotations

from collections import deque

from vslam_control.contract import messages as m
from vslam_control.ros.input_gate import StampWindow, WallBound, digest
from vslam_control.ros.pipeline_node import PipelineNode
from vslam_control.ros.step_clock import StepClock
from vslam_control.scenario.schema import SHARED


class FrameSensorNode(PipelineNode):
    """Base of the nodes that turn the true camera pose into camera frames (landmark_node, camera_node).

    On every /ground_truth/ee_pose (one per control step) the pose is read where the subclass needs it
    (:meth:`needs_pose`: frame poses, or every pose for an exposure), a frame is taken (:meth:`take_frame`), and the
    frames whose delivery time has come are published with their own stamp (:meth:`publish_frame`).

    lockstep: frames on camera steps, delivered at the step sensors.MeasurementDelay says (injected latency, in
    order), stamped t_k; with ``camera_clock_offset_s`` (a whole number m of steps) the frame stamped t_k shows the
    pose of step k − m (sensors.CameraClockDelay, as the offline loop). realtime: the poses' stamps are the arm's
    clock, whatever their spacing; a frame is taken at the first pose at or after each camera period (any camera
    rate), stamped on the camera's own clock (the pose's stamp plus ``camera_clock_offset_s``) and published once a
    pose stamped its latency later has come. The subclass sees ``k``: the step (lockstep) or the number of the pose
    (realtime: its exposure and noise seeds).
    """

    def start_frames(self) -> None:
        """Call at the end of the subclass's setup (needs ``self.scn``)."""
        from vslam_control.scenario.components import build_measurement_delay, camera_offset_steps
        from vslam_control.world.sensors import CameraClockDelay

        self.steps = StepClock(self.scn)
        shared = self.scn.sections[SHARED]
        self.base_frame, self.camera_frame = shared['base_frame'], shared['camera_frame']
        self.delay = build_measurement_delay(self.scn)
        self.in_flight: deque = deque()      # (stamp, delivery stamp, frame); lockstep: steps, realtime: ns
        self.last_k = -1
        self.realtime = self.mode == 'realtime'
        self.wall = WallBound(1e-9 if self.realtime else self.steps.dt)
        if self.realtime:
            self.pose_window = StampWindow(self.gate, '/ground_truth/ee_pose', self.wall)
            self.period_ns = int(round(1e9 / shared['camera_rate_hz']))
            self.clock_offset_ns = int(round(shared['camera_clock_offset_s'] * 1e9))
            self.next_exposure_ns: int | None = None
            self.poses_taken = 0
        else:
            self.clock_delay = CameraClockDelay(camera_offset_steps(self.scn))
        self.subscribe(m.msg_class('PoseStamped'), '/ground_truth/ee_pose', self._on_pose)

    def needs_pose(self, k: int) -> bool:
        return self.steps.is_camera_step(k)

    def reads_every_pose(self) -> bool:
        """realtime: whether every pose is read (an exposure over several), not only the frames'."""
        return False

    def observe(self, k: int, R, p) -> None:
        """Every pose that was read (before the frame of a camera step is taken)."""

    def take_frame(self, k: int, R, p):
        raise NotImplementedError

    def publish_frame(self, ns: int, frame) -> None:
        """Publish ``frame`` stamped ``ns`` (on the camera's clock)."""
        raise NotImplementedError

    def _checked_pose(self, msg, topic: str):
        # The pose is checked on every step, before the ledger (also where the subclass does not need it): a bad
        # one never uses up its step, so the real pose for it is still taken.
        try:
            return m.pose_to_arrays(msg.pose)
        except m.MessageError as exc:
            self.gate.drop(topic, 'malformed', str(exc))
            return None

    def _on_pose(self, msg) -> None:
        topic, gate = '/ground_truth/ee_pose', self.gate
        k = gate.step_of(topic, msg.header, self.base_frame)
        if k is None or not self.source_ok(topic):
            return
        if self.realtime:
            return self._on_pose_realtime(msg, topic, k)
        # lockstep: the next step exactly (any, before the first pose)
        lo = self.last_k + 1
        hi = lo if self.last_k >= 0 else 2 ** 62
        if not gate.admit(topic, k, lo, hi):
            return
        pose = self._checked_pose(msg, topic)
        if pose is None or not gate.accept(topic, k, lo, hi, digest(*pose)):
            return
        self.last_k = k
        clock = self.clock_delay
        clock.push(k, *pose)
        if self.needs_pose(k):
            shown = clock.pose(k)           # the camera's clock: the pose camera_clock_offset_s earlier
            self.observe(k, *shown)
            if self.steps.is_camera_step(k):
                self.in_flight.append((k, self.delay.arrival(k), self.take_frame(k, *shown)))
        while self.in_flight and self.in_flight[0][1] <= k:
            j, _, frame = self.in_flight.popleft()
            self.publish_frame(self.steps.ns(j), frame)

    def _on_pose_realtime(self, msg, topic: str, ns: int) -> None:
        window = self.pose_window
        if not window.admit(ns):
            return
        pose = self._checked_pose(msg, topic)
        if pose is None or not self.gate.accept(topic, ns, window.lo, window.hi, digest(*pose)):
            return
        window.taken(ns)
        k = self.poses_taken
        self.poses_taken += 1
        if self.next_exposure_ns is None:
            self.next_exposure_ns = ns
        exposure = ns >= self.next_exposure_ns
        if exposure or self.reads_every_pose():
            self.observe(k, *pose)
        if exposure:
            # the camera's next period: whole periods on from the last, those the arm's poses skipped included
            self.next_exposure_ns += ((ns - self.next_exposure_ns) // self.period_ns + 1) * self.period_ns
            late_ns = self.delay.delay_steps(k) * self.steps.dt_ns
            self.in_flight.append((ns, ns + late_ns, self.take_frame(k, *pose)))
        while self.in_flight and self.in_flight[0][1] <= ns:
            stamp, _, frame = self.in_flight.popleft()
            self.publish_frame(stamp + self.clock_offset_ns, frame)
