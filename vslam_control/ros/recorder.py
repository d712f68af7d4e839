"""An rclpy node that records topics into a rosbag2 (MCAP) with :class:`vslam_control.recording.bag_writer.BagWriter`.

Subscriptions are raw (the CDR bytes are written as received, nothing is deserialised) and use each topic's
own QoS, so every message a RELIABLE publisher sends after the match is recorded.

With ``derived`` (a :class:`vslam_control.recording.visualization.DerivedTopics`) the recorder also writes the
topics for the ROS tools (robot description, TF, markers, paths, errors) into the bag: each derived message at
the log time of the recorded message it comes from, in this callback, after that message is written (the recorder
is not on the lockstep path; the cost is a stamp read per source message and a few derivations per TF step).
Each derived topic whose message package is importable is also published live (the CDR bytes as they are; rclpy
publishes them raw); tf2_msgs is not in the PyPI wheels, so there /tf and /tf_static are in the bag only.
"""

from __future__ import annotations

import importlib
import sys
import time
from collections.abc import Callable, Iterable
from pathlib import Path

from rclpy.node import Node

from vslam_control.contract import messages as m
from vslam_control.contract.topics import Topic
from vslam_control.recording.bag_writer import BagWriter
from vslam_control.ros.qos import qos_profile


class BagRecorder(Node):
    def __init__(self, bag_path: Path, topics: Iterable[Topic], custom_data: dict[str, str] | None = None,
                 every: dict[str, int] | None = None, compress: bool = False,
                 on_message: dict[str, Callable[[bytes], None]] | None = None, derived=None, **kwargs):
        """``every``: record only every k-th message of these topics (images); ``compress``: zstd MCAP chunks;
        ``on_message``: also hand the raw message of these topics to a callback (after it is recorded);
        ``derived``: a visualization.DerivedTopics fed every recorded message of its sources (module docstring)."""
        super().__init__('vslam_recorder', **kwargs)
        self.on_message = dict(on_message or {})
        self.topics = list(topics)
        self.derived = derived
        derived_topics = list(derived.topics) if derived is not None else []
        self.writer = BagWriter(bag_path, self.topics + derived_topics, custom_data, compress=compress)
        self.counts = {t.name: 0 for t in self.topics}
        #: derived messages written per topic (not recorded ones: vslam_run's completeness check never sees them)
        self.derived_counts = {t.name: 0 for t in derived_topics}
        self.live = {}
        self.derived_s = 0.0            # CPU time spent deriving, writing and publishing them
        self.every = dict(every or {})
        self.sim_time_ns = 0
        for t in self.topics:
            cls = m.msg_class(t.msgtype.rsplit('/', 1)[-1])
            self.create_subscription(cls, t.name, self._writer_for(t.name), qos_profile(t.qos), raw=True)
        if derived is not None:
            for t in derived_topics:
                cls = _message_class(t.msgtype)
                if cls is not None:
                    self.live[t.name] = self.create_publisher(cls, t.name, qos_profile(t.qos))
            self._emit(time.time_ns(), derived.start())

    @property
    def bag_only(self) -> list[str]:
        """Derived topics written to the bag but not published live (their message package is not installed)."""
        return [name for name in self.derived_counts if name not in self.live]

    def _emit(self, t_ns: int, out) -> None:
        write, counts, live = self.writer.write, self.derived_counts, self.live
        for topic, data in out:
            write(topic, t_ns, data)
            counts[topic] += 1
            pub = live.get(topic)
            if pub is not None:
                try:
                    pub.publish(data)
                except Exception as exc:    # noqa: BLE001 - a viewer's topic must never stop the recording
                    del live[topic]
                    print(f'vslam_recorder: no longer publishing {topic} live: {exc}', file=sys.stderr)

    def _writer_for(self, name: str):
        write = self.writer.write
        counts = self.counts
        is_clock = name == '/clock'
        k = self.every.get(name, 1)
        feed = self.derived.feed if self.derived is not None and name in self.derived.sources else None
        if k > 1:
            received = [0]

            def decimated(raw: bytes) -> None:
                if received[0] % k == 0:
                    write(name, time.time_ns(), raw)
                    counts[name] += 1
                received[0] += 1
            return decimated

        def callback(raw: bytes) -> None:
            now = time.time_ns()
            write(name, now, raw)
            counts[name] += 1
            if is_clock:
                self.sim_time_ns = _clock_ns(raw)
        if feed is not None:
            emit = self._emit

            clock = time.thread_time

            def derive(raw: bytes) -> None:        # a source of derived topics: they share its log time
                now = time.time_ns()
                write(name, now, raw)
                counts[name] += 1
                t0 = clock()
                out = feed(name, raw)
                if out:
                    emit(now, out)
                self.derived_s += clock() - t0
            callback = derive
        hook = self.on_message.get(name)
        if hook is not None:
            def watched(raw: bytes) -> None:
                callback(raw)
                hook(raw)
            return watched
        return callback

    def close(self) -> None:
        """Write what closes the derived topics (each path with its last pose, the last map), then close the bag."""
        derived, self.derived = self.derived, None
        try:
            if derived is not None:
                t0 = time.thread_time()
                self._emit(time.time_ns(), derived.finish())
                self.derived_s += time.thread_time() - t0
        finally:
            self.writer.close()


def _message_class(msgtype: str):
    """The rclpy class of ``pkg/msg/Name``, or None if that message package is not installed."""
    pkg, _, name = msgtype.split('/')
    try:
        return getattr(importlib.import_module(f'{pkg}.msg'), name)
    except (ImportError, AttributeError):
        return None


def _clock_ns(raw: bytes) -> int:
    """sec, nanosec of a CDR rosgraph_msgs/Clock (4-byte encapsulation header, then int32 + uint32)."""
    sec = int.from_bytes(raw[4:8], 'little', signed=True)
    nsec = int.from_bytes(raw[8:12], 'little')
    return sec * 1_000_000_000 + nsec
