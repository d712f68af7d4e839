"""An rclpy node that records topics into a rosbag2 (MCAP) through :class:`vslam_control.bag.BagWriter`.

Subscriptions are raw (the CDR bytes are written as received, nothing is deserialised) and use each topic's
own QoS, so every message a RELIABLE publisher sends after the match is recorded.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable
from pathlib import Path

from rclpy.node import Node

from ..bag import BagWriter
from . import messages as m
from .node_common import qos_profile
from .topics import Topic


class BagRecorder(Node):
    def __init__(self, bag_path: Path, topics: Iterable[Topic], custom_data: dict[str, str] | None = None,
                 every: dict[str, int] | None = None, compress: bool = False,
                 on_message: dict[str, Callable[[bytes], None]] | None = None, **kwargs):
        """``every``: record only every k-th message of these topics (images); ``compress``: zstd MCAP chunks;
        ``on_message``: also hand the raw message of these topics to a callback (after it is recorded)."""
        super().__init__('vslam_recorder', **kwargs)
        self.on_message = dict(on_message or {})
        self.topics = list(topics)
        self.writer = BagWriter(bag_path, self.topics, custom_data, compress=compress)
        self.counts = {t.name: 0 for t in self.topics}
        self.every = dict(every or {})
        self.sim_time_ns = 0
        for t in self.topics:
            cls = m.msg_class(t.msgtype.rsplit('/', 1)[-1])
            self.create_subscription(cls, t.name, self._writer_for(t.name), qos_profile(t.qos), raw=True)

    def _writer_for(self, name: str):
        write = self.writer.write
        counts = self.counts
        is_clock = name == '/clock'
        k = self.every.get(name, 1)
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
        hook = self.on_message.get(name)
        if hook is not None:
            def watched(raw: bytes) -> None:
                callback(raw)
                hook(raw)
            return watched
        return callback

    def close(self) -> None:
        self.writer.close()


def _clock_ns(raw: bytes) -> int:
    """sec, nanosec of a CDR rosgraph_msgs/Clock (4-byte encapsulation header, then int32 + uint32)."""
    sec = int.from_bytes(raw[4:8], 'little', signed=True)
    nsec = int.from_bytes(raw[8:12], 'little')
    return sec * 1_000_000_000 + nsec
