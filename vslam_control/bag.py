"""rosbag2 recording and replay of the pipeline's topics, with rosbags only (no rclpy).

:class:`BagWriter` writes the raw CDR bytes the recorder receives into a version-9 MCAP rosbag2
directory (what Jazzy's ``ros2 bag record`` writes), with the QoS of the topic table so that
``ros2 bag play`` offers the same QoS as the live nodes. :func:`read_run_log` turns any rosbag2
bag with the required topics back into a :class:`~vslam_control.metrics.RunLog`, so the replay
reports metrics and figures through exactly the code path of the offline simulation.

Conversions of single messages are the duck-typed readers of :mod:`vslam_control.ros.messages`
(they accept rosbags message objects as well as rclpy ones); this module only collects them and
aligns the streams with vectorised numpy.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from types import TracebackType

import numpy as np
import yaml

from .errors import ConfigError
from .metrics import RunLog
from .ros import topics as tp
from .ros.messages import (
    MessageError,
    joint_vector,
    ns_from_stamp,
    parse_float,
    parse_floats,
    point_cloud_to_arrays,
    pose_to_arrays,
    status_values,
)

#: Key of :attr:`BagWriter` custom data (metadata.yaml ``custom_data``) holding the scenario name.
SCENARIO_KEY = 'scenario'

POSE = 'geometry_msgs/msg/PoseStamped'
JOINT_STATE = 'sensor_msgs/msg/JointState'
DIAGNOSTICS = 'diagnostic_msgs/msg/DiagnosticArray'
POINT_CLOUD = 'sensor_msgs/msg/PointCloud2'

#: Topics read by :func:`read_run_log` and the type each must have.
REPLAY_TYPES: dict[str, str] = {
    '/ground_truth/ee_pose': POSE,
    '/controller/desired_pose': POSE,
    '/vslam/pose': POSE,
    '/effort_command': JOINT_STATE,
    '/vslam/status': DIAGNOSTICS,
    '/controller/status': DIAGNOSTICS,
    '/vslam/map': POINT_CLOUD,
    '/ground_truth/landmarks': POINT_CLOUD,
}


@functools.cache
def _typestore():
    """The Jazzy typestore: building it takes ~0.1 s, so once per process."""
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_JAZZY)


def rosbags_qos(qos: tp.Qos):
    """The rosbags QoS profile (written to metadata.yaml) of a topic-table :class:`~vslam_control.ros.topics.Qos`.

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


# --------------------------------------------------------------------------- writing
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
            store = _typestore()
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


# --------------------------------------------------------------------------- reading
def _bag_metadata(bag: Path) -> dict:
    """The rosbag2_bagfile_information block of metadata.yaml ({} if unreadable).

    Read directly because rosbags exposes custom_data only through private attributes.
    """
    try:
        data = yaml.safe_load((bag / 'metadata.yaml').read_text())
        info = data.get('rosbag2_bagfile_information', {}) if isinstance(data, dict) else {}
        return info if isinstance(info, dict) else {}
    except (OSError, yaml.YAMLError, UnicodeDecodeError):
        return {}


def _hold_index(stamps: np.ndarray, t_ns: np.ndarray) -> np.ndarray:
    """Index of the latest sample with stamp <= each of ``t_ns`` (-1 if none): exact match or zero-order hold.

    ``stamps`` must be sorted; for equal stamps the last one (the most recently received) wins.
    """
    return np.searchsorted(stamps, t_ns, side='right') - 1


def _sorted_stream(stamps: list[int], *values: list) -> tuple[np.ndarray, list[np.ndarray]]:
    """Stamps and stacked values sorted by stamp (stable: receive order breaks ties)."""
    s = np.asarray(stamps, dtype=np.int64)
    order = np.argsort(s, kind='stable')
    return s[order], [np.asarray(v)[order] if len(v) else np.asarray(v) for v in values]


