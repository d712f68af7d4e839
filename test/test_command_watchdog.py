"""The command watchdog (issue 25, item 4): a forward_command arm whose controller stops commanding is held with the
safe torque after a command timeout, by a second writer of the command topic that intrusion detection accepts.

- The timeout state machine (method/command_watchdog.py), on given times: not armed before the first command,
  quiet while commands come, the hold for every joint state after the timeout (the controller's safe torque of that
  state), quiet again when they resume; counts and status.
- The topic table declares the watchdog (reader of /joint_states and the command topic, second writer of the
  command topic and /diagnostics) only where it runs (forward_command, realtime); vslam_run's watch and the
  simulator's source check accept it there and still flag an undeclared second publisher.
- Its health rule: ERROR while holding, a latched WARN once it has held.
- Node level (separate processes, a probe plays the controller): after the probe's commands stop, the watchdog's
  hold arrays (the safe hold of joint states it received) reach the simulator and are applied (no intrusion; the
  simulator's own safe hold may engage for a moment while its graph lags the watchdog's first array); when
  the probe commands again the watchdog goes quiet and its commands are applied; an outside node publishing on the
  command topic is still an intrusion.
"""

import math
import signal
import sys
import time
from types import SimpleNamespace

import numpy as np
import pytest
from conftest import PARAMS, PROBE_TRUSTED, Proc, node_ready_line, ros_env

from vslam_control.contract.topics import WATCHDOG, allowed_publishers, topics_for
from vslam_control.errors import ConfigError
from vslam_control.method.command_watchdog import HOLDING, WAITING, WATCHING, CommandWatchdog
from vslam_control.method.controller import safe_hold_torque
from vslam_control.recording.health import ERROR, OK, RULES, WARN, condition_level
from vslam_control.ros.intrusion import PublisherWatch, SourceGuard, fqn
from vslam_control.scenario.components import build_robot, command_order, command_watchdog_on, pipeline_topics
from vslam_control.scenario.schema import load_scenario

ARRAY = '/effort_controller/commands'
FORWARD = ['/**.command_interface=forward_command']
WATCHED = [*FORWARD, '/**.command_watchdog=true']


@pytest.fixture(scope='module')
def robot():
    return build_robot(load_scenario('paper.yaml'))


Q = np.array([0.1, -0.9, 1.2, 0.05, -0.3, 0.2])
DQ = np.array([0.2, -0.1, 0.3, 0.0, 0.4, -0.2])


# --------------------------------------------------------------------------- the state machine
def test_not_armed_before_the_first_command(robot):
    wd = CommandWatchdog(robot, 0.1, 5.0)
    for t in (0.0, 1.0, 100.0):
        assert wd.joint_state(t, Q, DQ) is None
    assert wd.state == WAITING and wd.counts.fires == 0


def test_quiet_while_commands_come_then_the_hold_after_the_timeout(robot):
    wd = CommandWatchdog(robot, 0.125, 5.0)              # (times in binary fractions: exact arithmetic)
    for i in range(50):                                  # commands every 1/64 s: never a hold
        wd.command(i / 64)
        assert wd.joint_state(i / 64 + 1 / 128, Q, DQ) is None
    last = 49 / 64
    assert wd.state == WATCHING
    assert wd.joint_state(last + 0.125, Q, DQ) is None   # exactly the timeout: not yet
    tau = wd.joint_state(last + 0.1251, Q, DQ)
    assert tau is not None and wd.state == HOLDING
    assert np.array_equal(tau, safe_hold_torque(robot, Q, DQ, 5.0))
    # every later state is answered with the hold of that state
    q2, dq2 = Q + 0.1, np.zeros(6)
    assert np.array_equal(wd.joint_state(last + 0.2, q2, dq2), safe_hold_torque(robot, q2, dq2, 5.0))
    c = wd.counts
    assert (c.fires, c.hold_commands, c.resumes) == (1, 2, 0)
    assert math.isclose(c.last_fire_silence_s, 0.1251)
    # commands resume: quiet again, and a second silence fires a second time
    assert wd.command(last + 0.3) is True
    assert wd.state == WATCHING and wd.joint_state(last + 0.31, Q, DQ) is None
    assert wd.joint_state(last + 0.425, Q, DQ) is None
    assert wd.joint_state(last + 0.45, Q, DQ) is not None
    assert (c.fires, c.hold_commands, c.resumes) == (2, 3, 1)
    assert math.isclose(c.longest_silence_s, 0.3)
    st = wd.status(last + 0.45)
    assert st['state'] == HOLDING and st['fires'] == 2 and math.isclose(st['silence_s'], 0.15)


def test_the_timeout_must_be_positive(robot):
    with pytest.raises(ValueError):
        CommandWatchdog(robot, 0.0, 5.0)


