"""One bad input at a time: the node drops it, counts it under exactly its ``topic:reason`` (the first of its checks
that fails), answers the valid ones, and no other counter moves (input_gate.InputGate; the counts are in each
node's status as dropped_messages and drops).

The checks, in order (issue 13): the frame, on topics with a fixed one (wrong_frame); the stamp (negative_stamp, and
off_grid when it is not a multiple of the control period); the source (untrusted_source: not exercised here, the
probe is the one, trusted publisher); the window of steps the node waits for (after it: future; before it and not in
the node's ledger of the last 1024 steps it accepted: stale); the content (malformed, implausible); the ledger (a
second message for a step already accepted: duplicate if it is identical, else conflicting_message, an intrusion).
An intrusion is latched (the lockstep simulator stops the run, the controller goes to safe mode), so it is the last
case of each test.

Each node process starts once; its cases run one after another as subtests. A case sends the bad message, then the
valid traffic that makes the node publish its next status (lockstep: every step up to the next camera step; the
observer, realtime: one twist and one frame, each answered), and compares that status's counts with the previous
one's. The messages of one topic arrive in order, so when the answer to the valid message after the bad one has come,
the bad one has been handled.

Windows: the lockstep simulator waits for exactly one step, landmark_node (lockstep) for the step after its last pose
(any step before its first one); the lockstep controller takes, on all three inputs, the step it computes and holds
up to HOLD_STEPS after it (any step before its first joint state, where it joins the run); the realtime observer
takes, per topic, any step after its last one up to a wall-clock bound. The controller's window moves when it has
all inputs of a step, and DDS keeps the order of one topic only: the inputs of a step are sent once it has answered
the step before (as in the pipeline, where that answer causes them), so that the step it is at when it reads a bad
message is known. landmark_node has no status topic: it runs in this process and its gate is read.
"""

import time
from pathlib import Path

import numpy as np
import pytest

from vslam_control.contract.topics import DATA

NAMES = ['slew', 'lift', 'tilt', 'wrist_yaw', 'wrist_pitch', 'wrist_roll']
Q0 = np.array([0.0, -0.9, 1.2, 0.0, -0.3, 0.0])
MS = 1_000_000                   # one control step (1 kHz) in ns
ZERO = np.zeros(6)
PARAMS = str(Path(__file__).resolve().parents[1] / 'config' / 'paper.yaml')
ANCHORS = np.array([[5.0, -1.0, 0.5], [5.5, 1.0, 0.7], [4.8, 0.3, 2.3], [6.0, -0.4, 1.8]])
AHEAD = 1000                     # steps: a stamp well ahead of a lockstep window
FAR = 10**7                      # steps (2.8 h): ahead of any wall-clock bound a realtime node can reach in this test
LEDGER = 1024                    # steps of a topic a node remembers (InputGate.LEDGER_STEPS)
CONFLICT = 'conflicting_message'


def _camera_pose():
    from vslam_control.scenario.components import build_robot
    from vslam_control.scenario.schema import load_scenario
    return build_robot(load_scenario('paper.yaml')).camera_pose(Q0)


R0, P0 = _camera_pose()


def _stamp(msg):
    return msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec


def _last_stamp(probe, topic):
    got = probe.received[topic]
    return _stamp(got[-1]) if got else None


def _values(m, msg, name):
    vals = m.status_values(msg, name)
    assert vals is not None
    plain = {k: v for k, v in vals.items() if v.startswith('np.') or v in ('True', 'False')}
    assert not plain, f'values not written as plain numbers / true / false: {plain}'
    return vals


def _drops(vals):
    """The status's drops as a dict, checked against its dropped_messages total."""
    from vslam_control.contract.messages import parse_drops

    out = parse_drops(vals['drops'])
    assert sum(out.values()) == int(vals['dropped_messages'])
    return out


def _moved(before, after):
    moved = {k: after.get(k, 0) - before.get(k, 0) for k in set(after) | set(before)}
    return {k: v for k, v in moved.items() if v}


class Cases:
    """Runs the cases of one node as subtests, each against the counts of the status before it."""

    def __init__(self, subtests, counts):
        self.subtests, self.counts = subtests, counts
        self.before = counts()

    def run(self, name, expected, send):
        """``send()`` the bad message(s); ``expected``: 'topic:reason' (counted once) or None (nothing counted)."""
        with self.subtests.test(msg=name):
            send()
            after = self.counts()
            before, self.before = self.before, after
            assert _moved(before, after) == ({expected: 1} if expected else {})


def _intrusion_report(msg, node, topic):
    """The values of ``node``'s /diagnostics ERROR (level 2) for a conflicting message on ``topic`` in ``msg``, or
    None."""
    for st in msg.status:
        level = st.level[0] if isinstance(st.level, bytes) else int(st.level)
        vals = {kv.key: kv.value for kv in st.values}
        if (st.name == node and level == 2 and vals.get('topic') == topic
                and vals.get('intrusion_kind') == CONFLICT and topic in st.message):
            return vals
    return None


