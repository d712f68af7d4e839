"""controller_node: the hybrid task-space controller with computed torque as a node.

Input: /joint_states (q, q̇), /vslam/pose (the estimate X̂_k), /vslam/status (U, for the start-up hold).
Output: the torques (/**.command_interface joint_state: /effort_command stamped with the state it answers;
forward_command: /effort_controller/commands, a Float64MultiArray in the order of /**.joints, as ros2_control's
forward_command_controller reads it), /controller/desired_pose, /controller/status.

lockstep: step k is computed once q_k, X̂_k and, on the steps a camera frame is delivered at, the observer status
are in.
realtime: every joint state is answered at once with the latest estimate.
"""

from __future__ import annotations

import math
import sys
import time

import numpy as np

from vslam_control.contract import messages as m
from vslam_control.contract.topics import COMMAND_TOPIC, CONTROLLER_STATUS, OBSERVER_STATUS
from vslam_control.method.command_delay import DelayCompensator, StampClock
from vslam_control.recording.health import inputs_status_name
from vslam_control.ros.input_gate import HOLD_STEPS, StampWindow, WallBound, digest
from vslam_control.ros.intrusion import CONFLICT, Intrusion
from vslam_control.ros.pipeline_node import PipelineNode
from vslam_control.ros.spinning import run_node
from vslam_control.ros.step_clock import StepClock
from vslam_control.scenario.components import (
    build_controller,
    build_measurement_delay,
    build_nominal_friction,
    build_robot,
    command_joints,
    command_order,
)


