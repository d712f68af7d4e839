"""The pipeline nodes are managed (lifecycle) nodes (issue 15, part 5; pipeline_node.PipelineNode).

configure validates the parameters and builds the model and publishers, activate makes the subscriptions,
deactivate stops the inputs (the controller instead answers with its safe torque), cleanup and shutdown release
everything. In-process for what a node holds at each state; through the lifecycle services, as vslam_run drives
them, for behaviour; and vslam_run naming a node whose configure fails.
"""

import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
PARAMS = str(ROOT / 'config' / 'paper.yaml')
Q0 = [0.0, -0.9, 1.2, 0.0, -0.3, 0.0]
NAMES = ['slew', 'lift', 'tilt', 'wrist_yaw', 'wrist_pitch', 'wrist_roll']
NODES = ('simulator_node', 'landmark_node', 'observer_node', 'controller_node')


def _node_class(name):
    import importlib

    module = importlib.import_module(f'vslam_control.ros.{name}')
    return next(v for v in vars(module).values() if getattr(v, 'NODE_NAME', None) == name)


def _pipeline_topics(node, kind):
    """The pipeline topics ``node`` publishes (kind 'pub') or subscribes to ('sub') right now."""
    from vslam_control.contract.topics import BY_NAME

    entities = node.publishers if kind == 'pub' else node.subscriptions
    return {e.topic_name for e in entities if e.topic_name in BY_NAME}


def _state(node):
    return node._state_machine.current_state[1]


def _make(name, ctx, *params):
    return _node_class(name)(context=ctx, cli_args=['--ros-args', '--params-file', PARAMS, '-p', 'autostart:=false',
                                                    '-p', 'use_sim_time:=false', *params])


@pytest.mark.parametrize('name', NODES)
def test_each_transition_makes_or_releases_what_it_should(name, context):
    from rclpy.lifecycle import TransitionCallbackReturn as R

    from vslam_control.contract.topics import TOPICS

    node = _make(name, context)
    try:
        inputs = {t.name for t in TOPICS if name in t.subscribers}
        outputs = {t.name for t in TOPICS if t.publisher == name}
        assert _state(node) == 'unconfigured'
        assert not _pipeline_topics(node, 'pub') and not _pipeline_topics(node, 'sub')
        assert node.trigger_configure() == R.SUCCESS and _state(node) == 'inactive'
        assert outputs <= _pipeline_topics(node, 'pub'), outputs - _pipeline_topics(node, 'pub')
        assert not _pipeline_topics(node, 'sub')                   # inputs are taken only once active
        assert node.trigger_activate() == R.SUCCESS and _state(node) == 'active'
        assert _pipeline_topics(node, 'sub') == inputs
        assert node.trigger_deactivate() == R.SUCCESS and _state(node) == 'inactive'
        # the controller keeps its inputs to answer with the safe torque; every other node stops taking them
        assert _pipeline_topics(node, 'sub') == (inputs if name == 'controller_node' else set())
        assert node.trigger_activate() == R.SUCCESS
        assert _pipeline_topics(node, 'sub') == inputs               # once each, also after a deactivate
        assert node.trigger_deactivate() == R.SUCCESS
        assert node.trigger_cleanup() == R.SUCCESS and _state(node) == 'unconfigured'
        assert not _pipeline_topics(node, 'pub') and not _pipeline_topics(node, 'sub')
        assert not list(node.timers)
        # configured again from its parameters, as after the first time
        assert node.trigger_configure() == R.SUCCESS and outputs <= _pipeline_topics(node, 'pub')
        assert node.trigger_shutdown() == R.SUCCESS and _state(node) == 'finalized'
        assert not _pipeline_topics(node, 'pub') and not list(node.timers)
    finally:
        node.destroy_node()


