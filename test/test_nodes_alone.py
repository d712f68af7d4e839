"""Each node on its own answers on its topics: a probe node in this process plays the rest of the pipeline.

No fixed waits: a lockstep node reads its inputs with the topics' transient-local QoS, so what the probe publishes
before the node has matched still reaches it; a realtime node reads latest-only (volatile), so there the probe waits
for the match and republishes until it is answered.
"""

import time
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
PARAMS = str(ROOT / 'config' / 'paper.yaml')
Q0 = [0.0, -0.9, 1.2, 0.0, -0.3, 0.0]
NAMES = ['slew', 'lift', 'tilt', 'wrist_yaw', 'wrist_pitch', 'wrist_roll']


def _stamp(msg):
    return msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec


def _camera_pose():
    from vslam_control.scenario.components import build_robot
    from vslam_control.scenario.schema import load_scenario
    return build_robot(load_scenario('paper.yaml')).camera_pose(np.array(Q0))


def test_landmark_node_answers_a_pose_with_landmarks(probe):
    probe.start('landmark_node')
    R, p = _camera_pose()
    probe.pubs['/ground_truth/ee_pose'].publish(probe.m.make_pose_stamped(0, 'base_link', R, p))
    msg = probe.wait_for('/landmarks', lambda x: _stamp(x) == 0)
    ids, pts = probe.m.point_cloud_to_arrays(msg)
    assert len(ids) >= 10 and msg.header.frame_id == 'camera'
    truth = probe.wait_for('/ground_truth/landmarks')
    assert len(probe.m.point_cloud_to_arrays(truth)[0]) == 24


def test_observer_node_answers_twist_and_landmarks_with_a_pose(probe):
    probe.start('observer_node')
    R, p = _camera_pose()
    anchors = np.array([[5.0, -1.0, 0.5], [5.5, 1.0, 0.7], [4.8, 0.3, 2.3], [6.0, -0.4, 1.8]])
    pts = (anchors - p) @ R
    probe.pubs['/ee_twist'].publish(probe.m.make_twist_stamped(0, 'camera', np.zeros(6)))
    probe.pubs['/landmarks'].publish(probe.m.make_point_cloud(0, 'camera', np.array([100, 101, 102, 103]), pts))
    pose = probe.wait_for('/vslam/pose', lambda x: _stamp(x) == 0)
    status = probe.wait_for('/vslam/status', lambda x: _stamp(x) == 0)
    vals = probe.m.status_values(status, 'vslam_observer')
    assert float(vals['potential']) > 0 and vals['visible_anchors'] == '4'
    _, p_hat = probe.m.pose_to_arrays(pose.pose)
    # X̂_0 is the configured initial estimate after this frame's correction (and jump): it has moved
    assert np.all(np.isfinite(p_hat)) and not np.allclose(p_hat, [3.6, 1.0, 0.0])


def test_controller_node_answers_a_state_with_a_torque(probe):
    probe.start('controller_node')
    R, p = _camera_pose()
    probe.pubs['/vslam/status'].publish(probe.m.make_status(0, 'vslam_observer', {'potential': 1e-9,
                                                                                   'measurements': 24}))
    probe.pubs['/vslam/pose'].publish(probe.m.make_pose_stamped(0, 'base_link', R, p))
    probe.pubs['/joint_states'].publish(probe.m.make_joint_state(0, NAMES, Q0, [0.0] * 6, [0.0] * 6))
    cmd = probe.wait_for('/effort_command', lambda x: _stamp(x) == 0)
    tau = probe.m.joint_vector(cmd, 'effort', NAMES)
    assert np.all(np.isfinite(tau)) and abs(tau[1]) > 1000         # holds the heavy boom against gravity
    probe.wait_for('/controller/desired_pose', lambda x: _stamp(x) == 0)


def test_simulator_node_steps_when_answered(probe):
    probe.start('simulator_node')
    js0 = probe.wait_for('/joint_states', lambda x: _stamp(x) == 0)
    assert np.allclose(probe.m.joint_vector(js0, 'position', NAMES), Q0)
    probe.wait_for('/ee_twist', lambda x: _stamp(x) == 0)
    probe.wait_for('/clock')
    probe.pubs['/effort_command'].publish(probe.m.make_joint_state(0, NAMES, effort=[0.0] * 6))
    js1 = probe.wait_for('/joint_states', lambda x: _stamp(x) == 1_000_000)
    q1 = probe.m.joint_vector(js1, 'position', NAMES)
    assert not np.allclose(q1, Q0, atol=0, rtol=0)          # zero torque: the boom starts to fall


