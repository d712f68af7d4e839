"""One corrupted input at a time: the node drops it, counts it under exactly its ``topic:reason``, and no other
counter moves (node_common.InputGate; the counts are in each node's status as dropped_messages and drops).

Each node process starts once; its cases run one after another as subtests. A case sends the bad message, then
the valid traffic that makes the node publish its next status (lockstep: up to the next camera step; the observer,
realtime: one twist and one frame, each answered), and compares that status's counts with the previous one's.
The messages of one topic arrive in order, so when the answer to the valid message after the bad one has come, the
bad one has been handled. landmark_node has no status topic: it runs in this process and its gate is read.
"""

from pathlib import Path

import numpy as np
import pytest

NAMES = ['slew', 'lift', 'tilt', 'wrist_yaw', 'wrist_pitch', 'wrist_roll']
Q0 = np.array([0.0, -0.9, 1.2, 0.0, -0.3, 0.0])
MS = 1_000_000
ZERO = np.zeros(6)
PARAMS = str(Path(__file__).resolve().parents[1] / 'config' / 'paper.yaml')
ANCHORS = np.array([[5.0, -1.0, 0.5], [5.5, 1.0, 0.7], [4.8, 0.3, 2.3], [6.0, -0.4, 1.8]])


def _camera_pose():
    from vslam_control.config import load_scenario
    from vslam_control.simulation import build_robot
    return build_robot(load_scenario('paper.yaml')).camera_pose(Q0)


R0, P0 = _camera_pose()


def _stamp(msg):
    return msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec


def _values(m, msg, name):
    vals = m.status_values(msg, name)
    assert vals is not None
    plain = {k: v for k, v in vals.items() if v.startswith('np.') or v in ('True', 'False')}
    assert not plain, f'values not written as plain numbers / true / false: {plain}'
    return vals


def _drops(vals):
    """The status's drops as a dict, checked against its dropped_messages total."""
    from vslam_control.ros.messages import parse_drops

    out = parse_drops(vals['drops'])
    assert sum(out.values()) == int(vals['dropped_messages'])
    return out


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
            moved = {k: after.get(k, 0) - before.get(k, 0) for k in set(after) | set(before)}
            moved = {k: v for k, v in moved.items() if v}
            assert moved == ({expected: 1} if expected else {})


def _joint_state(m, ns, names=NAMES, **fields):
    return m.make_joint_state(ns, names, **fields)


# --------------------------------------------------------------------------- simulator_node (lockstep)
@pytest.mark.parametrize('idx', [21])
def test_simulator_node_counts_each_dropped_command(probe, idx, subtests):
    m = probe.m
    topic = '/effort_command'
    probe.start('simulator_node', '-p', 'simulator_node:duration_s:=1000.0')
    probe.wait_for('/joint_states', lambda x: _stamp(x) == 0)
    step = [0]                                   # the step the simulator waits for

    def send(ns, names=NAMES, effort=ZERO):
        probe.pubs[topic].publish(_joint_state(m, ns, names, effort=effort))

    def counts():
        """Valid commands up to the next status (every 10th step); its drops."""
        while True:
            send(step[0] * MS)
            step[0] += 1
            if step[0] % 10 == 0:
                break
        st = probe.wait_for('/simulator/status', lambda x: _stamp(x) == step[0] * MS)
        return _drops(_values(m, st, 'vslam_simulator'))

    def k():
        return step[0] * MS

    cases = Cases(subtests, counts)
    nan, inf = ZERO.copy(), ZERO.copy()
    nan[2], inf[5] = np.nan, -np.inf
    cases.run('a NaN torque', f'{topic}:malformed', lambda: send(k(), effort=nan))
    cases.run('an infinite torque', f'{topic}:malformed', lambda: send(k(), effort=inf))
    cases.run('five torques for six joints', f'{topic}:malformed', lambda: send(k(), effort=ZERO[:5]))
    cases.run('an unknown joint', f'{topic}:malformed', lambda: send(k(), NAMES[:5] + ['gripper'], ZERO))
    cases.run('an extra joint', f'{topic}:malformed', lambda: send(k(), NAMES + ['gripper'], np.zeros(7)))
    cases.run('a missing joint', f'{topic}:malformed', lambda: send(k(), NAMES[1:], ZERO[1:]))
    cases.run('a joint named twice', f'{topic}:malformed', lambda: send(k(), NAMES[:5] + ['slew'], ZERO))
    cases.run('the last stamp again', f'{topic}:duplicate_stamp', lambda: send(k() - MS))
    cases.run('an older stamp', f'{topic}:out_of_order', lambda: send(k() - 5 * MS))
    cases.run('a negative stamp', f'{topic}:negative_stamp', lambda: send(-3 * MS))
    cases.run('a NaN torque with an older stamp: malformed first', f'{topic}:malformed',
              lambda: send(k() - 5 * MS, effort=nan))

    def permuted():
        tau = np.array([100.0, -200.0, 300.0, -40.0, 5.0, -6.0])
        order = [5, 3, 1, 0, 2, 4]
        send(k(), [NAMES[i] for i in order], tau[order])
        step[0] += 1
        js = probe.wait_for('/joint_states', lambda x: _stamp(x) == step[0] * MS)
        assert np.array_equal(m.joint_vector(js, 'effort', NAMES), tau)   # applied joint by joint, by name
    cases.run('joints in another order: used, not dropped', None, permuted)