def test_a_failed_configure_keeps_the_reason_and_can_be_retried(context):
    from rclpy.lifecycle import TransitionCallbackReturn as R
    from rclpy.parameter import Parameter

    node = _make('controller_node', context, '-p', 'controller_node:kd:=[-5.0]')
    try:
        assert node.trigger_configure() == R.FAILURE
        assert _state(node) == 'unconfigured'
        assert 'controller_node.kd' in node.configure_error, node.configure_error
        assert not _pipeline_topics(node, 'pub') and not list(node.timers)          # nothing half-built is left
        assert node.set_parameters([Parameter('kd', value=[20.0] * 6)])[0].successful
        assert node.trigger_configure() == R.SUCCESS and _state(node) == 'inactive'
        assert node.configure_error == ''
    finally:
        node.destroy_node()


def _change_state(probe, node, transition_id):
    from lifecycle_msgs.srv import ChangeState

    client = probe.node.create_client(ChangeState, f'/{node}/change_state')
    probe.wait_until(client.service_is_ready, f'{node}/change_state')
    req = ChangeState.Request()
    req.transition.id = transition_id
    fut = client.call_async(req)
    probe.wait_until(fut.done, f'an answer to transition {transition_id}')
    return fut.result().success


def _get_state(probe, node):
    from lifecycle_msgs.srv import GetState

    client = probe.node.create_client(GetState, f'/{node}/get_state')
    probe.wait_until(client.service_is_ready, f'{node}/get_state')
    fut = client.call_async(GetState.Request())
    probe.wait_until(fut.done, 'an answer to get_state')
    return fut.result().current_state.label


def _stamp(msg):
    return msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec


def test_a_deactivated_controller_answers_with_the_safe_torque_through_the_services(probe):
    from lifecycle_msgs.msg import Transition

    from vslam_control.contract.topics import CONTROLLER_STATUS
    from vslam_control.method.controller import safe_hold_torque
    from vslam_control.scenario.components import build_controller, build_robot
    from vslam_control.scenario.schema import load_scenario

    probe.start('controller_node', '-p', 'autostart:=false', ready=False)
    assert _get_state(probe, 'controller_node') == 'unconfigured'
    assert _change_state(probe, 'controller_node', Transition.TRANSITION_CONFIGURE)
    assert _get_state(probe, 'controller_node') == 'inactive'
    assert _change_state(probe, 'controller_node', Transition.TRANSITION_ACTIVATE)
    scn = load_scenario('paper.yaml')
    robot = build_robot(scn)
    R, p = robot.camera_pose(np.array(Q0))
    m = probe.m
    dq = [0.01, -0.02, 0.03, 0.0, 0.01, 0.0]

    def answer(k):
        ns = k * 1_000_000
        probe.pubs['/vslam/status'].publish(m.make_status(ns, 'vslam_observer', {'potential': 1e-9,
                                                                                'measurements': 24}))
        probe.pubs['/vslam/pose'].publish(m.make_pose_stamped(ns, 'base_link', R, p))
        probe.pubs['/joint_states'].publish(m.make_joint_state(ns, NAMES, Q0, dq, [0.0] * 6))
        cmd = probe.wait_for('/effort_command', lambda x: _stamp(x) == ns)
        return m.joint_vector(cmd, 'effort', NAMES)

    # the controller's safe mode: gravity compensation and damping, plus its friction compensation
    friction = build_controller(scn, robot, np.array(Q0)).friction.torque(np.array(dq))
    safe = safe_hold_torque(robot, np.array(Q0), np.array(dq),
                            float(scn.value('controller_node', 'hold_bandwidth'))) + friction
    law = answer(0)
    assert np.all(np.isfinite(law)) and not np.allclose(law, safe, rtol=0, atol=1e-6)
    assert _change_state(probe, 'controller_node', Transition.TRANSITION_DEACTIVATE)
    assert _get_state(probe, 'controller_node') == 'inactive'
    held = answer(1)
    assert np.allclose(held, safe, rtol=0, atol=1e-9), held - safe
    status = probe.wait_for('/controller/status', lambda x: _stamp(x) == 1_000_000)
    vals = m.status_values(status, CONTROLLER_STATUS)
    assert vals['deactivated'] == 'true' and vals['safe_mode'] == 'true', vals
    # and its health on /diagnostics turns ERROR at once, saying why
    diag = probe.wait_for('/diagnostics', lambda x: _stamp(x) == 1_000_000 and x.status[0].name.startswith(
        'controller_node') and 'deactivated' in x.status[0].message)
    assert diag.status[0].level in (2, b'\x02'), diag.status[0]
    assert _change_state(probe, 'controller_node', Transition.TRANSITION_ACTIVATE)
    again = answer(2)
    assert not np.allclose(again, safe, rtol=0, atol=1e-6)                  # the law commands again
    # an impossible transition is refused, not crashed on
    assert not _change_state(probe, 'controller_node', Transition.TRANSITION_CONFIGURE)
    assert probe.proc.poll() is None


