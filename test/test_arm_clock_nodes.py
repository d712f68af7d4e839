"""The nodes on an arm's own clock (issue 25), in-process and fed by hand: config/rehearsal.yaml, realtime, no /clock.

The controller answers joint states stamped on an epoch clock with jitter, counts its reference from the first one it
answers and holds the arm when that clock jumps back; the landmark sensor takes frames at 30 Hz from 500 Hz poses
(no divisor) and stamps them on the camera's clock; the observer applies frames at their exposure on the arm's clock,
out of order too, and reports what it dropped from its first second."""

import copy
from pathlib import Path

import numpy as np
import pytest

from vslam_control.contract import messages as m
from vslam_control.ros.pipeline_outputs import run_slack
from vslam_control.scenario.components import build_robot
from vslam_control.scenario.schema import load_scenario

ROOT = Path(__file__).resolve().parents[1]
PARAMS = str(ROOT / 'config' / 'rehearsal.yaml')
EPOCH_NS = 1_798_000_000_000_000_000
PERIOD_NS = 2_000_000
Q0 = np.array([0.0, -0.9, 1.2, 0.0, -0.3, 0.0])
NAMES = ['slew', 'lift', 'tilt', 'wrist_yaw', 'wrist_pitch', 'wrist_roll']


def _active(cls, ctx, *params):
    from rclpy.lifecycle import TransitionCallbackReturn as R

    node = cls(context=ctx, cli_args=['--ros-args', '--params-file', PARAMS, '-p', 'autostart:=false',
                                      '-p', 'mode:=realtime', *params])
    assert node.trigger_configure() == R.SUCCESS, node.configure_error
    assert node.trigger_activate() == R.SUCCESS
    return node


def _capture(pub):
    sent = []
    original = pub.publish

    def publish(msg):
        sent.append(copy.deepcopy(msg))              # the nodes reuse one message object per publisher
        original(msg)
    pub.publish = publish
    return sent


def _joint_state(ns, q=Q0, dq=None):
    """As joint_state_broadcaster sends it: its own order, a gripper, NaN efforts."""
    dq = np.zeros(6) if dq is None else dq
    order = [3, 0, 5, 1, 4, 2]
    return m.make_joint_state(ns, [NAMES[i] for i in order] + ['gripper_finger_joint'], np.append(q[order], 0.0),
                              np.append(dq[order], 0.0), np.full(7, np.nan))


def _stamp(msg):
    return m.ns_from_stamp(msg.header.stamp)


def test_the_controller_answers_jittered_epoch_stamps_from_its_own_origin_and_holds_on_a_clock_jump(context, rng):
    from vslam_control.ros.controller_node import ControllerNode

    node = _active(ControllerNode, context)
    try:
        robot = build_robot(load_scenario(PARAMS))
        R0, p0 = robot.camera_state(Q0, np.zeros(6))[:2]
        commands, desired = _capture(node.pub_cmd), _capture(node.pub_des)
        statuses = _capture(node.pub_status)
        stamps = EPOCH_NS + np.arange(400) * PERIOD_NS + rng.normal(0, 100_000, 400).astype(np.int64)
        stamps[200] += 2_000_000                                  # one update 2 ms late
        node._on_joints(_joint_state(int(stamps[0])))            # no estimate yet: not answered
        for ns in stamps[1:]:
            node._on_pose(m.make_pose_stamped(int(ns), 'base_link', R0, p0))
            node._on_joints(_joint_state(int(ns)))
            run_slack()
        assert node.gate.drops == {}
        assert len(commands) == len(desired) == len(stamps) - 1
        assert node.origin_ns == stamps[1]                         # t = 0: the first joint state answered
        assert [_stamp(d) for d in desired] == [int(ns) for ns in stamps[1:]]
        vals = m.status_values(statuses[-1], 'vslam_controller')
        assert int(vals['time_origin_ns']) == stamps[1] and vals['safe_mode'] == 'false'
        assert all(np.all(np.isfinite(c.data)) and len(c.data) == 6 for c in commands)
        # the start-up hold keeps the arm where it started: the reference is the start pose, at t from the origin
        np.testing.assert_allclose(m.pose_to_arrays(desired[-1].pose)[1], p0, atol=1e-9)

        # The arm's clock steps back by 10 s (an NTP step): refused as stale, then reported as a jump, and the
        # controller holds the arm (safe mode, latched) instead of driving it to the reference of the new time.
        back = int(stamps[-1]) - 10_000_000_000 + np.arange(40) * PERIOD_NS
        for ns in back:
            node._on_pose(m.make_pose_stamped(int(ns), 'base_link', R0, p0))
            node._on_joints(_joint_state(int(ns)))
            run_slack()
        assert node.gate.drops['/joint_states:clock_jump'] == 1
        assert node.clock_jump is not None and 'back' in node.clock_jump
        answered = len(commands) - (len(stamps) - 1)
        assert answered == len(back) - 25                          # everything after the jump is answered...
        vals = m.status_values(statuses[-1], 'vslam_controller')
        assert vals['safe_mode'] == 'true' and 'jumped back' in vals['clock_jump']     # ... with the safe torque
    finally:
        node.destroy_node()