# --------------------------------------------------------------------------- controller_node (lockstep)
@pytest.mark.parametrize('idx', [22])
def test_controller_node_counts_each_dropped_input(probe, idx, subtests):
    m = probe.m
    probe.start('controller_node')
    step = [0]

    def joints(ns, names=NAMES, position=Q0, velocity=ZERO):
        probe.pubs['/joint_states'].publish(_joint_state(m, ns, names, position=position, velocity=velocity))

    def pose(ns, frame='base_link', p=P0, scale=1.0):
        msg = m.make_pose_stamped(ns, frame, R0, p)
        o = msg.pose.orientation
        o.x, o.y, o.z, o.w = (scale * v for v in (o.x, o.y, o.z, o.w))
        probe.pubs['/vslam/pose'].publish(msg)

    def status(ns, name='vslam_observer', potential=1e-9, measurements=24):
        probe.pubs['/vslam/status'].publish(m.make_status(ns, name, {'potential': potential,
                                                                     'measurements': measurements}))

    def counts():
        """Valid steps up to the next camera step, whose answer comes with a status; its drops."""
        while True:
            k = step[0]
            joints(k * MS)
            pose(k * MS)
            if k % 10 == 0:
                status(k * MS)
            step[0] += 1
            if k % 10 == 0:
                break
        st = probe.wait_for('/controller/status', lambda x: _stamp(x) == k * MS)
        return _drops(_values(m, st, 'vslam_controller'))

    def k():
        return step[0] * MS

    def last_camera():
        return (step[0] - 1) // 10 * 10 * MS

    cases = Cases(subtests, counts)
    js, ps, vs = '/joint_states', '/vslam/pose', '/vslam/status'
    nan_q, inf_v = Q0.copy(), ZERO.copy()
    nan_q[1], inf_v[4] = np.nan, np.inf
    cases.run('joint states: an unknown joint', f'{js}:malformed', lambda: joints(k(), NAMES[:5] + ['gripper']))
    cases.run('joint states: an extra joint', f'{js}:malformed',
              lambda: joints(k(), NAMES + ['gripper'], np.r_[Q0, 0.0], np.zeros(7)))
    cases.run('joint states: a missing joint', f'{js}:malformed', lambda: joints(k(), NAMES[:5], Q0[:5], ZERO[:5]))
    cases.run('joint states: a NaN position', f'{js}:malformed', lambda: joints(k(), position=nan_q))
    cases.run('joint states: an infinite velocity', f'{js}:malformed', lambda: joints(k(), velocity=inf_v))
    cases.run('joint states: no velocities', f'{js}:malformed', lambda: joints(k(), velocity=[]))
    cases.run('joint states: the last stamp again', f'{js}:duplicate_stamp', lambda: joints(k() - MS))
    cases.run('joint states: an older stamp', f'{js}:out_of_order', lambda: joints(k() - 4 * MS))
    cases.run('joint states: a negative stamp', f'{js}:negative_stamp', lambda: joints(-MS))
    cases.run('joint states: NaN and the last stamp: malformed first', f'{js}:malformed',
              lambda: joints(k() - MS, position=nan_q))
    cases.run('pose: frame map instead of base_link', f'{ps}:wrong_frame', lambda: pose(k(), 'map'))
    cases.run('pose: a NaN position', f'{ps}:malformed', lambda: pose(k(), p=P0 + [np.nan, 0, 0]))
    cases.run('pose: a zero quaternion', f'{ps}:malformed', lambda: pose(k(), scale=0.0))
    cases.run('pose: wrong frame and NaN: malformed first', f'{ps}:malformed',
              lambda: pose(k(), 'map', p=P0 + [0, np.inf, 0]))
    cases.run('pose: wrong frame and the last stamp: wrong_frame first', f'{ps}:wrong_frame',
              lambda: pose(k() - MS, 'map'))
    cases.run('pose: the last stamp again', f'{ps}:duplicate_stamp', lambda: pose(k() - MS))
    cases.run('pose: an older stamp', f'{ps}:out_of_order', lambda: pose(k() - 3 * MS))
    cases.run('observer status: another status name', f'{vs}:malformed', lambda: status(k(), 'vslam_controller'))
    cases.run('observer status: a NaN potential', f'{vs}:malformed', lambda: status(k(), potential=float('nan')))
    cases.run('observer status: a negative count', f'{vs}:malformed', lambda: status(k(), measurements=-1))
    cases.run('observer status: the last stamp again', f'{vs}:duplicate_stamp', lambda: status(last_camera()))

    def permuted():
        """This step's valid inputs, the joints listed in reverse: answered like any other step."""
        n = step[0]
        joints(k(), NAMES[::-1], Q0[::-1], ZERO)
        pose(k())
        step[0] += 1
        probe.wait_for('/effort_command', lambda x: _stamp(x) == n * MS)
    cases.run('joint states in another order: used, not dropped', None, permuted)