def test_vslam_run_names_the_node_whose_configure_fails_and_leaves_no_bag(tmp_path):
    bag = tmp_path / 'bag'
    t0 = time.monotonic()
    run = subprocess.run([sys.executable, '-m', 'vslam_control.cli.run', '--no-isolate', '--duration', '1', '--bag',
                          str(bag), '--no-metrics', '--node-set', 'controller_node.kd=[-5.0]'],
                         capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert run.returncode == 2, run.stderr[-3000:]
    errors = [x for x in run.stderr.splitlines() if x.startswith('vslam_run: error:')]
    assert len(errors) == 1, run.stderr[-3000:]
    assert errors[0].startswith('vslam_run: error: controller_node: failed to configure: controller_node.kd'), \
        errors[0]
    assert 'Traceback' not in run.stderr
    assert not bag.exists()
    assert time.monotonic() - t0 < 240                   # reported when it happens, not after a stall timeout


class _Future:
    def __init__(self, result=None):
        self._result, self._done = result, result is not None

    def done(self):
        return self._done

    def result(self):
        return self._result


class _Client:
    """A service client whose calls are answered (or lost) as the test says."""

    def __init__(self, answers):
        self.answers, self.calls = list(answers), []

    def service_is_ready(self):
        return True

    def call_async(self, request):
        self.calls.append(request)
        return _Future(self.answers.pop(0))


class _Node:
    def __init__(self, clients):
        self.clients = clients

    def create_client(self, srv, name):
        return self.clients[name]

    def destroy_client(self, client):
        pass


def _bring_up(change_answers, state_answers, monkeypatch):
    from vslam_control.ros import lifecycle_manager as lm

    clock = [0.0]
    monkeypatch.setattr(lm.time, 'monotonic', lambda: clock[0])
    change, get = _Client(change_answers), _Client(state_answers)
    mgr = lm.LifecycleManager(_Node({'/n/change_state': change, '/n/get_state': get}))
    mgr.bring_up('n')
    failures = []
    for _ in range(20):
        failures += mgr.poll()
        clock[0] += 1.0                       # half the answer timeout per poll
    return mgr, failures, change, get


def test_the_lifecycle_manager_configures_then_activates_and_survives_a_lost_answer(monkeypatch):
    from lifecycle_msgs.msg import State
    from lifecycle_msgs.srv import ChangeState, GetState

    ok = ChangeState.Response(success=True)

    def state(label):
        return GetState.Response(current_state=State(label=label))

    mgr, failures, change, _ = _bring_up([ok, ok], [], monkeypatch)
    assert mgr.active == ['n'] and not failures
    assert [c.transition.id for c in change.calls] == [1, 3]           # configure, then activate
    # the configure's answer is lost, but the node is configured: get_state says so, activate follows
    mgr, failures, change, get = _bring_up([None, ok], [state('inactive')], monkeypatch)
    assert mgr.active == ['n'] and not failures and len(get.calls) == 1
    assert [c.transition.id for c in change.calls] == [1, 3]
    # the request itself was lost (still unconfigured): configure is sent again
    mgr, failures, change, get = _bring_up([None, ok, ok], [state('unconfigured')], monkeypatch)
    assert mgr.active == ['n'] and [c.transition.id for c in change.calls] == [1, 1, 3]
    # a refused configure is reported once, by node and transition
    mgr, failures, change, _ = _bring_up([ChangeState.Response(success=False)], [], monkeypatch)
    assert [(f.node, f.transition) for f in failures] == [('n', 'configure')] and not mgr.active


def test_a_deactivated_realtime_simulator_publishes_nothing_until_it_is_activated_again(context):
    """Spun in-process across deactivate: while inactive no message is published (the node's own publish calls
    and counts, and the joint states a subscriber receives), and after activate the arm continues from the step it
    stopped at. The graph check is answered by hand (no other pipeline node runs here)."""
    import rclpy
    from rclpy.clock import Clock, ClockType
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.lifecycle import TransitionCallbackReturn as R
    from sensor_msgs.msg import JointState

    from vslam_control.ros.qos import topic_qos

    node = _make('simulator_node', context, '-p', 'mode:=realtime', '-p', 'duration_s:=600.0')
    listener = rclpy.create_node('lifecycle_listener', context=context)
    executor = SingleThreadedExecutor(context=context)
    try:
        node.subscriber_count = lambda topic: 99          # every pipeline node and recorder "is there"
        node.count_publishers = lambda topic: 1
        got = []                                           # (stamp, phase it was received in)
        phase = ['active']
        listener.create_subscription(JointState, '/joint_states',
                                     lambda msg: got.append((_stamp(msg), phase[0])), topic_qos('/joint_states'))
        executor.add_node(node)
        executor.add_node(listener)
        assert node.trigger_configure() == R.SUCCESS, node.configure_error
        published_while_inactive = []
        for pub in node._counted:
            original = pub.publish

            def publish(msg, _original=original, _topic=pub._pub.topic_name):
                if _state(node) != 'active':
                    published_while_inactive.append(_topic)
                _original(msg)
            pub.publish = publish

        def spin_until(cond, what, limit_s=120.0):
            t_end = time.monotonic() + limit_s            # a bound for a failing run only, never a wait
            while not cond():
                assert time.monotonic() < t_end, f'no {what} in {limit_s} s'
                executor.spin_once(timeout_sec=0.1)

        assert node.trigger_activate() == R.SUCCESS
        spin_until(lambda: len(got) >= 50, '50 joint states')
        assert node.trigger_deactivate() == R.SUCCESS and _state(node) == 'inactive'
        phase[0] = 'inactive'
        step0, ns0, sent0 = node.sim.step_index, node.state_ns, dict(node.published)
        # While inactive, give a 1 ms timer of the node (the realtime tick period) 300 chances to fire: count the
        # firings of a timer of the same period in the same executor.
        ticks = []
        timer = listener.create_timer(node.clock_steps.dt, lambda: ticks.append(1),
                                      clock=Clock(clock_type=ClockType.STEADY_TIME))
        spin_until(lambda: len(ticks) >= 300, '300 ticks of the listener timer')
        listener.destroy_timer(timer)
        assert published_while_inactive == []
        assert node.published == sent0
        assert (node.sim.step_index, node.state_ns) == (step0, ns0)
        assert not [ns for ns, ph in got if ph == 'inactive' and ns > ns0]
        # activated again: it republishes the state it stopped at, then steps on from there
        phase[0] = 'again'
        assert node.trigger_activate() == R.SUCCESS
        spin_until(lambda: any(ns > ns0 for ns, _ in got), 'joint state after the activate')
        stamps = [ns for ns, _ in got]
        first_new = next(i for i, ns in enumerate(stamps) if ns > ns0)
        # DDS keeps one topic's order: everything published before this one has arrived; what came between the
        # deactivate and it is the state at ns0 (last before, first again after), never a step made while inactive
        assert stamps[first_new - 2:first_new] == [ns0, ns0], stamps[first_new - 5:first_new + 2]
        assert all(b > a for a, b in zip(stamps[:first_new - 1], stamps[1:first_new - 1])), 'out of order'
        assert stamps[first_new] - ns0 >= node.clock_steps.dt_ns and published_while_inactive == []
    finally:
        executor.shutdown()
        listener.destroy_node()
        node.destroy_node()