# --------------------------------------------------------------------------- the table and the scenario
def test_the_table_declares_the_watchdog_only_where_it_runs():
    plain = {t.name: t for t in topics_for('ideal', 'forward_command')}
    watched = {t.name: t for t in topics_for('ideal', 'forward_command', command_watchdog=True)}
    assert WATCHDOG not in allowed_publishers(plain[ARRAY], 'ideal')
    assert allowed_publishers(watched[ARRAY], 'ideal') == {'controller_node', WATCHDOG}
    assert WATCHDOG in watched[ARRAY].subscribers and WATCHDOG in watched['/joint_states'].subscribers
    assert WATCHDOG in allowed_publishers(watched['/diagnostics'], 'ideal')
    assert allowed_publishers(watched['/joint_states'], 'ideal') == {'simulator_node'}
    with pytest.raises(ValueError):
        topics_for('ideal', 'joint_state', command_watchdog=True)
    scn = load_scenario('paper.yaml', WATCHED)
    assert command_watchdog_on(scn, 'realtime') and not command_watchdog_on(scn, 'lockstep')
    assert WATCHDOG in {t.name: t for t in pipeline_topics(scn, 'realtime')}[ARRAY].subscribers
    assert WATCHDOG not in {t.name: t for t in pipeline_topics(scn, 'lockstep')}[ARRAY].subscribers
    with pytest.raises(ConfigError, match='command_watchdog'):
        load_scenario('paper.yaml', ['/**.command_watchdog=true'])          # joint_state: refused


def _graph(*names):
    info = [SimpleNamespace(node_name=n, node_namespace='/', endpoint_gid=bytes([i + 1]) * 16)
            for i, n in enumerate(names)]
    return SimpleNamespace(get_publishers_info_by_topic=lambda topic: info)


def _monitor_allowed(overrides, mode='realtime'):
    """What vslam_run's IntrusionMonitor allows per topic (its construction, on a fake graph)."""
    from vslam_control.cli.intrusion_monitor import IntrusionMonitor

    mon = IntrusionMonitor(_graph(), load_scenario('paper.yaml', overrides), 'ideal', lambda: 0.0, mode)
    return mon.watch.allowed


@pytest.mark.parametrize('who,flagged', [(('controller_node', WATCHDOG), False),
                                         (('controller_node', 'rogue'), True),
                                         (('controller_node', WATCHDOG, 'rogue'), True)])
def test_vslam_runs_watch_accepts_the_declared_watchdog_and_flags_anyone_else(who, flagged):
    allowed = _monitor_allowed(WATCHED)
    found = []
    watch = PublisherWatch(_graph(*who), allowed, 5.0, found.append)
    watch.check([ARRAY, '/diagnostics'] if 'rogue' not in who else [ARRAY])
    assert bool(found) == flagged, found
    if flagged:
        assert found[0].publisher == '/rogue' and found[0].kind == 'unexpected_publisher'


def test_an_undeclared_watchdog_is_an_intrusion():
    """Without /**.command_watchdog (or in lockstep, where it does not run) the same node is an outsider."""
    for overrides, mode in ((FORWARD, 'realtime'), (WATCHED, 'lockstep')):
        found = []
        PublisherWatch(_graph('controller_node', WATCHDOG), _monitor_allowed(overrides, mode), 5.0,
                       found.append).check([ARRAY])
        assert [f.publisher for f in found] == [fqn('/', WATCHDOG)], (overrides, mode)


@pytest.mark.parametrize('realtime', [True, False])
def test_the_simulators_source_check_uses_the_commands_of_the_two_declared_writers(realtime):
    """The simulator's per-message check on the unstamped array (SourceGuard, built from the table as
    pipeline_parameters does): two publishers, the controller and the declared watchdog, are not ambiguous."""
    t = {x.name: x for x in topics_for('ideal', 'forward_command', command_watchdog=True)}[ARRAY]
    allowed = {ARRAY: frozenset(fqn('/', n) for n in allowed_publishers(t, 'ideal'))}
    for who, ok in ((('controller_node', WATCHDOG), True), (('controller_node', 'rogue'), False),
                    (('controller_node', 'controller_node'), False)):
        found = []
        guard = SourceGuard(_graph(*who), allowed, 5.0, found.append, realtime=realtime)
        guard.watch(ARRAY, SimpleNamespace(get_publisher_count=lambda: 2, topic_name=ARRAY))
        guard.unstamped.add(ARRAY)
        assert guard.source_ok(ARRAY) is ok, who
        assert bool(found) == ('rogue' in who), who