# --------------------------------------------------------------------------- observer_node (realtime)
@pytest.mark.parametrize('idx', [23])
def test_observer_node_counts_each_dropped_input(probe, idx, subtests):
    m = probe.m
    probe.start('observer_node', '-p', 'observer_node:mode:=realtime')
    dt = 1.0 / 1000.0
    last = {'/ee_twist': -1, '/landmarks': -1}       # the last step accepted on each topic

    def twist(k, z=ZERO, frame='camera'):
        probe.pubs['/ee_twist'].publish(m.make_twist_stamped(k * MS, frame, z))

    def cloud(k, frame='camera', ids=None, pts=None, edit=None):
        if ids is None:
            ids, pts = np.array([100, 101, 102, 103]), (ANCHORS - P0) @ R0
        msg = m.make_point_cloud(k * MS, frame, ids, pts)
        if edit is not None:
            edit(msg)
        probe.pubs['/landmarks'].publish(msg)

    def counts():
        """A valid twist (answered with a pose) and frame (answered with a status); the status's drops."""
        for topic in last:
            last[topic] += 1
        kt, kc = last['/ee_twist'], last['/landmarks']
        twist(kt)
        probe.wait_for('/vslam/pose', lambda x: _stamp(x) == kt * MS)
        cloud(kc)
        st = probe.wait_for('/vslam/status', lambda x: m.parse_float(
            m.status_values(x, 'vslam_observer')['frame_stamp_s']) == kc * dt)
        return _drops(_values(m, st, 'vslam_observer'))

    def nt():
        return last['/ee_twist'] + 1

    def nc():
        return last['/landmarks'] + 1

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

    pts = (ANCHORS - P0) @ R0
    cases = Cases(subtests, counts)
    tw, lm = '/ee_twist', '/landmarks'
    cases.run('twist: NaN', f'{tw}:malformed', lambda: twist(nt(), z(0, np.nan)))
    cases.run('twist: infinite', f'{tw}:malformed', lambda: twist(nt(), z(4, -np.inf)))
    cases.run('twist: 2000 rad/s', f'{tw}:implausible', lambda: twist(nt(), z(1, 2e3)))
    cases.run('twist: 1e300 m/s', f'{tw}:implausible', lambda: twist(nt(), z(5, 1e300)))
    cases.run('twist: frame tool0 instead of camera', f'{tw}:wrong_frame', lambda: twist(nt(), frame='tool0'))
    cases.run('twist: the last stamp again', f'{tw}:duplicate_stamp', lambda: twist(nt() - 1))
    cases.run('twist: an older stamp', f'{tw}:out_of_order', lambda: twist(nt() - 2))
    cases.run('twist: a negative stamp', f'{tw}:negative_stamp', lambda: twist(-5))
    cases.run('twist: NaN in the wrong frame: malformed first', f'{tw}:malformed',
              lambda: twist(nt(), z(0, np.nan), 'tool0'))
    cases.run('twist: 1e300 in the wrong frame: implausible first', f'{tw}:implausible',
              lambda: twist(nt(), z(0, 1e300), 'tool0'))
    cases.run('twist: the last stamp in the wrong frame: wrong_frame first', f'{tw}:wrong_frame',
              lambda: twist(nt() - 1, frame='tool0'))
    cases.run('cloud: no z field', f'{lm}:malformed',
              lambda: cloud(nc(), edit=lambda msg: setattr(msg, 'fields', [f for f in msg.fields if f.name != 'z'])))
    cases.run('cloud: x as float32', f'{lm}:malformed', lambda: cloud(nc(), edit=field('x', datatype=7)))
    cases.run('cloud: ids as float64', f'{lm}:malformed', lambda: cloud(nc(), edit=field('id', datatype=8)))
    cases.run('cloud: truncated data', f'{lm}:malformed',
              lambda: cloud(nc(), edit=lambda msg: setattr(msg, 'data', bytes(msg.data)[:-8])))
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
    cases.run('cloud: the last stamp again', f'{lm}:duplicate_stamp', lambda: cloud(nc() - 1))
    cases.run('cloud: an older stamp', f'{lm}:out_of_order', lambda: cloud(nc() - 2))
    cases.run('cloud: a negative stamp', f'{lm}:negative_stamp', lambda: cloud(-1))
    cases.run('cloud: a NaN point in the wrong frame: malformed first', f'{lm}:malformed',
              lambda: cloud(nc(), 'base_link', ids, off(3, 0, np.nan)))
    cases.run('cloud: a far point in the wrong frame: implausible first', f'{lm}:implausible',
              lambda: cloud(nc(), 'base_link', ids, pts * 1e4))
    cases.run('cloud: empty, uint32 ids: used, not dropped', None,
              lambda: cloud(nc(), ids=np.zeros(0, dtype=int), pts=np.zeros((0, 3)), edit=field('id', datatype=6)))


