"""In-process hand-off between composed nodes (local_bus.LocalBus) and the publishers' reusable messages."""

import numpy as np
import pytest
from rclpy.serialization import serialize_message

from vslam_control.contract import messages as m
from vslam_control.ros.local_bus import CountedPublisher, LocalBus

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
    assert pub.message() is first                      # nothing published yet: one object
    if local_subscriber:
        # A message whose in-process deliveries have not run yet is never refilled; once they ran it is reused.
        pub.publish(m.make_joint_state(0, names, [1.0] * 3, into=first))
        second = pub.message()
        assert second is not first
        bus.run(10)
        assert pub.message() is first and not bus.in_flight
    for k in range(3):
        q, dq, tau = rng.normal(size=(3, 3))
        pub.publish(m.make_joint_state(k * 1000, names, q, dq, tau, into=pub.message()))
        ref.publish(m.make_joint_state(k * 1000, names, q, dq, tau))
    assert pub._pub.sent[-3:] == ref.sent


def test_quaternion_round_trip_is_exact_for_any_scale(rng):
    from vslam_control.method.lie import random_rotation

    for _ in range(200):
        r = random_rotation(rng)
        q = np.array(m.rotation_to_quaternion(r)) * rng.uniform(0.1, 10.0)
        np.testing.assert_allclose(m.quaternion_to_rotation(*q), r, atol=1e-14)
    with pytest.raises(m.MessageError):
        m.quaternion_to_rotation(0.0, 0.0, 0.0, 0.0)
    with pytest.raises(m.MessageError):
        m.quaternion_to_rotation(float('nan'), 0.0, 0.0, 1.0)


def test_pooled_messages_are_not_refilled_before_their_subscribers_ran():
    """A publisher that publishes again before the bus ran (lockstep bursts, a realtime tick that integrates missed
    periods) must not overwrite what a composed subscriber has still to read: each callback sees its own values."""
    bus = LocalBus(ALL_FOUR)
    seen: list = []
    bus.subscribe('/joint_states', lambda msg: seen.append((msg.header.stamp.nanosec, list(msg.position))))
    pub = CountedPublisher(_FakeDdsPublisher(m.msg_class('JointState')), {}, '/joint_states', bus)
    for k in range(6):
        pub.publish(m.make_joint_state(k, ['a'], [float(k)], into=pub.message()))
        if k == 3:
            bus.run(2)                        # part of the queue runs in between
    bus.run(10)
    assert seen == [(k, [float(k)]) for k in range(6)]
    assert not bus.in_flight and len(pub._pool) <= 4


def test_realtime_reporting_is_put_off_in_order_and_lockstep_reporting_is_not():
    """PipelineNode.later: realtime work waits in SLACK (the spin loop runs it when idle, a slice at a time), in the
    order it was put off; lockstep work runs at once (a lockstep step must not depend on the loop being idle)."""
    from types import SimpleNamespace

    from vslam_control.ros.pipeline_node import PipelineNode
    from vslam_control.ros.pipeline_outputs import SLACK, run_slack

    SLACK.clear()
    ran: list = []
    PipelineNode.later(SimpleNamespace(mode='lockstep'), lambda: ran.append('lockstep'))
    assert ran == ['lockstep'] and not SLACK
    rt = SimpleNamespace(mode='realtime')
    for i in range(3):
        PipelineNode.later(rt, lambda i=i: ran.append(i))
    assert ran == ['lockstep'] and len(SLACK) == 3
    assert run_slack(1) == 1 and ran == ['lockstep', 0]
    assert run_slack() == 2 and ran == ['lockstep', 0, 1, 2] and not SLACK


class _Msg:
    """A message object (the bus keys deliveries by identity)."""

    def __init__(self, k):
        self.k = k


def test_a_bounded_backlog_keeps_only_the_newest_unread_messages():
    """Realtime (contract.topics.REALTIME_BACKLOG_S): a subscriber with ``keep`` = 2 behind five messages runs the
    newest two, in order, and the three it skipped are counted and no longer in flight; an unbounded subscriber of
    the same topic still gets all five."""
    bus = LocalBus(ALL_FOUR)
    bounded, every = [], []

    def on_bounded(msg):
        bounded.append(msg.k)

    bus.subscribe('/joint_states', on_bounded, keep=2)
    bus.subscribe('/joint_states', lambda msg: every.append(msg.k))
    msgs = [_Msg(k) for k in range(5)]
    for msg in msgs:
        bus.deliver('/joint_states', msg)
    assert bus.skipped[on_bounded] == 3
    assert all(bus.in_flight[id(msg)] == 1 for msg in msgs[:3]) and all(bus.in_flight[id(msg)] == 2 for msg in msgs[3:])
    while bus.pending:
        bus.run(LocalBus.BATCH)
    assert bounded == [3, 4] and every == [0, 1, 2, 3, 4] and not bus.in_flight
    # keeping up, nothing is skipped: each message runs before the next comes
    for k in range(5, 9):
        bus.deliver('/joint_states', _Msg(k))
        bus.run(LocalBus.BATCH)
    assert bounded == [3, 4, 5, 6, 7, 8] and bus.skipped[on_bounded] == 3 and not bus.in_flight


def test_an_unsubscribed_bounded_callback_gets_nothing_of_its_queue():
    bus = LocalBus(ALL_FOUR)
    got = []

    def on_pose(msg):
        got.append(msg.k)

    bus.subscribe('/vslam/pose', on_pose, keep=1)
    bus.deliver('/vslam/pose', _Msg(0))
    bus.unsubscribe('/vslam/pose', on_pose)
    bus.run(LocalBus.BATCH)
    assert got == [] and not bus.in_flight and not bus.pending
