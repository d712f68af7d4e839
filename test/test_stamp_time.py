"""The realtime time base (issue 25): every time from the stamps, on whatever clock stamps them.

ROS-free parts: the stamp-keyed pose history that applies a frame at its own time between two twists
(world/latency.DelayedCorrection, spec §12), the per-topic stamp window with its clock-jump detection
(ros/input_gate.StampWindow), the rehearsed arm's update times and joint list (world/arm_clock)."""

import copy
import logging
from types import SimpleNamespace

import numpy as np
import pytest

from vslam_control.contract import messages as m
from vslam_control.method import kernels_observer
from vslam_control.ros.input_gate import CLOCK_JUMP_MESSAGES, InputGate, StampWindow, WallBound
from vslam_control.scenario.components import build_landmark_sensor, build_observer
from vslam_control.scenario.schema import load_scenario
from vslam_control.world.arm_clock import JointStateLayout, UpdateSchedule
from vslam_control.world.latency import DelayedCorrection

EPOCH_NS = 1_798_000_000_123_456_789          # an arm's ROS time: the system clock, not 0
PERIOD_NS = 2_000_000                         # 500 Hz


def _jittered_stamps(rng, n, sigma_ns=100_000):
    return EPOCH_NS + np.arange(n) * PERIOD_NS + np.clip(rng.normal(0, sigma_ns, n), -PERIOD_NS / 3,
                                                         PERIOD_NS / 3).astype(np.int64)


def _twists(rng, n):
    return np.column_stack([rng.normal(0, 0.2, (n, 3)), rng.normal(0, 0.3, (n, 3))])


def _propagated(r, p, z, dt):
    r2, p2 = np.empty((3, 3)), np.empty(3)
    kernels_observer.observer_propagate(r, p, z, dt, r2, p2)
    return r2, p2


def test_the_pose_history_gives_the_pose_at_any_stamp_between_and_after_the_twists(rng):
    """Between two jittered twist stamps the pose is the older record carried by the twist held after it (the zero-
    order hold the estimate itself was integrated with); after the newest, by the twist held now; older than the
    history, nothing."""
    scn = load_scenario('paper.yaml')
    fusion = DelayedCorrection(build_observer(scn), horizon_steps=50, tick_s=1e-9)
    stamps, twists = _jittered_stamps(rng, 80), _twists(rng, 80)
    fusion.start(int(stamps[0]))
    truth = [tuple(a.copy() for a in fusion.pose)]
    for i in range(1, len(stamps)):
        fusion.propagate(twists[i - 1], (stamps[i] - stamps[i - 1]) * 1e-9, int(stamps[i]))
        truth.append(tuple(a.copy() for a in fusion.pose))
    fusion.hold(twists[-1])
    for i in rng.integers(len(stamps) - 50, len(stamps) - 1, 20):
        t = int(stamps[i] + rng.integers(1, stamps[i + 1] - stamps[i]))
        want = _propagated(*truth[i], twists[i], (t - stamps[i]) * 1e-9)
        got = fusion.pose_at(t)
        np.testing.assert_allclose(got[0], want[0], rtol=0, atol=1e-12)
        np.testing.assert_allclose(got[1], want[1], rtol=0, atol=1e-12)
        assert np.linalg.norm(got[1] - truth[i][1]) > 1e-6       # really carried, not the older record
    ahead = int(stamps[-1] + 7_000_000)
    np.testing.assert_allclose(fusion.pose_at(ahead)[1], _propagated(*truth[-1], twists[-1], 7e-3)[1], atol=1e-12)
    assert fusion.pose_at(int(stamps[len(stamps) - 52])) is None          # beyond the 51 records kept


def test_a_late_frame_between_two_twists_equals_the_frame_applied_at_its_exposure(rng):
    """A frame exposed between two jittered twists and applied 40 ms late gives the estimate an observer gets that
    stops at the exposure, corrects, and goes on (spec §12: corrections left, propagation right)."""
    scn = load_scenario('paper.yaml')
    sensor = build_landmark_sensor(scn)
    start = build_observer(scn)
    stamps, twists = _jittered_stamps(rng, 60), _twists(rng, 60) * 0.1
    exposure = int(stamps[30] + 777_777)                       # between the 31st and the 32nd twist
    R_true, p_true = start.pose[0].copy(), start.pose[1] + np.array([0.02, -0.01, 0.0])
    ids, points = sensor.measure(R_true, p_true, 0.0)
    assert len(ids) > 3
    t_frame = (exposure - stamps[0]) * 1e-9
    oracle = copy.deepcopy(start)
    for i in range(1, len(stamps)):
        dt = (stamps[i] - stamps[i - 1]) * 1e-9
        if stamps[i - 1] < exposure < stamps[i]:
            first = (exposure - stamps[i - 1]) * 1e-9
            oracle.propagate(twists[i - 1], first)
            oracle.correct(t_frame, ids, points)
            oracle.propagate(twists[i - 1], dt - first)
        else:
            oracle.propagate(twists[i - 1], dt)

    def late(enabled):
        fusion = DelayedCorrection(copy.deepcopy(start), horizon_steps=200, enabled=enabled, tick_s=1e-9)
        fusion.start(int(stamps[0]))
        for i in range(1, len(stamps)):
            fusion.propagate(twists[i - 1], (stamps[i] - stamps[i - 1]) * 1e-9, int(stamps[i]))
        fusion.hold(twists[-1])
        assert fusion.correct(exposure, t_frame, ids, points) is not None
        return fusion

    fusion = late(True)
    assert fusion.compensated == 1 and fusion.uncompensated == 0
    np.testing.assert_allclose(fusion.pose[1], oracle.pose[1], rtol=0, atol=1e-9)
    np.testing.assert_allclose(fusion.pose[0], oracle.pose[0], rtol=0, atol=1e-9)
    ignored = late(False)                                   # the frame applied to the current estimate: wrong
    assert ignored.uncompensated == 1 and np.linalg.norm(ignored.pose[1] - oracle.pose[1]) > 1e-5