class ControllerNode(PipelineNode):
    RUNTIME_PARAMETERS = frozenset({'G', 'kd', 'feedforward', 'axis', 'warp_gains', 'delta', 'aux_angles', 'aux_gamma',
                                    'aux_k_theta', 'paper_angles', 'paper_printed_gradient', 'estimate_timeout_s'})

    NODE_NAME = 'controller_node'
    STATUS_NAME = CONTROLLER_STATUS

    def setup(self) -> None:
        self.scn, self.mode = self.load_parameters('controller_node')
        self.enable_runtime_parameters('controller_node')
        self.robot = build_robot(self.scn)
        self.names = list(self.robot.joint_names)
        self.steps = StepClock(self.scn)
        self.delay = build_measurement_delay(self.scn)     # the steps at which the observer reports a frame
        self.base_frame = self.scn.sections['/**']['base_frame']
        self.controller = None            # built at the first joint state: the reference starts at that pose
        self._check_law(self.scn)         # but its gains are checked now, so that a bad one fails configure
        self.states: dict[int, tuple] = {}             # k → (q, q̇, camera kinematics)
        self.poses: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self.reports: dict[int, tuple[float, int]] = {}
        self.latest_pose: tuple[np.ndarray, np.ndarray] | None = None
        self.latest_pose_k = 0
        self._last_safe = False
        self._last_safe_published = False
        self.k_next = 0
        self.joined = False               # lockstep: the first joint state fixes the step (mid-run restarts)
        self.last_status_k = -1
        self.realtime = self.mode == 'realtime'
        # realtime: every time from the stamps, in ns on the arm's clock; t = 0 of the reference and the start-up
        # hold is the first joint state answered
        self.wall = WallBound(1e-9 if self.realtime else self.steps.dt)
        self.origin_ns = 0
        self.clock_jump: str | None = None     # latched: the arm's clock stepped (safe mode, no lunge)
        self._last_answer_ns: int | None = None
        self._next_status_ns = 0
        self.status_period_ns = int(round(1e9 / self.scn.sections['/**']['camera_rate_hz']))
        # realtime: the estimate carried to the joint state's step, the state predicted to the step the torque
        # will act at (command_delay.py); the delay is timed from the joint states' stamps
        self.compensate = self.mode == 'realtime' and bool(self.scn.value('controller_node', 'delay_compensation'))
        self.compensator = DelayCompensator(self.robot, build_nominal_friction(self.scn, self.robot), self.steps.dt,
                                            int(self.scn.value('controller_node', 'delay_max_steps')))
        self.stamp_clock = StampClock()
        self.drive_in_process = self.bus is not None and self.bus.carries('/joint_states')
        self.last_tau: np.ndarray | None = None
        self.intrusion: str | None = None   # latched: safe mode for the rest of the run
        self.deactivated = False            # lifecycle: inactive after having been active → safe mode
        self._last_holding: bool | None = None
        # The torques: a stamped JointState (joint_state), or ros2_control's unstamped array in /**.joints order
        # (forward_command; command_order[i] is the model index of its i-th value).
        self.command_interface = self.scn.sections['/**']['command_interface']
        forward = self.command_interface == 'forward_command'
        self.command_joints = command_joints(self.scn, self.robot)
        self.command_order = command_order(self.scn, self.robot) if forward else None
        self.pub_cmd = self.counted_publisher(m.msg_class('Float64MultiArray' if forward else 'JointState'),
                                              COMMAND_TOPIC[self.command_interface])
        self.pub_des = self.counted_publisher(m.msg_class('PoseStamped'), '/controller/desired_pose')
        self.pub_status = self.counted_publisher(m.msg_class('DiagnosticArray'), '/controller/status')
        self.subscribe(m.msg_class('JointState'), '/joint_states', self._on_joints, latest_only=self.mode == 'realtime')
        self.subscribe(m.msg_class('PoseStamped'), '/vslam/pose', self._on_pose)
        self.subscribe(m.msg_class('DiagnosticArray'), '/vslam/status', self._on_status)
        self.subscribe(m.msg_class('DiagnosticArray'), '/diagnostics', self._on_diagnostics)
        if self.realtime:
            self.windows = {'/joint_states': StampWindow(self.gate, '/joint_states', self.wall),
                            '/vslam/pose': StampWindow(self.gate, '/vslam/pose', self.wall),
                            # a realtime observer may report two frames at one stamp: equal stamps are taken
                            '/vslam/status': StampWindow(self.gate, '/vslam/status', self.wall, strictly_newer=False)}
            self.windows['/joint_states'].on_jump = self._clock_jumped

    def activate(self) -> None:
        if self.deactivated:
            self.deactivated = False
            self.get_logger().info('activated: the task-space law commands again')

    def deactivate(self) -> None:
        """Stop commanding the law, but keep the inputs: every state is answered with the safe torque (gravity
        compensation and damping), the same safe mode as a lost estimate. A deactivated controller that went
        silent would leave a realtime drive applying its last law torque, and a lockstep loop stalled."""
        self.deactivated = True
        self.get_logger().warning('deactivated: safe mode (gravity compensation and damping) until activated')

    @staticmethod
    def _check_law(scn):
        """The law of ``scn`` (validated: SPD G, positive gains, synergy gap; ConfigError otherwise)."""
        from vslam_control.method.control_laws import TaskSpaceLaw
        from vslam_control.scenario.components import law_config

        return TaskSpaceLaw(law_config(scn))

    def apply_scenario(self, scn, changed) -> None:
        """New gains: a new law (validated: SPD G, positive gains, synergy gap), same mode h."""
        from dataclasses import replace

        law = self._check_law(scn)
        if self.controller is not None:
            if law.cfg.variant == self.controller.law.cfg.variant:
                law.reset(mode=self.controller.law.mode)
            self.controller.law = law
            self.controller.cfg = replace(self.controller.cfg, law=law.cfg, estimate_timeout_s=scn.value(
                'controller_node', 'estimate_timeout_s'))

    # ------------------------------------------------------------------ inputs
    def _window(self, last: int) -> tuple[int, int]:
        """lockstep: the steps an input may claim now, the one being computed and, held, up to HOLD_STEPS after it
        (any, before the first joint state). (realtime: StampWindow.)"""
        return self.k_next, self.k_next + HOLD_STEPS if self.joined else 2 ** 62

    def _on_joints(self, msg) -> None:
        topic, gate = '/joint_states', self.gate
        k = gate.step_of(topic, msg.header)
        if k is None or not self.source_ok(topic):
            return
        if self.realtime:
            return self._on_joints_realtime(msg, k)
        lo, hi = self._window(self.k_next - 1)
        if not gate.admit(topic, k, lo, hi):
            return
        try:
            q, dq = m.joint_state_arrays(msg, self.names)
        except m.MessageError as exc:
            return gate.drop(topic, 'malformed', str(exc))
        if not gate.accept(topic, k, lo, hi, digest(q, dq)):
            return
        if not self.joined:
            self.joined, self.k_next = True, k
            for held in (self.poses, self.reports):
                for j in [j for j in held if j < k]:
                    del held[j]
        elif k > self.k_next and self.command_order is not None:
            # forward_command has no stamp, so the simulator cannot tell which step a command answers: it takes the
            # one that comes while it waits. It publishes state k only once a command has come for step k - 1, so
            # a state ahead of the step this controller computes means the arm was driven by a command that was not
            # this controller's answer (a second command, an outsider's, or the replayed history of a restarted
            # controller). With joint_state the simulator's step checks refuse those; here this is the check.
            self.guard.report(Intrusion(COMMAND_TOPIC['forward_command'], CONFLICT, '',
                                        f'the simulator published step {k} before this controller answered step '
                                        f'{self.k_next}: a command that was not its answer was applied (the '
                                        'Float64MultiArray carries no stamp)'))
        # The camera kinematics at (q, q̇) now, while the observer is still working on step k: off the critical path.
        self.states[k] = (q, dq, self.robot.kinematics(q, dq))
        self._advance()

    def _on_joints_realtime(self, msg, ns: int) -> None:
        """realtime: answer the joint state stamped ``ns`` at once with the latest estimate (none yet: nothing to
        answer with)."""
        topic, gate, window = '/joint_states', self.gate, self.windows['/joint_states']
        if not window.admit(ns):
            return
        try:
            q, dq = m.joint_state_arrays(msg, self.names)
        except m.MessageError as exc:
            return gate.drop(topic, 'malformed', str(exc))
        if not gate.accept(topic, ns, window.lo, window.hi, digest(q, dq)):
            return
        window.taken(ns)
        self.k_next = ns + 1
        self.stamp_clock.note(ns * 1e-9, time.monotonic())
        if not self.compensate:
            if self.latest_pose is not None:
                self._answer(ns, q, dq, self.latest_pose)
            return
        kin = self.robot.kinematics(q, dq)
        self.compensator.note_pose(ns, kin.R, kin.p)
        if self.latest_pose is not None:
            self._answer_ahead(ns, q, dq, kin)

    def _clock_jumped(self, topic: str, direction: int, ns: int) -> None:
        """The arm's clock stepped: the reference's time means nothing any more, so the arm is held (safe mode,
        latched for the run) instead of being driven to wherever the reference is at the new time."""
        if self.clock_jump is None:
            self.clock_jump = f"the arm's clock jumped {'back' if direction < 0 else 'ahead'} (to {ns} ns)"
            self.get_logger().error(f'safe mode for the rest of the run (gravity compensation and damping): '
                                    f'{self.clock_jump}')
        self._last_answer_ns = None

    def _on_pose(self, msg) -> None:
        topic, gate = '/vslam/pose', self.gate
        k = gate.step_of(topic, msg.header, self.base_frame)
        if k is None or not self.source_ok(topic):
            return
        if self.realtime:
            window = self.windows[topic]
            if not window.admit(k):
                return
            lo, hi = window.lo, window.hi
        else:
            lo, hi = self._window(self.latest_pose_k if self.latest_pose is not None else -1)
            if not gate.admit(topic, k, lo, hi):
                return
        try:
            pose = m.pose_to_arrays(msg.pose)
        except m.MessageError as exc:
            return gate.drop(topic, 'malformed', str(exc))
        if not gate.accept(topic, k, lo, hi, digest(*pose)):
            return
        self.latest_pose = pose
        self.latest_pose_k = k
        if self.mode == 'lockstep':
            self.poses[k] = pose
            self._advance()
        else:
            window.taken(k)

    def _on_status(self, msg) -> None:
        topic, gate = '/vslam/status', self.gate
        k = gate.step_of(topic, msg.header)
        if k is None or not self.source_ok(topic):
            return
        if self.realtime:
            window = self.windows[topic]
            if not window.admit(k):
                return
        else:
            lo, hi = self._window(self.last_status_k)
            if not gate.admit(topic, k, lo, hi):
                return
        vals = m.status_values(msg, OBSERVER_STATUS)
        if vals is None:
            if m.status_values(msg, inputs_status_name(OBSERVER_STATUS)) is not None:
                return                    # the observer's report on its inputs (InputWatch), not a correction
            return gate.drop(topic, 'malformed', 'no vslam_observer status')
        potential = m.parse_float(vals.get('potential', 'nan'))
        n_meas = m.parse_float(vals.get('measurements', 'nan'))
        if not (math.isfinite(potential) and potential >= 0 and math.isfinite(n_meas) and n_meas >= 0):
            return gate.drop(topic, 'malformed', 'potential or measurements not a finite number')
        report = (potential, int(n_meas))
        if self.mode == 'realtime':
            # A realtime observer may correct two frames at one step (the twist for the next had not come): several
            # statuses per step are legitimate here, so no ledger; future and stale stamps were dropped above.
            window.taken(k)
            if self.controller is not None:
                self.controller.note_observer_report(*report)
            return
        if not gate.accept(topic, k, lo, hi, digest(np.array([potential, n_meas]))):
            return
        self.last_status_k = k
        self.reports[k] = report
        self._advance()

    def _on_diagnostics(self, msg) -> None:
        """An intrusion reported by any pipeline node (level ERROR with an intrusion_kind): safe mode."""
        if not self.source_ok('/diagnostics'):
            return
        for st in msg.status:
            level = st.level[0] if isinstance(st.level, bytes) else int(st.level)
            if level >= 2 and any(kv.key == 'intrusion_kind' for kv in st.values):
                self._enter_intrusion_safe_mode(f'{st.name} reports {st.message}')

    def intruded(self, intrusion) -> None:
        self._enter_intrusion_safe_mode(intrusion.describe())

    def _enter_intrusion_safe_mode(self, why: str) -> None:
        if self.intrusion is None:
            self.intrusion = why
            self.get_logger().error(f'safe mode for the rest of the run (gravity compensation and damping): {why}')

    # ------------------------------------------------------------------ stepping
    def _advance(self) -> None:
        """lockstep: compute step k once its joint state, estimate and (camera steps) observer report are in."""
        while self.k_next in self.states:
            k = self.k_next
            if k not in self.poses or (self.delay.frames_arriving(k) and k not in self.reports):
                return
            q, dq, kin = self.states.pop(k)
            self._answer(k, q, dq, self.poses.pop(k), self.reports.pop(k, None), kin)
            self.k_next = k + 1

    def _start_law(self, k: int, q) -> None:
        """The first state answered: the reference starts at its pose, its time (realtime: the origin) is 0."""
        self.controller = build_controller(self.scn, self.robot, q)
        if self.realtime:
            self.origin_ns = k
            self.get_logger().info(f"time origin: the joint state stamped {k} ns on the arm's clock")

    def _answer(self, k: int, q, dq, pose, report=None, kin=None) -> None:
        if self.controller is None:
            self._start_law(k, q)
        if report is not None:
            self.controller.note_observer_report(*report)
        self._compute(k, q, dq, pose, kin)

    def _answer_ahead(self, k: int, q, dq, kin) -> None:
        """realtime with delay compensation: the latest estimate carried to step k, then (q, q̇), the estimate and
        the reference to the step the torque will act at, k + a (a: the state's age now, from the stamps)."""
        if self.controller is None:
            self._start_law(k, q)
        dt = self.steps.dt
        # Composed with the simulator, the answer is handed over before the executor can run the next tick: the age
        # is 0 by construction (the simulator measures p99 0), and the wall-clock estimate, which cannot see how late
        # that tick will be, would predict a step too far after a late tick.
        age = 0 if self.drive_in_process else self.stamp_clock.age_steps(k * 1e-9, time.monotonic(), dt)
        q, dq, R_hat, p_hat, kin, a = self.compensator.ahead(q, dq, kin, *self.latest_pose, self.latest_pose_k, k,
                                                             self.last_tau, age)
        self._compute(k, q, dq, (R_hat, p_hat), kin, ahead_steps=a)

    def _compute(self, k: int, q, dq, pose, kin=None, ahead_steps: int = 0) -> None:
        ctl, dt = self.controller, self.steps.dt
        if self.realtime:
            # the reference's time and the law's step from the stamps (the interval since the last answer, at
            # most 5 nominal periods: a gap is not integrated as one long step)
            t = (k - self.origin_ns) * 1e-9
            age = (k - self.latest_pose_k) * 1e-9
            if self._last_answer_ns is not None:
                dt = min(max((k - self._last_answer_ns) * 1e-9, 0.0), 5 * self.steps.dt)
            self._last_answer_ns = k
        else:
            t, age = k * dt, 0.0
        # The command keeps the stamp k of the state it answers (the drive times its age by it); a state predicted
        # ahead is controlled at its own time.
        out = ctl.step(t + ahead_steps * self.steps.dt, q, dq, pose[0], pose[1], dt, kin, estimate_age_s=age,
                       force_safe=self.intrusion is not None or self.deactivated or self.clock_jump is not None)
        self.last_tau = out.tau
        if out.safe_mode != self._last_safe:
            self._last_safe = out.safe_mode
            why = ('(intrusion)' if self.intrusion is not None else '(deactivated)' if self.deactivated
                   else '(clock jump)' if self.clock_jump is not None else f'(estimate age {age:.3f} s)')
            text = f'safe mode at t = {t:.3f} s {why}'
            if out.safe_mode:
                self.get_logger().warning('entering ' + text)
            else:
                self.get_logger().info('leaving ' + text)
        ns = k if self.realtime else self.steps.ns(k)
        if self.command_order is None:
            self.pub_cmd.publish(m.make_joint_state(ns, self.names, effort=out.tau, into=self.pub_cmd.message()))
        else:
            self.pub_cmd.publish(m.make_float64_array(out.tau[self.command_order], into=self.pub_cmd.message()))
        self.pub_des.publish(m.make_pose_stamped(ns, self.base_frame, out.reference_R, out.reference_p,
                                                 into=self.pub_des.message()))
        if self.realtime:
            periodic = k >= self._next_status_ns
            if periodic:
                self._next_status_ns = k + self.status_period_ns
        else:
            periodic = self.steps.is_camera_step(k)
        if (periodic or out.jumped or out.holding != self._last_holding
                or out.safe_mode != self._last_safe_published):
            self._last_holding = out.holding
            self._last_safe_published = out.safe_mode
            w0, w1 = ctl.trajectory.window
            release = ctl.hold_release_time
            vals = {'potential': float(out.potential), 'mode': out.mode, 'jumped': out.jumped, 'jumps': ctl.jumps,
                    'holding': out.holding, 'hold_release_time_s': math.nan if release is None else float(release),
                    'saturated': out.saturated, 'saturated_steps': ctl.saturated_steps,
                    'nonfinite_torques': ctl.nonfinite_count, 'raw_nonfinite_torques': ctl.raw_nonfinite_count,
                    'window_start_s': float(w0), 'window_end_s': float(w1),
                    'effort_limits': ctl.tau_max, 'joint_names': ','.join(self.names),
                    'command_interface': self.command_interface, 'command_joints': ','.join(self.command_joints),
                    'safe_mode': out.safe_mode, 'estimate_age_s': age,
                    'intrusion': self.intrusion or '', 'deactivated': self.deactivated,
                    'clock_jump': self.clock_jump or '', 'time_origin_ns': self.origin_ns, **self.input_status()}
            holding, timeout = out.holding, ctl.cfg.estimate_timeout_s

            def report() -> None:
                self.pub_status.publish(m.make_status(ns, CONTROLLER_STATUS, vals, level=1 if holding else 0,
                                                      message='start-up hold' if holding else ''))
                self.report_health(ns, {**vals, 'estimate_timeout_s': timeout})
            self.later(report)


def main(args: list[str] | None = None) -> int:
    return run_node('controller_node', ControllerNode, args)


if __name__ == '__main__':
    sys.exit(main())
