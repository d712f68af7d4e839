"""The inputs of a pipeline node (PipelineNode): its subscriptions (over DDS, or on the in-process bus; made on
activate), the per-message source check, and what an intrusion on them does."""

from __future__ import annotations

from collections.abc import Callable

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile

from vslam_control.contract import messages as m
from vslam_control.contract.topics import realtime_depth
from vslam_control.ros.intrusion import Intrusion
from vslam_control.ros.qos import topic_qos
from vslam_control.ros.realtime_process import Lateness
from vslam_control.scenario.schema import SHARED


class PipelineInputs:
    """PipelineNode's inputs: subscribe, watch, source_ok, the input-hygiene status and the intrusion report."""

    def subscribe(self, msg_type, topic: str, callback: Callable, latest_only: bool = False) -> None:
        """Subscribe with the topic's QoS, in-process if its publisher is composed with this node: at once while
        active, else when the node is activated (configure only notes it).

        ``latest_only``: keep only the newest unread message (depth 1, RELIABLE, volatile; compatible with the
        topic's publisher), for realtime inputs where an older sample behind a newer one is worthless.
        """
        self._sub_specs.append((msg_type, topic, callback, latest_only))
        if self.active:
            self._make_subscription(msg_type, topic, callback, latest_only)

    def _make_subscription(self, msg_type, topic: str, callback: Callable, latest_only: bool) -> None:
        keep = self._realtime_keep(topic, latest_only)
        if getattr(self, 'mode', '') == 'realtime':
            if self.lateness is None:
                self.lateness = Lateness()
            callback = self.lateness.timed(topic, callback)
        if self.bus is not None and self.bus.carries(topic):
            self.bus.subscribe(topic, callback, keep)
            self._subs.append((topic, None, callback))
            return
        qos = topic_qos(topic)
        if keep is not None:
            qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=keep, reliability=qos.reliability,
                             durability=DurabilityPolicy.VOLATILE)
        sub = self.create_subscription(msg_type, topic, callback, qos)
        self._subs.append((topic, sub, callback))
        self.watch(topic, sub)

    #: realtime: the lateness of the inputs (realtime_process.Lateness), made with the first subscription
    lateness: Lateness | None = None

    def _realtime_keep(self, topic: str, latest_only: bool) -> int | None:
        """The backlog a subscription keeps: 1 for ``latest_only``; in realtime the topic's bound
        (contract.topics.REALTIME_BACKLOG_S); None (the table's depth, every message in order) otherwise."""
        if latest_only:
            return 1
        if getattr(self, 'mode', '') != 'realtime':
            return None
        shared = self.scn.sections[SHARED]
        return realtime_depth(topic, shared['control_rate_hz'], shared['camera_rate_hz'])

    def watch(self, topic: str, subscription) -> None:
        """Check the publishers of ``subscription`` (an input on the table's ``topic``) on every message."""
        if self.guard is not None:
            self.guard.watch(topic, subscription)

    def _on_intrusion(self, intrusion: Intrusion) -> None:
        """Latched: logged with topic and node, counted, /diagnostics ERROR, then the node's own reaction."""
        self.get_logger().error(f'intrusion: {intrusion.describe()}')
        vals = {'intrusion_kind': intrusion.kind, 'topic': intrusion.topic, 'publisher': intrusion.publisher,
                'detail': intrusion.detail, 'intrusions': len(self.guard.intrusions) if self.guard else 1}
        self.pub_diagnostics.publish(m.make_status(self.gate.dt_ns * max(self.gate.last_k, 0), self.get_name(),
                                                   vals, level=2, message='intrusion: ' + intrusion.describe()))
        self.intruded(intrusion)

    def intruded(self, intrusion: Intrusion) -> None:
        """The node's reaction to an intrusion on its inputs (default: none beyond the report)."""

    @property
    def intrusions(self) -> int:
        return len(self.guard.intrusions) if self.guard is not None else 0

    def input_status(self) -> dict:
        """The input-hygiene fields of every node's status: drops by reason and intrusions."""
        out = {'dropped_messages': self.gate.total, 'drops': self.gate.summary(), 'intrusions': self.intrusions}
        if self.lateness is not None:            # realtime: how late the node acts on its inputs, and what it skipped
            out.update(self.lateness.status())
            if self.bus is not None:
                out['backlog_skipped'] = sum(self.bus.skipped.get(cb, 0) for _, sub, cb in self._subs if sub is None)
        return out

    #: the DiagnosticStatus name of the node's status topic (``pub_status``), if it has one
    STATUS_NAME: str | None = None

    def start_input_watch(self) -> None:
        """realtime: judge at a fixed wall-clock rate whether the node takes any input (recording/health.py
        InputWatch), so that a node that drops everything says so from its first second."""
        from rclpy.clock import Clock, ClockType

        from vslam_control.recording.health import INPUT_WATCH_PERIOD_S, InputWatch

        self._input_watch = InputWatch()
        self.create_timer(INPUT_WATCH_PERIOD_S, self._input_watch_tick, clock=Clock(clock_type=ClockType.STEADY_TIME))

    def _input_watch_tick(self) -> None:
        from vslam_control.recording.health import INPUTS_WHAT, inputs_status_name

        if not self.active:
            return
        report = self._input_watch.tick(sum(self.gate.taken.values()), self.gate.drops)
        if report is None:
            return
        ns = self.get_clock().now().nanoseconds
        if report.level >= 2:
            self.get_logger().error(report.message)
        elif report.level:
            self.get_logger().warning(report.message)
        self.pub_diagnostics.publish(m.make_status(ns, f'{self.get_name()}: {INPUTS_WHAT}', report.values,
                                                  level=report.level, message=report.message))
        # On the status topic only an ERROR and the OK that ends it: its readers expect the node's own status, and a
        # node that takes its inputs has nothing to add there.
        shown, self._inputs_error_shown = getattr(self, '_inputs_error_shown', False), report.level >= 2
        pub = getattr(self, 'pub_status', None)
        if pub is not None and self.STATUS_NAME and (report.level >= 2 or shown):
            pub.publish(m.make_status(ns, inputs_status_name(self.STATUS_NAME), report.values, level=report.level,
                                      message=report.message))

    def source_ok(self, topic: str) -> bool:
        """The per-message source check (one publisher on the subscription, or the lockstep step checks)."""
        if self.guard is None or self.guard.source_ok(topic):
            return True
        return self.gate.drop(topic, 'untrusted_source', 'more than one publisher: the message cannot be '
                              'attributed')
