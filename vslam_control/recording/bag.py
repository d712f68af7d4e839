"""rosbag2 recording and replay of the pipeline's topics, with rosbags only (no rclpy).

:class:`BagWriter` writes the raw CDR bytes the recorder receives into a version-9 MCAP rosbag2
directory (what Jazzy's ``ros2 bag record`` writes), with the QoS of the topic table so that
``ros2 bag play`` offers the same QoS as the live nodes. :func:`read_run_log` turns any rosbag2
bag with the required topics back into a :class:`~vslam_control.recording.metrics.RunLog`, so the replay
reports metrics and figures through exactly the code path of the offline simulation. It survives
what an outside publisher or a restarted node leaves in a bag: a message that fails validation is
skipped and counted per topic and reason, and of several messages with one stamp the first recorded
is used, as a lockstep consumer did.

Conversions of single messages are the duck-typed readers of :mod:`vslam_control.contract.messages`
(they accept rosbags message objects as well as rclpy ones); this module only collects them and
aligns the streams with vectorised numpy.
"""

from __future__ import annotations

import functools
import math
import os
from collections import Counter
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from types import TracebackType

import numpy as np
import yaml

from vslam_control.contract import topics as tp
from vslam_control.contract.messages import (
    MessageError,
    parse_float,
    parse_floats,
    point_cloud_to_arrays,
    pose_to_arrays,
    status_values,
)
from vslam_control.errors import ConfigError
from vslam_control.recording.metrics import RunLog

#: Key of :attr:`BagWriter` custom data (metadata.yaml ``custom_data``) holding the scenario name.
SCENARIO_KEY = 'scenario'

POSE = 'geometry_msgs/msg/PoseStamped'
JOINT_STATE = 'sensor_msgs/msg/JointState'
DIAGNOSTICS = 'diagnostic_msgs/msg/DiagnosticArray'
POINT_CLOUD = 'sensor_msgs/msg/PointCloud2'
FLOAT64_ARRAY = 'std_msgs/msg/Float64MultiArray'
#: the torques of a forward_command run (ros2_control's forward_command_controller topic): no header
ARRAY_COMMANDS = tp.COMMAND_TOPIC['forward_command']

