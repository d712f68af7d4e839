"""In-process hand-off between composed nodes (node_common.LocalBus) and the publishers' reusable messages."""

import numpy as np
import pytest
from rclpy.serialization import serialize_message

from vslam_control.ros import messages as m
from vslam_control.ros.node_common import CountedPublisher, LocalBus

ALL_FOUR = ('simulator_node', 'landmark_node', 'observer_node', 'controller_node')


class _FakeDdsPublisher:
    """Stands in for an rclpy publisher: records what was published, and its message type."""

    def __init__(self, msg_type):
        self.msg_type = msg_type
        self.sent: list = []

    def publish(self, msg):
        self.sent.append(serialize_message(msg))        # serialised at once, as rclpy does


def test_bus_carries_only_topics_published_inside_the_composition():
    bus = LocalBus(('observer_node', 'controller_node'))
    assert bus.carries('/vslam/pose') and bus.carries('/effort_command')
    assert not bus.carries('/joint_states')             # its publisher (the simulator) is another process
    assert not bus.carries('/no/such/topic')


def test_bus_delivers_in_publish_order_and_never_inside_publish():
    bus = LocalBus(ALL_FOUR)
    seen = []

    def on_state(msg):
        seen.append(('state', msg))
        bus.deliver('/effort_command', f'cmd{msg}')      # answering inside a callback only queues the answer

    bus.subscribe('/joint_states', on_state)
    bus.subscribe('/effort_command', lambda msg: seen.append(('cmd', msg)))
    bus.deliver('/joint_states', 0)
    bus.deliver('/joint_states', 1)
    assert seen == [] and bus.pending                   # nothing runs until the spin loop drains the queue
    assert bus.run(limit=3) == 3
    assert seen == [('state', 0), ('state', 1), ('cmd', 'cmd0')]
    assert bus.run(limit=10) == 1 and not bus.pending
    assert seen[-1] == ('cmd', 'cmd1')
    assert bus.local_subscribers('/joint_states') == 1 and bus.local_subscribers('/vslam/map') == 0


def test_counted_publisher_hands_over_in_process_and_counts():
    bus = LocalBus(ALL_FOUR)
    got = []
    bus.subscribe('/vslam/pose', got.append)
    dds = _FakeDdsPublisher(m.msg_class('PoseStamped'))
    counts: dict[str, int] = {}
    pub = CountedPublisher(dds, counts, '/vslam/pose', bus)
    msg = m.make_pose_stamped(5_000_000, 'base_link', np.eye(3), np.array([1.0, 2.0, 3.0]), into=pub.message())
    pub.publish(msg)
    bus.run(10)
    assert counts == {'/vslam/pose': 1} and len(dds.sent) == 1 and got == [msg]


@pytest.mark.parametrize('local_subscriber', [False, True])
def test_reused_message_serialises_like_a_fresh_one(local_subscriber, rng):
    bus = LocalBus(ALL_FOUR)
    if local_subscriber:
        bus.subscribe('/joint_states', lambda msg: None)
    names = ['a', 'b', 'c']
    ref = _FakeDdsPublisher(m.msg_class('JointState'))
    pub = CountedPublisher(_FakeDdsPublisher(m.msg_class('JointState')), {}, '/joint_states', bus)
    first = pub.message()
    # A message an in-process subscriber may still hold is never refilled; otherwise one object is reused.
    assert (pub.message() is first) is (not local_subscriber)
    for k in range(3):
        q, dq, tau = rng.normal(size=(3, 3))
        pub.publish(m.make_joint_state(k * 1000, names, q, dq, tau, into=pub.message()))
        ref.publish(m.make_joint_state(k * 1000, names, q, dq, tau))
    assert pub._pub.sent == ref.sent


def test_quaternion_round_trip_is_exact_for_any_scale(rng):
    from vslam_control.lie import random_rotation

    for _ in range(200):
        r = random_rotation(rng)
        q = np.array(m.rotation_to_quaternion(r)) * rng.uniform(0.1, 10.0)
        np.testing.assert_allclose(m.quaternion_to_rotation(*q), r, atol=1e-14)
    with pytest.raises(m.MessageError):
        m.quaternion_to_rotation(0.0, 0.0, 0.0, 0.0)
    with pytest.raises(m.MessageError):
        m.quaternion_to_rotation(float('nan'), 0.0, 0.0, 1.0)