# --------------------------------------------------------------------------- health
def test_health_is_an_error_while_holding_and_a_latched_warning_after():
    rule = RULES[WATCHDOG]
    base = {'command_timeout_s': 0.1, 'silence_s': 0.0, 'longest_silence_s': 0.01, 'intrusions': 0}
    assert condition_level(rule, {**base, 'state': 'watching', 'fires': 0}) == OK
    assert condition_level(rule, {**base, 'state': 'holding', 'fires': 1, 'silence_s': 0.3}) == ERROR
    assert condition_level(rule, {**base, 'state': 'watching', 'fires': 1}) == WARN


# --------------------------------------------------------------------------- node level
def _wait_for_an_applied_hold(probe, procs, robot, names, skip, n_arrays, timeout=60.0):
    """Spin until a joint state i shows that the simulator applied one of the watchdog's hold arrays: its effort is
    an array heard on the command topic (after the first ``n_arrays``, not ``skip``) that is the safe-hold torque
    of an earlier joint state j the probe received. The state just before i (one period earlier) must have been
    received too and its own safe hold must differ from that effort: the simulator's own safe hold (while its
    command topic is briefly ambiguous) is the safe hold of exactly that state, and the watchdog's array for it
    would look the same. Returns the hold (model order).

    Every message is looked at once, as it comes: a check of everything received so far per message (wait_for)
    made the probe fall behind the 1 kHz joint states and arrays until its subscriptions' histories overflowed and
    the joint states a hold was computed from were often lost. The probe need not receive every message (on a
    loaded machine it still may not): it waits for one such i."""
    m = probe.m
    scn = load_scenario('paper.yaml', WATCHED)
    order = command_order(scn, robot)               # model index of each value of the array
    dt_ns = round(scn.control_dt * 1e9)
    js_in, arr_in = probe.received['/joint_states'], probe.received[ARRAY]
    n_js = 0
    holds = np.empty((1024, len(names)))            # the safe hold of each joint state received, in order
    index_of: dict[int, int] = {}                   # stamp → its row
    effort_of: dict[int, np.ndarray] = {}            # stamp → its effort
    sent: dict[bytes, np.ndarray] = {}               # the watchdog's arrays (model order)
    waiting: dict[bytes, list[int]] = {}             # effort → joint states not yet matched with an array

    def close(x, y):
        return np.allclose(x, y, rtol=0, atol=1e-9)

    def applied_hold(i):
        tau, prev = effort_of[i], index_of.get(i - dt_ns)
        if prev is None or close(holds[prev], tau):     # maybe the simulator's own hold
            return None
        k = index_of[i]                             # the states received before i
        return tau if k and (np.abs(holds[:k] - tau).max(axis=1) <= 1e-9).any() else None

    t0 = time.monotonic()
    while True:
        for x in arr_in[max(n_arrays, 0):]:
            data = np.asarray(x.data, dtype=float)
            tau = np.empty_like(data)
            tau[order] = data
            if not np.array_equal(data, skip):
                key = tau.tobytes()
                sent[key] = tau
                for i in waiting.pop(key, ()):
                    if (found := applied_hold(i)) is not None:
                        return found
        n_arrays = len(arr_in)
        for js in js_in[n_js:]:
            i = _stamp_ns(js)
            if len(index_of) == len(holds):
                holds = np.concatenate([holds, np.empty_like(holds)])
            index_of[i] = len(index_of)
            holds[index_of[i]] = safe_hold_torque(robot, m.joint_vector(js, 'position', names),
                                                  m.joint_vector(js, 'velocity', names), 5.0)
            effort_of[i] = tau = m.joint_vector(js, 'effort', names)
            if tau.tobytes() in sent:
                if (found := applied_hold(i)) is not None:
                    return found
            else:
                waiting.setdefault(tau.tobytes(), []).append(i)
        n_js = len(js_in)
        for p in (probe.proc, *procs):
            assert p.poll() is None, p.communicate()[1][-4000:]
        assert time.monotonic() - t0 < timeout, (
            f'no applied hold within {timeout} s: {len(sent)} hold arrays, {len(index_of)} joint states received\n'
            + ''.join(p.text()[-2000:] for p in procs))
        probe.spin()


def _stamp_ns(msg):
    return msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec


def _levels(msg, name_prefix):
    out = []
    for st in msg.status:
        if st.name.startswith(name_prefix):
            level = st.level[0] if isinstance(st.level, bytes) else int(st.level)
            out.append((level, {kv.key: kv.value for kv in st.values}, st.message))
    return out


