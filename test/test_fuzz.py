"""Fuzzed input: 10,000 random and corrupted messages per node. Each node drops exactly the corrupted ones, counts
each under the reason of the first of its checks that fails, reports the counts in its status, and keeps answering
the valid ones with finite outputs within the URDF limits.

The sending side keeps the ledger: the faults each message carries and, from the order of the node's checks, the
``topic:reason`` counter it must land in (InputGate's stamp rule: per topic, stamps strictly increase and a
negative one is dropped; a message dropped for its content or frame does not advance the stamp). The node's final
status must hold exactly those counts.

Synchronisation is on what the nodes publish, never on sleeps: the floods go in batches far below the topics'
history depth (1000), each closed by a valid message whose answer is awaited, so no message is lost in a queue.
That is also why the simulator and the controller run in lockstep here: in realtime their /effort_command and
/joint_states subscriptions keep only the newest message (depth 1), and what they skip there is never read, so
never counted. The observer runs in realtime, where every message is read as it comes.

landmark_node has no status topic: it runs in this process (same class, same subscriptions over DDS) and its
InputGate is read directly.
"""

from collections import Counter
from pathlib import Path

import numpy as np
import pytest

NAMES = ['slew', 'lift', 'tilt', 'wrist_yaw', 'wrist_pitch', 'wrist_roll']
Q0 = np.array([0.0, -0.9, 1.2, 0.0, -0.3, 0.0])
N_MESSAGES = 10_000
BATCH = 250                      # messages between two synchronisations (history depth: 1000)
MS = 1_000_000
NONFINITE = (np.nan, np.inf, -np.inf)
PARAMS = str(Path(__file__).resolve().parents[1] / 'config' / 'paper.yaml')
ANCHORS = np.array([[5.0, -1.0, 0.5], [5.5, 1.0, 0.7], [4.8, 0.3, 2.3], [6.0, -0.4, 1.8]])


def _robot():
    from vslam_control.config import load_scenario
    from vslam_control.simulation import build_robot
    return build_robot(load_scenario('paper.yaml'))


ROBOT = _robot()
TAU_MAX = ROBOT.tau_max                        # per joint, from the URDF <limit effort>
R0, P0 = ROBOT.camera_pose(Q0)


def _stamp(msg):
    return msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec


def _drops(vals):
    """The status's drops as a dict, checked against its dropped_messages total."""
    from vslam_control.ros.messages import parse_drops

    out = parse_drops(vals['drops'])
    assert sum(out.values()) == int(vals['dropped_messages'])
    return out


class Ledger:
    """What was sent, and what the node must make of it."""

    def __init__(self, probe):
        self.probe = probe
        self.last: dict[str, int] = {}           # per topic, the last stamp the node accepted
        self.expected: Counter = Counter()       # topic:reason → drops the node must count
        self.faults: Counter = Counter()         # topic:fault → messages sent with that fault
        self.multi = 0                           # messages with more than one fault
        self.sent = 0

    def stamp_reason(self, topic, ns):
        if ns < 0:
            return 'negative_stamp'
        last = self.last.get(topic)
        if last is not None and ns <= last:
            return 'duplicate_stamp' if ns == last else 'out_of_order'
        return None

    def bad_stamp(self, rng, topic):
        """A stamp the gate refuses: a repeat of the last accepted one, an older one or a negative one."""
        last = self.last.get(topic)
        r = rng.random()
        if last is None or r < 0.2:
            return -int(rng.integers(1, 5000)) * MS, 'stamp_negative'
        if r < 0.6:
            return last, 'stamp_repeated'
        return last - int(rng.integers(1, 50)) * MS, 'stamp_older'      # below 0 near the start: negative

    def send(self, topic, msg, faults, reason=None):
        """Publish ``msg`` (``faults``: what was done to it). ``reason``: the node's check before the stamp that it
        fails first (None: the stamp check decides). Returns the reason it is dropped for (None: accepted)."""
        ns = _stamp(msg)
        if reason is None:
            reason = self.stamp_reason(topic, ns)
            if reason is None:
                self.last[topic] = ns
        if reason is not None:
            self.expected[f'{topic}:{reason}'] += 1
        self.faults.update(f'{topic}:{f}' for f in faults)
        self.multi += len(faults) > 1
        self.probe.pubs[topic].publish(msg)
        self.sent += 1
        return reason

    def check(self, drops, kinds):
        """The node's counts are the expected ones, and the flood did send every kind of fault of ``kinds``."""
        assert drops == dict(self.expected)
        missing = {k for k in kinds if not self.faults[k]}
        assert not missing, f'never sent: {missing}'
        assert self.multi > 50