def test_the_landmark_sensor_takes_30_hz_frames_from_500_hz_poses_on_its_own_clock(context, rng):
    from vslam_control.ros.landmark_node import LandmarkNode

    offset_ns, latency_ns = 40_000_000, 40_000_000              # rehearsal.yaml: camera_clock_offset_s, latency_s
    node = _active(LandmarkNode, context)
    try:
        frames = _capture(node.pub)
        robot = build_robot(load_scenario(PARAMS))
        R0, p0 = robot.camera_state(Q0, np.zeros(6))[:2]
        n = 1500                                                  # 3 s of poses
        stamps = EPOCH_NS + np.arange(n) * PERIOD_NS + rng.integers(-300_000, 300_000, n)
        for ns in stamps:
            node._on_pose(m.make_pose_stamped(int(ns), 'base_link', R0, p0))
        assert node.gate.drops == {}
        got = np.array([_stamp(f) for f in frames])
        exposures = got - offset_ns
        assert set(exposures) <= set(int(s) for s in stamps)       # taken at a pose, stamped on the camera's clock
        period = np.diff(exposures)
        # 30 Hz on average, though 500/30 is no integer (a frame every 17 poses would be 29.4 Hz: 0.67 ms off)
        assert abs(np.mean(period) - 1e9 / 30) < 200_000
        assert np.all(np.abs(period - 1e9 / 30) <= PERIOD_NS + 600_000)
        # each frame published once a pose 40 ms after its exposure had come, so the last 40 ms are still in flight
        assert len(frames) == int(np.count_nonzero(exposures + latency_ns <= stamps[-1]))
        assert stamps[-1] - exposures[-1] >= latency_ns
        assert len(node.in_flight) >= 1
    finally:
        node.destroy_node()


def test_the_observer_applies_frames_at_their_exposure_out_of_order_and_counts_what_it_cannot(context, rng):
    from vslam_control.ros.observer_node import ObserverNode
    from vslam_control.scenario.components import build_landmark_sensor

    node = _active(ObserverNode, context)
    try:
        scn = load_scenario(PARAMS)
        sensor = build_landmark_sensor(scn)
        robot = build_robot(scn)
        R0, p0 = robot.camera_state(Q0, np.zeros(6))[:2]
        ids, pts = sensor.measure(R0, p0, 0.0)
        poses, statuses = _capture(node.pub_pose), _capture(node.pub_status)
        frame = m.make_point_cloud(EPOCH_NS, 'camera', ids, pts)
        node._on_landmarks(frame)                                  # before any twist: nothing to correct
        assert node.gate.drops == {'/landmarks:before_first_twist': 1}
        stamps = EPOCH_NS + np.arange(200) * PERIOD_NS + rng.integers(-200_000, 200_000, 200)
        for ns in stamps:
            node._on_twist(_joint_state(int(ns)))
        assert [_stamp(p) for p in poses] == [int(s) for s in stamps]
        offset = 40_000_000                                        # camera_time_offset_s: 0.04
        exposures = [int(stamps[150]) + 333_333, int(stamps[120]) + 1_000_000, int(stamps[199]) + 5_000_000]
        for t in exposures:                                        # the second is older than the first
            node._on_landmarks(m.make_point_cloud(t + offset, 'camera', ids, pts))
            run_slack()
        assert node.gate.drops == {'/landmarks:before_first_twist': 1}
        assert node.fusion.compensated == 2 and node.fusion.uncompensated == 0
        reported = [m.status_values(s, 'vslam_observer') for s in statuses]
        assert [round(float(v['frame_stamp_s']) * 1e9) for v in reported] == pytest.approx(exposures, abs=1000)   # s as text
        assert len({_stamp(s) for s in statuses}) == 3             # one report each, at distinct stamps
        node._on_landmarks(m.make_point_cloud(int(stamps[0]) - 10**9 + offset, 'camera', ids, pts))
        assert node.gate.drops['/landmarks:stale'] == 1            # older than the pose history
        node._on_landmarks(m.make_point_cloud(int(stamps[-1]) + 30 * 10**9, 'camera', ids, pts))
        assert node.gate.drops['/landmarks:future'] == 1           # far ahead of the arm's clock
    finally:
        node.destroy_node()


def test_a_node_that_takes_no_input_says_why_on_its_status_topic_and_diagnostics(context):
    """Joint states without one of the model's joints are all dropped: the controller publishes nothing else, so its
    input watch (a 1 s wall-clock timer from activation) reports ERROR with the reason and the count."""
    from vslam_control.recording.health import INPUT_WATCH_PERIOD_S
    from vslam_control.ros.controller_node import ControllerNode

    node = _active(ControllerNode, context)
    try:
        assert any(t.timer_period_ns == int(INPUT_WATCH_PERIOD_S * 1e9) for t in node._made_timers)
        diagnostics, statuses = _capture(node.pub_diagnostics), _capture(node.pub_status)
        node._input_watch_tick()
        assert [d.status[0].level for d in diagnostics] == [b'\x01']           # WARN: nothing came yet
        for i in range(30):
            msg = m.make_joint_state(EPOCH_NS + i * PERIOD_NS, NAMES[1:], Q0[1:], np.zeros(5))
            node._on_joints(msg)
        node._input_watch_tick()
        last = diagnostics[-1].status[0]
        assert last.level == b'\x02' and last.name == 'controller_node: inputs'
        assert '/joint_states:malformed ×30' in last.message
        assert m.status_values(statuses[-1], 'vslam_controller inputs')['drops'] == '/joint_states:malformed=30'
        for i in range(30, 33):
            node._on_joints(_joint_state(EPOCH_NS + i * PERIOD_NS))
        node._input_watch_tick()
        assert diagnostics[-1].status[0].level == b'\x00'                       # taken again: OK, once
        node._on_joints(_joint_state(EPOCH_NS + 40 * PERIOD_NS))
        node._input_watch_tick()
        assert len(diagnostics) == 3
    finally:
        node.destroy_node()