class _Streams:
    """Per-topic accumulators filled in one pass over the bag; one handler call per message."""

    def __init__(self) -> None:
        self.poses: dict[str, tuple[list[int], list[np.ndarray], list[np.ndarray]]] = {
            name: ([], [], []) for name in ('/ground_truth/ee_pose', '/controller/desired_pose', '/vslam/pose')}
        self.joint_names: list[str] | None = None
        self.tau_stamps: list[int] = []
        self.tau: list[np.ndarray] = []
        self.obs: list[tuple[int, dict[str, str]]] = []
        self.ctl: list[tuple[int, dict[str, str]]] = []
        self.map_msg = None
        self.landmarks_msg = None
        self.unnamed_status = 0

    def handler(self, topic: str) -> Callable[[object], None]:
        if topic in self.poses:
            stamps, rots, pos = self.poses[topic]

            def pose(msg) -> None:
                r, p = pose_to_arrays(msg.pose)
                stamps.append(ns_from_stamp(msg.header.stamp))
                rots.append(r)
                pos.append(p)
            return pose
        if topic == '/effort_command':
            return self._effort
        if topic == '/vslam/status':
            return functools.partial(self._status, self.obs, tp.OBSERVER_STATUS)
        if topic == '/controller/status':
            return functools.partial(self._status, self.ctl, tp.CONTROLLER_STATUS)
        if topic == '/vslam/map':
            return self._map
        if topic == '/ground_truth/landmarks':
            return self._landmarks
        raise KeyError(topic)

    def _effort(self, msg) -> None:
        if self.joint_names is None:
            self.joint_names = [str(n) for n in msg.name]
        self.tau.append(joint_vector(msg, 'effort', self.joint_names))
        self.tau_stamps.append(ns_from_stamp(msg.header.stamp))

    def _status(self, out: list, name: str, msg) -> None:
        values = status_values(msg, name)
        if values is None:
            self.unnamed_status += 1
        else:
            out.append((ns_from_stamp(msg.header.stamp), values))

    def _map(self, msg) -> None:
        self.map_msg = msg

    def _landmarks(self, msg) -> None:
        self.landmarks_msg = msg


def _open_reader(bag: Path):
    """An opened AnyReader, or ConfigError with a one-line reason (never a rosbags traceback)."""
    from rosbags.highlevel import AnyReader, AnyReaderError
    from rosbags.rosbag2 import ReaderError

    if not bag.exists():
        raise ConfigError('bag', f'{bag} does not exist')
    if not bag.is_dir() or not (bag / 'metadata.yaml').is_file():
        raise ConfigError('bag', f'{bag} is not a rosbag2 directory (no metadata.yaml)')
    try:
        reader = AnyReader([bag], default_typestore=_typestore())
        reader.open()
    except (AnyReaderError, ReaderError, OSError, KeyError, ValueError) as exc:
        detail = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise ConfigError('bag', f'cannot open {bag}: {detail}') from None
    return reader


def _read_streams(bag: Path, require: bool = True) -> tuple[_Streams, dict[str, int], dict[str, str]]:
    """Decode the replay topics of ``bag``: (streams, message count per topic, type per topic)."""
    from rosbags.highlevel import AnyReaderError
    from rosbags.rosbag2 import ReaderError

    reader = _open_reader(bag)
    try:
        counts: dict[str, int] = {}
        types: dict[str, str] = {}
        for conn in reader.connections:
            counts[conn.topic] = counts.get(conn.topic, 0) + int(conn.msgcount)
            types.setdefault(conn.topic, conn.msgtype)
        missing = [name for name in tp.REPLAY_REQUIRED if name not in counts or counts[name] == 0]
        if missing and require:
            raise ConfigError('bag', f"bag {bag} lacks topics: {', '.join(missing)} "
                              f"(has: {', '.join(sorted(counts)) or 'nothing'})")
        wrong = [f'{c.topic} is {c.msgtype}, expected {REPLAY_TYPES[c.topic]}' for c in reader.connections
                 if c.topic in REPLAY_TYPES and c.msgtype != REPLAY_TYPES[c.topic]]
        if wrong:
            raise ConfigError('bag', f"bag {bag} has topics of the wrong type: {'; '.join(wrong)}")
        streams = _Streams()
        wanted = [c for c in reader.connections if c.topic in REPLAY_TYPES]
        handlers = {c.id: (streams.handler(c.topic), c.msgtype) for c in wanted}
        deserialize = reader.deserialize
        where = 'before the first message'
        try:
            for conn, ts, raw in reader.messages(connections=wanted):
                where = f'in a {conn.topic} message at bag time {ts} ns'
                handle, msgtype = handlers[conn.id]
                handle(deserialize(raw, msgtype))
        except (MessageError, AnyReaderError, ReaderError, AttributeError, TypeError, KeyError) as exc:
            raise ConfigError('bag', f'{bag}: cannot decode {where}: {exc}') from None
        return streams, counts, types
    finally:
        reader.close()