def _until(probe, cond, what, led=None, status=None, timeout=30.0):
    """Spin the probe until ``cond()`` (checks the tail of what arrived, not the whole list). On a timeout, the
    counts of the node's last ``status`` (topic, name) against the ledger's: a message the node took for valid
    when the ledger did not (or the reverse) stalls a lockstep node."""
    import time
    t0 = time.monotonic()
    while not cond():
        if time.monotonic() - t0 > timeout:
            got = probe.received[status[0]] if status else []
            last = _drops(probe.m.status_values(got[-1], status[1])) if got else None
            what = what() if callable(what) else what
            raise AssertionError(f'timed out waiting for {what}; last status counts {last}, '
                                 f'ledger {dict(led.expected) if led else None}')
        probe.spin(0.0)
        proc = getattr(probe, 'proc', None)
        if proc is not None:
            assert proc.poll() is None, proc.communicate()[1]


def _last_stamp(probe, topic):
    got = probe.received[topic]
    return _stamp(got[-1]) if got else None


# --------------------------------------------------------------------------- message makers
def _joints(rng, fields, corrupt):
    """names and per-field values (6 joints, maybe permuted); with ``corrupt``, 1-3 faults that each make
    messages.joint_vector fail: a missing, unknown or repeated joint, a value count that is not the name count,
    a non-finite value. Returns (names, fields, faults)."""
    names = list(NAMES)
    vals = {f: np.array(v, dtype=float) for f, v in fields.items()}
    if rng.random() < 0.15:                                  # permuted: still valid, the node reorders
        perm = rng.permutation(6)
        names = [names[i] for i in perm]
        vals = {f: v[perm] for f, v in vals.items()}
    faults = []
    if corrupt:
        kinds = ['missing_joint', 'unknown_joint', 'repeated_joint', 'value_count', 'nonfinite']
        faults = sorted(rng.choice(kinds, size=int(rng.integers(1, 4)), replace=False),
                        key=kinds.index)
        for fault in faults:
            if fault == 'missing_joint':
                i = int(rng.integers(len(names)))
                names.pop(i)
                vals = {f: np.delete(v, i) for f, v in vals.items()}
            elif fault == 'unknown_joint':
                if rng.random() < 0.5:
                    names[int(rng.integers(len(names)))] = 'gripper'
                else:
                    names.append('gripper')
                    vals = {f: np.append(v, 0.0) for f, v in vals.items()}
            elif fault == 'repeated_joint':
                i, j = rng.choice(len(names), size=2, replace=False)
                names[i] = names[j]
            elif fault == 'value_count':
                f = rng.choice(list(vals))
                vals[f] = vals[f][:-1] if rng.random() < 0.5 else np.append(vals[f], 0.0)
            else:
                f = rng.choice(list(vals))
                vals[f][int(rng.integers(len(vals[f])))] = rng.choice(NONFINITE)
    return names, vals, list(faults)


