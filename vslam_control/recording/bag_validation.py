"""What a message of the replay topics must be for the replay to use it: the checks and :class:`Streams`.

Every message the replay reads is validated; one that fails is skipped and counted per topic and reason,
and of several messages with one stamp the first recorded is kept, as a lockstep consumer did. This
survives what an outside publisher or a restarted node leaves in a bag.

Conversions of single messages are the duck-typed readers of :mod:`vslam_control.contract.messages`
(they accept rosbags message objects as well as rclpy ones); this module only collects and checks them.
"""

from __future__ import annotations

import functools
import math
from collections import Counter
from collections.abc import Callable, Iterable, Mapping

import numpy as np

from vslam_control.contract import topics as tp
from vslam_control.contract.messages import (
    MessageError,
    point_cloud_to_arrays,
    pose_to_arrays,
    status_values,
)
from vslam_control.recording.health import inputs_status_name

POSE = 'geometry_msgs/msg/PoseStamped'
JOINT_STATE = 'sensor_msgs/msg/JointState'
DIAGNOSTICS = 'diagnostic_msgs/msg/DiagnosticArray'
POINT_CLOUD = 'sensor_msgs/msg/PointCloud2'
FLOAT64_ARRAY = 'std_msgs/msg/Float64MultiArray'
#: the torques of a forward_command run (ros2_control's forward_command_controller topic): no header
ARRAY_COMMANDS = tp.COMMAND_TOPIC['forward_command']

#: Topics read by :func:`~vslam_control.recording.bag_replay.read_run_log` and the type each must have.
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


#: how far (in control steps) a lockstep message may be stamped ahead of the last /clock recorded before it: the
#: recorder takes the topics' messages in an order that can differ from the order they were sent by hundreds of
#: steps on a loaded machine (two runs at once: more than 500 measured), so only far-future stamps are refused
AHEAD_OF_CLOCK_STEPS = 5000


def _step_ns(params: Mapping) -> int | None:
    """The control step in ns as the nodes compute it (ros/step_clock.StepClock), None if the rate is not given or
    the run was realtime (its stamps are the arm's clock, on no grid)."""
    if params.get('mode') == 'realtime':
        return None
    rate = params.get('control_rate_hz')
    if isinstance(rate, bool) or not isinstance(rate, (int, float)) or not math.isfinite(rate) or rate <= 0:
        return None
    step = int(round(1.0 / rate * 1e9))
    return step if step >= 1 else None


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


class _NotASample(Exception):
    """A message on a replay topic that is not one of its samples and is not counted (a node's input report)."""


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
        if status_values(msg, inputs_status_name(name)) is not None:
            raise _NotASample()           # the node's report on its inputs (health.InputWatch)
        raise _Skip('no_status_entry')
    for key, nan_ok in _STATUS_FLOATS[name].items():
        if key in values:
            _parsed_float(values[key], nan_ok)
    if 'jumped' in values and values['jumped'].strip().lower() not in ('true', 'false'):
        raise _Skip('unparsable')
    if 'jumps' in values and int_or_none(values['jumps']) is None:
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


class Streams:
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
        except _NotASample:
            return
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
            out.append(f"skipped {n} message{'' if n == 1 else 's'} on {topic} ({reasons_text(reasons)})")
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


def reasons_text(reasons: Mapping[str, int]) -> str:
    return ', '.join(f'{reason}: {n}' for reason, n in sorted(reasons.items()))


def int_or_none(text: str | None) -> int | None:
    try:
        return int(text) if text is not None else None
    except ValueError:
        return None