# --------------------------------------------------------------------------- landmark_node (in this process)
@pytest.mark.parametrize('idx', [24])
def test_landmark_node_counts_each_dropped_pose(probe, landmark_node, idx, subtests):
    import time

    m = probe.m
    topic = '/ground_truth/ee_pose'
    step = [-10]                                   # the last camera step a pose was accepted for

    def pose(k, frame='base_link', p=P0, scale=1.0):
        msg = m.make_pose_stamped(k * MS, frame, R0, p)
        o = msg.pose.orientation
        o.x, o.y, o.z, o.w = (scale * v for v in (o.x, o.y, o.z, o.w))
        probe.pubs[topic].publish(msg)

    def frames_at(ns):
        return sum(_stamp(c) == ns for c in probe.received['/landmarks'])

    def counts():
        """A valid pose on the next camera step; once its frame is out, the gate's counts."""
        step[0] += 10
        ns = step[0] * MS
        pose(step[0])
        t0 = time.monotonic()
        while not frames_at(ns):
            assert time.monotonic() - t0 < 30.0, f'no /landmarks at {ns}'
            probe.spin(0.0)
        assert frames_at(ns) == 1
        return dict(landmark_node.gate.drops)

    def next_camera():
        return step[0] + 10

    def consumed(k):
        """The bad pose used up camera step k (its stamp was accepted): the next valid one comes after it."""
        step[0] = k

    cases = Cases(subtests, counts)
    cases.run('frame map instead of base_link', f'{topic}:wrong_frame', lambda: pose(next_camera(), 'map'))
    cases.run('the last stamp again', f'{topic}:duplicate_stamp', lambda: pose(step[0]))
    cases.run('an older stamp', f'{topic}:out_of_order', lambda: pose(step[0] - 3))
    cases.run('a negative stamp', f'{topic}:negative_stamp', lambda: pose(-10))
    cases.run('the last stamp in the wrong frame: wrong_frame first', f'{topic}:wrong_frame',
              lambda: pose(step[0], 'camera'))

    def malformed(**kw):
        k = next_camera()
        pose(k, **kw)
        consumed(k)
    cases.run('a NaN position on a camera step', f'{topic}:malformed', lambda: malformed(p=P0 + [np.nan, 0, 0]))
    cases.run('a zero quaternion on a camera step', f'{topic}:malformed', lambda: malformed(scale=0.0))
    cases.run('a NaN position between camera steps: not read, not counted', None,
              lambda: pose(step[0] + 5, p=P0 + [np.nan, 0, 0]))
    for msg in probe.received['/landmarks']:
        assert msg.header.frame_id == 'camera' and len(m.point_cloud_to_arrays(msg)[0]) > 0