def _call(probe, client, request, attempts=3, timeout=10.0):
    """A service call, sent again if unanswered: wait_for_service only says the request topic matched, and a
    response sent before the server has discovered the client's response reader is lost (a known DDS race).
    The parameter requests here are idempotent, so a repeat is harmless."""
    for _ in range(attempts):
        fut = client.call_async(request)
        t0 = time.monotonic()
        while not fut.done() and time.monotonic() - t0 < timeout:
            assert probe.proc.poll() is None, probe.proc.communicate()[1]
            probe.spin(0.05)
        if fut.done():
            return fut.result()
    raise AssertionError(f'no answer from the parameter service after {attempts} requests')


def _set_parameter(probe, node, name, value):
    from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
    from rcl_interfaces.srv import GetParameters, SetParameters

    client = probe.node.create_client(SetParameters, f'/{node}/set_parameters')
    assert client.wait_for_service(timeout_sec=20.0)
    pv = ParameterValue(type=ParameterType.PARAMETER_DOUBLE_ARRAY, double_array_value=list(value)) \
        if isinstance(value, list) else ParameterValue(type=ParameterType.PARAMETER_DOUBLE, double_value=value)
    result = _call(probe, client, SetParameters.Request(parameters=[Parameter(name=name, value=pv)])).results[0]
    getter = probe.node.create_client(GetParameters, f'/{node}/get_parameters')
    assert getter.wait_for_service(timeout_sec=20.0)
    v = _call(probe, getter, GetParameters.Request(names=[name])).values[0]
    current = list(v.double_array_value) if v.type == ParameterType.PARAMETER_DOUBLE_ARRAY else v.double_value
    return result, current


def test_runtime_parameter_changes_are_validated(probe):
    probe.start('controller_node')
    result, current = _set_parameter(probe, 'controller_node', 'kd', [-5.0])
    assert not result.successful and 'controller_node.kd' in result.reason
    assert current == [20.0] * 6                                   # the old value stays
    result, current = _set_parameter(probe, 'controller_node', 'G', [1.0, 1.0, -1.0, 1.0])
    assert not result.successful and 'positive definite' in result.reason
    result, current = _set_parameter(probe, 'controller_node', 'kd', [25.0])
    assert result.successful and current == [25.0]
    result, _ = _set_parameter(probe, 'controller_node', 'square_side_m', 1.0)
    assert not result.successful and 'restart' in result.reason


def test_controller_enters_and_leaves_safe_mode_on_a_stale_estimate(probe):
    """realtime: the estimate's age comes from the probe's own stamps (state k at k ms, estimates at 0 and 501 ms)."""
    from vslam_control.scenario.components import build_robot
    from vslam_control.scenario.schema import load_scenario

    probe.start('controller_node', '-p', 'controller_node:mode:=realtime')
    R, p = _camera_pose()
    m = probe.m
    # The controller reads /joint_states latest-only (volatile): a state sent before it matched would be lost.
    probe.wait_matched('/joint_states', '/vslam/pose')
    # The estimate is in the controller's reader (acknowledged) before any state is sent: its callback comes first.
    probe.publish_acked('/vslam/pose', m.make_pose_stamped(0, 'base_link', R, p))

    def status_after_state(k):
        """Send state k (again, until answered: a repeat is dropped as a duplicate stamp) and return the status."""
        msg = probe.publish_until('/joint_states', m.make_joint_state(k * 10**6, NAMES, Q0, [0.0] * 6, [0.0] * 6),
                                  '/controller/status', lambda x: _stamp(x) == k * 10**6)
        return m.status_values(msg, 'vslam_controller')

    st = status_after_state(1)
    assert st['safe_mode'] == 'false' and float(st['estimate_age_s']) == pytest.approx(0.001)
    st = status_after_state(500)                                   # 0.5 s without a new estimate (timeout 0.05 s)
    assert st['safe_mode'] == 'true' and float(st['estimate_age_s']) == pytest.approx(0.5)
    cmd = probe.wait_for('/effort_command', lambda x: _stamp(x) == 500 * 10**6)
    g = build_robot(load_scenario('paper.yaml')).gravity(np.array(Q0))
    assert np.allclose(m.joint_vector(cmd, 'effort', NAMES), g, rtol=1e-9, atol=1e-6)   # gravity compensation
    probe.publish_acked('/vslam/pose', m.make_pose_stamped(501 * 10**6, 'base_link', R, p))
    st = status_after_state(502)
    assert st['safe_mode'] == 'false' and float(st['estimate_age_s']) == pytest.approx(0.001)
    # every state was answered once, stamped with the state it answers (its own topic: it may come after the status)
    probe.wait_for('/effort_command', lambda x: _stamp(x) == 502 * 10**6)
    assert [_stamp(c) // 10**6 for c in probe.received['/effort_command']] == [1, 500, 502]