#: Topics read by :func:`read_run_log` and the type each must have.
REPLAY_TYPES: dict[str, str] = {
    '/ground_truth/ee_pose': POSE,
    '/controller/desired_pose': POSE,
    '/vslam/pose': POSE,
    '/effort_command': JOINT_STATE,
    ARRAY_COMMANDS: FLOAT64_ARRAY,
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


#: how far (in control steps) a lockstep message may be stamped ahead of the last /clock recorded before it: the
#: recorder takes the topics' messages in an order that can differ from the order they were sent by hundreds of
#: steps on a loaded machine (two runs at once: more than 500 measured), so only far-future stamps are refused
AHEAD_OF_CLOCK_STEPS = 5000


def _run_params(bag: Path) -> dict:
    """The shared (``/**``) parameters of the run from the params.yaml vslam_run keeps beside the data ({} if none)."""
    try:
        data = yaml.safe_load((bag / 'params.yaml').read_text())
    except (OSError, yaml.YAMLError, UnicodeDecodeError):
        return {}
    shared = data.get('/**') if isinstance(data, dict) else None
    shared = shared.get('ros__parameters') if isinstance(shared, dict) else None
    return shared if isinstance(shared, dict) else {}


def _command_interface(params: Mapping, custom: Mapping, counts: Mapping[str, int]) -> str:
    """The run's command interface: params.yaml's /**.command_interface, else the bag's custom data (vslam_run
    writes both), else forward_command if the bag has its array topic and no /effort_command."""
    for given in (params.get('command_interface'), custom.get('command_interface')):
        if given in tp.COMMAND_TOPIC:
            return str(given)
    if counts.get(ARRAY_COMMANDS) and not counts.get(tp.COMMAND_TOPIC['joint_state']):
        return 'forward_command'
    return 'joint_state'


def _step_ns(params: Mapping) -> int | None:
    """The control step in ns as the nodes compute it (step_clock.StepClock), None if the rate is not given."""
    rate = params.get('control_rate_hz')
    if isinstance(rate, bool) or not isinstance(rate, (int, float)) or not math.isfinite(rate) or rate <= 0:
        return None
    step = int(round(1.0 / rate * 1e9))
    return step if step >= 1 else None


def _scrub(text: str, path: Path, shown: str) -> str:
    """``text`` with every spelling of ``path`` replaced by the name the user gave (never a temporary folder)."""
    for spelling in sorted({str(path), str(path.resolve())}, key=len, reverse=True):
        text = text.replace(spelling, shown)
    return text


def _hold_index(stamps: np.ndarray, t_ns: np.ndarray) -> np.ndarray:
    """Index of the latest sample with stamp <= each of ``t_ns`` (-1 if none): exact match or zero-order hold.

    ``stamps`` must be sorted and unique (:class:`_Streams` keeps one message per stamp).
    """
    return np.searchsorted(stamps, t_ns, side='right') - 1


# ---- validation: every message the replay reads is checked; a message that fails is skipped and counted
NS_PER_S = 1_000_000_000
POSE_TOPICS = ('/ground_truth/ee_pose', '/controller/desired_pose', '/vslam/pose')
CLOUD_TOPICS = ('/vslam/map', '/ground_truth/landmarks')
#: Replay topics whose header frame is the scenario's base frame; the others (effort, statuses) have no fixed frame.
BASE_FRAME_TOPICS = POSE_TOPICS + CLOUD_TOPICS
#: Float-valued status keys the replay reads, and whether NaN is a legal value (the node's "not yet").
_STATUS_FLOATS: dict[str, dict[str, bool]] = {
    tp.OBSERVER_STATUS: {'potential': False},
    tp.CONTROLLER_STATUS: {'potential': True, 'hold_release_time_s': True, 'window_start_s': False,
                           'window_end_s': False},
}


class _Skip(Exception):
    """A message the replay does not use; ``reason`` is its counter in ``info['skipped_messages']``."""

    def __init__(self, reason: str):
        super().__init__(reason)
        self.reason = reason


def _pose_payload(msg) -> tuple[np.ndarray, np.ndarray]:
    o, t = msg.pose.orientation, msg.pose.position
    if not all(math.isfinite(v) for v in (t.x, t.y, t.z, o.x, o.y, o.z, o.w)):
        raise _Skip('non_finite')
    try:
        return pose_to_arrays(msg.pose)
    except MessageError:
        raise _Skip('bad_quaternion') from None


def _effort_payload(msg) -> tuple[tuple[str, ...], np.ndarray]:
    """(names, effort) of a JointState; the names are checked against the run's joints later."""
    names = tuple(str(n) for n in msg.name)
    effort = np.asarray(msg.effort, dtype=float)
    if effort.shape != (len(names),):
        raise _Skip('wrong_length')
    if not np.all(np.isfinite(effort)):
        raise _Skip('non_finite')
    return names, effort


def _parsed_float(text: str, nan_ok: bool) -> float:
    try:
        x = float(text)
    except (TypeError, ValueError):
        raise _Skip('unparsable') from None
    if math.isinf(x) or (math.isnan(x) and not nan_ok):
        raise _Skip('non_finite')
    return x


def _status_payload(name: str, msg) -> dict[str, str]:
    """The KeyValues of the node's DiagnosticStatus; every value the replay reads must parse."""
    values = status_values(msg, name)
    if values is None:
        raise _Skip('no_status_entry')
    for key, nan_ok in _STATUS_FLOATS[name].items():
        if key in values:
            _parsed_float(values[key], nan_ok)
    if 'jumped' in values and values['jumped'].strip().lower() not in ('true', 'false'):
        raise _Skip('unparsable')
    if 'jumps' in values and _int_or_none(values['jumps']) is None:
        raise _Skip('unparsable')
    if 'effort_limits' in values:
        if any(_parsed_float(x, False) <= 0 for x in values['effort_limits'].split(',')):
            raise _Skip('implausible')
    return values


def _cloud_payload(msg) -> tuple[np.ndarray, np.ndarray]:
    try:
        return point_cloud_to_arrays(msg)
    except MessageError as exc:
        text = str(exc)
        reason = 'non_finite' if 'non-finite' in text else 'duplicate_ids' if 'duplicate' in text else 'malformed'
        raise _Skip(reason) from None


_PAYLOADS: dict[str, Callable[[object], object]] = {
    **{name: _pose_payload for name in POSE_TOPICS},
    '/effort_command': _effort_payload,
    '/vslam/status': functools.partial(_status_payload, tp.OBSERVER_STATUS),
    '/controller/status': functools.partial(_status_payload, tp.CONTROLLER_STATUS),
    **{name: _cloud_payload for name in CLOUD_TOPICS},
}


def _most_common(items: Iterable) -> object | None:
    """The most frequent item (the first seen on a tie), None if there is none."""
    counts = Counter(items)
    return counts.most_common(1)[0][0] if counts else None


class _Streams:
    """The replay topics of a bag, validated, in one pass over the bag plus one over what it kept.

    :meth:`add` (once per message, in recording order) decodes a message and applies the checks that need no
    context: stamp (negative, nanosec out of range, off the control-step grid when the step is known), finite
    values, array lengths, parsable status values. :meth:`finish` applies those that need the whole bag (the base
    frame and the joint names, unless params.yaml gives them) and keeps, per topic and stamp, the first valid
    message in recording order: what a lockstep consumer uses, which drops a later message for a step it has
    consumed already as stale. A later message with the same stamp is counted ``duplicate`` (identical bytes) or
    ``conflicting_stamp`` (different content). Every message that is not used is counted per topic and reason
    in :attr:`skipped`.

    The torques are read from the command topic of the run's ``command_interface``: /effort_command (JointState,
    stamped), or /effort_controller/commands (forward_command: a Float64MultiArray without a header, in the order
    of the controller status's ``command_joints``). An array's step is that of the /controller/desired_pose the
    controller published right after it for the same answer: the i-th array recorded gets the stamp of the i-th
    desired pose recorded (one writer each, and DDS keeps one writer's order). From there the arrays take the path
    of the stamped commands (names, first per stamp, duplicate, conflicting_stamp). What the pairing cannot see: a
    message of another publisher on either topic, or a controller killed between its two publications, shifts
    every later pair; counts that differ are skipped as ``unpaired`` and reported in the warnings.
    """

    def __init__(self, params: Mapping | None = None, command_interface: str = 'joint_state') -> None:
        params = params or {}
        self.command_topic = tp.COMMAND_TOPIC[command_interface]
        self.required = tp.replay_required(command_interface)
        #: forward_command: every array recorded, in order ((data, raw), None where it failed), and the stamp of
        #: every /controller/desired_pose recorded (None where it has none), to pair them by position
        self.arrays: list[tuple[np.ndarray, bytes] | None] = []
        self.answer_stamps: list[int | None] = []
        self.unpaired: tuple[int, int] | None = None
        self.step_ns = _step_ns(params)
        frame = params.get('base_frame')
        self.base_frame: str | None = frame if isinstance(frame, str) and frame else None
        self.base_frame_from = 'params.yaml' if self.base_frame else None
        self.joint_names: list[str] = []
        self.joint_names_from: str | None = None
        topics = [name for name in REPLAY_TYPES if name not in tp.COMMAND_TOPIC.values() or name == self.command_topic]
        self.records: dict[str, list[tuple[int, str, object, bytes]]] = {name: [] for name in topics}
        self.kept: dict[str, list[tuple[int, object]]] = {name: [] for name in topics}
        self.skipped: dict[str, Counter] = {}
        self.conflicting_stamps: dict[str, int] = {}
        #: lockstep bags: the newest /clock recorded so far (None: no rule, e.g. realtime)
        self.clock_ns: int | None = None

    def clock(self, raw: bytes) -> None:
        """A recorded /clock message (lockstep bags): the simulated time the pipeline had reached. The chain only
        advances one step at a time (the simulator's), so an outsider's /clock cannot move it ahead."""
        if len(raw) < 12 or self.step_ns is None:
            return
        ns = int.from_bytes(raw[4:8], 'little', signed=True) * NS_PER_S + int.from_bytes(raw[8:12], 'little')
        if (self.clock_ns is None and ns >= 0) or (self.clock_ns is not None
                                                   and 0 < ns - self.clock_ns <= self.step_ns):
            self.clock_ns = ns

    def skip(self, topic: str, reason: str) -> None:
        self.skipped.setdefault(topic, Counter())[reason] += 1

    def add(self, topic: str, raw: bytes, deserialize: Callable[[], object]) -> None:
        """Decode and check one message (``deserialize`` decodes ``raw``); a failing one is counted, not kept."""
        if topic == ARRAY_COMMANDS:
            self._add_array(raw, deserialize)
            return
        answer = topic == '/controller/desired_pose' and self.command_topic == ARRAY_COMMANDS
        stamp_ns = None
        try:
            try:
                msg = deserialize()
                stamp = msg.header.stamp
                sec, nsec, frame = int(stamp.sec), int(stamp.nanosec), str(msg.header.frame_id)
            except Exception:       # noqa: BLE001 - whatever the CDR decoder raises: the bytes are not a message
                raise _Skip('undecodable') from None
            if not 0 <= nsec < NS_PER_S:
                raise _Skip('bad_stamp')
            ns = sec * NS_PER_S + nsec
            if ns < 0:
                raise _Skip('negative_stamp')
            stamp_ns = ns
            if self.step_ns is not None and ns % self.step_ns:
                raise _Skip('off_grid')
            if self.clock_ns is not None and ns > self.clock_ns + AHEAD_OF_CLOCK_STEPS * self.step_ns:
                raise _Skip('ahead_of_clock')
            try:
                payload = _PAYLOADS[topic](msg)
            except (MessageError, ValueError, TypeError, AttributeError):
                raise _Skip('malformed') from None
        except _Skip as skip:
            self.skip(topic, skip.reason)
            return
        finally:
            if answer:
                self.answer_stamps.append(stamp_ns)     # the stamp it claims, for the array published with it
        self.records[topic].append((ns, frame, payload, bytes(raw)))

    def _add_array(self, raw: bytes, deserialize: Callable[[], object]) -> None:
        """A forward_command array: decoded and checked (finite values); its step comes in :meth:`finish`."""
        try:
            try:
                data = np.asarray(deserialize().data, dtype=float)
            except Exception:       # noqa: BLE001 - whatever the CDR decoder raises: the bytes are not a message
                raise _Skip('undecodable') from None
            if data.ndim != 1 or not data.size:
                raise _Skip('wrong_length')
            if not np.all(np.isfinite(data)):
                raise _Skip('non_finite')
        except _Skip as skip:
            self.skip(ARRAY_COMMANDS, skip.reason)
            self.arrays.append(None)                    # keeps its place in the pairing
            return
        self.arrays.append((data, bytes(raw)))

    def _pair_arrays(self, names: tuple[str, ...]) -> None:
        """Each array gets the stamp of the desired pose recorded at its position (class docstring)."""
        stamps, arrays = self.answer_stamps, self.arrays
        if len(stamps) != len(arrays):
            self.unpaired = (len(arrays), len(stamps))
        records = self.records[ARRAY_COMMANDS]
        for i, item in enumerate(arrays):
            if item is None:
                continue                                # counted when it was read
            ns = stamps[i] if i < len(stamps) else None
            if ns is None or (self.step_ns is not None and ns % self.step_ns):
                self.skip(ARRAY_COMMANDS, 'unpaired')
                continue
            data, raw = item
            if len(data) != len(names):
                self.skip(ARRAY_COMMANDS, 'wrong_length')
                continue
            records.append((ns, '', (names, data), raw))
        self.arrays, self.answer_stamps = [], []

    def finish(self) -> None:
        """Checks that need the whole bag, then the first valid message per stamp; frees the raw records."""
        if self.base_frame is None:
            self.base_frame = _most_common(rec[1] for name in BASE_FRAME_TOPICS for rec in self.records[name])
            self.base_frame_from = 'most messages' if self.base_frame is not None else None
        declared = _most_common(names for names in (
            tuple(n.strip() for n in rec[2].get('joint_names', '').split(',') if n.strip())
            for rec in self.records['/controller/status']) if names)
        command_joints = _most_common(names for names in (
            tuple(n.strip() for n in rec[2].get('command_joints', '').split(',') if n.strip())
            for rec in self.records['/controller/status']) if names)
        if self.command_topic == ARRAY_COMMANDS:
            if declared is None:
                declared = command_joints
            self._pair_arrays(command_joints or declared or ())
        if declared is not None:
            self.joint_names, self.joint_names_from = list(declared), 'controller status'
        else:
            sent = _most_common(rec[2][0] for rec in self.records[self.command_topic])
            if sent is not None:
                self.joint_names, self.joint_names_from = list(sent), f'most {self.command_topic} messages'
        for topic, records in self.records.items():
            first: dict[int, tuple[object, bytes]] = {}
            conflicting: set[int] = set()
            for ns, frame, payload, raw in records:
                try:
                    # lockstep: the simulator publishes /clock k after the state of step k, so no message of the
                    # pipeline is stamped after the last clock recorded (a run stopped by an intrusion leaves the
                    # outsider's messages there)
                    if self.clock_ns is not None and ns > self.clock_ns:
                        raise _Skip('after_last_clock')
                    if topic in BASE_FRAME_TOPICS and frame != self.base_frame:
                        raise _Skip('wrong_frame')
                    if topic == self.command_topic:
                        payload = self._ordered_effort(*payload)
                    elif topic == '/controller/status':
                        self._check_declared_joints(payload)
                except _Skip as skip:
                    self.skip(topic, skip.reason)
                    continue
                if ns in first:
                    if first[ns][1] == raw:
                        self.skip(topic, 'duplicate')
                    else:
                        self.skip(topic, 'conflicting_stamp')
                        conflicting.add(ns)
                    continue
                first[ns] = (payload, raw)
            self.kept[topic] = sorted(((ns, kept[0]) for ns, kept in first.items()), key=lambda item: item[0])
            if conflicting:
                self.conflicting_stamps[topic] = len(conflicting)
        self.records = {}

    def _ordered_effort(self, names: tuple[str, ...], effort: np.ndarray) -> np.ndarray:
        """The effort in the order of the run's joints; the message may list them in any order."""
        if list(names) == self.joint_names:
            return effort
        if len(set(names)) != len(names) or set(names) != set(self.joint_names):
            raise _Skip('wrong_names')
        index = {n: i for i, n in enumerate(names)}
        return effort[[index[n] for n in self.joint_names]]

    def _check_declared_joints(self, values: dict[str, str]) -> None:
        names = [n.strip() for n in values.get('joint_names', '').split(',') if n.strip()]
        if names and sorted(names) != sorted(self.joint_names):
            raise _Skip('wrong_names')
        limits = values.get('effort_limits')
        if limits and self.joint_names and len(limits.split(',')) != len(self.joint_names):
            raise _Skip('wrong_length')

    def stamps(self, topic: str) -> np.ndarray:
        return np.array([ns for ns, _ in self.kept[topic]], dtype=np.int64)

    def poses(self, topic: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(stamps, R (n,3,3), p (n,3)) of a pose topic, by stamp."""
        kept = self.kept[topic]
        rots = np.array([payload[0] for _, payload in kept], dtype=float).reshape(-1, 3, 3)
        pos = np.array([payload[1] for _, payload in kept], dtype=float).reshape(-1, 3)
        return self.stamps(topic), rots, pos

    def status(self, topic: str) -> list[tuple[int, dict[str, str]]]:
        return list(self.kept[topic])

    def latest(self, topic: str):
        """The payload of the valid message with the latest stamp (None if there is none)."""
        return self.kept[topic][-1][1] if self.kept[topic] else None

    def warnings(self) -> list[str]:
        out = []
        for topic, reasons in sorted(self.skipped.items()):
            n = sum(reasons.values())
            out.append(f"skipped {n} message{'' if n == 1 else 's'} on {topic} ({_reasons_text(reasons)})")
        if self.unpaired is not None:
            n_arrays, n_poses = self.unpaired
            out.append(f'{n_arrays} messages on {ARRAY_COMMANDS} and {n_poses} on /controller/desired_pose: an array '
                       'has no stamp and takes the step of the desired pose recorded at its position, so with counts '
                       'that differ (another publisher, a controller killed between the two) the pairs after the '
                       'first extra message may be off')
        for topic, n in sorted(self.conflicting_stamps.items()):
            out.append(f"{n} {'stamp' if n == 1 else 'stamps'} of {topic} {'has' if n == 1 else 'have'} conflicting "
                       'messages: the first recorded is used; the bag holds no publisher id per message, so they '
                       'cannot be attributed')
        return out


def _reasons_text(reasons: Mapping[str, int]) -> str:
    return ', '.join(f'{reason}: {n}' for reason, n in sorted(reasons.items()))


def _open_reader(bag: Path, shown: str | None = None):
    """An opened AnyReader, or ConfigError with a one-line reason (never a rosbags traceback).

    ``shown`` is the name the messages give the bag (default: ``bag``), so that a temporary copy is never named."""
    from rosbags.highlevel import AnyReader, AnyReaderError
    from rosbags.rosbag2 import ReaderError

    shown = str(bag) if shown is None else shown
    if not bag.exists():
        raise ConfigError('bag', f'{shown} does not exist')
    if not bag.is_dir() or not (bag / 'metadata.yaml').is_file():
        raise ConfigError('bag', f'{shown} is not a rosbag2 directory (no metadata.yaml)')
    try:
        reader = AnyReader([bag], default_typestore=_typestore())
        reader.open()
    except (AnyReaderError, ReaderError, OSError, KeyError, ValueError) as exc:
        detail = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise ConfigError('bag', f'cannot open {shown}: {_scrub(detail, bag, shown)}') from None
    return reader


def _read_streams(bag: Path, require: bool = True, shown: str | None = None,
                  params: Mapping | None = None) -> tuple[_Streams, dict[str, int], dict[str, str]]:
    """Decode and validate the replay topics of ``bag``: (streams, message count per topic, type per topic).

    Raises ConfigError naming ``shown`` (default: ``bag``) if the bag cannot be opened or read, lacks a required
    topic (with ``require``) or has a replay topic only in a wrong type. A single message that fails to decode or
    to validate is not an error: it is counted in ``streams.skipped``.
    """
    from rosbags.highlevel import AnyReaderError
    from rosbags.rosbag2 import ReaderError

    shown = str(bag) if shown is None else shown
    reader = _open_reader(bag, shown)
    try:
        counts: dict[str, int] = {}
        types: dict[str, str] = {}
        for conn in reader.connections:
            counts[conn.topic] = counts.get(conn.topic, 0) + int(conn.msgcount)
            types.setdefault(conn.topic, conn.msgtype)
        custom = (_bag_metadata(bag).get('custom_data') or {}) if (bag / 'metadata.yaml').is_file() else {}
        custom = custom if isinstance(custom, dict) else {}
        interface = _command_interface(params or {}, custom, counts)
        required = tp.replay_required(interface)
        missing = [name for name in required if name not in counts or counts[name] == 0]
        if missing and require:
            raise ConfigError('bag', f"bag {shown} lacks topics: {', '.join(missing)} "
                              f"(has: {', '.join(sorted(counts)) or 'nothing'})")
        streams = _Streams(params, interface)
        used = streams.kept                    # the replay topics of this interface (one command topic)
        right = {c.topic for c in reader.connections if REPLAY_TYPES.get(c.topic) == c.msgtype}
        wrong = [f'{c.topic} is {c.msgtype}, expected {REPLAY_TYPES[c.topic]}' for c in reader.connections
                 if c.topic in used and c.topic not in right]
        if wrong:
            raise ConfigError('bag', f"bag {shown} has topics of the wrong type: {'; '.join(wrong)}")
        wanted = [c for c in reader.connections if c.topic in used]
        # Lockstep: no message of the pipeline is stamped ahead of the simulated time it has reached, by more than
        # the recorder's reordering between writers; an outsider's message stamped further ahead is skipped
        # (ahead_of_clock) before it could win its stamp over the real one recorded later.
        mode = custom.get('mode')
        clocks = [c for c in reader.connections if c.topic == '/clock' and c.msgtype == 'rosgraph_msgs/msg/Clock'] \
            if mode == 'lockstep' else []
        typed = {c.id: c.msgtype == REPLAY_TYPES[c.topic] for c in wanted}
        deserialize = reader.deserialize
        where = 'before the first message'
        try:
            for conn, ts, raw in reader.messages(connections=wanted + clocks):
                where = f'in a {conn.topic} message at bag time {ts} ns'
                if conn.topic == '/clock':
                    streams.clock(raw)
                    continue
                if not typed[conn.id]:               # a second connection of another type beside the right one
                    streams.skip(conn.topic, 'wrong_type')
                    continue
                streams.add(conn.topic, raw, functools.partial(deserialize, raw, conn.msgtype))
        except (AnyReaderError, ReaderError, OSError) as exc:
            detail = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise ConfigError('bag', f'{shown}: cannot read {where}: {_scrub(detail, bag, shown)}') from None
        streams.finish()
        return streams, counts, types
    finally:
        reader.close()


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


def _foreign_publishers(bag: Path, warnings: list[str]) -> dict[str, list[dict]] | None:
    """``foreign_publishers`` of the run report in the bag (topic → publishers vslam_run saw in the graph that the
    topic table does not name), with one warning per topic; None if the report or the key is absent."""
    import json

    path = bag / 'vslam_run_report.json'
    if not path.is_file():
        return None
    try:
        report = json.loads(path.read_text())
    except (OSError, ValueError, UnicodeDecodeError):
        warnings.append('vslam_run_report.json in the bag is unreadable: unexpected publishers, if any, are unknown')
        return None
    if not isinstance(report, dict) or 'foreign_publishers' not in report:
        return None
    given = report['foreign_publishers']
    out: dict[str, list[dict]] = {}
    malformed = 0
    for topic, publishers in (given.items() if isinstance(given, dict) else ()):
        for pub in publishers if isinstance(publishers, list) else [publishers]:
            if not isinstance(pub, dict) or not isinstance(pub.get('node'), str):
                malformed += 1
                continue
            seen = pub.get('first_seen_s')
            seen = float(seen) if isinstance(seen, (int, float)) and not isinstance(seen, bool) \
                and math.isfinite(seen) else None
            out.setdefault(str(topic), []).append(
                {'node': pub['node'], 'namespace': str(pub.get('namespace') or '/'), 'first_seen_s': seen})
    if malformed or not isinstance(given, dict):
        warnings.append('vslam_run_report.json: foreign_publishers has malformed entries (ignored)')
    for topic, pubs in sorted(out.items()):
        one = len(pubs) == 1
        who = ', '.join(f"'{p['node']}' ({p['namespace']})" for p in pubs)
        seen = [p['first_seen_s'] for p in pubs if p['first_seen_s'] is not None]
        when = f' (first seen at {min(seen):g} s)' if seen else ''
        what, verb = ('an unexpected publisher', 'was') if one else ('unexpected publishers', 'were')
        warnings.append(f'messages on {topic} recorded while {what} {who} {verb} in the graph cannot be '
                        f'attributed{when}')
    return dict(sorted(out.items()))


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

    shown = os.fspath(bag_dir)
    bag = Path(bag_dir)
    mcap_path = _single_mcap(bag)
    if mcap_path is None:
        raise ConfigError('bag', f'{shown}: no single .mcap file to repair')
    if (bag / 'metadata.yaml').is_file():
        try:
            _read_streams(bag, require=False, shown=shown)
            return {'repaired': False, 'reason': 'the bag is readable as it is'}
        except ConfigError:
            pass
    custom = {str(k): str(v) for k, v in (_bag_metadata(bag).get('custom_data') or {}).items()} \
        if (bag / 'metadata.yaml').is_file() else None
    with tempfile.TemporaryDirectory(dir=bag.parent, prefix='.repair_') as tmp:
        new = Path(tmp) / 'bag'
        try:
            info = rebuild_bag(mcap_path, new, custom)
        except (ConfigError, KeyError, ValueError, OSError) as exc:      # never name the temporary copy
            detail = _scrub(str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__,
                            new, shown)
            raise ConfigError('bag', f'{shown}: cannot rebuild {mcap_path.name}: {detail}') from None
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
    runs); leading samples before every stream has a message are dropped.

    Every message is validated first (see :class:`_Streams`): one that does not decode, has a negative stamp or
    one off the control-step grid (the step is known from the params.yaml vslam_run keeps in the bag), non-finite
    values, wrong array lengths, joint names other than the run's, a frame other than the base frame on the pose
    and map topics, or status values that do not parse, is skipped and counted per topic and reason; of several
    messages with one stamp the first recorded is used (what a lockstep consumer used) and the later ones are
    counted ``duplicate`` or ``conflicting_stamp``. ``info`` holds the message count per topic, the scenario, the
    bag metadata (storage, version, custom_data), how many samples needed the hold per stream, the skipped
    messages (``skipped_messages``: {topic: {reason: count}}), stamps with conflicting messages, the unexpected
    publishers the run report names (``foreign_publishers``, only if it has the key) and ``warnings`` (one line
    each: skipped messages per topic, conflicting stamps, unexpected publishers, missing status fields filled with
    safe defaults). Raises ConfigError (one line, naming the bag as given) for a path that is not a bag, missing
    topics, or a required topic without a single valid message.
    """
    import tempfile

    shown = os.fspath(bag_dir)
    bag = Path(bag_dir)
    params = _run_params(bag) if bag.is_dir() else {}
    recovered = None
    with tempfile.TemporaryDirectory(prefix='vslam_replay_') as tmp:
        damaged = _single_mcap(bag) is not None and not (bag / 'metadata.yaml').is_file()
        if not damaged:
            try:
                streams, counts, types = _read_streams(bag, shown=shown, params=params)
            except ConfigError as exc:
                if 'lacks topics' in exc.message or 'wrong type' in exc.message or _single_mcap(bag) is None:
                    raise
                damaged = True
        if damaged:
            # No metadata (recorder killed) or an unreadable file: read what the MCAP file still holds.
            mcap_path = _single_mcap(bag)
            copy = Path(tmp) / 'recovered'
            try:
                recovered = rebuild_bag(mcap_path, copy)
            except (ConfigError, KeyError, ValueError, OSError) as exc:
                detail = _scrub(str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__,
                                copy, shown)
                raise ConfigError('bag', f'{shown}: cannot recover {mcap_path.name}: {detail}') from None
            if recovered['messages'] == 0:
                raise ConfigError('bag', f'{shown}: nothing readable in {mcap_path.name}')
            streams, counts, types = _read_streams(copy, shown=shown, params=params)
    empty = [name for name in streams.required if not streams.kept[name]]
    if empty:
        raise ConfigError('bag', f'{shown}: no valid message left on ' + '; '.join(
            f"{name} ({sum(streams.skipped.get(name, {}).values())} skipped: "
            f"{_reasons_text(streams.skipped.get(name, {})) or 'none recorded'})" for name in empty))
    meta = _bag_metadata(bag) if (bag / 'metadata.yaml').is_file() else {}
    custom = meta.get('custom_data') or {}
    custom = {str(k): str(v) for k, v in custom.items()} if isinstance(custom, dict) else {}
    warnings: list[str] = []
    foreign = _foreign_publishers(bag, warnings)
    warnings += streams.warnings()

    gt_ns, r_true, p_true = streams.poses('/ground_truth/ee_pose')
    des_ns, r_des, p_des = streams.poses('/controller/desired_pose')
    hat_ns, r_hat, p_hat = streams.poses('/vslam/pose')
    cmd = streams.command_topic                 # /effort_command, or the forward_command array's topic
    tau_ns = streams.stamps(cmd)
    names = streams.joint_names
    tau = np.array([v for _, v in streams.kept[cmd]], dtype=float).reshape(len(tau_ns), len(names))

    aligned = {'/controller/desired_pose': _hold_index(des_ns, gt_ns), '/vslam/pose': _hold_index(hat_ns, gt_ns),
               cmd: _hold_index(tau_ns, gt_ns)}
    first = max(int(np.argmax(idx >= 0)) if np.any(idx >= 0) else len(gt_ns) for idx in aligned.values())
    if first >= len(gt_ns):
        raise ConfigError('bag', f'{shown}: no ground-truth stamp has a desired pose, estimate and effort at or '
                          f'before it (stamps {gt_ns[0]}..{gt_ns[-1]} ns)')
    t_ns = gt_ns[first:]
    idx = {k: v[first:] for k, v in aligned.items()}
    stamps = {'/controller/desired_pose': des_ns, '/vslam/pose': hat_ns, cmd: tau_ns}
    held = {k: int(np.count_nonzero(stamps[k][v] != t_ns)) for k, v in idx.items()}
    t = t_ns / 1e9

    # Observer potential: at the sample with the status stamp (or the latest earlier one), NaN elsewhere.
    obs = streams.status('/vslam/status')
    obs_ns = np.array([ns for ns, _ in obs], dtype=np.int64)
    obs_u = np.array([parse_float(v or '') for v in _status_column(obs, 'potential')], dtype=float)
    observer_potential = np.full(len(t_ns), math.nan)
    at = _hold_index(t_ns, obs_ns)
    ok = (at >= 0) & (obs_ns <= t_ns[-1])           # statuses before the first or after the last sample are dropped
    observer_potential[at[ok]] = obs_u[ok]            # ascending stamps: the last status of a sample wins

    # Controller potential and everything else of the controller status: last message at or before each sample.
    ctl = streams.status('/controller/status')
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

    tau_max = _effort_limits(ctl, names, warnings, shown, cmd)
    hold = [parse_float(v) for v in _status_column(ctl, 'hold_release_time_s') if v is not None]
    hold = [h for h in hold if math.isfinite(h)]

    latest_map = streams.latest('/vslam/map')
    map_estimate = None if latest_map is None else latest_map[1][np.argsort(latest_map[0], kind='stable')]
    latest_landmarks = streams.latest('/ground_truth/landmarks')
    landmarks = None if latest_landmarks is None else latest_landmarks[1]    # in the order the landmark node has them

    scenario = custom.get(SCENARIO_KEY) or bag.resolve().name
    log = RunLog(
        t=t, p_true=p_true[first:], R_true=r_true[first:], p_des=p_des[idx['/controller/desired_pose']],
        R_des=r_des[idx['/controller/desired_pose']], p_hat=p_hat[idx['/vslam/pose']],
        R_hat=r_hat[idx['/vslam/pose']], tau=tau[idx[cmd]], tau_max=tau_max, joint_names=names,
        observer_potential=observer_potential, controller_potential=controller_potential,
        observer_jump_times=_jump_times(obs), controller_jump_times=_jump_times(ctl),
        window=(float(window[0]), float(window[1])), scenario=scenario, landmarks=landmarks, map_estimate=map_estimate,
        hold_release_time=hold[-1] if hold else None)
    try:
        log.validate()
    except ValueError as exc:
        raise ConfigError('bag', f'{shown}: inconsistent run: {exc}') from None
    if recovered is not None:
        warnings.append(f"bag is damaged (no metadata.yaml or a truncated file): read the {recovered['messages']} "
                        "messages its MCAP file still holds; `vslam_replay --repair` makes it a complete bag again")
    info = {
        'recovered': recovered,
        'bag': shown,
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
        'observer_status_messages': len(obs),
        'controller_status_messages': len(ctl),
        'observer_jumps_reported': _int_or_none(_last_value(obs, 'jumps')),
        'controller_jumps_reported': _int_or_none(_last_value(ctl, 'jumps')),
        'skipped_messages': {name: dict(sorted(r.items())) for name, r in sorted(streams.skipped.items())},
        'conflicting_stamps': dict(sorted(streams.conflicting_stamps.items())),
        'command_topic': cmd,
        'checks': {'base_frame': streams.base_frame, 'base_frame_from': streams.base_frame_from,
                   'step_ns': streams.step_ns, 'joint_names_from': streams.joint_names_from},
        'warnings': warnings,
    }
    if foreign is not None:
        info['foreign_publishers'] = foreign
    return log, info


def _int_or_none(text: str | None) -> int | None:
    try:
        return int(text) if text is not None else None
    except ValueError:
        return None


def _effort_limits(ctl: list[tuple[int, dict[str, str]]], names: list[str], warnings: list[str],
                   shown: str = 'bag', command_topic: str = '/effort_command') -> np.ndarray:
    """tau_max ordered like the effort columns; +inf (never saturated) with a warning if the status lacks it."""
    limits = parse_floats(_last_value(ctl, 'effort_limits') or '')
    status_names = [n.strip() for n in (_last_value(ctl, 'joint_names') or '').split(',') if n.strip()]
    if len(limits) != len(names) or not np.all(limits > 0):
        warnings.append(f'controller status effort_limits {limits.tolist()} do not fit {len(names)} joints; '
                        'saturation is not evaluated')
        return np.full(len(names), math.inf)
    if status_names and status_names != names:
        if sorted(status_names) != sorted(names):
            raise ConfigError('bag', f'{shown}: controller status joint_names {status_names} differ from the '
                              f'{command_topic} joints {names}')
        limits = limits[[status_names.index(n) for n in names]]
    return limits
