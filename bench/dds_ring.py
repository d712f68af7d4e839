"""The DDS floor of the lockstep pipeline: the same four nodes' topology, topics, message types and QoS, no work.

    python bench/dds_ring.py [--steps 3000] [--composed]

Nodes run with use_sim_time, as the pipeline's do. Per step the "simulator" publishes /clock, /joint_states,
/ee_twist and /ground_truth/ee_pose and waits for /effort_command; the "camera" answers camera steps with /landmarks
(24 points); the "observer" answers with /vslam/pose (and /vslam/status on camera steps); the "controller" waits for
joint state, pose (and status) and publishes /effort_command and /controller/desired_pose. A counting subscriber on
every topic stands in for the recorder. Messages are built once and only restamped, so the rate is what rclpy and
DDS cost. Processes are separate (as ``vslam_run``) or composed in one executor (``--composed``), on a locked domain
id with the profile ``vslam_run`` uses. Composed, the in-process edges go through the same ``LocalBus`` as the
composed pipeline (DDS only towards the counter), so in both modes the ring moves messages exactly as the pipeline
does. Prints steps per wall second (after the first 200 steps); bench/run_all.py compares it with the real pipeline.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

CAMERA_EVERY = 10
JOINTS = ['slew', 'lift', 'tilt', 'wrist_yaw', 'wrist_pitch', 'wrist_roll']


def _nodes(steps: int, out_file: str | None, bus=None):
    from rclpy.clock import Clock, ClockType
    from rclpy.node import Node
    from rclpy.parameter import Parameter

    from vslam_control.contract import messages as m
    from vslam_control.ros.local_bus import CountedPublisher
    from vslam_control.ros.qos import topic_qos

    counts: dict[str, int] = {}
    # The pipeline's nodes run with use_sim_time (the ROS convention for a simulation), so each subscribes to
    # /clock through its time source: part of the same graph, and of what rclpy and DDS cost per step.
    SIM_TIME = [Parameter('use_sim_time', value=True)]

    def pub(node, kind, topic):
        return CountedPublisher(node.create_publisher(m.msg_class(kind), topic, topic_qos(topic)), counts, topic, bus)

    def sub(node, kind, topic, cb):
        if bus is not None and bus.carries(topic):
            return bus.subscribe(topic, cb)
        return node.create_subscription(m.msg_class(kind), topic, cb, topic_qos(topic))

    eye, zero = np.eye(3), np.zeros(3)

    class Sim(Node):
        def __init__(self):
            super().__init__('ring_sim', parameter_overrides=SIM_TIME)
            self.k, self.t0, self.finished = 0, None, False
            self.clock = m.msg_class('Clock')()
            self.js = m.make_joint_state(0, JOINTS, position=np.zeros(6), velocity=np.zeros(6), effort=np.zeros(6))
            self.tw = m.make_twist_stamped(0, 'camera', np.zeros(6))
            self.pose = m.make_pose_stamped(0, 'base_link', eye, zero)
            self.p = [pub(self, 'Clock', '/clock'), pub(self, 'JointState', '/joint_states'),
                      pub(self, 'TwistStamped', '/ee_twist'), pub(self, 'PoseStamped', '/ground_truth/ee_pose')]
            sub(self, 'JointState', '/effort_command', self._on_cmd)
            self.ready_at = time.monotonic() + 2.0          # let discovery finish before stepping
            self.timer = self.create_timer(0.05, self._start, clock=Clock(clock_type=ClockType.STEADY_TIME))

        def _start(self):
            if time.monotonic() >= self.ready_at and self.k == 0:
                self.timer.cancel()
                self._publish()

        def _publish(self):
            ns = self.k * 1_000_000
            m.fill_stamp(self.clock.clock, ns)
            for msg in (self.js, self.tw, self.pose):
                m.fill_stamp(msg.header.stamp, ns)
            for p, msg in zip(self.p, (self.clock, self.js, self.tw, self.pose)):
                p.publish(msg)

        def _on_cmd(self, msg):
            if m.ns_from_stamp(msg.header.stamp) != self.k * 1_000_000:
                return
            if self.k == 200:
                self.t0 = time.monotonic()
            self.k += 1
            if self.k >= steps:
                rate = (self.k - 200) / (time.monotonic() - self.t0)
                if out_file:
                    Path(out_file).write_text(json.dumps({'steps_per_s': rate}))
                self.finished = True                  # _spin stops on it
                return
            self._publish()

    class Camera(Node):
        def __init__(self):
            super().__init__('ring_camera', parameter_overrides=SIM_TIME)
            self.cloud = m.make_point_cloud(0, 'camera', np.arange(24), np.ones((24, 3)))
            self.p = pub(self, 'PointCloud2', '/landmarks')
            sub(self, 'PoseStamped', '/ground_truth/ee_pose', self._on_pose)

        def _on_pose(self, msg):
            ns = m.ns_from_stamp(msg.header.stamp)
            if (ns // 1_000_000) % CAMERA_EVERY == 0:
                m.fill_stamp(self.cloud.header.stamp, ns)
                self.p.publish(self.cloud)

    class Observer(Node):
        def __init__(self):
            super().__init__('ring_observer', parameter_overrides=SIM_TIME)
            self.pose = m.make_pose_stamped(0, 'base_link', eye, zero)
            self.status = m.make_status(0, 'vslam_observer', {'potential': 0.0, 'measurements': 24})
            self.p_pose, self.p_status = pub(self, 'PoseStamped', '/vslam/pose'), pub(self, 'DiagnosticArray',
                                                                                    '/vslam/status')
            self.twists, self.frames = set(), set()
            sub(self, 'TwistStamped', '/ee_twist', lambda msg: self._got(self.twists, msg))
            sub(self, 'PointCloud2', '/landmarks', lambda msg: self._got(self.frames, msg))

        def _got(self, box, msg):
            ns = m.ns_from_stamp(msg.header.stamp)
            box.add(ns)
            k = ns // 1_000_000
            if ns in self.twists and (k % CAMERA_EVERY or ns in self.frames):
                self.twists.discard(ns)
                self.frames.discard(ns)
                if k % CAMERA_EVERY == 0:
                    m.fill_stamp(self.status.header.stamp, ns)
                    self.p_status.publish(self.status)
                m.fill_stamp(self.pose.header.stamp, ns)
                self.p_pose.publish(self.pose)

    class Controller(Node):
        def __init__(self):
            super().__init__('ring_controller', parameter_overrides=SIM_TIME)
            self.cmd = m.make_joint_state(0, JOINTS, effort=np.zeros(6))
            self.des = m.make_pose_stamped(0, 'base_link', eye, zero)
            self.p_cmd, self.p_des = pub(self, 'JointState', '/effort_command'), pub(self, 'PoseStamped',
                                                                                   '/controller/desired_pose')
            self.have: dict[int, set] = {}
            sub(self, 'JointState', '/joint_states', lambda msg: self._got('q', msg))
            sub(self, 'PoseStamped', '/vslam/pose', lambda msg: self._got('x', msg))
            sub(self, 'DiagnosticArray', '/vslam/status', lambda msg: self._got('u', msg))

        def _got(self, what, msg):
            ns = m.ns_from_stamp(msg.header.stamp)
            box = self.have.setdefault(ns, set())
            box.add(what)
            need = {'q', 'x'} | ({'u'} if (ns // 1_000_000) % CAMERA_EVERY == 0 else set())
            if need <= box:
                del self.have[ns]
                m.fill_stamp(self.cmd.header.stamp, ns)
                m.fill_stamp(self.des.header.stamp, ns)
                self.p_cmd.publish(self.cmd)
                self.p_des.publish(self.des)

    return {'sim': Sim, 'camera': Camera, 'observer': Observer, 'controller': Controller}


def _counter():
    from rclpy.node import Node

    from vslam_control.contract import messages as m
    from vslam_control.contract.topics import TOPICS
    from vslam_control.ros.qos import topic_qos

    class Counter(Node):
        def __init__(self):
            super().__init__('ring_counter')
            self.count = 0
            for t in TOPICS:
                self.create_subscription(m.msg_class(t.msgtype.rsplit('/', 1)[-1]), t.name, self._on, topic_qos(t.name))

        def _on(self, _msg):
            self.count += 1
    return Counter


def _spin(nodes, done=None, bus=None):
    from rclpy.executors import ExternalShutdownException
    from rclpy.experimental import EventsExecutor

    from vslam_control.ros.spinning import spin

    ex = EventsExecutor()
    for n in nodes:
        ex.add_node(n)
    if done is None:
        def done():
            return any(getattr(n, 'finished', False) for n in nodes)
    try:
        spin(ex, bus=bus, until=done)               # the pipeline's own spin loop
    except (ExternalShutdownException, KeyboardInterrupt):
        pass
    finally:
        ex.shutdown()


def run_node(name: str, steps: int, out_file: str | None) -> int:
    import rclpy

    rclpy.init(args=[])
    node = _nodes(steps, out_file)[name]()
    _spin([node])
    rclpy.try_shutdown()
    return 0


def measure(steps: int = 3000, composed: bool = False) -> float:
    """Steps per wall second of the bare ring (separate processes unless ``composed``)."""
    import rclpy

    from vslam_control.cli.dds import DomainLock, dds_environment, fastdds_profile

    lock = DomainLock()
    with tempfile.TemporaryDirectory(prefix='dds_ring_') as tmp:
        profile = Path(tmp) / 'profile.xml'
        profile.write_text(fastdds_profile())
        os.environ.update(dds_environment(lock.domain, profile))
        out = Path(tmp) / 'rate.json'
        procs = []
        try:
            rclpy.init(args=[])
            counter = _counter()()
            if composed:
                procs.append(subprocess.Popen([sys.executable, __file__, '--composed-child', '--steps', str(steps),
                                               '--out', str(out)]))
            else:
                for name in ('camera', 'observer', 'controller', 'sim'):
                    procs.append(subprocess.Popen([sys.executable, __file__, '--node', name, '--steps', str(steps),
                                                   '--out', str(out)]))
            sim = procs[-1]
            _spin([counter], done=lambda: sim.poll() is not None)
        finally:
            for p in procs:
                if p.poll() is None:
                    p.terminate()
                p.wait(timeout=10)
            rclpy.try_shutdown()
            lock.release()
        return float(json.loads(out.read_text())['steps_per_s'])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument('--steps', type=int, default=3000)
    ap.add_argument('--composed', action='store_true')
    ap.add_argument('--node', choices=('sim', 'camera', 'observer', 'controller'), help=argparse.SUPPRESS)
    ap.add_argument('--composed-child', action='store_true', help=argparse.SUPPRESS)
    ap.add_argument('--out', default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.node:
        return run_node(args.node, args.steps, args.out)
    if args.composed_child:
        import rclpy

        from vslam_control.contract.topics import TOPICS
        from vslam_control.ros.local_bus import LocalBus

        rclpy.init(args=[])
        bus = LocalBus({t.publisher for t in TOPICS})        # the ring stands in for all four pipeline nodes
        classes = _nodes(args.steps, args.out, bus)
        _spin([classes[n]() for n in ('camera', 'observer', 'controller', 'sim')], bus=bus)
        rclpy.try_shutdown()
        return 0
    rate = measure(args.steps, args.composed)
    print(f'bare ring ({"composed" if args.composed else "separate processes"}): {rate:.0f} steps per wall second')
    return 0


if __name__ == '__main__':
    sys.exit(main())
