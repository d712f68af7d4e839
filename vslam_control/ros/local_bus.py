"""In-process hand-off between composed nodes (LocalBus), and the publishers that count what they send and hand
it to the bus (CountedPublisher)."""

from __future__ import annotations

from collections import deque
from collections.abc import Callable

from vslam_control.contract.topics import TOPICS, Topic


class LocalBus:
    """In-process hand-off between composed nodes, as rclcpp's intra-process communication does it.

    A topic whose publisher node is composed in this process reaches the composed subscribers by reference,
    through one FIFO that the spin loop drains (never a nested call, so a lockstep loop cannot recurse), and is
    still published to DDS for everyone else (the recorder, tools). The composed subscribers do not subscribe
    to it over DDS as well: that delivery (take, deserialise, dispatch) is what the bus saves. So an outside
    publisher on such a topic is not heard inside the process; a composed process owns its topics. Subscribers
    only read the messages, and a publisher refills a message of its own only on topics no composed node
    subscribes to (:meth:`CountedPublisher.message`), so sharing them is safe.
    """

    BATCH = 64          # in-process callbacks between two non-blocking DDS polls

    #: per-step topics whose composed subscribers only read the message inside their callback (audited: they
    #: convert it to arrays at once), so a publisher may refill a message once its deliveries have run
    POOLED = frozenset({'/joint_states', '/ee_twist', '/ground_truth/ee_pose', '/vslam/pose', '/effort_command',
                        '/controller/desired_pose'})

    def __init__(self, node_names, topics: tuple[Topic, ...] = TOPICS):
        self.nodes = frozenset(node_names)
        self._publisher = {t.name: t.publisher for t in topics}
        self._callbacks: dict[str, list[Callable]] = {}
        self._queue: deque = deque()
        self.in_flight: dict[int, int] = {}      # id(message) → deliveries not yet run
        #: callbacks with a bounded backlog (realtime, contract.topics.REALTIME_BACKLOG_S): callback → (keep, its
        #: queued entries oldest first); an entry pushed out is marked dead and counted in ``skipped`` (per callback)
        self._bounded: dict[Callable, tuple[int, deque]] = {}
        self.skipped: dict[Callable, int] = {}
        self._clock_source = None                # the TimeSource of share_clock

    def carries(self, topic: str) -> bool:
        return self._publisher.get(topic) in self.nodes

    def share_clock(self, node) -> bool:
        """Realtime: ``node``'s simulated-time clock follows /clock from the bus, through one TimeSource for the
        process, instead of its own /clock subscription over DDS. In realtime every period's /clock reaches every
        composed node's depth-1 subscription: four DDS deliveries and executor dispatches a period, about 0.15 ms of
        the 1 ms (in lockstep the bus's batches let those subscriptions drop most of them, which is cheaper than
        this, so lockstep keeps them). False if /clock is not published in this process or the node is on wall
        time."""
        from rclpy.time_source import TimeSource

        own = getattr(node, '_time_source', None)        # rclpy keeps a node's TimeSource there (no public getter)
        if not self.carries('/clock') or own is None or not own.ros_time_is_active:
            return False
        if self._clock_source is None:
            self._clock_source = TimeSource()
            self._clock_source.ros_time_is_active = True  # (no node: it subscribes to nothing itself)
            self.subscribe('/clock', self._clock_source.clock_callback)
        own.detach_node()                                 # drops the node's own /clock subscription
        self._clock_source.attach_clock(node.get_clock())
        return True

    def subscribe(self, topic: str, callback: Callable, keep: int | None = None) -> None:
        """``keep``: at most this many of the topic's messages wait for ``callback`` (older ones are skipped, as a
        KEEP_LAST depth does over DDS); None: every message, in order."""
        self._callbacks.setdefault(topic, []).append(callback)
        if keep is not None:
            self._bounded[callback] = (max(1, int(keep)), deque())
            self.skipped.setdefault(callback, 0)

    def unsubscribe(self, topic: str, callback: Callable) -> None:
        self._callbacks[topic] = [cb for cb in self._callbacks.get(topic, ()) if cb is not callback]
        bounded = self._bounded.pop(callback, None)
        if bounded is not None:
            for entry in bounded[1]:             # its queued deliveries will not run
                self._kill(entry)

    def local_subscribers(self, topic: str) -> int:
        return len(self._callbacks.get(topic, ()))

    def deliver(self, topic: str, msg) -> None:
        callbacks = self._callbacks.get(topic, ())
        if callbacks:
            key = id(msg)
            self.in_flight[key] = self.in_flight.get(key, 0) + len(callbacks)
            bounded = self._bounded
            for cb in callbacks:
                entry = [cb, msg]
                if bounded:
                    limit = bounded.get(cb)
                    if limit is not None:
                        keep, queued = limit
                        queued.append(entry)
                        if len(queued) > keep:
                            self._kill(queued.popleft())
                            self.skipped[cb] += 1
                self._queue.append(entry)

    def _kill(self, entry: list) -> None:
        """A queued delivery that will not run (pushed out of a bounded backlog, or unsubscribed)."""
        if entry[0] is None:
            return
        entry[0] = None
        self._done(id(entry[1]))

    def _done(self, key: int) -> None:
        left = self.in_flight[key] - 1
        if left:
            self.in_flight[key] = left
        else:
            del self.in_flight[key]

    @property
    def pending(self) -> bool:
        return bool(self._queue)

    def run(self, limit: int) -> int:
        """Call up to ``limit`` queued callbacks (in publish order); returns how many ran."""
        queue, in_flight, bounded = self._queue, self.in_flight, self._bounded
        n = 0
        while queue and n < limit:
            cb, msg = entry = queue.popleft()
            if cb is None:                       # skipped (a newer message of a bounded backlog came)
                continue
            if bounded:
                limit_cb = bounded.get(cb)
                if limit_cb is not None:
                    limit_cb[1].popleft()        # (its oldest queued entry is this one)
            try:
                cb(msg)
            finally:
                entry[0] = None
                key = id(msg)
                left = in_flight[key] - 1
                if left:
                    in_flight[key] = left
                else:
                    del in_flight[key]
            n += 1
        return n


