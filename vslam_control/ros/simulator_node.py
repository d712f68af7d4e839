"""simulator_node: the arm's dynamics and its encoders and velocity sensor; owns /clock.

lockstep: publishes step k, waits for the torque stamped t_k, integrates, publishes step k+1.
realtime: a wall-clock timer advances the arm every period with the latest torque (read latest-only); periods the
loop overran are integrated at the next tick and counted as deadline misses. Misses, the age of the command in use
and, in the final status, the p50/p99 of command age and tick lateness are published on /simulator/status.

The torques come as /**.command_interface says: joint_state, a JointState on /effort_command stamped with the state
it answers; forward_command, a Float64MultiArray on /effort_controller/commands in the order of /**.joints, as
ros2_control's forward_command_controller takes them. That array has no stamp: in lockstep the command that comes
while the simulator waits for step k is taken as the answer to step k (a second one for the same step cannot be told
from the answer to the next: the controller's own check catches that, controller_node._on_joints), in realtime the
newest command is used and its age is unknown (reported as NaN).
"""

from __future__ import annotations

import math
import sys
import time

import numpy as np
from rclpy.clock import Clock, ClockType
from rosgraph_msgs.msg import Clock as ClockMsg

from vslam_control.contract import messages as m
from vslam_control.contract.topics import COMMAND_TOPIC, SIMULATOR_STATUS
from vslam_control.method.controller import safe_hold_torque
from vslam_control.ros.buffers import resident_zeros
from vslam_control.ros.input_gate import digest
from vslam_control.ros.pipeline_node import PipelineNode
from vslam_control.ros.pipeline_outputs import run_slack
from vslam_control.ros.spinning import request_stop, run_node
from vslam_control.ros.step_clock import StepClock
from vslam_control.scenario.components import (
    build_arm_clock,
    build_robot,
    build_simulator,
    command_order,
    pipeline_topics,
)

TICK_HISTORY = 100_000     # realtime ticks kept for the final percentiles (100 s at 1 kHz, 1.6 MB)