def _stack_poses(entry: tuple[list[int], list[np.ndarray], list[np.ndarray]]):
    stamps, rots, pos = entry
    s, (r, p) = _sorted_stream(stamps, rots, pos)
    return s, r.reshape(-1, 3, 3), p.reshape(-1, 3)


def _sorted_status(status: list[tuple[int, dict[str, str]]]) -> list[tuple[int, dict[str, str]]]:
    """Status messages by stamp (stable: receive order breaks ties, so 'last' means last published)."""
    return sorted(status, key=lambda item: item[0])


def _status_column(status: list[tuple[int, dict[str, str]]], key: str) -> list[str | None]:
    return [values.get(key) for _, values in status]


def _jump_times(status: list[tuple[int, dict[str, str]]]) -> np.ndarray:
    return np.array([ns for ns, values in status if values.get('jumped', '').strip().lower() == 'true'],
                    dtype=np.int64) / 1e9


def _last_value(status: list[tuple[int, dict[str, str]]], key: str) -> str | None:
    for _, values in reversed(status):
        if key in values:
            return values[key]
    return None


# --------------------------------------------------------------------------- damaged bags
def read_mcap_prefix(mcap_path: Path) -> tuple[dict[int, tuple[str, str]], list[tuple[int, int, bytes]], bool]:
    """Everything readable from an MCAP file, in order, even if it is truncated (recorder killed).

    Returns ({channel id: (topic, msgtype)}, [(channel id, log time ns, CDR bytes)], complete).
    """
    from mcap.records import Channel, Message, Schema
    from mcap.stream_reader import StreamReader

    schemas: dict[int, str] = {}
    channels: dict[int, tuple[str, str]] = {}
    messages: list[tuple[int, int, bytes]] = []
    complete = True
    with open(mcap_path, 'rb') as fh:
        try:
            for rec in StreamReader(fh, skip_magic=False).records:
                if isinstance(rec, Schema):
                    schemas[rec.id] = rec.name
                elif isinstance(rec, Channel):
                    channels[rec.id] = (rec.topic, schemas.get(rec.schema_id, ''))
                elif isinstance(rec, Message) and rec.channel_id in channels:
                    messages.append((rec.channel_id, rec.log_time, bytes(rec.data)))
        except Exception:        # noqa: BLE001 - any decoding error ends the readable prefix
            complete = False
    return channels, messages, complete


def rebuild_bag(mcap_path: Path, dst: Path, custom_data: Mapping[str, str] | None = None) -> dict:
    """Write the readable prefix of ``mcap_path`` as a complete new bag ``dst`` (metadata.yaml + .mcap)."""
    channels, messages, complete = read_mcap_prefix(mcap_path)
    known = dict(tp.BY_NAME)
    topics = [known.get(topic) or tp.Topic(topic, msgtype, '', (), tp.Qos(), 'recovered')
              for topic, msgtype in dict(channels.values()).items()]
    with BagWriter(dst, topics, custom_data) as writer:
        for cid, t_ns, raw in messages:
            writer.write(channels[cid][0], t_ns, raw)
    return {'messages': len(messages), 'complete_file': complete, 'topics': len(topics)}


