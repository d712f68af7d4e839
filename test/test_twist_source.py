"""The camera's body twist from the joint states (``/**.twist_source: joint_states``): J(q)q̇ through the robot model,
the code the simulator's /ee_twist comes from, so an arm without an end-effector velocity sensor needs no
/ee_twist."""

from types import SimpleNamespace

import numpy as np
import pytest

from vslam_control.contract import messages as m
from vslam_control.contract.topics import BY_NAME, topics_for
from vslam_control.ros.observer_node import ObserverNode
from vslam_control.scenario.components import build_robot, build_simulator
from vslam_control.scenario.schema import load_scenario
from vslam_control.world.offline_loop import run_closed_loop

FRAME = 'camera'


def _observer(scn):
    robot = build_robot(scn)
    return SimpleNamespace(twist_topic='/joint_states', robot=robot, joint_names=list(robot.joint_names))


def test_the_twist_of_a_joint_state_equals_the_simulators_ee_twist(rng):
    """On the same states, J(q)q̇ of a joint state as joint_state_broadcaster publishes it (shuffled names, a gripper
    joint with NaN effort) equals what the simulator publishes on /ee_twist with an ideal velocity sensor."""
    scn = load_scenario('paper.yaml')
    observer = _observer(scn)
    robot = observer.robot
    _, ideal_sensor = build_simulator(scn, robot)
    names = list(robot.joint_names)
    order = rng.permutation(len(names))
    for _ in range(50):
        q = rng.uniform(robot.q_lower, robot.q_upper)
        dq = rng.normal(scale=0.5, size=robot.nv)
        published = m.make_twist_stamped(7, FRAME, ideal_sensor.measure(robot.camera_state(q, dq)[2]))
        state = m.make_joint_state(7, [names[i] for i in order] + ['gripper_finger'],
                                   np.append(q[order], 0.01), np.append(dq[order], 0.0),
                                   np.append(np.zeros(len(names)), np.nan))
        z = ObserverNode.twist_of(observer, state)
        np.testing.assert_allclose(z, m.twist_to_array(published.twist), rtol=0, atol=1e-9)
        assert np.max(np.abs(z)) > 1e-3                     # a real motion, not two zeros


def test_a_joint_state_without_a_joint_of_the_model_is_malformed():
    observer = _observer(load_scenario('paper.yaml'))
    names = observer.joint_names[1:]
    with pytest.raises(m.MessageError, match='lacks joints'):
        ObserverNode.twist_of(observer, m.make_joint_state(0, names, np.zeros(len(names)), np.zeros(len(names))))


def test_with_joint_states_the_observer_reads_joint_states_and_nothing_reads_ee_twist():
    table = {t.name: t for t in topics_for('ideal', 'joint_state', 'joint_states')}
    assert set(table['/joint_states'].subscribers) == {'controller_node', 'observer_node'}
    assert table['/ee_twist'].subscribers == ()
    assert {t.name: t for t in topics_for('ideal')}['/ee_twist'].subscribers == BY_NAME['/ee_twist'].subscribers
    with pytest.raises(ValueError, match='unknown twist source'):
        topics_for('ideal', 'joint_state', 'imu')


def test_offline_the_joint_state_twist_is_blind_to_the_velocity_sensors_bias():
    """A biased velocity sensor moves the estimate of an observer that reads it, not that of one that takes J(q)q̇ of
    the encoders: that one equals the run with an unbiased sensor."""
    short = ['simulator_node.duration_s=1.0']
    bias = ['simulator_node.twist_bias_linear=[0.02,0,0]']
    joints = ['twist_source=joint_states']
    clean = run_closed_loop(load_scenario('paper.yaml', short)).log
    biased = run_closed_loop(load_scenario('paper.yaml', short + bias)).log
    from_joints = run_closed_loop(load_scenario('paper.yaml', short + bias + joints)).log
    assert np.max(np.abs(biased.p_hat - clean.p_hat)) > 1e-4
    np.testing.assert_allclose(from_joints.p_hat, clean.p_hat, rtol=0, atol=1e-12)
    np.testing.assert_allclose(from_joints.R_hat, clean.R_hat, rtol=0, atol=1e-12)