def _pose(m, rng, ns, corrupt, R=R0, p=P0, frame='base_link'):
    """A PoseStamped; with ``corrupt`` 1-2 faults among a non-finite position, a zero, tiny or non-finite
    quaternion (messages.pose_to_arrays: malformed) and a wrong frame. Valid ones may carry a finite absurd
    position or an unnormalised quaternion. Returns (msg, content faults, frame fault)."""
    p = np.array(p, dtype=float)
    content, wrong = [], False
    if corrupt:
        kinds = ['nonfinite_position', 'zero_quaternion', 'tiny_quaternion', 'nonfinite_quaternion', 'wrong_frame']
        picked = list(rng.choice(kinds, size=int(rng.integers(1, 3)), replace=False))
        wrong = 'wrong_frame' in picked
        content = [k for k in picked if k != 'wrong_frame']
    elif rng.random() < 0.03:
        p[int(rng.integers(3))] = rng.choice((1e300, -1e300))
    if 'nonfinite_position' in content:
        p[int(rng.integers(3))] = rng.choice(NONFINITE)
    msg = m.make_pose_stamped(ns, rng.choice(('map', 'camera', '', 'base_link ')) if wrong else frame, R, p)
    o = msg.pose.orientation
    scale = 1.0
    if 'zero_quaternion' in content:
        scale = 0.0
    elif 'tiny_quaternion' in content:
        scale = 1e-10                                        # |q|² = 1e-20: below 1e-18, refused
    elif not corrupt and rng.random() < 0.05:
        scale = rng.choice((1e-8, 1e3))                      # unnormalised, still a rotation
    o.x, o.y, o.z, o.w = (scale * v for v in (o.x, o.y, o.z, o.w))
    if 'nonfinite_quaternion' in content:
        setattr(o, 'xyzw'[int(rng.integers(4))], float(rng.choice(NONFINITE)))
    return msg, content, wrong


# A fixed world in front of the camera at Q0: the anchors and 20 map points (ids 0-19).
WORLD = np.vstack((ANCHORS, P0 + (np.random.default_rng(0).normal(size=(20, 3)) * 0.5 + [0, 0, 2.5]) @ R0.T))
WORLD_IDS = np.r_[100, 101, 102, 103, np.arange(20)]


def _camera_points(rng):
    """A random part of the world as the camera at Q0 sees it (a millimetre of noise), with ids."""
    keep = rng.random(len(WORLD_IDS)) < rng.uniform(0.2, 1.0)
    return WORLD_IDS[keep], (WORLD[keep] - P0) @ R0 + rng.normal(size=(int(keep.sum()), 3)) * 1e-3