def _single_mcap(bag: Path) -> Path | None:
    files = sorted(bag.glob('*.mcap')) if bag.is_dir() else []
    return files[0] if len(files) == 1 else None


def repair_bag(bag_dir: str | Path) -> dict:
    """Make a damaged bag (no metadata.yaml, or a truncated .mcap) readable again, losing nothing.

    The readable prefix is written as a new .mcap with metadata.yaml; the original file is kept beside it as
    ``<name>.mcap.orig``. A bag that opens and decodes already is left alone.
    """
    import shutil
    import tempfile

    bag = Path(bag_dir)
    mcap_path = _single_mcap(bag)
    if mcap_path is None:
        raise ConfigError('bag', f'{bag}: no single .mcap file to repair')
    if (bag / 'metadata.yaml').is_file():
        try:
            _read_streams(bag, require=False)
            return {'repaired': False, 'reason': 'the bag is readable as it is'}
        except ConfigError:
            pass
    custom = {str(k): str(v) for k, v in (_bag_metadata(bag).get('custom_data') or {}).items()} \
        if (bag / 'metadata.yaml').is_file() else None
    with tempfile.TemporaryDirectory(dir=bag.parent, prefix='.repair_') as tmp:
        new = Path(tmp) / 'bag'
        info = rebuild_bag(mcap_path, new, custom)
        orig = mcap_path.with_name(mcap_path.name + '.orig')
        mcap_path.rename(orig)
        (bag / 'metadata.yaml').unlink(missing_ok=True)
        for f in new.iterdir():
            shutil.move(str(f), str(bag / (mcap_path.name if f.suffix == '.mcap' else f.name)))
    _fix_relative_path(bag, mcap_path.name)
    return {'repaired': True, 'kept_original_as': orig.name, **info}


def _fix_relative_path(bag: Path, mcap_name: str) -> None:
    """Point metadata.yaml at the (renamed) .mcap file."""
    meta_path = bag / 'metadata.yaml'
    meta = yaml.safe_load(meta_path.read_text())
    info = meta['rosbag2_bagfile_information']
    old = info['relative_file_paths'][0]
    info['relative_file_paths'] = [mcap_name]
    for f in info.get('files', []):
        if f.get('path') == old:
            f['path'] = mcap_name
    meta_path.write_text(yaml.safe_dump(meta, sort_keys=False))


