"""Shared test helpers: the dense matrix exponential (from dense_observer) and a random landmark scene."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from vslam_control.dense_observer import expm_dense  # noqa: F401  (re-exported for the tests)

ROOT = Path(__file__).resolve().parents[1]
PARAMS = str(ROOT / "config" / "paper.yaml")




@pytest.fixture
def rng():
    return np.random.default_rng(12345)


@pytest.fixture
def probe(request):
    """A node in the test process that plays the rest of the pipeline around one node under test."""
    import rclpy
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node

    from vslam_control.ros import messages as m
    from vslam_control.ros.node_common import topic_qos
    from vslam_control.ros.topics import TOPICS

    domain = 200 + request.node.callspec.params.get('idx', 0) if hasattr(request.node, 'callspec') else 200
    ctx = Context()
    rclpy.init(context=ctx, domain_id=domain)
    node = Node('probe', context=ctx)
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    received: dict[str, list] = {t.name: [] for t in TOPICS}
    pubs = {}
    for t in TOPICS:
        cls = m.msg_class(t.msgtype.rsplit('/', 1)[-1])
        node.create_subscription(cls, t.name, received[t.name].append, topic_qos(t.name))
        pubs[t.name] = node.create_publisher(cls, t.name, topic_qos(t.name))

    class Probe:
        def __init__(self):
            self.m, self.received, self.pubs, self.domain, self.node = m, received, pubs, domain, node
            self.proc = None

        def start(self, module, *extra):
            env = dict(os.environ, ROS_DOMAIN_ID=str(domain), ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST')
            self.proc = subprocess.Popen([sys.executable, '-m', f'vslam_control.ros.{module}', '--ros-args',
                                          '--params-file', PARAMS, '-p', 'use_sim_time:=false', *extra], env=env,
                                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)

        def spin(self, seconds=0.0):
            t0 = time.monotonic()
            while True:
                ex.spin_once(timeout_sec=0.01)
                if time.monotonic() - t0 >= seconds:
                    return

        def wait_for(self, topic, pred=lambda msg: True, timeout=30.0):
            t0 = time.monotonic()
            while time.monotonic() - t0 < timeout:
                ex.spin_once(timeout_sec=0.05)
                for msg in received[topic]:
                    if pred(msg):
                        return msg
                assert self.proc.poll() is None, self.proc.communicate()[1]
            raise AssertionError(f'nothing on {topic} within {timeout} s')

    pr = Probe()
    yield pr
    if pr.proc is not None and pr.proc.poll() is None:
        pr.proc.send_signal(signal.SIGINT)
        _, err = pr.proc.communicate(timeout=20)
        assert pr.proc.returncode == 0, err
    ex.shutdown()
    node.destroy_node()
    rclpy.shutdown(context=ctx)


