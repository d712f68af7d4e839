"""observer_node: the hybrid VSLAM observer on SLAM_n(3) as a node.

Input: the camera's body twist every control step, from /ee_twist or (``/**.twist_source: joint_states``, what a
real arm has) as J(q)q̇ of /joint_states through the robot model, the code the simulator's /ee_twist comes from;
/landmarks (camera steps). Output: /vslam/pose every step, /vslam/status on camera frames, /vslam/map at a lower rate.

lockstep: step k is processed once its twist and every frame delivered at step k have arrived (on camera steps,
that step's frame; with injected latency, the frames the shared schedule delivers then): correct with the frames,
publish X̂_k, propagate with z_k (the order of the offline loop). realtime: every message is used when it arrives.
Either way a late frame is applied at its stamp and the correction carried to now (latency.py, spec §12), unless
``latency_compensation`` is off. /vslam/status is stamped with the step the correction took effect at and carries
the frame's own stamp and latency.
"""

from __future__ import annotations

import sys

import numpy as np

from vslam_control.contract import messages as m
from vslam_control.contract.topics import OBSERVER_STATUS
from vslam_control.errors import ConfigError
from vslam_control.ros.input_gate import HOLD_STEPS, StampWindow, WallBound, digest
from vslam_control.ros.pipeline_node import PipelineNode
from vslam_control.ros.spinning import run_node
from vslam_control.ros.step_clock import StepClock
from vslam_control.scenario.components import (
    build_delayed_correction,
    build_measurement_delay,
    build_observer,
    build_robot,
    told_camera_offset_steps,
)

# Physically implausible inputs are dropped before they reach the filter state (a 1e300 twist is finite but
# would overflow the state to Inf).
MAX_RATE = 1e3        # rad/s and m/s
MAX_RANGE_M = 1e4
MAP_EVERY_FRAMES = 1      # the map changes only on camera frames: publish it on each (10x below the pose rate)


