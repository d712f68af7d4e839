"""Writing a rosbag2 bag with rosbags only (no rclpy): the Jazzy typestore, the QoS of a topic and :class:`BagWriter`.

:class:`BagWriter` writes the raw CDR bytes the recorder receives into a version-9 MCAP rosbag2
directory (what Jazzy's ``ros2 bag record`` writes), with the QoS of the topic table so that
``ros2 bag play`` offers the same QoS as the live nodes.
"""

from __future__ import annotations

import functools
from collections.abc import Iterable, Mapping
from pathlib import Path
from types import TracebackType

from vslam_control.contract import topics as tp
from vslam_control.errors import ConfigError

#: Key of :attr:`BagWriter` custom data (metadata.yaml ``custom_data``) holding the scenario name.
SCENARIO_KEY = 'scenario'


@functools.cache
def typestore():
    """The Jazzy typestore: building it takes ~0.1 s, so once per process."""
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_JAZZY)


def rosbags_qos(qos: tp.Qos):
    """The rosbags QoS profile (written to metadata.yaml) of a topic-table :class:`~vslam_control.contract.topics.Qos`.

    History is KEEP_LAST with the table's depth, as the nodes create their endpoints. Deadline, lifespan and
    lease duration are {0, 0} ("unspecified", rclpy's default), which a player maps to the RMW default.
    """
    from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime

    zero = QosTime(0, 0)
    try:
        reliability = QosReliability[qos.reliability.upper()]
        durability = QosDurability[qos.durability.upper()]
    except KeyError as exc:
        raise ValueError(f'unknown QoS value {exc} in {qos}') from None
    return Qos(history=QosHistory.KEEP_LAST, depth=int(qos.depth), reliability=reliability,
               durability=durability, deadline=zero, lifespan=zero, liveliness=QosLiveliness.AUTOMATIC,
               liveliness_lease_duration=zero, avoid_ros_namespace_conventions=False)


class BagWriter:
    """A version-9 MCAP rosbag2 directory with one connection per topic of the table.

    ``write`` is a dict lookup plus the rosbags MCAP writer (no deserialisation, no per-message
    bookkeeping here), so a recorder keeps up with every step of a lockstep run. The bag is closed
    (metadata.yaml written) also when the ``with`` block ends in an exception: a recording cut short
    by Ctrl-C is then still a readable bag with everything received so far.
    """

    def __init__(self, path: str | Path, topics: Iterable[tp.Topic], custom_data: Mapping[str, str] | None = None,
                 compress: bool = False):
        """``compress``: zstd-compressed MCAP chunks (rosbags' storage compression; readers decompress them
        transparently). Worth it for images: a rendered frame compresses about 10x."""
        from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin, Writer, WriterError

        self.path = Path(path)
        if self.path.exists():
            raise ConfigError('--bag', f'{self.path} exists already; not overwriting a bag (choose a new path)')
        writer = Writer(self.path, version=9, storage_plugin=StoragePlugin.MCAP)
        if compress:
            writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
        for key, value in (custom_data or {}).items():
            writer.set_custom_data(str(key), str(value))
        try:
            writer.open()
        except WriterError as exc:
            raise ConfigError('--bag', str(exc)) from None
        except OSError as exc:
            raise ConfigError('--bag', f'cannot create {self.path}: {exc.strerror}') from None
        self._writer = writer
        self._connections: dict = {}
        try:
            store = typestore()
            for topic in topics:
                self._connections[topic.name] = writer.add_connection(
                    topic.name, topic.msgtype, typestore=store, offered_qos_profiles=[rosbags_qos(topic.qos)])
        except BaseException:
            self.close()
            raise
        self._closed = False

    @property
    def topics(self) -> list[str]:
        return list(self._connections)

    def write(self, topic_name: str, t_ns: int, raw_cdr: bytes | memoryview) -> None:
        """Append one serialised message; ``t_ns`` is the bag (receive) time in ns."""
        try:
            conn = self._connections[topic_name]
        except KeyError:
            raise ValueError(f'BagWriter: topic {topic_name!r} was not registered '
                             f'(registered: {", ".join(self._connections)})') from None
        self._writer.write(conn, t_ns, raw_cdr)

    def close(self) -> None:
        """Finish the MCAP file and write metadata.yaml; later calls do nothing."""
        if getattr(self, '_closed', False) or self._writer.storage is None:
            self._closed = True
            return
        self._closed = True
        self._writer.close()

    def __enter__(self) -> BagWriter:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()