@pytest.mark.alone
def test_the_watchdogs_hold_reaches_the_simulator_after_the_controller_stops(probe, robot):
    """Realtime simulator_node and command_watchdog_node as processes; the probe plays the controller (trusted) and
    stops commanding: the watchdog's arrays (the safe hold of a joint state) are applied by the simulator, which
    reports no intrusion; the probe's next command silences the watchdog; an
    outside node on the command topic is an intrusion."""
    m = probe.m
    common = ['-p', 'command_interface:=forward_command', '-p', 'command_watchdog:=true']
    probe.start('simulator_node', *common, '-p', 'simulator_node:duration_s:=1000.0',
                '-p', 'simulator_node:mode:=realtime')
    watchdog = Proc([sys.executable, '-m', 'vslam_control.ros.command_watchdog_node', '--ros-args', '--params-file',
                     PARAMS, '-p', 'use_sim_time:=false', '-p', f'trusted_publishers:={PROBE_TRUSTED}', *common,
                     '-p', 'command_watchdog_node:mode:=realtime',
                     '-p', 'command_watchdog_node:command_timeout_s:=0.2'], env=ros_env(probe.domain))
    try:
        watchdog.wait_for_line(node_ready_line(WATCHDOG))
        # the simulator waits for the watchdog's subscriptions (the table has it) before it steps
        probe.wait_until(lambda: probe.received['/joint_states'], 'the first joint state', timeout=120)
        names = list(robot.joint_names)

        def applied(tau):
            return lambda js: np.array_equal(m.joint_vector(js, 'effort', names), tau)

        a = np.array([900.0, -700.0, 500.0, -30.0, 20.0, -10.0])    # not a hold: far from gravity compensation
        probe.publish_until(ARRAY, m.make_float64_array(a), '/joint_states', applied(a))
        # ... and until the watchdog is armed by it (it says 'watching'): a command sent before its subscription
        # (latest-only, volatile) matched, or while its graph still lags the topic's writers, is not taken, and
        # without a first command it never holds
        probe.publish_until(ARRAY, m.make_float64_array(a), '/diagnostics', lambda d: any(
            v.get('state') == 'watching' for _, v, _ in _levels(d, WATCHDOG)), every=0.05)
        # The probe is silent now: the watchdog answers the joint states with its hold arrays (the probe hears them)
        # and the simulator applies them.
        hold = _wait_for_an_applied_hold(probe, [watchdog], robot, names, a, len(probe.received[ARRAY]))
        assert not np.array_equal(hold, a)
        # (what has been checked is forgotten: the probe's waits below look through everything received, per message)
        probe.received['/joint_states'].clear()
        probe.received[ARRAY].clear()
        # the watchdog says it holds (ERROR on /diagnostics); the simulator saw no intrusion
        probe.wait_for('/diagnostics', lambda d: any(lv == 2 and v.get('state') == 'holding'
                                                     for lv, v, _ in _levels(d, WATCHDOG)))

        def sim_status():
            st = probe.received['/simulator/status'][-1]
            return m.status_values(st, 'vslam_simulator')
        probe.wait_until(lambda: probe.received['/simulator/status'], 'a simulator status')
        # (the watchdog's first array can make the topic briefly ambiguous to the simulator, whose graph lags the
        # match: it then holds with its own safe torque for a moment, which is safe and no intrusion)
        assert sim_status()['intrusions'] == '0'
        # the controller commands again, every 20 ms (well inside the timeout): its torque is applied and the
        # watchdog goes quiet (a latched WARN: it has held once)
        b = -a
        probe.publish_until(ARRAY, m.make_float64_array(b), '/joint_states', applied(b), every=0.02)
        quiet = probe.publish_until(ARRAY, m.make_float64_array(b), '/diagnostics', lambda d: any(
            lv == 1 and v.get('state') == 'watching' and int(v.get('resumes', 0)) >= 1
            for lv, v, _ in _levels(d, WATCHDOG)), every=0.02)
        n1 = len(probe.received['/joint_states'])
        probe.publish_until(ARRAY, m.make_float64_array(b), '/joint_states',
                            lambda js: len(probe.received['/joint_states']) > n1 + 100, every=0.02)
        later = probe.received['/joint_states'][n1:]
        # (were the watchdog still sending its hold for every state, almost none would carry b)
        assert sum(applied(b)(js) for js in later) >= 0.8 * len(later), _levels(quiet, WATCHDOG)
        assert sim_status()['intrusions'] == '0'
        # an undeclared second writer is still an intrusion
        _rogue_publisher(probe).publish(m.make_float64_array(np.zeros(6)))
        probe.wait_for('/diagnostics', lambda d: any(
            st.name == 'simulator_node' and any(kv.key == 'publisher' and kv.value == '/rogue' for kv in st.values)
            for st in d.status))
    finally:
        if watchdog.poll() is None:
            watchdog.send_signal(signal.SIGINT)
        watchdog.communicate(timeout=30)


def _rogue_publisher(probe):
    from rclpy.node import Node

    from vslam_control.ros.qos import topic_qos

    node = Node('rogue', context=probe.node.context)
    probe._rogue = node                              # kept alive for the rest of the test
    return node.create_publisher(probe.m.msg_class('Float64MultiArray'), ARRAY, topic_qos(ARRAY))
