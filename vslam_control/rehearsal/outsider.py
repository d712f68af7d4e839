"""An outside participant: an independent rclpy node that joins a run's domain and publishes on its input topics.

What an attacker on the same machine can do (issue 13): the domain id is printed, the discovery settings are easy
to reproduce. Used by the intrusion rows of the fault matrix (attacks.py ``ATTACKS``), by ``test_intrusion.py`` and
by ``bench/flood.py``; never by the pipeline itself.

    python -m vslam_control.rehearsal.outsider DOMAIN [--kinds future,current,malformed] [--topics ...] [--name rogue]
        [--rate 200] [--from-s T] [--report FILE]

Every ``1/rate`` s it publishes one message on each topic, cycling through the kinds, stamped from the run's
/clock. Kinds: ``future`` (five steps ahead), ``far_future`` (20000 steps ahead: beyond the 1000 steps a
lockstep node holds and the replay's 5000), ``current`` (the current step, well formed, other content: torques of
1e3 N m on every joint, a pose 0.5 m off, ...), ``malformed`` (NaN content), ``frame`` (a wrong frame_id),
``off_grid`` (a stamp between steps), ``negative`` (a negative stamp). Its /clock is the run's history first
(transient local), so early "current" stamps are old steps.
With ``--from-s T`` it joins the domain at once but creates its publishers only when the run's /clock reaches T:
its participant is discovered while the run starts up, so the attack begins at T on a loaded machine too
(creating endpoints for a known participant takes milliseconds, discovering a new one can take seconds).
It prints ``outsider: publishing`` once its publishers exist; on SIGINT/SIGTERM it writes the number of messages
sent per topic and kind to ``--report`` and exits 0.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
from pathlib import Path

import numpy as np

from vslam_control.contract import messages as m
from vslam_control.contract.topics import BY_NAME

INPUTS = ('/effort_command', '/joint_states', '/ee_twist', '/ground_truth/ee_pose', '/landmarks', '/vslam/pose',
          '/vslam/status')
KINDS = ('future', 'far_future', 'current', 'malformed', 'frame', 'off_grid', 'negative')
FRAMELESS = ('/effort_command', '/joint_states', '/vslam/status', '/diagnostics')
STEP_NS = 1_000_000                      # the paper scenario's control period (the stamps it forges)


class Outsider:
    """The node (in a context of its own) and its publishers; :meth:`tick` publishes one round."""

    def __init__(self, domain: int, kinds=('future', 'current', 'malformed'), topics=INPUTS, name='rogue',
                 joint_names=('slew', 'lift', 'tilt', 'wrist_yaw', 'wrist_pitch', 'wrist_roll'),
                 effort=None):
        import rclpy
        from rclpy.context import Context
        from rclpy.node import Node

        from vslam_control.ros.qos import topic_qos

        unknown = [k for k in kinds if k not in KINDS]
        if unknown:
            raise ValueError(f"unknown kinds {unknown} (known: {', '.join(KINDS)})")
        self.context = Context()
        rclpy.init(context=self.context, domain_id=domain)
        self.node = Node(name, context=self.context)
        self.clock_ns = 0
        self.node.create_subscription(m.msg_class('Clock'), '/clock', self._on_clock, topic_qos('/clock'))
        self.topics = tuple(topics)
        self.pubs: dict = {}
        self.kinds = tuple(kinds)
        self.names = list(joint_names)
        #: the torque it sends as well-formed commands: +1e3 N m on every joint (clipped to the limits by the plant)
        self.effort = np.full(len(self.names), 1e3) if effort is None else np.asarray(effort, dtype=float)
        self.rounds = 0
        self.sent: dict[str, dict[str, int]] = {t: {} for t in topics}

    def create_publishers(self) -> None:
        from vslam_control.ros.qos import topic_qos

        self.pubs = {t: self.node.create_publisher(m.msg_class(BY_NAME[t].msgtype.rsplit('/', 1)[-1]), t,
                                                   topic_qos(t)) for t in self.topics}

    def _on_clock(self, msg) -> None:
        self.clock_ns = max(self.clock_ns, m.ns_from_stamp(msg.clock))

    def stamp(self, kind: str) -> int:
        c = self.clock_ns
        return {'future': c + 5 * STEP_NS, 'far_future': c + 20000 * STEP_NS, 'off_grid': c + 5 * STEP_NS + 1,
                'negative': -5 * STEP_NS}.get(kind, c)

    def message(self, topic: str, kind: str):
        ns = self.stamp(kind)
        n = len(self.names)
        # joint states and statuses have no frame the nodes check: a wrong-frame one is sent malformed instead
        bad = kind == 'malformed' or (kind == 'frame' and topic in FRAMELESS)
        frame = 'nowhere' if kind == 'frame' else None
        if topic == '/effort_command':
            return m.make_joint_state(ns, self.names, effort=np.full(n, np.nan) if bad else self.effort)
        if topic == '/joint_states':
            return m.make_joint_state(ns, self.names, np.full(n, np.nan if bad else 0.3), np.zeros(n), np.zeros(n))
        if topic == '/ee_twist':
            return m.make_twist_stamped(ns, frame or 'camera', np.full(6, np.nan if bad else 0.2))
        if topic in ('/ground_truth/ee_pose', '/vslam/pose'):
            return m.make_pose_stamped(ns, frame or 'base_link', np.eye(3), np.full(3, np.nan if bad else 0.5))
        if topic == '/landmarks':
            pts = np.full((4, 3), np.nan if bad else 1.0)
            return m.make_point_cloud(ns, frame or 'camera', np.array([100, 101, 102, 103]), pts)
        if topic in ('/vslam/status', '/diagnostics'):
            return m.make_status(ns, 'vslam_observer', {'potential': float('nan') if bad else 0.0,
                                                        'measurements': 24})
        raise ValueError(f'the outsider has no message for {topic}')

    def tick(self) -> None:
        if not self.pubs:
            return
        kind = self.kinds[self.rounds % len(self.kinds)]
        for topic, pub in self.pubs.items():
            pub.publish(self.message(topic, kind))
            self.sent[topic][kind] = self.sent[topic].get(kind, 0) + 1
        self.rounds += 1

    def close(self) -> None:
        self.node.destroy_node()
        self.context.try_shutdown()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog='outsider', description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument('domain', type=int)
    ap.add_argument('--kinds', default='future,current,malformed')
    ap.add_argument('--topics', default=','.join(INPUTS))
    ap.add_argument('--name', default='rogue')
    ap.add_argument('--rate', type=float, default=200.0, help='rounds per second (one message per topic each)')
    ap.add_argument('--from-s', type=float, default=None,
                    help="create the publishers when the run's /clock reaches this time (s); default: at once")
    ap.add_argument('--report', default=None)
    args = ap.parse_args(argv)
    stop: list[int] = []                 # first, so that a stop during start-up still writes the report
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda signum, _frame: stop.append(signum))
    os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    from rclpy.clock import Clock, ClockType
    from rclpy.executors import SingleThreadedExecutor

    try:
        out = Outsider(args.domain, args.kinds.split(','), args.topics.split(','), args.name)
    except ValueError as exc:
        print(f'outsider: error: {exc}', file=sys.stderr)
        return 2
    ex = SingleThreadedExecutor(context=out.context)
    ex.add_node(out.node)
    out.node.create_timer(1.0 / args.rate, out.tick, clock=Clock(clock_type=ClockType.STEADY_TIME))
    start_ns = None if args.from_s is None else int(round(args.from_s * 1e9))
    try:
        while not stop:
            if not out.pubs and (start_ns is None or out.clock_ns >= start_ns):
                out.create_publishers()
                print('outsider: publishing', file=sys.stderr, flush=True)
            ex.spin_once(timeout_sec=0.05)
    finally:
        if args.report:
            Path(args.report).write_text(json.dumps({'name': args.name, 'rounds': out.rounds, 'sent': out.sent}))
        ex.shutdown()
        out.close()
    return 0


if __name__ == '__main__':
    sys.exit(main())