class CountedPublisher:
    """A publisher that counts what it sent, so a run can prove the bag holds every published message."""

    def __init__(self, pub, counts: dict[str, int], topic: str, bus: LocalBus | None = None):
        self._pub, self._counts, self._topic = pub, counts, topic
        self._bus = bus if bus is not None and bus.carries(topic) else None
        self._scratch = None
        self._pool: list = []
        counts[topic] = 0

    def message(self):
        """A message to fill and publish: one kept by this publisher and refilled each time (publish serialises at
        once, so DDS keeps no reference to it). While in-process subscribers may still hold one (the bus hands over
        references): on a pooled topic (LocalBus.POOLED) one of a few kept messages whose deliveries have all run,
        otherwise a fresh one. (Building the nested message objects costs about 10 µs a message.)"""
        bus = self._bus
        if bus is not None and bus.local_subscribers(self._topic):
            if self._topic not in LocalBus.POOLED:
                return self._pub.msg_type()
            for msg in self._pool:
                if id(msg) not in bus.in_flight:
                    return msg
            msg = self._pub.msg_type()
            if len(self._pool) < 4:
                self._pool.append(msg)
            return msg
        if self._scratch is None:
            self._scratch = self._pub.msg_type()
        return self._scratch

    def publish(self, msg) -> None:
        self._pub.publish(msg)
        self._counts[self._topic] += 1
        if self._bus is not None:
            self._bus.deliver(self._topic, msg)

    def get_subscription_count(self) -> int:
        return self._pub.get_subscription_count()

    def wait_for_all_acked(self, timeout_s: float) -> bool:
        from rclpy.duration import Duration
        return self._pub.wait_for_all_acked(Duration(nanoseconds=int(timeout_s * 1e9)))