class _FakeClock:
    def __init__(self, t):
        self.t = t

    def __call__(self):
        return self.t


def _window(strictly_newer=True, history_ns=0):
    node = SimpleNamespace(get_logger=lambda: logging.getLogger('test_stamp_time'))
    gate = InputGate(node)
    gate.dt_ns = 1
    wall = WallBound(1e-9)
    wall._now = clock = _FakeClock(100.0)
    window = StampWindow(gate, '/joint_states', wall, strictly_newer, history_ns)
    jumps = []
    window.on_jump = lambda topic, direction, ns: jumps.append((direction, ns))
    return gate, window, clock, jumps


def _offer(gate, window, ns):
    if not window.admit(ns) or not gate.accept(window.topic, ns, window.lo, window.hi, hash(ns)):
        return False
    window.taken(ns)
    return True


def test_jittered_epoch_stamps_are_all_taken_and_the_future_and_the_reordered_are_dropped(rng):
    gate, window, clock, jumps = _window()
    stamps = _jittered_stamps(rng, 500)
    for i, ns in enumerate(stamps):
        clock.t = 100.0 + i * 2e-3 + 4e-4                  # delivered a little after each stamp
        assert _offer(gate, window, int(ns)), (i, gate.drops)
    assert gate.drops == {} and gate.taken['/joint_states'] == 500
    assert not _offer(gate, window, int(stamps[-1] + 5_000_000_000))           # 5 s ahead of the arm's clock
    assert not _offer(gate, window, int(stamps[-3]) + 1)                       # one reordered, older message
    assert not _offer(gate, window, int(stamps[-1]))                           # the same message again
    assert gate.drops == {'/joint_states:future': 1, '/joint_states:stale': 1, '/joint_states:duplicate': 1}
    assert jumps == [] and window.jumps == 0
    clock.t += 2e-3
    assert _offer(gate, window, int(stamps[-1] + PERIOD_NS))                   # and the next is taken


@pytest.mark.parametrize('direction', [-1, +1])
def test_a_jump_of_the_arms_clock_is_reported_once_and_followed(rng, direction):
    """A run of stamps 5 s before (NTP step back) or after (step ahead) the window: the first
    CLOCK_JUMP_MESSAGES - 1 are dropped as stale or future, then the jump is reported once, counted, and the
    window goes on at the new time."""
    gate, window, clock, jumps = _window()
    for i in range(100):
        clock.t = 100.0 + i * 2e-3
        assert _offer(gate, window, EPOCH_NS + i * PERIOD_NS)
    base = EPOCH_NS + 100 * PERIOD_NS + direction * 5_000_000_000
    taken = [_offer(gate, window, base + i * PERIOD_NS) for i in range(CLOCK_JUMP_MESSAGES + 10)]
    assert taken[:CLOCK_JUMP_MESSAGES] == [False] * CLOCK_JUMP_MESSAGES
    assert all(taken[CLOCK_JUMP_MESSAGES:])
    reason = 'stale' if direction < 0 else 'future'
    assert gate.drops == {f'/joint_states:{reason}': CLOCK_JUMP_MESSAGES, '/joint_states:clock_jump': 1}
    assert jumps == [(direction, base + (CLOCK_JUMP_MESSAGES - 1) * PERIOD_NS)] and window.jumps == 1


def test_out_of_order_frames_within_the_history_are_taken():
    gate, window, clock, jumps = _window(strictly_newer=False, history_ns=250_000_000)
    for ns in (EPOCH_NS, EPOCH_NS + 66_000_000, EPOCH_NS + 33_000_000, EPOCH_NS - 300_000_000):
        _offer(gate, window, ns)
    assert gate.taken['/joint_states'] == 3
    assert gate.drops == {'/joint_states:stale': 1}


def test_the_update_schedule_is_jittered_strictly_increasing_and_late_as_configured():
    s = UpdateSchedule(2e-3, jitter_s=1e-4, late_fraction=0.01, late_s=2e-3, seed=5)
    t = np.array([s.next() for _ in range(20000)])
    assert np.all(np.diff(t) > 0)
    e = t - np.arange(len(t)) * 2e-3
    on_time = e[e < 1e-3]
    assert 0.8e-4 < np.std(on_time) < 1.2e-4
    assert 0.007 < s.late_updates / len(t) < 0.013
    assert np.count_nonzero(e > 1.5e-3) == s.late_updates


def test_the_joint_state_layout_is_read_back_by_name_whatever_its_order():
    names = ['slew', 'lift', 'tilt', 'wrist_yaw', 'wrist_pitch', 'wrist_roll']
    layout = JointStateLayout(names, ['gripper_finger_joint'], shuffle=True, nan_efforts=True, seed=5)
    assert layout.names != names + ['gripper_finger_joint'] and sorted(layout.names) == sorted(
        names + ['gripper_finger_joint'])
    q, dq = np.arange(6) * 0.1, np.arange(6) * -0.2
    msg = m.make_joint_state(EPOCH_NS, layout.names, *layout.arrays(q, dq, np.ones(6)))
    assert np.all(np.isnan(msg.effort))
    q2, dq2 = m.joint_state_arrays(msg, names)
    np.testing.assert_array_equal(q2, q)
    np.testing.assert_array_equal(dq2, dq)
    with pytest.raises(ValueError, match='extra joint'):
        JointStateLayout(names, ['lift'])
