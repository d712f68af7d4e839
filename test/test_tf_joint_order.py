"""TF from joint states as a real system sends them (issue 28): joint_state_broadcaster lists the joints in its own
order and every joint of the hardware, a gripper's included. The /tf derived from such a message must be the one
from the joint states in model order, and its chain must give the camera pose at the named positions."""

import numpy as np
from test_tf import quat_matrix

from vslam_control.recording.bag_writer import typestore
from vslam_control.recording.visualization import DerivedTopics, deserialize
from vslam_control.scenario.schema import load_scenario

TS = typestore()
T = TS.types


def joint_state_cdr(ns, names, positions):
    sec, nsec = divmod(int(ns), 1_000_000_000)
    header = T['std_msgs/msg/Header'](stamp=T['builtin_interfaces/msg/Time'](sec=sec, nanosec=nsec), frame_id='')
    msg = T['sensor_msgs/msg/JointState'](header=header, name=list(names), position=np.asarray(positions, dtype=float),
                                          velocity=np.zeros(len(names)), effort=np.zeros(len(names)))
    return TS.serialize_cdr(msg, 'sensor_msgs/msg/JointState')


def tf_of(derived, raw):
    out = derived.feed('/joint_states', raw)
    assert [topic for topic, _ in out] == ['/tf']
    return out[0][1]


def camera_from_tf(derived, raw_tf):
    """T_root_camera composed from the /tf message and /tf_static, with test_tf's own quaternion formula."""
    tree = {}
    static = deserialize(derived.start()[1][1], 'tf2_msgs/msg/TFMessage')
    for t in [*static.transforms, *deserialize(raw_tf, 'tf2_msgs/msg/TFMessage').transforms]:
        m = np.eye(4)
        r, tr = t.transform.rotation, t.transform.translation
        m[:3, :3], m[:3, 3] = quat_matrix(r.x, r.y, r.z, r.w), (tr.x, tr.y, tr.z)
        tree[t.child_frame_id] = (t.header.frame_id, m)
    out, frame = np.eye(4), derived.robot_tf.camera_frame
    while frame != derived.robot_tf.root_link:
        parent, m = tree[frame]
        out, frame = m @ out, parent
    return out


def test_shuffled_joint_states_with_a_gripper_give_the_tf_of_the_ordered_ones():
    scn = load_scenario('paper.yaml')
    ordered, shuffled = DerivedTopics.from_scenario(scn), DerivedTopics.from_scenario(scn)
    robot = ordered.robot_tf.robot
    names = list(ordered.robot_tf.joint_names)
    rng = np.random.default_rng(28)
    for k in range(5):
        ns = (k + 1) * ordered.tf_ns
        q = rng.uniform(robot.q_lower, robot.q_upper)
        perm = rng.permutation(len(names) + 1)
        while np.array_equal(perm[:len(names)], np.arange(len(names))):
            perm = rng.permutation(len(names) + 1)
        all_names, all_q = names + ['gripper_finger_joint'], np.r_[q, 0.04]
        tf_ordered = tf_of(ordered, joint_state_cdr(ns, names, q))
        tf_shuffled = tf_of(shuffled, joint_state_cdr(ns, [all_names[i] for i in perm], all_q[perm]))
        assert tf_shuffled == tf_ordered
        cam = camera_from_tf(shuffled, tf_shuffled)
        r_true, p_true = robot.camera_pose(q)
        np.testing.assert_allclose(cam[:3, :3], r_true, atol=1e-9)
        np.testing.assert_allclose(cam[:3, 3], p_true, atol=1e-9)