def read_run_log(bag_dir: str | Path) -> tuple[RunLog, dict]:
    """Rebuild the RunLog of a recorded run from its topics alone; returns (log, info).

    Sample times are the ground-truth stamps. Desired pose, estimate and effort are aligned to them by
    stamp: an exact match in lockstep, otherwise the latest earlier message (zero-order hold, realtime
    runs); leading samples before every stream has a message are dropped. ``info`` holds the message
    count per topic, the scenario, the bag metadata (storage, version, custom_data), how many samples
    needed the hold per stream and warnings about missing status fields (filled with safe defaults).
    Raises ConfigError (one line) for a path that is not a bag, missing topics or undecodable messages.
    """
    import tempfile

    bag = Path(bag_dir)
    recovered = None
    with tempfile.TemporaryDirectory(prefix='vslam_replay_') as tmp:
        damaged = _single_mcap(bag) is not None and not (bag / 'metadata.yaml').is_file()
        if not damaged:
            try:
                streams, counts, types = _read_streams(bag)
            except ConfigError as exc:
                if 'lacks topics' in exc.message or 'wrong type' in exc.message or _single_mcap(bag) is None:
                    raise
                damaged = True
        if damaged:
            # No metadata (recorder killed) or an unreadable file: read what the MCAP file still holds.
            recovered = rebuild_bag(_single_mcap(bag), Path(tmp) / 'recovered')
            if recovered['messages'] == 0:
                raise ConfigError('bag', f'{bag}: nothing readable in {_single_mcap(bag).name}')
            streams, counts, types = _read_streams(Path(tmp) / 'recovered')
    meta = _bag_metadata(bag) if (bag / 'metadata.yaml').is_file() else {}
    custom = meta.get('custom_data') or {}
    custom = {str(k): str(v) for k, v in custom.items()} if isinstance(custom, dict) else {}
    warnings: list[str] = []

    gt_ns, r_true, p_true = _stack_poses(streams.poses['/ground_truth/ee_pose'])
    keep_last = np.append(gt_ns[1:] != gt_ns[:-1], True)         # duplicate stamps: the last received wins
    gt_ns, r_true, p_true = gt_ns[keep_last], r_true[keep_last], p_true[keep_last]
    des_ns, r_des, p_des = _stack_poses(streams.poses['/controller/desired_pose'])
    hat_ns, r_hat, p_hat = _stack_poses(streams.poses['/vslam/pose'])
    tau_ns, (tau,) = _sorted_stream(streams.tau_stamps, streams.tau)
    names = streams.joint_names or []
    tau = tau.reshape(len(tau_ns), len(names))

    aligned = {'/controller/desired_pose': _hold_index(des_ns, gt_ns), '/vslam/pose': _hold_index(hat_ns, gt_ns),
               '/effort_command': _hold_index(tau_ns, gt_ns)}
    first = max(int(np.argmax(idx >= 0)) if np.any(idx >= 0) else len(gt_ns) for idx in aligned.values())
    if first >= len(gt_ns):
        raise ConfigError('bag', f'{bag}: no ground-truth stamp has a desired pose, estimate and effort at or '
                          f'before it (stamps {gt_ns[0]}..{gt_ns[-1]} ns)')
    t_ns = gt_ns[first:]
    idx = {k: v[first:] for k, v in aligned.items()}
    stamps = {'/controller/desired_pose': des_ns, '/vslam/pose': hat_ns, '/effort_command': tau_ns}
    held = {k: int(np.count_nonzero(stamps[k][v] != t_ns)) for k, v in idx.items()}
    t = t_ns / 1e9

    # Observer potential: at the sample with the status stamp (or the latest earlier one), NaN elsewhere.
    obs = _sorted_status(streams.obs)
    obs_ns = np.array([ns for ns, _ in obs], dtype=np.int64)
    obs_u = np.array([parse_float(v or '') for v in _status_column(obs, 'potential')], dtype=float)
    observer_potential = np.full(len(t_ns), math.nan)
    at = _hold_index(t_ns, obs_ns)
    ok = (at >= 0) & (obs_ns <= t_ns[-1])           # statuses before the first or after the last sample are dropped
    observer_potential[at[ok]] = obs_u[ok]            # ascending stamps: the last status of a sample wins

    # Controller potential and everything else of the controller status: last message at or before each sample.
    ctl = _sorted_status(streams.ctl)
    ctl_ns = np.array([ns for ns, _ in ctl], dtype=np.int64)
    ctl_u = np.array([parse_float(v or '') for v in _status_column(ctl, 'potential')], dtype=float)
    controller_potential = np.full(len(t_ns), math.nan)
    if ctl:
        ci = _hold_index(ctl_ns, t_ns)
        controller_potential[ci >= 0] = ctl_u[ci[ci >= 0]]

    window_text = (_last_value(ctl, 'window_start_s'), _last_value(ctl, 'window_end_s'))
    window = (parse_float(window_text[0] or ''), parse_float(window_text[1] or ''))
    if not all(math.isfinite(w) for w in window) or window[0] > window[1]:
        warnings.append(f'controller status has no valid window ({window_text}); using the whole run')
        window = (float(t[0]), float(t[-1]))

    tau_max = _effort_limits(ctl, names, warnings)
    hold = [parse_float(v) for v in _status_column(ctl, 'hold_release_time_s') if v is not None]
    hold = [h for h in hold if math.isfinite(h)]

    map_estimate = None
    if streams.map_msg is not None:
        try:
            ids, pts = point_cloud_to_arrays(streams.map_msg)
        except MessageError as exc:
            raise ConfigError('bag', f'{bag}: bad /vslam/map message: {exc}') from None
        map_estimate = pts[np.argsort(ids, kind='stable')]

    landmarks = None
    if streams.landmarks_msg is not None:
        try:
            landmarks = point_cloud_to_arrays(streams.landmarks_msg)[1]   # in the order the landmark node has them
        except MessageError as exc:
            raise ConfigError('bag', f'{bag}: bad /ground_truth/landmarks message: {exc}') from None

    scenario = custom.get(SCENARIO_KEY) or bag.resolve().name
    log = RunLog(
        t=t, p_true=p_true[first:], R_true=r_true[first:], p_des=p_des[idx['/controller/desired_pose']],
        R_des=r_des[idx['/controller/desired_pose']], p_hat=p_hat[idx['/vslam/pose']],
        R_hat=r_hat[idx['/vslam/pose']], tau=tau[idx['/effort_command']], tau_max=tau_max, joint_names=names,
        observer_potential=observer_potential, controller_potential=controller_potential,
        observer_jump_times=_jump_times(obs), controller_jump_times=_jump_times(ctl),
        window=(float(window[0]), float(window[1])), scenario=scenario, landmarks=landmarks, map_estimate=map_estimate,
        hold_release_time=hold[-1] if hold else None)
    try:
        log.validate()
    except ValueError as exc:
        raise ConfigError('bag', f'{bag}: inconsistent run: {exc}') from None
    if streams.unnamed_status:
        warnings.append(f'{streams.unnamed_status} status messages without a '
                        f'{tp.OBSERVER_STATUS}/{tp.CONTROLLER_STATUS} entry were ignored')
    if recovered is not None:
        warnings.append(f"bag is damaged (no metadata.yaml or a truncated file): read the {recovered['messages']} "
                        "messages its MCAP file still holds; `vslam_replay --repair` makes it a complete bag again")
    info = {
        'recovered': recovered,
        'bag': str(bag),
        'scenario': scenario,
        'scenario_from': 'custom_data' if custom.get(SCENARIO_KEY) else 'directory name',
        'custom_data': custom,
        'storage': meta.get('storage_identifier'),
        'version': meta.get('version'),
        'ros_distro': meta.get('ros_distro'),
        'message_counts': dict(sorted(counts.items())),
        'topic_types': dict(sorted(types.items())),
        'samples': int(len(t_ns)),
        'dropped_leading_samples': int(first),
        'held_samples': held,
        'observer_status_messages': len(streams.obs),
        'controller_status_messages': len(streams.ctl),
        'observer_jumps_reported': _int_or_none(_last_value(obs, 'jumps')),
        'controller_jumps_reported': _int_or_none(_last_value(ctl, 'jumps')),
        'warnings': warnings,
    }
    return log, info


def _int_or_none(text: str | None) -> int | None:
    try:
        return int(text) if text is not None else None
    except ValueError:
        return None


def _effort_limits(ctl: list[tuple[int, dict[str, str]]], names: list[str], warnings: list[str]) -> np.ndarray:
    """tau_max ordered like the effort columns; +inf (never saturated) with a warning if the status lacks it."""
    limits = parse_floats(_last_value(ctl, 'effort_limits') or '')
    status_names = [n.strip() for n in (_last_value(ctl, 'joint_names') or '').split(',') if n.strip()]
    if len(limits) != len(names) or not np.all(limits > 0):
        warnings.append(f'controller status effort_limits {limits.tolist()} do not fit {len(names)} joints; '
                        'saturation is not evaluated')
        return np.full(len(names), math.inf)
    if status_names and status_names != names:
        if sorted(status_names) != sorted(names):
            raise ConfigError('bag', f'controller status joint_names {status_names} differ from the '
                              f'/effort_command joints {names}')
        limits = limits[[status_names.index(n) for n in names]]
    return limits