class ObserverNode(PipelineNode):
    RUNTIME_PARAMETERS = frozenset({'k_o', 'k_map', 'k_anchor', 'k_direction', 'delta_fraction', 'jump_dwell_s',
                                    'flow_step_target',
                                    'max_substeps', 'inekf_twist_noise_angular', 'inekf_twist_noise_linear',
                                    'inekf_landmark_noise_m', 'inekf_anchor_noise_m', 'inekf_direction_noise'})

    NODE_NAME = 'observer_node'
    STATUS_NAME = OBSERVER_STATUS

    def setup(self) -> None:
        self.scn, self.mode = self.load_parameters('observer_node')
        self.enable_runtime_parameters('observer_node')
        if self.scn.sections['/**']['directions']:
            raise ConfigError('observer_node.directions', 'known directions need a direction-sensor topic, which '
                              'the ROS pipeline does not have yet; use them offline (vslam_sim)')
        self.observer = build_observer(self.scn, None)
        self.realtime = self.mode == 'realtime'
        # realtime: every time from the stamps, in ns on the arm's clock (the camera's shifted onto it)
        self.fusion = build_delayed_correction(self.scn, self.observer, 1e-9 if self.realtime else None)
        self.delay = build_measurement_delay(self.scn)
        self.steps = StepClock(self.scn)
        shared = self.scn.sections['/**']
        self.base_frame, self.camera_frame = shared['base_frame'], shared['camera_frame']
        self.twists: dict[int, np.ndarray] = {}
        self.frames: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self.k_next = 0
        self.joined = False               # the first twist fixes the step (a mid-run restart joins the run there)
        self.last_frame_k = -1
        self.wall = WallBound(1e-9 if self.realtime else self.steps.dt)
        self._last_twist: tuple[int, np.ndarray] | None = None
        obs = self.scn.sections['observer_node']
        self.camera_offset_ns = int(round(obs['camera_time_offset_s'] * 1e9))
        # lockstep: the frame stamped at step j is applied as the exposure of step j − this (as the offline loop)
        self.camera_offset_steps = 0 if self.realtime else told_camera_offset_steps(self.scn)
        self.origin_ns: int | None = None     # realtime: the first twist's stamp (the estimator's t = 0)
        self._report_ns = -1                  # realtime: the stamp of the last status
        self.frames_done = 0
        self.t_last_measured: float | None = None
        self.pub_pose = self.counted_publisher(m.msg_class('PoseStamped'), '/vslam/pose')
        self.pub_map = self.counted_publisher(m.msg_class('PointCloud2'), '/vslam/map')
        self.pub_status = self.counted_publisher(m.msg_class('DiagnosticArray'), '/vslam/status')
        self.twist_topic = '/joint_states' if shared['twist_source'] == 'joint_states' else '/ee_twist'
        if self.twist_topic == '/joint_states':
            self.robot = build_robot(self.scn)
            self.joint_names = list(self.robot.joint_names)
            self.subscribe(m.msg_class('JointState'), '/joint_states', self._on_twist)
        else:
            self.subscribe(m.msg_class('TwistStamped'), '/ee_twist', self._on_twist)
        self.subscribe(m.msg_class('PointCloud2'), '/landmarks', self._on_landmarks)
        if self.realtime:
            self.twist_window = StampWindow(self.gate, self.twist_topic, self.wall)
            self.twist_window.on_jump = self._clock_jumped
            # frames may come out of order: any stamp the pose history still covers
            self.frame_window = StampWindow(self.gate, '/landmarks', self.wall, strictly_newer=False,
                                            history_ns=int(obs['latency_horizon_s'] * 1e9))

    def apply_scenario(self, scn, changed) -> None:
        """New gains (or InEKF noise levels), checked like at start-up (positive, stability bound, synergy gap)."""
        from vslam_control.scenario.components import estimator_config
        self.observer.reconfigure(estimator_config(scn))

    # ------------------------------------------------------------------ inputs
    def twist_of(self, msg) -> np.ndarray:
        """The camera frame's body twist [ω; v] of a twist message (/ee_twist) or a joint state (/joint_states:
        J(q)q̇ by RobotModel.camera_state, the simulator's own /ee_twist code: one forward-kinematics pass, no
        Jacobian, equal to the controller's J q̇). Raises MessageError."""
        if self.twist_topic == '/ee_twist':
            return m.twist_to_array(msg.twist)
        q, dq = m.joint_state_arrays(msg, self.joint_names)
        return self.robot.camera_state(q, dq)[2]

    def _twist_checked(self, msg, topic: str) -> np.ndarray | None:
        """The twist of an input message, or None if it is malformed or implausible (counted)."""
        try:
            z = self.twist_of(msg)
        except m.MessageError as exc:
            return self.gate.drop(topic, 'malformed', str(exc)) or None
        if max(map(abs, z.tolist())) > MAX_RATE:
            return self.gate.drop(topic, 'implausible', f'|z| > {MAX_RATE:g}') or None
        return z

    def _on_twist(self, msg) -> None:
        topic, gate = self.twist_topic, self.gate
        # a twist is given in the camera frame; a joint state has no frame of its own (joint_state_broadcaster)
        k = gate.step_of(topic, msg.header, self.camera_frame if topic == '/ee_twist' else None)
        if k is None or not self.source_ok(topic):
            return
        if self.realtime:
            return self._on_twist_realtime(msg, topic, k)
        # lockstep: the step being processed and, held, up to HOLD_STEPS after it (any before the first twist)
        lo = self.k_next
        hi = self.k_next + HOLD_STEPS if self.joined else 2 ** 62
        if not gate.admit(topic, k, lo, hi):
            return
        z = self._twist_checked(msg, topic)
        if z is None or not gate.accept(topic, k, lo, hi, digest(z)):
            return
        if not self.joined:
            self.joined = True
            if k > 0:
                self.k_next = k    # (re)started mid-run: begin with the oldest step the history still holds
                self.get_logger().info(f'joining the run at step {k} (t = {k * self.steps.dt:.3f} s)')
            for j in [j for j in self.frames if self.delay.arrival(j) < k]:
                del self.frames[j]
        if self.fusion.step is None:
            self.fusion.start(k)
        self.twists[k] = z
        self._advance()

    def _on_twist_realtime(self, msg, topic: str, ns: int) -> None:
        """realtime: the estimate at the twist's stamp ``ns`` (the previous twist held since its own stamp: exact
        for a zero-order-hold twist, whatever the interval), published at once."""
        window = self.twist_window
        if not window.admit(ns):
            return
        z = self._twist_checked(msg, topic)
        if z is None or not self.gate.accept(topic, ns, window.lo, window.hi, digest(z)):
            return
        window.taken(ns)
        if self._last_twist is None:
            self.origin_ns = ns if self.origin_ns is None else self.origin_ns
            self.fusion.start(ns)
        else:
            ns_prev, z_prev = self._last_twist
            self.fusion.propagate(z_prev, (ns - ns_prev) * 1e-9, ns)
        self.fusion.hold(z)
        self._last_twist = (ns, z)
        self._publish_pose(ns)

    def _clock_jumped(self, topic: str, direction: int, ns: int) -> None:
        """The arm's clock stepped: the estimate is kept, its history and the held twist are dropped (no twist is
        integrated across the jump), and it goes on from the next stamp."""
        self.get_logger().error(f"the arm's clock jumped {'back' if direction < 0 else 'ahead'} (to {ns} ns on "
                                f'{topic}): the estimate goes on from the new time, without integrating across')
        self._last_twist = None
        if self.fusion.step is not None:
            self.fusion.restart(ns)
            self._last_twist = None

    def _on_landmarks(self, msg) -> None:
        topic, gate = '/landmarks', self.gate
        k = gate.step_of(topic, msg.header, self.camera_frame)
        if k is None or not self.source_ok(topic):
            return
        if self.realtime:
            return self._on_frame_realtime(msg, topic, k)
        # lockstep: frames are taken on camera steps only (one that is not would never be due: held for ever)
        if not self.steps.is_camera_step(k):
            return gate.drop(topic, 'not_camera_step', f'step {k} is not a camera step')
        # a frame is due (sensors.MeasurementDelay) at exactly the step being processed
        due = self.delay.arrival(k)
        if self.joined and due > self.k_next + HOLD_STEPS:
            return gate.drop(topic, 'future', f'frame of step {k} due at step {due}, processing {self.k_next}')
        lo, hi = (k if due >= self.k_next else k + 1), k
        if not gate.admit(topic, k, lo, hi):
            return
        frame = self._frame_checked(msg, topic)
        if frame is None or not gate.accept(topic, k, lo, hi, digest(*frame)):
            return
        self.frames[k] = frame
        self._advance()

    def _frame_checked(self, msg, topic: str) -> tuple[np.ndarray, np.ndarray] | None:
        try:
            ids, pts = m.point_cloud_to_arrays(msg)
        except m.MessageError as exc:
            return self.gate.drop(topic, 'malformed', str(exc)) or None
        if len(pts) and np.any(np.abs(pts) > MAX_RANGE_M):
            return self.gate.drop(topic, 'implausible', f'a point beyond {MAX_RANGE_M:g} m') or None
        return ids, pts

    def _on_frame_realtime(self, msg, topic: str, camera_ns: int) -> None:
        """realtime: a frame stamped ``camera_ns`` on the camera's clock, applied at its time on the arm's clock
        (camera_ns − camera_time_offset_s) against the pose history, whenever it comes (late, out of order)."""
        if self.fusion.step is None:
            return self.gate.drop(topic, 'before_first_twist', 'no estimate to correct yet (no twist taken)')
        ns = camera_ns - self.camera_offset_ns
        window = self.frame_window
        if not window.admit(ns):
            return
        frame = self._frame_checked(msg, topic)
        if frame is None or not self.gate.accept(topic, ns, window.lo, window.hi, digest(*frame)):
            return
        window.taken(ns)
        # stamped with the estimate's time, made unique: two frames corrected between two twists are two reports
        k = self._report_ns = max(self.fusion.step, self._report_ns + 1)
        if self._correct(k, [(ns, *frame)]):
            self._publish_map(k)

    # ------------------------------------------------------------------ stepping
    def _advance(self) -> None:
        """lockstep: step k once its twist and (camera steps) its frame are in: correct, publish, propagate."""
        while self.k_next in self.twists:
            k = self.k_next
            due = self.delay.frames_arriving(k)
            if any(j not in self.frames for j in due):
                return
            told = self.camera_offset_steps
            corrected = bool(due) and self._correct(k, [(max(j - told, 0), *self.frames.pop(j)) for j in due])
            self._publish_pose(k)
            if corrected:
                self._publish_map(k)               # after the pose: no step waits for the map
            self.fusion.propagate(self.twists.pop(k), self.steps.dt, k + 1)
            self.k_next = k + 1

    def _seconds(self, ticks: int) -> float:
        """A stamp or an interval in seconds: ns in realtime, control steps in lockstep."""
        return ticks / 1e9 if self.realtime else ticks * self.steps.dt

    def _stamp_ns(self, k: int) -> int:
        return k if self.realtime else self.steps.ns(k)

    def _correct(self, k: int, frames: list[tuple[int, np.ndarray, np.ndarray]]) -> bool:
        """Apply the frames delivered at step (realtime: stamp) k (stamps j ≤ k, oldest first; realtime also
        later ones); one status for them, stamped k.

        True if a frame was applied (the map may have changed)."""
        if self.realtime:
            got = self.fusion.correct_frames(frames, 1e-9, self.origin_ns or 0)
        else:
            got = self.fusion.correct_frames(frames, self.steps.dt)
        for _ in range(got.rejected):                    # not finite: the estimate was restored
            self.gate.drop('/landmarks', 'nonfinite_result')
        if got.last_measured_step is not None:
            self.t_last_measured = self._seconds(got.last_measured_step)
        rep, j, n = got.report, got.stamp_step, got.measurements
        if rep is None:
            return False
        t = self._seconds(k)
        staleness = float('nan') if self.t_last_measured is None else t - self.t_last_measured
        vals = {'potential': rep.potential, 'potential_before_jump': rep.potential_before_jump,
                'jumped': got.jumped, 'jumps': self.observer.jumps, 'visible_map': rep.visible_map,
                'visible_anchors': rep.visible_anchors, 'measurements': n,
                'landmarks_in_map': len(self.observer.landmark_ids), 'jump_enabled': rep.jump_enabled,
                'gain_scale': rep.gain_scale, 'substeps': rep.substeps, 'staleness_s': staleness,
                'frame_stamp_s': self._seconds(j), 'latency_s': self._seconds(k - j),
                'late_frames_compensated': self.fusion.compensated,
                'late_frames_uncompensated': self.fusion.uncompensated,
                'mode': 'corrected' if n else 'dead_reckoning', **self.input_status()}
        if self.realtime:
            vals['clock_jumps'] = self.twist_window.jumps       # of the twist's source (the arm's clock)
        ns = self._stamp_ns(k)

        def report() -> None:
            self.pub_status.publish(m.make_status(ns, OBSERVER_STATUS, vals, level=0 if n else 1,
                                                  message='' if n else 'no landmarks visible: velocity only'))
            self.report_health(ns, vals)
        self.later(report)
        self.frames_done += 1
        return True

    def _publish_map(self, k: int) -> None:
        if self.frames_done % MAP_EVERY_FRAMES == 0 and self.observer.landmark_ids:
            ns, ids, pts = self._stamp_ns(k), np.array(self.observer.landmark_ids), self.observer.map_positions()
            self.later(lambda: self.pub_map.publish(m.make_point_cloud(ns, self.base_frame, ids, pts)))

    def _publish_pose(self, k: int) -> None:
        R, p = self.observer.pose
        self.pub_pose.publish(m.make_pose_stamped(self._stamp_ns(k), self.base_frame, R, p,
                                                  into=self.pub_pose.message()))


def main(args: list[str] | None = None) -> int:
    return run_node('observer_node', ObserverNode, args)


if __name__ == '__main__':
    sys.exit(main())