# --------------------------------------------------------------------------- simulator_node
@pytest.mark.parametrize('idx', [14])
def test_fuzzed_simulator_drops_exactly_the_corrupt_commands(probe, idx):
    m = probe.m
    topic = '/effort_command'
    probe.start('simulator_node', '-p', 'simulator_node:duration_s:=1000.0')
    probe.wait_for('/joint_states', lambda x: _stamp(x) == 0)
    rng = np.random.default_rng(4)
    led = Ledger(probe)
    applied = {0: np.zeros(6)}     # state k → the torque the simulator must report as applied over step k-1
    k = 0                          # the step the simulator waits for: a valid command must be stamped k

    def sync():
        _until(probe, lambda: _last_stamp(probe, '/joint_states') == k * MS, f'/joint_states at step {k}', led,
               ('/simulator/status', 'vslam_simulator'))

    def valid():
        nonlocal k
        tau = rng.normal(size=6) * 0.5 * TAU_MAX
        if rng.random() < 0.1:
            tau[int(rng.integers(6))] = rng.choice((3.0, -3.0, 1e300, -1e300)) * TAU_MAX[0]
        names, vals, _ = _joints(rng, {'effort': tau}, corrupt=False)
        assert led.send(topic, m.make_joint_state(k * MS, names, effort=vals['effort']), []) is None
        k += 1
        applied[k] = np.clip(tau, -TAU_MAX, TAU_MAX)

    while led.sent < N_MESSAGES - 12:
        if rng.random() < 0.45:
            corrupt_content = rng.random() < 0.6
            names, vals, faults = _joints(rng, {'effort': rng.normal(size=6) * TAU_MAX}, corrupt_content)
            ns = k * MS
            if not corrupt_content or rng.random() < 0.3:
                ns, fault = led.bad_stamp(rng, topic)
                faults.append(fault)
            reason = led.send(topic, m.make_joint_state(ns, names, effort=vals['effort']), faults,
                              'malformed' if corrupt_content else None)
            assert reason is not None
        else:
            valid()
        if led.sent % BATCH == 0:
            sync()
    while k % 10:                  # up to the next status (every camera step)
        valid()
    st = probe.wait_for('/simulator/status', lambda x: _stamp(x) == k * MS)
    vals = m.status_values(st, 'vslam_simulator')
    assert N_MESSAGES - 12 <= led.sent <= N_MESSAGES

    led.check(_drops(vals), [f'{topic}:{f}' for f in ('missing_joint', 'unknown_joint', 'repeated_joint',
                                                        'value_count', 'nonfinite', 'stamp_negative',
                                                        'stamp_repeated', 'stamp_older')])
    assert set(led.expected) == {f'{topic}:{r}' for r in ('malformed', 'negative_stamp', 'duplicate_stamp',
                                                          'out_of_order')}
    sync()
    states = probe.received['/joint_states']
    assert [_stamp(s) // MS for s in states] == list(range(k + 1))        # one state per valid command
    for s in states:
        assert np.array_equal(m.joint_vector(s, 'effort', NAMES), applied[_stamp(s) // MS])   # clipped per joint
        assert np.all(np.isfinite(m.joint_vector(s, 'position', NAMES)))
        assert np.all(np.abs(m.joint_vector(s, 'velocity', NAMES)) <= ROBOT.v_max)


# --------------------------------------------------------------------------- controller_node
def _observer_status(m, rng, ns, corrupt):
    """/vslam/status; with ``corrupt`` 1-3 faults of its content (another status name, a potential or a count
    that is missing, not a number, non-finite or negative): all malformed. Returns (msg, faults)."""
    vals = {'potential': float(abs(rng.normal()) * 1e-7), 'measurements': int(rng.integers(0, 30))}
    if not corrupt and rng.random() < 0.05:
        vals['potential'] = float(rng.choice((0.0, 1e300)))
    name, faults = 'vslam_observer', []
    if corrupt:
        kinds = ['other_status', 'bad_potential', 'bad_measurements']
        faults = list(rng.choice(kinds, size=int(rng.integers(1, 4)), replace=False))
        if 'other_status' in faults:
            name = rng.choice(('vslam_controller', '', 'vslam_observer2'))
        for key in ('potential', 'measurements'):
            if f'bad_{key}' in faults:
                bad = rng.choice(['missing', 'nan', 'inf', '-inf', '-1.0', 'abc', ''])
                if bad == 'missing':
                    del vals[key]
                else:
                    vals[key] = bad
    return m.make_status(ns, name, vals), faults


@pytest.mark.parametrize('idx', [11])
def test_fuzzed_controller_drops_exactly_the_corrupt_inputs_and_keeps_every_torque_in_its_limit(probe, idx):
    m = probe.m
    probe.start('controller_node')
    rng = np.random.default_rng(1)
    led = Ledger(probe)
    k = 0
    todo: list[str] = []           # the valid messages step k still needs

    def new_step():
        todo[:] = ['/joint_states', '/vslam/pose'] + (['/vslam/status'] if k % 10 == 0 else [])
        rng.shuffle(todo)

    def valid(topic):
        ns = k * MS
        if topic == '/joint_states':
            q = np.clip(Q0 + rng.normal(size=6) * 0.05, ROBOT.q_lower, ROBOT.q_upper)
            dq = rng.normal(size=6) * 0.05
            if rng.random() < 0.02:                          # finite, so accepted, however absurd
                (q if rng.random() < 0.5 else dq)[int(rng.integers(6))] = rng.choice((1e300, -1e300))
            names, vals, _ = _joints(rng, {'position': q, 'velocity': dq}, corrupt=False)
            msg = m.make_joint_state(ns, names, vals['position'], vals['velocity'])
        elif topic == '/vslam/pose':
            msg, _, _ = _pose(m, rng, ns, corrupt=False, p=P0 + rng.normal(size=3) * 0.01)
        else:
            msg, _ = _observer_status(m, rng, ns, corrupt=False)
        assert led.send(topic, msg, []) is None

    def corrupt(topic):
        content = rng.random() < 0.6
        ns = k * MS if rng.random() < 0.7 else (k + int(rng.integers(1, 100))) * MS
        if topic == '/joint_states':
            q, dq = Q0 + rng.normal(size=6) * 0.05, rng.normal(size=6) * 0.05
            names, vals, faults = _joints(rng, {'position': q, 'velocity': dq}, content)
            msg = m.make_joint_state(ns, names, vals['position'], vals['velocity'])
            reason = 'malformed' if faults else None
        elif topic == '/vslam/pose':
            msg, cf, wrong = _pose(m, rng, ns, corrupt=content)
            faults = cf + (['wrong_frame'] if wrong else [])
            reason = 'malformed' if cf else 'wrong_frame' if wrong else None
        else:
            msg, faults = _observer_status(m, rng, ns, corrupt=content)
            reason = 'malformed' if faults else None
        if not faults or rng.random() < 0.3:
            ns, fault = led.bad_stamp(rng, topic)
            m.fill_stamp(msg.header.stamp, ns)
            faults.append(fault)
        assert led.send(topic, msg, faults, reason) is not None

    new_step()
    while True:
        if led.sent >= N_MESSAGES - 40 and not todo and (k - 1) % 10 == 0:
            break                  # the last step sent was a camera step: its status accounts for everything
        if led.sent < N_MESSAGES - 40 and rng.random() < 0.4:
            corrupt(rng.choice(['/joint_states'] * 6 + ['/vslam/pose'] * 3 + ['/vslam/status']))
        else:
            if not todo:
                new_step()
            valid(todo.pop())
            if not todo:
                k += 1
        if led.sent % BATCH == 0 and k > 0:
            _until(probe, lambda ns=(k - 1) * MS: _last_stamp(probe, '/effort_command') == ns,
                   f'/effort_command at step {k - 1}', led, ('/controller/status', 'vslam_controller'))
    last = k - 1
    st = probe.wait_for('/controller/status', lambda x: _stamp(x) == last * MS)
    vals = m.status_values(st, 'vslam_controller')
    assert N_MESSAGES - 40 <= led.sent <= N_MESSAGES

    led.check(_drops(vals), [f'/joint_states:{f}' for f in ('missing_joint', 'unknown_joint', 'repeated_joint',
                                                             'value_count', 'nonfinite', 'stamp_negative',
                                                             'stamp_repeated', 'stamp_older')]
              + [f'/vslam/pose:{f}' for f in ('nonfinite_position', 'zero_quaternion', 'tiny_quaternion',
                                               'nonfinite_quaternion', 'wrong_frame', 'stamp_repeated')]
              + [f'/vslam/status:{f}' for f in ('other_status', 'bad_potential', 'bad_measurements',
                                                 'stamp_repeated')])
    assert np.array_equal(m.parse_floats(vals['effort_limits']), TAU_MAX)
    _until(probe, lambda: _last_stamp(probe, '/effort_command') == last * MS, 'the last torque')
    cmds = probe.received['/effort_command']
    assert [_stamp(c) // MS for c in cmds] == list(range(k))              # every step answered, once
    efforts = np.array([m.joint_vector(c, 'effort', NAMES) for c in cmds])
    assert all(list(c.name) == NAMES for c in cmds)
    assert np.all(np.isfinite(efforts))
    assert np.all(np.abs(efforts) <= TAU_MAX), np.max(np.abs(efforts) / TAU_MAX, axis=0)   # each joint's own limit


# --------------------------------------------------------------------------- observer_node
def _twist(m, rng, ns, corrupt):
    """/ee_twist; with ``corrupt`` 1-3 faults: a non-finite component (malformed), one beyond 1e3 (implausible),
    a wrong frame. Returns (msg, faults, reason of the content and frame checks in the node's order)."""
    z = rng.normal(size=6) * 0.05
    faults = []
    if corrupt:
        faults = list(rng.choice(['nonfinite', 'implausible', 'wrong_frame'], size=int(rng.integers(1, 4)),
                                 replace=False))
        if 'implausible' in faults:
            z[int(rng.integers(6))] = rng.choice((2e3, -5e3, 1e300, -1e300))
        if 'nonfinite' in faults:
            z[int(rng.integers(6))] = rng.choice(NONFINITE)
    frame = rng.choice(('tool0', 'base_link', '')) if 'wrong_frame' in faults else 'camera'
    reason = next((r for f, r in (('nonfinite', 'malformed'), ('implausible', 'implausible'),
                                  ('wrong_frame', 'wrong_frame')) if f in faults), None)
    return m.make_twist_stamped(ns, frame, z), faults, reason


CLOUD_MALFORMED = ('missing_field', 'float32_field', 'id_not_integer', 'big_endian', 'truncated', 'zero_point_step',
                   'repeated_id', 'nonfinite_point')


def _cloud(m, rng, ns, corrupt):
    """/landmarks; with ``corrupt`` 1-3 faults: the malformed ones of messages.point_cloud_to_arrays, a point beyond
    1e4 m (implausible), a wrong frame. Valid ones may be empty or carry uint32 ids.
    Returns (msg, faults, reason of the content and frame checks in the node's order)."""
    ids, pts = _camera_points(rng)
    faults = []
    if corrupt:
        kinds = list(CLOUD_MALFORMED) + ['implausible', 'wrong_frame']
        faults = list(rng.choice(kinds, size=int(rng.integers(1, 4)), replace=False))
        if len(ids) < 2:
            ids, pts = np.array([100, 101]), (ANCHORS[:2] - P0) @ R0
    elif rng.random() < 0.05:
        ids, pts = ids[:0], pts[:0]
    pts = np.array(pts)
    if 'implausible' in faults:
        pts[int(rng.integers(len(pts))), int(rng.integers(3))] = rng.choice((2e4, -1e6, 1e300))
    if 'nonfinite_point' in faults:
        pts[int(rng.integers(len(pts))), int(rng.integers(3))] = rng.choice(NONFINITE)
    if 'repeated_id' in faults:
        i, j = rng.choice(len(ids), size=2, replace=False)
        ids = ids.copy()
        ids[i] = ids[j]
    msg = m.make_point_cloud(ns, rng.choice(('base_link', 'tool0', '')) if 'wrong_frame' in faults else 'camera',
                             ids, pts)
    if not corrupt and rng.random() < 0.1:
        msg.fields[3].datatype = 6                           # uint32 ids: accepted
    if 'missing_field' in faults:
        drop = int(rng.integers(4))
        msg.fields = [f for i, f in enumerate(msg.fields) if i != drop]
    if 'float32_field' in faults:
        msg.fields[int(rng.integers(min(3, len(msg.fields))))].datatype = 7
    if 'id_not_integer' in faults:
        for f in msg.fields:
            if f.name == 'id':
                f.datatype = 8
        if not any(f.name == 'id' for f in msg.fields):
            faults.remove('id_not_integer')                  # already without an id field: still malformed
    if 'big_endian' in faults:
        msg.is_bigendian = True
    if 'truncated' in faults:
        msg.data = bytes(msg.data)[: int(rng.integers(0, len(msg.data)))]
    if 'zero_point_step' in faults:
        msg.point_step = 0
    malformed = any(f in CLOUD_MALFORMED for f in faults)
    reason = 'malformed' if malformed else 'implausible' if 'implausible' in faults else \
        'wrong_frame' if 'wrong_frame' in faults else None
    return msg, faults, reason


@pytest.mark.parametrize('idx', [12])
def test_fuzzed_observer_drops_exactly_the_corrupt_inputs_and_keeps_a_finite_estimate(probe, idx):
    m = probe.m
    probe.start('observer_node', '-p', 'observer_node:mode:=realtime')
    rng = np.random.default_rng(2)
    led = Ledger(probe)
    dt = 1.0 / 1000.0
    accepted = {'/ee_twist': [], '/landmarks': []}

    def next_ns(topic):
        last = led.last.get(topic)
        return 0 if last is None else last + MS * int(rng.integers(1, 3))

    def send(topic, corrupt_it):
        maker = _twist if topic == '/ee_twist' else _cloud
        ns = next_ns(topic)
        msg, faults, reason = maker(m, rng, ns, corrupt_it and rng.random() < 0.6)
        if corrupt_it and (not faults or rng.random() < 0.3):
            ns, fault = led.bad_stamp(rng, topic)
            m.fill_stamp(msg.header.stamp, ns)
            faults.append(fault)
        if led.send(topic, msg, faults, reason) is None:
            assert not faults
            accepted[topic].append(ns)
        else:
            assert faults

    def sync():
        """A valid twist and cloud, and their answers: a pose at the twist's stamp, a status for the frame."""
        send('/ee_twist', False)
        send('/landmarks', False)
        t, j = accepted['/ee_twist'][-1], accepted['/landmarks'][-1] // MS
        status = ('/vslam/status', 'vslam_observer')
        _until(probe, lambda: _last_stamp(probe, '/vslam/pose') == t, f'/vslam/pose at {t}', led, status)
        _until(probe, lambda: probe.received['/vslam/status'] and m.parse_float(m.status_values(
            probe.received['/vslam/status'][-1], 'vslam_observer')['frame_stamp_s']) == j * dt, f'status of frame {j}',
            led, status)

    while led.sent < N_MESSAGES - 2:
        send('/ee_twist' if rng.random() < 0.75 else '/landmarks', rng.random() < 0.45)
        if led.sent % BATCH == 0:
            sync()
    sync()
    vals = m.status_values(probe.received['/vslam/status'][-1], 'vslam_observer')
    assert led.sent == N_MESSAGES

    drops = _drops(vals)
    rejected = drops.pop('/landmarks:nonfinite_result', 0)         # accepted, then refused by the estimator
    led.check(drops, [f'/ee_twist:{f}' for f in ('nonfinite', 'implausible', 'wrong_frame', 'stamp_negative',
                                                  'stamp_repeated', 'stamp_older')]
              + [f'/landmarks:{f}' for f in CLOUD_MALFORMED + ('implausible', 'wrong_frame', 'stamp_repeated')])
    statuses = probe.received['/vslam/status']
    assert len(statuses) + rejected == len(accepted['/landmarks'])   # one status per frame used
    poses = probe.received['/vslam/pose']
    assert [_stamp(p) for p in poses] == accepted['/ee_twist']         # one pose per twist used, at its stamp
    for msg in poses:
        R, p = m.pose_to_arrays(msg.pose)                              # raises on a non-finite pose
        assert np.all(np.isfinite(R)) and np.all(np.abs(p) < 1e6)


# --------------------------------------------------------------------------- landmark_node
@pytest.mark.parametrize('idx', [13])
def test_fuzzed_landmark_node_drops_exactly_the_corrupt_poses(probe, landmark_node, idx):
    m = probe.m
    topic = '/ground_truth/ee_pose'
    rng = np.random.default_rng(3)
    led = Ledger(probe)
    frames = []                    # the stamps a frame must be published for

    def next_k(camera=None):
        last = led.last.get(topic)
        k = -1 if last is None else last // MS
        if camera or (camera is None and rng.random() < 0.2):
            return (k // 10 + 1) * 10                        # the next camera step
        return k + int(rng.integers(1, 10))

    def send(corrupt):
        k = next_k()
        msg, content, wrong = _pose(m, rng, k * MS, corrupt and rng.random() < 0.6, p=P0 + rng.normal(size=3) * 0.01)
        faults = content + (['wrong_frame'] if wrong else [])
        if corrupt and (not faults or rng.random() < 0.3):
            ns, fault = led.bad_stamp(rng, topic)
            m.fill_stamp(msg.header.stamp, ns)
            faults.append(fault)
        # The node's order: frame, stamp; then, on camera steps only (the pose is not read on the others),
        # the pose itself. A malformed pose on a camera step has used up its stamp.
        reason = led.send(topic, msg, faults, 'wrong_frame' if wrong else None)
        if reason is None and k % 10 == 0:
            if content:
                led.expected[f'{topic}:malformed'] += 1
            else:
                frames.append(k * MS)
        return reason

    def sync():
        k = next_k(camera=True)
        assert led.send(topic, _pose(m, rng, k * MS, False)[0], []) is None
        frames.append(k * MS)
        _until(probe, lambda: _last_stamp(probe, '/landmarks') == k * MS,
               lambda: f'/landmarks at step {k} (gate counts {dict(landmark_node.gate.drops)})', led)

    while led.sent < N_MESSAGES - 1:
        send(rng.random() < 0.45)
        if led.sent % BATCH == 0:
            sync()
    sync()
    assert led.sent == N_MESSAGES
    led.check(dict(landmark_node.gate.drops), [f'{topic}:{f}' for f in (
        'nonfinite_position', 'zero_quaternion', 'tiny_quaternion', 'nonfinite_quaternion', 'wrong_frame',
        'stamp_negative', 'stamp_repeated', 'stamp_older')])
    clouds = probe.received['/landmarks']
    assert [_stamp(c) for c in clouds] == frames                     # a frame for each camera pose used, only
    for msg in clouds:
        ids, pts = m.point_cloud_to_arrays(msg)                      # raises on NaN points or repeated ids
        assert msg.header.frame_id == 'camera'
