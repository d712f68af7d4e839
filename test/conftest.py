"""Shared test helpers: the dense matrix exponential (from dense_observer), a random landmark scene, a ROS domain of
the test's own, child processes a test can wait on (a line, never a fixed time), and the probe node."""

import fcntl
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest

from vslam_control.method.dense_observer import expm_dense  # noqa: F401  (re-exported for the tests)

ROOT = Path(__file__).resolve().parents[1]
PARAMS = str(ROOT / "config" / "paper.yaml")


# --------------------------------------------------------------------------- sharing the machine
#: One lock for every test of every suite on this machine: a test marked ``alone`` holds it exclusively, every other
#: test shared. Under pytest-xdist (the test command runs two workers) the other worker therefore idles while an
#: ``alone`` test runs. Marked so: the pipeline runs (vslam_run records a lockstep loop that does not wait for its
#: recorder, and takes kill times from the recorder's clock: with two pipelines on two cores the recorder fell
#: behind and lost messages) and the wall-clock loops. The offline tests, CPU-bound and load-independent, share. Held over the whole protocol of a test (setup, call, teardown), so a
#: module fixture's runs are covered by the test that sets them up.
MACHINE_LOCK = Path(tempfile.gettempdir()) / 'vslam_control_tests.lock'
#: Taken first by both kinds: an ``alone`` test waiting for the machine lock holds it, so no new shared holder can
#: slip in ahead of it (no starvation).
TURNSTILE = Path(tempfile.gettempdir()) / 'vslam_control_tests.turnstile'


def pytest_sessionstart(session):
    """Compile (an empty cache: .ci/run starts from one) or load the numba kernels of the per-step path once, before
    any test and before the xdist workers start (their sessionstart is trylast): otherwise every node process of the
    first pipeline tests would compile them at its first step, tens of seconds inside a test's timeout."""
    if hasattr(session.config, 'workerinput'):
        return
    from vslam_control.world.offline_loop import compile_kernels

    seconds = compile_kernels()
    reporter = session.config.pluginmanager.get_plugin('terminalreporter')
    if reporter is not None and seconds > 5.0:
        reporter.write_line(f'numba kernels compiled in {seconds:.1f} s (empty cache)')


def pytest_configure(config):
    config.addinivalue_line('markers', 'alone: a pipeline run, a wall-clock loop or a local Dask cluster; runs while '
                                       'no other test of any suite on this machine runs')


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item, nextitem):
    exclusive = item.get_closest_marker('alone') is not None
    with open(TURNSTILE, 'a') as gate, open(MACHINE_LOCK, 'a') as lock:
        fcntl.flock(gate, fcntl.LOCK_EX)
        try:
            fcntl.flock(lock, fcntl.LOCK_EX if exclusive else fcntl.LOCK_SH)
        finally:
            if not exclusive:
                fcntl.flock(gate, fcntl.LOCK_UN)
        try:
            yield
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)
            if exclusive:
                fcntl.flock(gate, fcntl.LOCK_UN)


@pytest.fixture
def rng():
    return np.random.default_rng(12345)


@contextmanager
def domain_lock():
    """A ROS_DOMAIN_ID nobody else uses while the block runs: taken from the lock vslam_run takes its own from
    (DomainLock), so a test never shares a domain with a concurrent run, a concurrent suite or another test."""
    from vslam_control.cli.dds import DomainLock

    lock = DomainLock()
    try:
        yield lock.domain
    finally:
        lock.release()


@pytest.fixture
def ros_domain():
    """The test's own ROS_DOMAIN_ID (see domain_lock), held for the whole test."""
    with domain_lock() as domain:
        yield domain


@pytest.fixture
def context(ros_domain):
    """An rclpy context on the test's own domain, for nodes made in the test's process."""
    import rclpy
    from rclpy.context import Context

    ctx = Context()
    rclpy.init(context=ctx, domain_id=ros_domain)
    yield ctx
    rclpy.shutdown(context=ctx)


