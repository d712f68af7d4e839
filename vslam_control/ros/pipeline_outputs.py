"""What a pipeline node (PipelineNode) publishes and reports: counted publishers, reporting put off the realtime
critical path (later; the spin loop runs it from SLACK), the flush and report at exit, and its heartbeat on
/diagnostics."""

from __future__ import annotations

from collections import deque
from collections.abc import Callable

from vslam_control.contract import messages as m
from vslam_control.ros.local_bus import CountedPublisher
from vslam_control.ros.qos import topic_qos
from vslam_control.scenario.schema import SHARED

#: Work a realtime node has put off until the loop is idle (PipelineNode.later), in order; run_nodes drains it
#: before the nodes flush at shutdown.
SLACK: deque = deque()


def run_slack(limit: int | None = None) -> int:
    """Run what was put off, oldest first: all of it, or at most ``limit`` items. Returns how many ran."""
    n = 0
    while SLACK and (limit is None or n < limit):
        SLACK.popleft()()
        n += 1
    return n


class PipelineOutputs:
    """PipelineNode's outputs: counted_publisher, subscriber_count, later, flush, write_report, report_health."""

    def counted_publisher(self, msg_type, topic: str) -> CountedPublisher:
        pub = CountedPublisher(self.create_publisher(msg_type, topic, topic_qos(topic)), self.published, topic,
                               self.bus)
        self._counted.append(pub)
        return pub

    def subscriber_count(self, topic: str) -> int:
        """Subscribers over DDS plus the composed ones on the bus."""
        local = self.bus.local_subscribers(topic) if self.bus is not None else 0
        return self.count_subscribers(topic) + local

    def later(self, fn: Callable[[], None]) -> None:
        """Reporting off the realtime critical path: in realtime ``fn`` runs when the spin loop is idle (after the
        step's torque, in order, one item between two polls of DDS and the timers), in lockstep at once.

        A camera step of the composed realtime loop did all its reporting at once (the observer's status and map,
        the controller's and the simulator's statuses, the heartbeats: about a millisecond) and so overran that
        period: a deadline miss at every camera frame. The messages keep the stamps of their step."""
        if getattr(self, 'mode', 'lockstep') == 'realtime':
            SLACK.append(fn)
        else:
            fn()

    def flush(self, timeout_s: float = 6.0) -> bool:
        """Wait until every subscriber (the recorder too) has acknowledged what was published.

        Generous on purpose: on a loaded machine the recorder can be seconds behind, and what is not acknowledged
        when the node exits is lost. Stays below vslam_run's 8 s wait before SIGTERM.
        """
        import time

        if not self.context.ok():
            return True                  # already flushed before the context was shut down

        deadline = time.monotonic() + timeout_s
        ok = True
        for pub in self._counted:
            ok &= pub.wait_for_all_acked(max(deadline - time.monotonic(), 0.0))
        return ok

    def write_report(self) -> None:
        """At process exit: flush, log what was published and dropped, write ``report_file``."""
        import json
        import os
        import time

        if not self.flush():
            self.get_logger().warning('not every published message was acknowledged before shutdown')
        if not self.configure_error:             # (a node that never got configured has nothing to say)
            self.get_logger().info('published ' + ', '.join(f'{t}={n}' for t, n in self.published.items()))
        if self.gate.drops or self.intrusions:
            self.get_logger().info(f'dropped {self.gate.summary() or "nothing"}; intrusions {self.intrusions}')
        path = self.get_parameter('report_file').value
        if path:
            t = os.times()
            # CPU of the whole process: composed nodes share one (the pid tells them apart from separate ones)
            with open(path, 'w') as fh:
                json.dump({'node': self.get_name(), 'published': self.published, 'pid': os.getpid(),
                           'cpu_s': t.user + t.system, 'wall_s': time.monotonic() - self._t_created}, fh)

    def report_health(self, ns: int, values: dict) -> None:
        """The node's heartbeat on /diagnostics (recording/health.py): called with each status the node publishes
        (stamp ``ns``, its values); reports once per simulated second and at once when a condition changes level,
        and, while the simulated clock runs on without a status from the node, idle reports (Heartbeat.idle)."""
        beat = getattr(self, '_heartbeat', None)
        if beat is None:
            from pathlib import Path

            from vslam_control.recording.health import IDLE_AFTER_S, RULES, Heartbeat
            beat = self._heartbeat = Heartbeat(RULES[self.NODE_NAME])
            name = f'{self.get_name()}: {beat.rule.what}'
            hardware_id = Path(str(self.scn.sections[SHARED]['robot_file'])).stem     # the arm

            def send(report) -> None:
                msg = m.make_status(beat.stamp_ns, name, report.values, level=report.level, message=report.message)
                msg.status[0].hardware_id = hardware_id
                self.pub_diagnostics.publish(msg)

            def idle() -> None:
                report = beat.idle(self.get_clock().now().nanoseconds, self.input_status())
                if report is not None:
                    send(report)
            self._send_health = send
            if getattr(self, 'mode', '') == 'realtime' and self.get_parameter('use_sim_time').value:
                # Realtime only (a lockstep loop waits for every node: nothing runs on while one is silent), with
                # stamps and clock in simulated time; polled on the wall clock, as the intrusion watch is.
                from rclpy.clock import Clock, ClockType
                self._idle_timer = self.create_timer(IDLE_AFTER_S / 2, idle,
                                                     clock=Clock(clock_type=ClockType.STEADY_TIME))
        report = beat.update(ns, values)
        if report is not None:
            self._send_health(report)