class SimulatorNode(PipelineNode):
    NODE_NAME = 'simulator_node'
    STATUS_NAME = SIMULATOR_STATUS

    def setup(self) -> None:
        self.scn, self.mode = self.load_parameters('simulator_node')
        self.declare_parameter('expected_recorders', 0)
        self.declare_parameter('start_timeout_s', 60.0)
        self.declare_parameter('exit_when_done', True)
        # the simulated world's model: its camera frame at the true mount (simulator_node.true_camera_xyz/rpy), so
        # /ground_truth/ee_pose and /ee_twist are the true camera's; the dynamics are the told model's (the mount
        # is a frame, not a body)
        self.robot = build_robot(self.scn, world=True)
        self.sim, self.twist_sensor = build_simulator(self.scn, self.robot)
        shared = self.scn.sections['/**']
        self.base_frame, self.camera_frame = shared['base_frame'], shared['camera_frame']
        self.clock_steps = StepClock(self.scn)
        self.n_steps = int(round(self.scn.value('simulator_node', 'duration_s') / self.clock_steps.dt))
        self.names = list(self.robot.joint_names)
        self.tau_applied = np.zeros(self.robot.nv)
        v = self.scn.sections['simulator_node']
        # realtime on the wall clock: a ros2_control arm's stamps (epoch ns at each update, jittered), its joint
        # list, no /clock; the steps clock: k·dt from 0, /clock (lockstep always)
        self.arm_clock = v['arm_clock'] if self.mode == 'realtime' else 'steps'
        self.schedule, self.layout = build_arm_clock(self.scn, self.robot)
        if self.layout.names == self.names and not self.layout.nan_efforts:
            self.layout = None          # the model's joints in its order, measured efforts: sent as they are
        self.publish_twist = bool(v['publish_ee_twist'])
        self.clock_offset_ns = int(round(v['clock_offset_s'] * 1e9))
        self.state_ns = 0                  # the stamp of the newest state published
        self.epoch_ns = 0                  # wall: the system time of update time 0
        self.next_update_s = 0.0
        self.last_update_s = 0.0
        self.rt_tau: np.ndarray | None = None     # wall: the torque the last update read, applied until the next
        self.done = False
        self.exit_code = 0

        self.pub_clock = self.counted_publisher(ClockMsg, '/clock')
        self.pub_js = self.counted_publisher(m.msg_class('JointState'), '/joint_states')
        self.pub_twist = self.counted_publisher(m.msg_class('TwistStamped'), '/ee_twist')
        self.pub_gt = self.counted_publisher(m.msg_class('PoseStamped'), '/ground_truth/ee_pose')
        self.pub_status = self.counted_publisher(m.msg_class('DiagnosticArray'), '/simulator/status')
        self.command_interface = shared['command_interface']
        self.command_topic = COMMAND_TOPIC[self.command_interface]
        if self.command_interface == 'forward_command':
            self.command_order = command_order(self.scn, self.robot)    # model index of each value of the array
            self.subscribe(m.msg_class('Float64MultiArray'), self.command_topic, self._on_command_array,
                           latest_only=self.mode == 'realtime')
            # No stamp, so no step check can back up a message from an ambiguous source (two publisher endpoints
            # with the controller's name): treated as in realtime, not used (ros/intrusion.py).
            self.guard.unstamped.add(self.command_topic)
        else:
            self.subscribe(m.msg_class('JointState'), self.command_topic, self._on_command,
                           latest_only=self.mode == 'realtime')
        # Intrusion on the command topic: lockstep ends the run (exit code 4, vslam_run names the intruder);
        # realtime holds the arm with its own safe torque from then on, as a drive does when its command channel
        # is compromised (controller.safe_hold_torque), and also while the channel is ambiguous.
        self.intrusion: str | None = None
        self.untrusted_until = -1.0
        self.safe_hold_steps = 0
        self.hold_bandwidth = float(self.scn.value('controller_node', 'hold_bandwidth'))
        # realtime bookkeeping
        self.latest_command: tuple[int, np.ndarray] | None = None
        self.deadline_misses = 0
        self.early_ticks = 0               # realtime: timer callbacks before their period (skipped)
        self.command_age_max = 0
        self.stale_steps = 0
        # per tick, for the percentiles of the final status: how late it fired, the age of the command it used
        n_ticks = self.n_steps if self.mode == 'realtime' else 0
        # The last TICK_HISTORY ticks only: a buffer as long as the run grew the resident memory by 16 bytes per
        # tick (57 MB per simulated hour, measured by bench/soak.py) as its pages were first written; the ring's
        # pages are written now, so that filling it does not grow the process either (ros/buffers.py).
        n_ticks = min(n_ticks, TICK_HISTORY)
        self.tick_late_s = resident_zeros(n_ticks)
        self.tick_age = resident_zeros(n_ticks, dtype=np.int64)
        self.ticks = 0
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self._steady = steady
        self._t_start_wait = time.monotonic()
        self._t0 = self._t_start_wait
        self._graph_timer = None
        self._rt_timer = None

    def activate(self) -> None:
        """Wait for the graph (every other node active), then step; after a deactivate, from where it stopped."""
        self._t_start_wait = time.monotonic()
        self._graph_timer = self.create_timer(0.05, self._check_graph, clock=self._steady)
        self.get_logger().info(f'{self.mode} mode, {self.n_steps} steps of {self.clock_steps.dt * 1e3:g} ms; '
                               f'waiting for the graph at step {self.sim.step_index}')

    def deactivate(self) -> None:
        """Stop stepping: no command is taken, the arm is not integrated, nothing is published."""
        super().deactivate()
        for timer in (self._graph_timer, self._rt_timer):
            if timer is not None:
                timer.cancel()
        self._graph_timer = self._rt_timer = None

    # ------------------------------------------------------------------ start-up
    def _check_graph(self) -> None:
        """Start only when every pipeline topic has its publisher and its subscribers (and the recorders)."""
        extra = int(self.get_parameter('expected_recorders').value)
        missing = []
        for t in pipeline_topics(self.scn, self.mode):       # (with the command watchdog where it runs)
            subs = len(t.subscribers) + extra
            have = self.subscriber_count(t.name)
            if have < subs:
                missing.append(f'{t.name} (subscribers {have}/{subs})')
            if t.publisher != 'simulator_node' and self.count_publishers(t.name) < 1:
                missing.append(f'{t.name} (no publisher)')
        if missing:
            if time.monotonic() - self._t_start_wait > float(self.get_parameter('start_timeout_s').value):
                self.get_logger().error(f"graph not connected: {', '.join(missing)}")
                self.exit_code = 3
                self._finish()
            return
        self._graph_timer.cancel()
        self.get_logger().info('graph connected, starting')
        if self.mode == 'lockstep':
            self._publish_state()
        else:
            self._t0 = time.monotonic() - self.sim.step_index * self.clock_steps.dt
            if self.arm_clock == 'wall':
                return self._start_arm()
            self._publish_state()
            self._rt_timer = self.create_timer(self.clock_steps.dt, self._on_tick, clock=self._steady)

    # ------------------------------------------------------------------ stepping
    def _publish_state(self, ns: int | None = None) -> None:
        """The state now, stamped ``ns`` (default: its step on the steps clock)."""
        if ns is None:
            ns = self.clock_steps.ns(self.sim.step_index)
        self.state_ns = ns
        R, p, z = self.robot.camera_state(self.sim.q, self.sim.dq)
        # Lockstep's critical path first: twist → observer → pose → controller, the truth → camera → frame (camera
        # steps), the joint state; /clock, which no step waits for, last.
        if self.publish_twist:
            z_meas = self.twist_sensor.measure(z)
            self.pub_twist.publish(m.make_twist_stamped(ns, self.camera_frame, z_meas,
                                                        into=self.pub_twist.message()))
        self.pub_gt.publish(m.make_pose_stamped(ns, self.base_frame, R, p, into=self.pub_gt.message()))
        if self.layout is None:
            self.pub_js.publish(m.make_joint_state(ns, self.names, self.sim.q, self.sim.dq, self.tau_applied,
                                                   into=self.pub_js.message()))
        else:
            self.pub_js.publish(m.make_joint_state(ns, self.layout.names,
                                                   *self.layout.arrays(self.sim.q, self.sim.dq, self.tau_applied),
                                                   into=self.pub_js.message()))
        if self.arm_clock == 'steps':
            clk = self.pub_clock.message()
            m.fill_stamp(clk.clock, ns)
            self.pub_clock.publish(clk)

    def _on_command(self, msg) -> None:
        if self.done:
            return
        topic = '/effort_command'
        gate = self.gate
        k_cmd = gate.step_of(topic, msg.header)
        if k_cmd is None:
            return
        if not self.source_ok(topic):
            self.untrusted_until = time.monotonic() + 0.5
            return
        # lockstep waits for exactly the answer to step k; realtime takes any answer newer than the one it has,
        # never one for a state not yet published (stamps in ns there)
        k_now = self.sim.step_index if self.mode == 'lockstep' else self.state_ns
        lo = k_now if self.mode == 'lockstep' else (self.latest_command[0] + 1 if self.latest_command else 0)
        if not gate.admit(topic, k_cmd, lo, k_now):
            return
        try:
            tau = m.joint_vector(msg, 'effort', self.names)
        except m.MessageError as exc:
            gate.drop(topic, 'malformed', str(exc))
            return
        if not gate.accept(topic, k_cmd, lo, k_now, digest(tau)):
            return
        if self.mode == 'realtime':
            self.latest_command = (k_cmd, tau)
            return
        self._advance(tau)

    def _on_command_array(self, msg) -> None:
        """forward_command: the effort array, one value per joint of /**.joints, no header. lockstep: the answer to
        the step it waits for (the only step a command can answer then); realtime: the newest, of unknown age."""
        if self.done:
            return
        topic, gate = self.command_topic, self.gate
        if not self.source_ok(topic):
            self.untrusted_until = time.monotonic() + 0.5
            return
        try:
            tau = m.command_vector(msg, self.command_order)
        except m.MessageError as exc:
            gate.drop(topic, 'malformed', str(exc))
            return
        if self.mode == 'realtime':
            self.latest_command = (None, tau)
            gate.took(topic)
            return
        k = self.sim.step_index
        if not gate.accept(topic, k, k, k, digest(tau)):
            return
        self._advance(tau)

    def intruded(self, intrusion) -> None:
        if intrusion.topic != self.command_topic or self.intrusion is not None:
            return
        self.intrusion = intrusion.describe()
        if self.mode == 'lockstep' and not self.done:
            self.get_logger().error(f'stopping the run at step {self.sim.step_index}: {self.intrusion}')
            self.exit_code = 4
            self._finish()
        else:
            self.get_logger().error('holding the arm with the safe torque from now on (gravity compensation and '
                                    'damping): the command topic cannot be trusted')

    def _advance(self, tau: np.ndarray, publish: bool = True, dt: float | None = None) -> None:
        """Integrate one step with τ (over ``dt``, default the period), publish the new state, then (camera steps)
        the status nobody waits for."""
        self.sim.step(tau, dt)                      # the plant enforces the limits (and counts the clamps)
        self.tau_applied = self.sim.tau_applied
        if self.sim.step_index >= self.n_steps:
            self._finish()
            return
        if publish:
            self._publish_state()
            if self.sim.step_index % self.clock_steps.every == 0:
                self._publish_status()

    def _on_tick(self) -> None:
        """realtime: the arm follows the wall clock. The tick for step k integrates [t_k, t_k+1] and is due at
        t_k+1; when the loop overran and whole periods passed without a tick, the arm still moved through them
        (with the torque it had): each such period is a deadline miss, integrated now, only the last published."""
        if self.done:
            return
        dt = self.clock_steps.dt
        now = time.monotonic() - self._t0
        k = self.sim.step_index
        n = int(now / dt) - k                      # steps the wall clock has made since the last tick
        if n < 1:
            # Early: the executor fires a timer that fell behind several times in a row. Stepping here would run
            # the arm ahead of the wall clock (seconds ahead after a stall: the controller's answers then looked
            # hundreds of steps stale), so the tick waits for its period.
            self.early_ticks += 1
            return
        self.deadline_misses += n - 1
        late = now - (k + n) * dt                  # how far into its period the tick came
        if self.intrusion is not None or time.monotonic() < self.untrusted_until:
            tau = safe_hold_torque(self.robot, self.sim.q, self.sim.dq, self.hold_bandwidth)
            self.safe_hold_steps += n
            age = -1
        elif self.latest_command is None:
            # No command yet (the controller answers once it has an estimate): the drive holds the arm with the
            # safe torque, as it does on an intrusion. Zero torque here let the heavy boom fall for as long as the
            # start-up took (a 0.39 m lunge in a realtime run).
            tau = safe_hold_torque(self.robot, self.sim.q, self.sim.dq, self.hold_bandwidth)
            self.stale_steps += n
            age = -1                               # no command yet
        elif self.latest_command[0] is None:
            tau = self.latest_command[1]           # forward_command: the newest array; no stamp, so no age
            age = -1
        else:
            ns_cmd, tau = self.latest_command
            # in steps; 0: the answer to state k came before its tick (in-process)
            age = int(round((self.state_ns - ns_cmd) / self.clock_steps.dt_ns))
            self.command_age_max = max(self.command_age_max, age + n - 1)
            self.stale_steps += (age > 1) + n - 1
        if len(self.tick_late_s):
            i = self.ticks % len(self.tick_late_s)          # a ring: the percentiles are over the last ticks
            self.tick_late_s[i], self.tick_age[i] = late, age
            self.ticks += 1
        for _ in range(n - 1):
            self._advance(tau, publish=False)
            if self.done:
                return
        self._advance(tau)

    # ------------------------------------------------------------------ a ros2_control arm (arm_clock wall)
    def _start_arm(self) -> None:
        """Updates on the schedule of a controller manager, stamped with the system clock (plus the arm's offset),
        from the first one on; the timer polls at the period and runs every update that has come due."""
        self.epoch_ns = time.time_ns() - int(round((time.monotonic() - self._t0) * 1e9)) + self.clock_offset_ns
        self.last_update_s = self.next_update_s = self.schedule.next()
        self._publish_state(self._arm_ns(self.next_update_s))
        self.next_update_s = self.schedule.next()
        self._rt_timer = self.create_timer(self.clock_steps.dt / 4, self._on_arm_tick, clock=self._steady)

    def _arm_ns(self, t: float) -> int:
        return self.epoch_ns + int(round(t * 1e9))

    def _on_arm_tick(self) -> None:
        """Every update now due, as ros2_control's read → update → write: the arm moved from the last update to
        this one under the torque that update read (any interval: the updates are jittered), the state is
        published stamped with the update's time, and the newest command is read for the next interval
        (forward_command_controller: the last one received, however old)."""
        now = time.monotonic() - self._t0
        while not self.done and self.next_update_s <= now:
            t = self.next_update_s
            tau = self._arm_torque()
            self.deadline_misses += now - t > self.clock_steps.dt     # ran more than a period after it was due
            self._advance(tau, publish=False, dt=t - self.last_update_s)
            if self.done:
                return
            self.last_update_s = t
            self._publish_state(self._arm_ns(t))
            if self.sim.step_index % self.clock_steps.every == 0:
                self._publish_status()
            self.next_update_s = self.schedule.next()
            if len(self.tick_late_s):
                i = self.ticks % len(self.tick_late_s)
                self.tick_late_s[i], self.tick_age[i] = now - t, -1
                self.ticks += 1

    def _arm_torque(self) -> np.ndarray:
        """The torque of the interval that ends now: the newest command (or, with none yet, an untrusted command
        topic or an intrusion, the drive's safe hold)."""
        if self.intrusion is not None or time.monotonic() < self.untrusted_until or self.latest_command is None:
            self.safe_hold_steps += self.intrusion is not None or time.monotonic() < self.untrusted_until
            self.stale_steps += self.latest_command is None
            return safe_hold_torque(self.robot, self.sim.q, self.sim.dq, self.hold_bandwidth)
        ns_cmd, tau = self.latest_command
        if ns_cmd is not None:
            age = int(round((self.state_ns - ns_cmd) / self.clock_steps.dt_ns))
            self.command_age_max = max(self.command_age_max, age)
            self.stale_steps += age > 1
        return tau

    def _publish_status(self, final: bool = False) -> None:
        k = self.sim.step_index
        if self.mode == 'lockstep':
            lag = 0.0
        else:
            done_s = self.last_update_s if self.arm_clock == 'wall' else k * self.clock_steps.dt
            lag = (time.monotonic() - self._t0) - done_s
        # forward_command carries no stamp: the age of a command, and so stale commands, cannot be measured (NaN)
        unstamped = self.command_interface == 'forward_command' and self.mode == 'realtime'
        vals = {'mode': self.mode, 'plant': self.sim.description, 'step': k, 'done': final,
                'deadline_misses': self.deadline_misses,
                'early_ticks': self.early_ticks,
                'wall_lag_s': lag, 'command_interface': self.command_interface,
                'command_age_max_steps': math.nan if unstamped else self.command_age_max,
                'stale_command_steps': math.nan if unstamped else self.stale_steps,
                **self.input_status(), 'safe_hold_steps': self.safe_hold_steps,
                'intrusion': self.intrusion or '',
                'velocity_clamps': self.sim.velocity_clamps, 'joint_limit_hits': self.sim.limit_hits,
                'torque_clamps': self.sim.torque_clamps}
        if final and self.mode == 'realtime':
            vals.update(self._tick_percentiles())
        ns = self.clock_steps.ns(k) if self.arm_clock == 'steps' else self.state_ns

        def report() -> None:
            self.pub_status.publish(m.make_status(ns, SIMULATOR_STATUS, vals))
            self.report_health(ns, vals)
        if final:
            run_slack()            # what was put off comes before the final status (the last one of the run)
            report()
        else:
            self.later(report)

    def _tick_percentiles(self) -> dict:
        """p50/p99 of the command age (steps, ticks that had a command) and of the tick lateness (s)."""
        n = min(self.ticks, len(self.tick_late_s))
        late, age = self.tick_late_s[:n], self.tick_age[:n]
        age = age[age >= 0]
        out = {'ticks': int(self.ticks)}
        for q in (50, 99):
            out[f'command_age_p{q}_steps'] = float(np.percentile(age, q)) if len(age) else float('nan')
            out[f'tick_late_p{q}_s'] = float(np.percentile(late, q)) if len(late) else float('nan')
        return out

    def _finish(self) -> None:
        if self.done:
            return
        self.done = True
        if self._rt_timer is not None:
            self._rt_timer.cancel()
        self._publish_status(final=True)
        self.get_logger().info(f'finished at step {self.sim.step_index}')
        if bool(self.get_parameter('exit_when_done').value):
            request_stop('simulation finished')    # run_nodes flushes every node before the process exits


def main(args: list[str] | None = None) -> int:
    return run_node('simulator_node', SimulatorNode, args)


if __name__ == '__main__':
    sys.exit(main())