def ros_env(domain: int, **extra) -> dict:
    """The environment of a node a test starts: its domain, discovery on localhost only."""
    return dict(os.environ, ROS_DOMAIN_ID=str(domain), ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST', **extra)


def node_ready_line(name: str) -> str:
    """What a node process prints on stderr once SIGINT/SIGTERM stop it cleanly (spinning.run_nodes)."""
    return f'{name}: ready'


class Proc(subprocess.Popen):
    """A child whose stdout and stderr are read line by line by two threads as they come, so a test waits for a
    line it prints (wait_for_line) instead of a fixed time, and the pipes never fill up. ``communicate()`` waits for
    the exit and returns everything it printed, as Popen's does."""

    def __init__(self, args, **kwargs):
        super().__init__(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kwargs)
        self._lines: dict[str, list[str]] = {'stdout': [], 'stderr': []}
        self._eof: set[str] = set()
        self._cond = threading.Condition()
        self._pumps = [threading.Thread(target=self._pump, args=(name, getattr(self, name)), daemon=True)
                       for name in self._lines]
        for t in self._pumps:
            t.start()

    def _pump(self, name: str, stream) -> None:
        for line in stream:
            with self._cond:
                self._lines[name].append(line)
                self._cond.notify_all()
        with self._cond:
            self._eof.add(name)
            self._cond.notify_all()

    def text(self, stream: str = 'stderr') -> str:
        with self._cond:
            return ''.join(self._lines[stream])

    def wait_for_line(self, pattern: str, stream: str = 'stderr', timeout: float = 60.0) -> str:
        """The first line containing ``pattern``; AssertionError (with the output) if the stream ends or the time
        runs out first."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while True:
                for line in self._lines[stream]:
                    if pattern in line:
                        return line
                left = deadline - time.monotonic()
                if stream in self._eof or left <= 0:
                    why = f'exit code {self.poll()}' if stream in self._eof else f'not within {timeout:g} s'
                    raise AssertionError(f'no line with {pattern!r} on {stream} ({why}):\n'
                                         + ''.join(self._lines['stderr'][-40:]))
                self._cond.wait(left)

    def wait_until(self, pred, what: str, timeout: float = 60.0, every: float = 0.02):
        """Poll ``pred()`` (a file size, ...) until it is true; AssertionError if the process exits or the time runs
        out first. Between polls it waits on the process itself, so an early exit is seen at once."""
        deadline = time.monotonic() + timeout
        while not (value := pred()):
            if self.poll() is not None:
                raise AssertionError(f'exited with code {self.returncode} before {what}:\n{self.text()[-4000:]}')
            if time.monotonic() > deadline:
                raise AssertionError(f'no {what} within {timeout:g} s:\n{self.text()[-4000:]}')
            try:
                self.wait(timeout=every)
            except subprocess.TimeoutExpired:
                pass
        return value

    def communicate(self, input=None, timeout=None):
        self.wait(timeout)                       # TimeoutExpired, as Popen.communicate
        for t in self._pumps:
            t.join(timeout=10.0)
        return self.text('stdout'), self.text('stderr')


def _probe_trusted() -> str:
    """The probe stands in for a node's real peers: trusted on every topic (intrusion detection stays on)."""
    from vslam_control.contract.topics import FORWARD_COMMAND_TOPICS, TOPICS
    return '[' + ', '.join(f"'{t.name}=/probe'" for t in TOPICS + FORWARD_COMMAND_TOPICS) + ']'


PROBE_TRUSTED = _probe_trusted()


@pytest.fixture
def probe(ros_domain):
    """A node in the test process that plays the rest of the pipeline around one node under test.

    Its publishers and subscriptions use the topics' own QoS (transient-local on the step topics: a message published
    before the node under test has matched still reaches it, unless that node reads the topic latest-only). Note
    that the probe hears itself: a publisher's get_subscription_count() includes the probe's own subscription.
    """
    import rclpy
    from rclpy.context import Context
    from rclpy.duration import Duration
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node

    from vslam_control.contract import messages as m
    from vslam_control.contract.topics import FORWARD_COMMAND_TOPICS, TOPICS
    from vslam_control.ros.qos import topic_qos

    domain = ros_domain
    ctx = Context()
    rclpy.init(context=ctx, domain_id=domain)
    node = Node('probe', context=ctx)
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    received: dict[str, list] = {t.name: [] for t in TOPICS + FORWARD_COMMAND_TOPICS}
    pubs = {}
    from vslam_control.recording.health import INPUTS_WHAT

    def keep(topic):
        """The received messages of ``topic``; on a status topic without the nodes' input reports (InputWatch),
        which the tests of a node's statuses do not expect (test_arm_clock_nodes checks those)."""
        if not topic.endswith('/status'):
            return received[topic].append

        def append(msg):
            if not all(st.name.endswith(' ' + INPUTS_WHAT) for st in msg.status):
                received[topic].append(msg)
        return append

    for t in TOPICS + FORWARD_COMMAND_TOPICS:          # both command interfaces' topics
        cls = m.msg_class(t.msgtype.rsplit('/', 1)[-1])
        node.create_subscription(cls, t.name, keep(t.name), topic_qos(t.name))
        pubs[t.name] = node.create_publisher(cls, t.name, topic_qos(t.name))

    class Probe:
        def __init__(self):
            self.m, self.received, self.pubs, self.domain, self.node = m, received, pubs, domain, node
            self.proc = None

        def start(self, module, *extra, ready=True):
            """Start ``vslam_control.ros.<module>``; with ``ready``, return once it handles SIGINT/SIGTERM."""
            self.proc = Proc([sys.executable, '-m', f'vslam_control.ros.{module}', '--ros-args', '--params-file',
                              PARAMS, '-p', 'use_sim_time:=false', '-p', f'trusted_publishers:={PROBE_TRUSTED}',
                              *extra], env=ros_env(domain))
            if ready:
                self.proc.wait_for_line(node_ready_line(module))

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

        def wait_until(self, pred, what, timeout=30.0):
            """Spin until ``pred()`` (the graph matched, ...) holds."""
            t0 = time.monotonic()
            while not pred():
                assert self.proc is None or self.proc.poll() is None, self.proc.communicate()[1]
                assert time.monotonic() - t0 < timeout, f'no {what} within {timeout} s'
                ex.spin_once(timeout_sec=0.05)

        def wait_matched(self, *topics, timeout=30.0):
            """Until the node under test subscribes to each of ``topics`` (the probe's own subscription is one)."""
            self.wait_until(lambda: all(pubs[t].get_subscription_count() >= 2 for t in topics),
                            f'subscriber of {", ".join(topics)}', timeout)

        def publish_acked(self, topic, msg, timeout=10.0):
            """Publish and wait until every matched subscription has the message (RELIABLE acknowledgement)."""
            pubs[topic].publish(msg)
            assert pubs[topic].wait_for_all_acked(Duration(seconds=timeout)), f'{topic} not acknowledged'

        def publish_until(self, topic, msg, answer_topic, pred, every=0.2, timeout=30.0):
            """Publish ``msg`` again every ``every`` s until an answer matching ``pred`` comes (for a topic the node
            reads latest-only, where a message sent before both sides matched is lost); returns the answer."""
            t0 = time.monotonic()
            while time.monotonic() - t0 < timeout:
                pubs[topic].publish(msg)
                t_sent = time.monotonic()
                while time.monotonic() - t_sent < every:
                    ex.spin_once(timeout_sec=0.02)
                    for ans in received[answer_topic]:
                        if pred(ans):
                            return ans
                assert self.proc.poll() is None, self.proc.communicate()[1]
            raise AssertionError(f'no answer on {answer_topic} within {timeout} s')

    pr = Probe()
    yield pr
    if pr.proc is not None and pr.proc.poll() is None:
        pr.proc.send_signal(signal.SIGINT)
        _, err = pr.proc.communicate(timeout=20)
        assert pr.proc.returncode == 0, err
    ex.shutdown()
    node.destroy_node()
    rclpy.shutdown(context=ctx)


@pytest.fixture
def landmark_node(probe):
    """landmark_node in this process, on the probe's context (so on its domain), spun in a thread."""
    from rclpy.executors import SingleThreadedExecutor

    from vslam_control.ros.landmark_node import LandmarkNode

    ctx = probe.node.context
    node = LandmarkNode(context=ctx, cli_args=['--ros-args', '--params-file', PARAMS, '-p', 'use_sim_time:=false',
                                               '-p', f'trusted_publishers:={PROBE_TRUSTED}'])
    node.start()
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    thread = threading.Thread(target=ex.spin, daemon=True)
    thread.start()
    yield node
    ex.shutdown()
    thread.join(timeout=10)
    node.destroy_node()