def _collect(probe, topic, pred, timeout=30.0):
    """Spin until a message on ``topic`` satisfies ``pred`` (also once the node under test has exited)."""
    t0 = time.monotonic()
    while True:
        for msg in probe.received[topic]:
            if pred(msg):
                return msg
        assert time.monotonic() - t0 < timeout, f'nothing matching on {topic} within {timeout} s'
        probe.spin(0.0)


def _joint_state(m, ns, names=NAMES, **fields):
    return m.make_joint_state(ns, names, **fields)


def _pose_msg(m, ns, frame='base_link', p=P0, scale=1.0):
    msg = m.make_pose_stamped(ns, frame, R0, p)
    o = msg.pose.orientation
    o.x, o.y, o.z, o.w = (scale * v for v in (o.x, o.y, o.z, o.w))
    return msg


# --------------------------------------------------------------------------- simulator_node (lockstep)
@pytest.mark.parametrize('idx', [21])
def test_simulator_node_counts_each_dropped_command(probe, idx, subtests):
    m = probe.m
    topic = '/effort_command'
    probe.start('simulator_node', '-p', 'simulator_node:duration_s:=1000.0')
    probe.wait_for('/joint_states', lambda x: _stamp(x) == 0)
    step = [0]                    # the step the simulator waits for: its window is [step, step]
    taken = {}                    # step → the torque it was commanded with (NAMES order)

    def send(ns, names=NAMES, effort=ZERO):
        probe.pubs[topic].publish(_joint_state(m, ns, names, effort=effort))

    def command(tau=ZERO, names=NAMES):
        """The valid command for the awaited step: ``tau`` (NAMES order), its joints listed as ``names``."""
        tau = np.asarray(tau, dtype=float)
        send(step[0] * MS, names, tau[[NAMES.index(n) for n in names]])
        taken[step[0]] = tau
        step[0] += 1

    def copy_of(j, names=NAMES):
        """The command step j was taken with, again (joints listed as ``names``)."""
        send(j * MS, names, taken[j][[NAMES.index(n) for n in names]])

    def counts():
        """Valid commands up to the next status (every 10th step); its drops."""
        while True:
            command()
            if step[0] % 10 == 0:
                break
        st = probe.wait_for('/simulator/status', lambda x: _stamp(x) == step[0] * MS)
        return _drops(_values(m, st, 'vslam_simulator'))

    def run_to(n):
        """Valid commands up to step n, 100 at a time, each batch answered before the next (queues stay short)."""
        while step[0] < n:
            for _ in range(min(100, n - step[0])):
                command()
            probe.wait_until(lambda: _last_stamp(probe, '/joint_states') == step[0] * MS, f'joint state {step[0]}')

    def k():
        return step[0] * MS

    def last():
        return step[0] - 1

    cases = Cases(subtests, counts)
    nan, inf = ZERO.copy(), ZERO.copy()
    nan[2], inf[5] = np.nan, -np.inf
    ma, fu, st_ = f'{topic}:malformed', f'{topic}:future', f'{topic}:stale'
    cases.run('a NaN torque', ma, lambda: send(k(), effort=nan))
    cases.run('an infinite torque', ma, lambda: send(k(), effort=inf))
    cases.run('five torques for six joints', ma, lambda: send(k(), effort=ZERO[:5]))
    cases.run('an unknown joint', ma, lambda: send(k(), NAMES[:5] + ['gripper'], ZERO))
    cases.run('an extra joint', ma, lambda: send(k(), NAMES + ['gripper'], np.zeros(7)))
    cases.run('a missing joint', ma, lambda: send(k(), NAMES[1:], ZERO[1:]))
    cases.run('a joint named twice', ma, lambda: send(k(), NAMES[:5] + ['slew'], ZERO))
    cases.run('the last command again: duplicate', f'{topic}:duplicate', lambda: copy_of(last()))
    cases.run('an older command again: duplicate, not stale (the ledger remembers it)', f'{topic}:duplicate',
              lambda: copy_of(last() - 5))
    cases.run('a negative stamp', f'{topic}:negative_stamp', lambda: send(-3 * MS))
    cases.run('half a step after the awaited one: off_grid', f'{topic}:off_grid', lambda: send(k() + MS // 2))
    cases.run('1 ns after the awaited step: off_grid', f'{topic}:off_grid', lambda: send(k() + 1))
    cases.run('negative and off the grid: negative_stamp first', f'{topic}:negative_stamp', lambda: send(-MS // 2))
    # The stall of issue 13: a future stamp must not move the window, so the command the simulator waits for, which
    # counts() sends next, is still taken.
    cases.run('the next step: future, the awaited one still taken', fu, lambda: send(k() + MS))
    cases.run(f'{AHEAD} steps ahead: future, the awaited one still taken', fu, lambda: send(k() + AHEAD * MS))
    cases.run(f'a NaN torque {AHEAD} steps ahead: future first', fu, lambda: send(k() + AHEAD * MS, effort=nan))
    cases.run(f'off the grid, {AHEAD} steps ahead: off_grid first', f'{topic}:off_grid',
              lambda: send(k() + AHEAD * MS + 1))
    cases.run('a NaN torque for the last step: malformed (a remembered step passes the window, the content comes '
              'before the ledger)', ma, lambda: send(last() * MS, effort=nan))

    p_step = []

    def permuted():
        tau = np.array([100.0, -200.0, 300.0, -40.0, 5.0, -6.0])
        p_step.append(step[0])
        command(tau, [NAMES[i] for i in (5, 3, 1, 0, 2, 4)])
        js = probe.wait_for('/joint_states', lambda x: _stamp(x) == k())
        assert np.array_equal(m.joint_vector(js, 'effort', NAMES), tau)   # applied joint by joint, by name
    cases.run('joints in another order: used, not dropped', None, permuted)
    cases.run('that command again, joints in yet another order: duplicate (the same torque per joint)',
              f'{topic}:duplicate', lambda: copy_of(p_step[0], NAMES[::-1]))
    cases.run(f'{LEDGER + 80} valid commands: nothing counted', None, lambda: run_to(step[0] + LEDGER + 80))
    cases.run(f'the command {LEDGER} steps back again: duplicate (the oldest step remembered)', f'{topic}:duplicate',
              lambda: copy_of(step[0] - LEDGER))
    cases.run(f'the command {LEDGER + 1} steps back again: stale (forgotten)', st_,
              lambda: copy_of(step[0] - LEDGER - 1))
    cases.run('a NaN torque for a forgotten step: stale first', st_,
              lambda: send((step[0] - LEDGER - 5) * MS, effort=nan))

    with subtests.test(msg='another command for the last step: conflicting_message, an intrusion: the run stops'):
        before, j = cases.before, last()
        send(j * MS, effort=taken[j] + 1.0)
        assert probe.proc.wait(timeout=30) == 4, probe.proc.communicate()[1]      # lockstep: exit code 4
        diag = _collect(probe, '/diagnostics', lambda x: _intrusion_report(x, 'simulator_node', topic))
        assert _intrusion_report(diag, 'simulator_node', topic)['intrusions'] == '1'
        st = _collect(probe, '/simulator/status', lambda x: m.status_values(x, 'vslam_simulator')['done'] == 'true')
        vals = _values(m, st, 'vslam_simulator')
        assert vals['intrusions'] == '1' and topic in vals['intrusion'] and CONFLICT in vals['intrusion']
        # InputGate.accept counts the drop before on_conflict (→ SimulatorNode.intruded → _finish, which publishes
        # this final status): the simulator's last word includes it. Strict: the other order fails here.
        assert _moved(before, _drops(vals)) == {f'{topic}:{CONFLICT}': 1}


# --------------------------------------------------------------------------- controller_node (lockstep)
FIRST = 30      # the controller's first joint state: it joins the run there, so no step before it was ever accepted
HOLD = DATA.depth   # lockstep: inputs this far after the step computed are held (the history depth); beyond: future


@pytest.mark.parametrize('idx', [22])
def test_controller_node_counts_each_dropped_input(probe, idx, subtests):
    m = probe.m
    probe.start('controller_node')
    step = [FIRST]                # the step the controller computes next: its window is [step, step + HOLD]
    status_vals = {}              # the values of the last status counts() read

    def joints(ns, names=NAMES, position=Q0, velocity=ZERO):
        probe.pubs['/joint_states'].publish(_joint_state(m, ns, names, position=position, velocity=velocity))

    def pose(ns, frame='base_link', p=P0, scale=1.0):
        probe.pubs['/vslam/pose'].publish(_pose_msg(m, ns, frame, p, scale))

    def status(ns, name='vslam_observer', potential=1e-9, measurements=24):
        probe.pubs['/vslam/status'].publish(m.make_status(ns, name, {'potential': potential,
                                                                     'measurements': measurements}))

    def answered(n):
        probe.wait_until(lambda: _last_stamp(probe, '/effort_command') == n * MS, f'/effort_command at step {n}')

    def counts():
        """Valid steps up to the next camera step, each answered before the next; that step's status, its drops."""
        while True:
            n = step[0]
            joints(n * MS)
            pose(n * MS)
            if n % 10 == 0:
                status(n * MS)
            answered(n)
            step[0] += 1
            if n % 10 == 0:
                break
        st = probe.wait_for('/controller/status', lambda x: _stamp(x) == n * MS)
        status_vals.clear()
        status_vals.update(_values(m, st, 'vslam_controller'))
        return _drops(status_vals)

    def k():
        return step[0] * MS

    def last():                    # the last step computed: a camera step after counts()
        return (step[0] - 1) * MS

    cases = Cases(subtests, counts)
    js, ps, vs = '/joint_states', '/vslam/pose', '/vslam/status'
    nan_q, inf_v = Q0.copy(), ZERO.copy()
    nan_q[1], inf_v[4] = np.nan, np.inf
    before_first = (FIRST - 25) * MS
    cases.run('joint states: an unknown joint', f'{js}:malformed', lambda: joints(k(), NAMES[:5] + ['gripper']))
    # A joint the model does not have is ignored, as joint_state_broadcaster publishes every joint of the hardware
    # (e.g. a gripper finger, here with NaN values): the state is used, so the step's own state is a duplicate.
    cases.run('joint states: an extra joint (NaN values): used, so the step\'s own state in turn is a duplicate',
              f'{js}:duplicate', lambda: joints(k(), NAMES + ['gripper'], np.r_[Q0, np.nan], np.r_[ZERO, np.nan]))
    cases.run('joint states: a missing joint', f'{js}:malformed', lambda: joints(k(), NAMES[:5], Q0[:5], ZERO[:5]))
    cases.run('joint states: a NaN position', f'{js}:malformed', lambda: joints(k(), position=nan_q))
    cases.run('joint states: an infinite velocity', f'{js}:malformed', lambda: joints(k(), velocity=inf_v))
    cases.run('joint states: no velocities', f'{js}:malformed', lambda: joints(k(), velocity=[]))
    cases.run('joint states: the last one again: duplicate', f'{js}:duplicate', lambda: joints(last()))
    cases.run('joint states: an older one again: duplicate, not stale (remembered)', f'{js}:duplicate',
              lambda: joints(last() - 4 * MS))
    cases.run('joint states: a step before the first one: stale (never accepted)', f'{js}:stale',
              lambda: joints(before_first))
    cases.run('joint states: a negative stamp', f'{js}:negative_stamp', lambda: joints(-MS))
    cases.run('joint states: half a step after the awaited one: off_grid', f'{js}:off_grid',
              lambda: joints(k() + MS // 2))
    # Lockstep holds inputs up to HOLD steps ahead of the step it computes (input_gate.HOLD_STEPS, the topics'
    # history depth): one sent early is taken, so the step's own input, sent later, is in turn a duplicate; only after
    # the hold is a stamp future, and it moves nothing (the stall of issue 13): the awaited input, which counts()
    # sends next, is still taken.
    cases.run('joint states: the next step, early: held, so its input in turn is a duplicate', f'{js}:duplicate',
              lambda: joints(k() + MS))
    far = []

    def hold_far():
        far.append(step[0] + HOLD)                # never reached here (its own input would be a duplicate)
        joints(far[0] * MS)
    cases.run(f'joint states: {HOLD} steps ahead: held, not counted', None, hold_far)
    cases.run(f'joint states: {HOLD + 1} steps ahead: future, the awaited one still taken', f'{js}:future',
              lambda: joints(k() + (HOLD + 1) * MS))
    cases.run(f'joint states: {HOLD + AHEAD} steps ahead: future, the awaited one still taken', f'{js}:future',
              lambda: joints(k() + (HOLD + AHEAD) * MS))
    cases.run('joint states: NaN, one step ahead: malformed (inside the hold)', f'{js}:malformed',
              lambda: joints(k() + MS, position=nan_q))
    cases.run(f'joint states: NaN, {HOLD + 1} steps ahead: future first', f'{js}:future',
              lambda: joints(k() + (HOLD + 1) * MS, position=nan_q))
    cases.run('joint states: NaN before the first one: stale first', f'{js}:stale',
              lambda: joints(before_first, position=nan_q))
    cases.run('joint states: NaN for the last step: malformed (the content before the ledger)', f'{js}:malformed',
              lambda: joints(last(), position=nan_q))
    cases.run('pose: frame map instead of base_link', f'{ps}:wrong_frame', lambda: pose(k(), 'map'))
    cases.run('pose: a NaN position', f'{ps}:malformed', lambda: pose(k(), p=P0 + [np.nan, 0, 0]))
    cases.run('pose: a zero quaternion', f'{ps}:malformed', lambda: pose(k(), scale=0.0))
    cases.run('pose: wrong frame and NaN: wrong_frame first', f'{ps}:wrong_frame',
              lambda: pose(k(), 'map', p=P0 + [0, np.inf, 0]))
    cases.run('pose: wrong frame and the last stamp: wrong_frame first', f'{ps}:wrong_frame',
              lambda: pose(last(), 'map'))
    cases.run('pose: wrong frame and a negative stamp: wrong_frame first', f'{ps}:wrong_frame',
              lambda: pose(-MS, 'map'))
    cases.run('pose: the last one again: duplicate', f'{ps}:duplicate', lambda: pose(last()))
    cases.run('pose: an older one again: duplicate', f'{ps}:duplicate', lambda: pose(last() - 7 * MS))
    cases.run('pose: a step before the first joint state: stale', f'{ps}:stale', lambda: pose(before_first))
    cases.run('pose: a negative stamp', f'{ps}:negative_stamp', lambda: pose(-2 * MS))
    cases.run('pose: 1 ns after the awaited step: off_grid', f'{ps}:off_grid', lambda: pose(k() + 1))
    cases.run('pose: the next step, early: held, so its input in turn is a duplicate', f'{ps}:duplicate',
              lambda: pose(k() + MS))
    cases.run(f'pose: {HOLD + 1} steps ahead: future, the awaited one still taken', f'{ps}:future',
              lambda: pose(k() + (HOLD + 1) * MS))
    cases.run(f'pose: off the grid, {HOLD + 1} steps ahead: off_grid first', f'{ps}:off_grid',
              lambda: pose(k() + (HOLD + 1) * MS + 1))
    cases.run('pose: a zero quaternion for the last step: malformed', f'{ps}:malformed',
              lambda: pose(last(), scale=0.0))
    cases.run('pose: a zero quaternion one step ahead: malformed (inside the hold)', f'{ps}:malformed',
              lambda: pose(k() + MS, scale=0.0))
    cases.run('observer status: another status name', f'{vs}:malformed', lambda: status(k(), 'vslam_controller'))
    cases.run('observer status: a NaN potential', f'{vs}:malformed', lambda: status(k(), potential=float('nan')))
    cases.run('observer status: a negative count', f'{vs}:malformed', lambda: status(k(), measurements=-1))
    cases.run('observer status: the last one again: duplicate', f'{vs}:duplicate', lambda: status(last()))
    cases.run('observer status: a step no status was taken for: stale', f'{vs}:stale', lambda: status(last() - MS))

    def status_early():
        """The next camera step's status, early (held), and the steps up to it, whose status is then a duplicate:
        the last status message before that step is computed (its report is in), so the count shows at the next."""
        status(last() + 10 * MS)
        counts()
    cases.run('observer status: the next camera step, early: held, so its input in turn is a duplicate',
              f'{vs}:duplicate', status_early)
    cases.run(f'observer status: {HOLD + 1} steps ahead: future', f'{vs}:future',
              lambda: status(k() + (HOLD + 1) * MS))
    cases.run('observer status: off the grid', f'{vs}:off_grid', lambda: status(k() - MS // 3))
    cases.run('observer status: a NaN potential for a stale step: stale first', f'{vs}:stale',
              lambda: status(last() - 2 * MS, potential=float('nan')))
    cases.run('observer status: another status name for the last step: malformed', f'{vs}:malformed',
              lambda: status(last(), 'vslam_controller'))

    def permuted():
        """This step's valid inputs, the joints listed in reverse: answered like any other step."""
        n = step[0]
        joints(k(), NAMES[::-1], Q0[::-1], ZERO)
        pose(k())
        answered(n)
        step[0] += 1
    cases.run('joint states in another order: used, not dropped', None, permuted)

    # Last: an intrusion is latched (safe mode for the rest of the run).
    cases.run('pose: another pose for the last step: conflicting_message, an intrusion', f'{ps}:{CONFLICT}',
              lambda: pose(last(), p=P0 + [0.01, 0.0, 0.0]))
    with subtests.test(msg='the intrusion: in the status (safe mode) and on /diagnostics'):
        assert status_vals['intrusions'] == '1' and status_vals['safe_mode'] == 'true'
        assert ps in status_vals['intrusion']
        diag = _collect(probe, '/diagnostics', lambda x: _intrusion_report(x, 'controller_node', ps))
        assert _intrusion_report(diag, 'controller_node', ps)['intrusions'] == '1'
    assert step[0] < far[0]


# --------------------------------------------------------------------------- observer_node (realtime)
@pytest.mark.parametrize('idx', [23])
def test_observer_node_counts_each_dropped_input(probe, idx, subtests):
    m = probe.m
    probe.start('observer_node', '-p', 'observer_node:mode:=realtime')
    dt = 1.0 / 1000.0
    tw, lm = '/ee_twist', '/landmarks'
    # realtime inputs are volatile (contract.topics.REALTIME_BACKLOG_S): a message sent before both sides matched is
    # lost, so step 0 is sent until it is answered (its copies are duplicates, before the counts the cases compare)
    probe.publish_until(tw, m.make_twist_stamped(0, 'camera', ZERO), '/vslam/pose', lambda x: _stamp(x) == 0)
    probe.publish_until(lm, m.make_point_cloud(0, 'camera', np.array([100, 101, 102, 103]), (ANCHORS - P0) @ R0),
                        '/vslam/status', lambda x: m.status_values(x, 'vslam_observer') is not None)
    # realtime windows: a step after the last one accepted on the topic, up to the wall clock's bound (WallBound)
    last = {tw: 0, lm: 0}              # the last step accepted on each topic
    skipped = {}
    status_vals = {}                   # the values of the last status counts() read

    def twist(ns, z=ZERO, frame='camera'):
        probe.pubs[tw].publish(m.make_twist_stamped(ns, frame, z))

    def cloud(ns, frame='camera', ids=None, pts=None, edit=None):
        if ids is None:
            ids, pts = np.array([100, 101, 102, 103]), (ANCHORS - P0) @ R0
        msg = m.make_point_cloud(ns, frame, ids, pts)
        if edit is not None:
            edit(msg)
        probe.pubs[lm].publish(msg)

    def frame_status(j):
        # (realtime: the stamp is in ns, j·1e-9 s need not print as j·dt does)
        return probe.wait_for('/vslam/status', lambda x: abs(m.parse_float(
            m.status_values(x, 'vslam_observer')['frame_stamp_s']) - j * dt) < 1e-9)

    def take(topic, k, **kw):
        """A valid message for step k on ``topic``, and its answer: a pose at the twist's stamp, a status for the
        frame. Returns the status values (frames)."""
        last[topic] = k
        if topic == tw:
            twist(k * MS, **kw)
            probe.wait_for('/vslam/pose', lambda x: _stamp(x) == k * MS)
            return None
        cloud(k * MS, **kw)
        return _values(m, frame_status(k), 'vslam_observer')

    def counts():
        """A valid twist and frame for the next steps, each answered; the status's drops."""
        take(tw, last[tw] + 1)
        vals = take(lm, last[lm] + 1)
        status_vals.clear()
        status_vals.update(vals)
        return _drops(vals)

    def nt():
        return (last[tw] + 1) * MS

    def nc():
        return (last[lm] + 1) * MS

    def z(i, v):
        out = ZERO.copy()
        out[i] = v
        return out

    def field(name, **kw):
        def edit(msg):
            for f in msg.fields:
                if f.name == name:
                    for key, v in kw.items():
                        setattr(f, key, v)
        return edit

    def skip(topic):
        """Realtime takes any step after the last one, up to the wall clock: one skipped, the next one is taken."""
        skipped[topic] = last[topic] + 1
        take(topic, last[topic] + 2)

    def truncate(msg):
        msg.data = bytes(msg.data)[:-8]

    pts = (ANCHORS - P0) @ R0
    cases = Cases(subtests, counts)
    cases.run('twist: NaN', f'{tw}:malformed', lambda: twist(nt(), z(0, np.nan)))
    cases.run('twist: infinite', f'{tw}:malformed', lambda: twist(nt(), z(4, -np.inf)))
    cases.run('twist: 2000 rad/s', f'{tw}:implausible', lambda: twist(nt(), z(1, 2e3)))
    cases.run('twist: 1e300 m/s', f'{tw}:implausible', lambda: twist(nt(), z(5, 1e300)))
    cases.run('twist: frame tool0 instead of camera', f'{tw}:wrong_frame', lambda: twist(nt(), frame='tool0'))
    cases.run('twist: NaN in the wrong frame: wrong_frame first', f'{tw}:wrong_frame',
              lambda: twist(nt(), z(0, np.nan), 'tool0'))
    cases.run('twist: 1e300 in the wrong frame: wrong_frame first', f'{tw}:wrong_frame',
              lambda: twist(nt(), z(0, 1e300), 'tool0'))
    cases.run('twist: the last stamp in the wrong frame: wrong_frame first', f'{tw}:wrong_frame',
              lambda: twist(nt() - MS, frame='tool0'))
    cases.run('twist: the last one again: duplicate', f'{tw}:duplicate', lambda: twist(nt() - MS))
    cases.run('twist: the first one again: duplicate, not stale (remembered)', f'{tw}:duplicate', lambda: twist(0))
    cases.run('twist: a negative stamp', f'{tw}:negative_stamp', lambda: twist(-5 * MS))
    cases.run('twist: half a step before the next one: taken (realtime: no grid)', None, lambda: twist(nt() - MS // 2))
    cases.run('twist: far ahead of the wall clock: future, the next one still taken', f'{tw}:future',
              lambda: twist(nt() + FAR * MS))
    cases.run('twist: NaN, far ahead: future first', f'{tw}:future', lambda: twist(nt() + FAR * MS, z(2, np.nan)))
    cases.run('twist: one step skipped: taken (realtime)', None, lambda: skip(tw))
    cases.run('twist: the skipped step: stale', f'{tw}:stale', lambda: twist(skipped[tw] * MS))
    cases.run('twist: 1e300 for the skipped step: stale first', f'{tw}:stale',
              lambda: twist(skipped[tw] * MS, z(3, 1e300)))
    cases.run('twist: NaN for the last step: malformed (the content before the ledger)', f'{tw}:malformed',
              lambda: twist(nt() - MS, z(0, np.nan)))
    cases.run('cloud: no z field', f'{lm}:malformed',
              lambda: cloud(nc(), edit=lambda msg: setattr(msg, 'fields', [f for f in msg.fields if f.name != 'z'])))
    cases.run('cloud: x as float32', f'{lm}:malformed', lambda: cloud(nc(), edit=field('x', datatype=7)))
    cases.run('cloud: ids as float64', f'{lm}:malformed', lambda: cloud(nc(), edit=field('id', datatype=8)))
    cases.run('cloud: truncated data', f'{lm}:malformed', lambda: cloud(nc(), edit=truncate))
    cases.run('cloud: point_step 0', f'{lm}:malformed',
              lambda: cloud(nc(), edit=lambda msg: setattr(msg, 'point_step', 0)))
    cases.run('cloud: big-endian', f'{lm}:malformed',
              lambda: cloud(nc(), edit=lambda msg: setattr(msg, 'is_bigendian', True)))
    cases.run('cloud: an id twice', f'{lm}:malformed', lambda: cloud(nc(), ids=np.array([100, 101, 102, 101]), pts=pts))

    def off(i, j, v):
        """The anchors with point i's coordinate j set to v."""
        out = pts.copy()
        out[i, j] = v
        return out
    ids = np.arange(100, 104)
    cases.run('cloud: a NaN point', f'{lm}:malformed', lambda: cloud(nc(), ids=ids, pts=off(0, 0, np.nan)))
    cases.run('cloud: an infinite point', f'{lm}:malformed', lambda: cloud(nc(), ids=ids, pts=off(1, 1, np.inf)))
    cases.run('cloud: a point 20 km away', f'{lm}:implausible', lambda: cloud(nc(), ids=ids, pts=off(2, 2, 2e4)))
    cases.run('cloud: frame base_link instead of camera', f'{lm}:wrong_frame', lambda: cloud(nc(), 'base_link'))
    cases.run('cloud: a NaN point in the wrong frame: wrong_frame first', f'{lm}:wrong_frame',
              lambda: cloud(nc(), 'base_link', ids, off(3, 0, np.nan)))
    cases.run('cloud: a far point in the wrong frame: wrong_frame first', f'{lm}:wrong_frame',
              lambda: cloud(nc(), 'base_link', ids, pts * 1e4))
    cases.run('cloud: the last one again: duplicate', f'{lm}:duplicate', lambda: cloud(nc() - MS))
    cases.run('cloud: the first one again: duplicate, not stale (remembered)', f'{lm}:duplicate', lambda: cloud(0))
    cases.run('cloud: a negative stamp', f'{lm}:negative_stamp', lambda: cloud(-MS))
    cases.run('cloud: 1 ns after the next step: taken (realtime: no grid)', None, lambda: cloud(nc() + 1))
    cases.run('cloud: far ahead of the wall clock: future, the next one still taken', f'{lm}:future',
              lambda: cloud(nc() + FAR * MS))
    cases.run('cloud: truncated, far ahead: future first', f'{lm}:future',
              lambda: cloud(nc() + FAR * MS, edit=truncate))
    cases.run('cloud: one step skipped: taken (realtime)', None, lambda: skip(lm))
    # frames may come out of order: one older than the last, within the pose history, is applied at its stamp
    cases.run('cloud: the skipped step: taken, out of order', None, lambda: cloud(skipped[lm] * MS))
    cases.run('cloud: a point 20 km away for the skipped step: implausible (the content before the ledger)',
              f'{lm}:implausible', lambda: cloud(skipped[lm] * MS, ids=ids, pts=off(2, 2, 2e4)))
    cases.run('cloud: truncated data for the last step: malformed (the content before the ledger)',
              f'{lm}:malformed', lambda: cloud(nc() - MS, edit=truncate))
    cases.run('cloud: empty, uint32 ids: used, not dropped', None,
              lambda: take(lm, last[lm] + 1, ids=np.zeros(0, dtype=int), pts=np.zeros((0, 3)),
                           edit=field('id', datatype=6)))

    # Last: an intrusion is latched.
    cases.run('twist: another twist for the last step: conflicting_message, an intrusion', f'{tw}:{CONFLICT}',
              lambda: twist(nt() - MS, z(0, 0.01)))
    with subtests.test(msg='the intrusion: in the status and on /diagnostics'):
        assert status_vals['intrusions'] == '1'
        diag = _collect(probe, '/diagnostics', lambda x: _intrusion_report(x, 'observer_node', tw))
        assert _intrusion_report(diag, 'observer_node', tw)['intrusions'] == '1'


# --------------------------------------------------------------------------- landmark_node (in this process)
FIRST_POSE = 20      # landmark_node's first pose: no step before it was ever accepted


@pytest.mark.parametrize('idx', [24])
def test_landmark_node_counts_each_dropped_pose(probe, landmark_node, idx, subtests):
    from vslam_control.ros.intrusion import CONFLICT as KIND

    m = probe.m
    topic = '/ground_truth/ee_pose'
    # lockstep: the window is the step after the last pose accepted (any step before the first), so a pose comes for
    # every step; the pose is read on camera steps only (every 10th), where a frame is taken and published
    last = [FIRST_POSE - 1]

    def pose(ns, frame='base_link', p=P0, scale=1.0):
        probe.pubs[topic].publish(_pose_msg(m, ns, frame, p, scale))

    def frames_at(ns):
        return sum(_stamp(c) == ns for c in probe.received['/landmarks'])

    def up_to_camera(**kw):
        """Valid poses for the steps up to the next camera step, and one (``kw``) for it; returns that step."""
        c = (last[0] // 10 + 1) * 10
        for j in range(last[0] + 1, c):
            pose(j * MS)
        pose(c * MS, **kw)
        last[0] = c
        return c

    def counts():
        """Valid poses up to the next camera step; once its frame is out, the gate's counts."""
        ns = up_to_camera() * MS
        t0 = time.monotonic()
        while not frames_at(ns):
            assert time.monotonic() - t0 < 30.0, f'no /landmarks at {ns} (gate counts {landmark_node.gate.drops})'
            probe.spin(0.0)
        assert frames_at(ns) == 1
        return dict(landmark_node.gate.drops)

    def lo():
        return (last[0] + 1) * MS

    def camera_step_bad_first(**kw):
        """Valid poses up to the step before the next camera step, then a bad pose for the camera step (the valid
        one follows in counts(), whose frame proves the step was still open)."""
        c = (last[0] // 10 + 1) * 10
        for j in range(last[0] + 1, c):
            pose(j * MS)
        last[0] = c - 1
        pose(c * MS, **kw)

    cases = Cases(subtests, counts)
    nan_p = P0 + [np.nan, 0, 0]
    before_first = (FIRST_POSE - 15) * MS
    cases.run('frame map instead of base_link', f'{topic}:wrong_frame', lambda: pose(lo(), 'map'))
    cases.run('the last pose again: duplicate', f'{topic}:duplicate', lambda: pose(lo() - MS))
    cases.run('an older pose again: duplicate, not stale (remembered)', f'{topic}:duplicate',
              lambda: pose(lo() - 4 * MS))
    cases.run('a step before the first pose: stale (never accepted)', f'{topic}:stale', lambda: pose(before_first))
    cases.run('a negative stamp', f'{topic}:negative_stamp', lambda: pose(-10 * MS))
    cases.run('half a step after the awaited one: off_grid', f'{topic}:off_grid', lambda: pose(lo() + MS // 2))
    cases.run('the step after the awaited one: future, the awaited one still taken', f'{topic}:future',
              lambda: pose(lo() + MS))
    cases.run(f'{AHEAD} steps ahead: future, the awaited one still taken', f'{topic}:future',
              lambda: pose(lo() + AHEAD * MS))
    cases.run('the last stamp in the wrong frame: wrong_frame first', f'{topic}:wrong_frame',
              lambda: pose(lo() - MS, 'camera'))
    cases.run(f'a NaN position {AHEAD} steps ahead: future first', f'{topic}:future',
              lambda: pose(lo() + AHEAD * MS, p=nan_p))
    cases.run('a NaN position before the first pose: stale first', f'{topic}:stale',
              lambda: pose(before_first, p=nan_p))
    # Every pose is checked before the ledger, on every step: a malformed one never uses up its step, so the valid
    # pose that follows for the same step is still taken (and, on a camera step, its frame published).
    cases.run('a NaN position on the awaited step: malformed, the step still open', f'{topic}:malformed',
              lambda: pose(lo(), p=nan_p))
    cases.run('a zero quaternion on the awaited step: malformed, the step still open', f'{topic}:malformed',
              lambda: pose(lo(), scale=0.0))
    cases.run('a NaN position on an awaited camera step: malformed, its frame still comes', f'{topic}:malformed',
              lambda: camera_step_bad_first(p=nan_p))

    # Last: an intrusion is latched.
    cases.run('another pose for the last step: conflicting_message, an intrusion', f'{topic}:{CONFLICT}',
              lambda: pose(lo() - MS, p=P0 + [0.01, 0.0, 0.0]))
    with subtests.test(msg='the intrusion: reported by the node and on /diagnostics'):
        assert [i.topic for i in landmark_node.guard.intrusions if i.kind == KIND] == [topic]
        _collect(probe, '/diagnostics', lambda x: _intrusion_report(x, 'landmark_node', topic))
    for msg in probe.received['/landmarks']:
        assert msg.header.frame_id == 'camera' and len(m.point_cloud_to_arrays(msg)[0]) > 0
