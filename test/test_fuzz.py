"""Fuzzed input: 10,000 random and corrupted messages per node never crash it and never yield a non-finite output."""

import numpy as np
import pytest

NAMES = ['slew', 'lift', 'tilt', 'wrist_yaw', 'wrist_pitch', 'wrist_roll']
Q0 = np.array([0.0, -0.9, 1.2, 0.0, -0.3, 0.0])
N_MESSAGES = 10_000
BAD = (np.nan, np.inf, -np.inf, 1e300, -1e300)


def _value(rng, good):
    return rng.choice(BAD) if rng.random() < 0.3 else good


def _stamp(rng, k):
    r = rng.random()
    if r < 0.1:
        return max(k - int(rng.integers(1, 50)), 0)     # out of order
    if r < 0.2:
        return k                                         # duplicate
    return k + 1


def _names(rng):
    r = rng.random()
    if r < 0.1:
        return NAMES[:-1]
    if r < 0.2:
        return NAMES[:-1] + ['gripper']
    if r < 0.3:
        return list(rng.permutation(NAMES))
    return list(NAMES)


def _joint_state(m, rng, k, field):
    names = _names(rng)
    n = len(names) + (int(rng.integers(-1, 2)) if rng.random() < 0.1 else 0)
    vals = [float(_value(rng, g)) for g in (Q0[:1].tolist() * n)]
    kw = {'position': vals, 'velocity': [float(_value(rng, 0.0)) for _ in range(n)]} if field == 'state' else \
        {'effort': [float(_value(rng, rng.normal() * 100)) for _ in range(n)]}
    return m.make_joint_state(k * 1_000_000, names, **kw)


def _pose(m, rng, k, frame='base_link'):
    R = np.eye(3)
    p = np.array([3.0, 0.0, 1.3])
    msg = m.make_pose_stamped(k * 1_000_000, frame if rng.random() > 0.1 else 'map', R, p)
    if rng.random() < 0.3:
        setattr(msg.pose.position, 'xyz'[int(rng.integers(3))], float(rng.choice(BAD)))
    if rng.random() < 0.1:
        msg.pose.orientation.x = msg.pose.orientation.y = msg.pose.orientation.z = msg.pose.orientation.w = 0.0
    return msg


def _cloud(m, rng, k):
    n = int(rng.integers(0, 30))
    ids = rng.integers(0, 120, n)
    pts = rng.normal(size=(n, 3)) + [0, 0, 2]
    if rng.random() < 0.2 and n:
        pts[int(rng.integers(n)), int(rng.integers(3))] = rng.choice(BAD)
    msg = m.make_point_cloud(k * 1_000_000, 'camera' if rng.random() > 0.1 else 'base_link', ids, pts)
    r = rng.random()
    if r < 0.1:
        msg.fields = msg.fields[:2]                               # missing field
    elif r < 0.2:
        msg.fields[0].datatype = 7                                # float32 instead of float64
    elif r < 0.3:
        msg.data = bytes(msg.data)[: len(msg.data) // 2]          # truncated
    elif r < 0.35:
        msg.point_step = 0
    return msg


def _status(m, rng, k):
    vals = {'potential': float(_value(rng, abs(rng.normal()))), 'measurements': int(rng.integers(-2, 30))}
    name = 'vslam_observer' if rng.random() > 0.1 else 'other'
    return m.make_status(k * 1_000_000, name, vals)


def _flood(probe, makers, rng):
    k = 0
    for i in range(N_MESSAGES):
        topic, make = makers[int(rng.integers(len(makers)))]
        k = _stamp(rng, k)
        probe.pubs[topic].publish(make(k))
        if i % 200 == 0:
            probe.spin(0.0)
    probe.spin(2.0)
    assert probe.proc.poll() is None, probe.proc.communicate()[1]


def _finite_efforts(probe, m):
    efforts = [np.asarray(msg.effort, dtype=float) for msg in probe.received['/effort_command']]
    assert efforts, 'no torque was published'
    assert all(np.all(np.isfinite(e)) and len(e) == 6 for e in efforts)
    return efforts


@pytest.mark.parametrize('idx', [11])
def test_fuzzed_controller_never_publishes_a_non_finite_torque(probe, idx):
    m = probe.m
    probe.start('controller_node', '-p', 'controller_node:mode:=realtime')
    probe.spin(1.5)
    rng = np.random.default_rng(1)
    makers = [('/joint_states', lambda k: _joint_state(m, rng, k, 'state'))] * 6 + \
             [('/vslam/pose', lambda k: _pose(m, rng, k))] * 3 + [('/vslam/status', lambda k: _status(m, rng, k))]
    _flood(probe, makers, rng)
    efforts = _finite_efforts(probe, m)
    assert np.max(np.abs(np.vstack(efforts))) <= 40000.0      # never beyond the URDF effort limits


@pytest.mark.parametrize('idx', [12])
def test_fuzzed_observer_keeps_a_finite_estimate(probe, idx):
    m = probe.m
    probe.start('observer_node', '-p', 'observer_node:mode:=realtime')
    probe.spin(1.5)
    rng = np.random.default_rng(2)

    def twist(k):
        z = np.array([_value(rng, rng.normal() * 0.1) for _ in range(6)], dtype=float)
        return m.make_twist_stamped(k * 1_000_000, 'camera' if rng.random() > 0.1 else 'tool0', z)
    makers = [('/ee_twist', twist)] * 3 + [('/landmarks', lambda k: _cloud(m, rng, k))]
    _flood(probe, makers, rng)
    poses = probe.received['/vslam/pose']
    assert poses
    for msg in poses:
        R, p = m.pose_to_arrays(msg.pose)                        # raises on a non-finite pose
        assert np.all(np.isfinite(R)) and np.all(np.abs(p) < 1e6)


@pytest.mark.parametrize('idx', [13])
def test_fuzzed_landmark_node_publishes_only_valid_clouds(probe, idx):
    m = probe.m
    probe.start('landmark_node')
    probe.spin(1.5)
    rng = np.random.default_rng(3)
    _flood(probe, [('/ground_truth/ee_pose', lambda k: _pose(m, rng, 10 * k))], rng)
    clouds = probe.received['/landmarks']
    assert clouds
    for msg in clouds:
        ids, pts = m.point_cloud_to_arrays(msg)                  # raises on NaN points or duplicate ids
        assert msg.header.frame_id == 'camera'


@pytest.mark.parametrize('idx', [14])
def test_fuzzed_simulator_keeps_the_arm_finite(probe, idx):
    m = probe.m
    probe.start('simulator_node', '-p', 'simulator_node:mode:=realtime', '-p', 'simulator_node:duration_s:=1000.0')
    probe.wait_for('/joint_states')
    rng = np.random.default_rng(4)
    _flood(probe, [('/effort_command', lambda k: _joint_state(m, rng, k, 'effort'))], rng)
    states = probe.received['/joint_states']
    assert len(states) > 100
    for msg in states[-50:]:
        q = m.joint_vector(msg, 'position', NAMES)
        assert np.all(np.isfinite(q))
