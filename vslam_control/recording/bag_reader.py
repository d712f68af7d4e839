"""Opening a recorded bag and reading its replay topics, validated, into
:class:`~vslam_control.recording.bag_validation.Streams`.

Errors are one-line ConfigErrors naming the bag as the user gave it (never a rosbags traceback, never a
temporary copy).
"""

from __future__ import annotations

import functools
from collections.abc import Mapping
from pathlib import Path

import yaml

from vslam_control.contract import topics as tp
from vslam_control.errors import ConfigError, first_line
from vslam_control.recording.bag_validation import ARRAY_COMMANDS, REPLAY_TYPES, Streams
from vslam_control.recording.bag_writer import typestore


def bag_metadata(bag: Path) -> dict:
    """The rosbag2_bagfile_information block of metadata.yaml ({} if unreadable).

    Read directly because rosbags exposes custom_data only through private attributes.
    """
    try:
        data = yaml.safe_load((bag / 'metadata.yaml').read_text())
        info = data.get('rosbag2_bagfile_information', {}) if isinstance(data, dict) else {}
        return info if isinstance(info, dict) else {}
    except (OSError, yaml.YAMLError, UnicodeDecodeError):
        return {}


def _command_interface(params: Mapping, custom: Mapping, counts: Mapping[str, int]) -> str:
    """The run's command interface: params.yaml's /**.command_interface, else the bag's custom data (vslam_run
    writes both), else forward_command if the bag has its array topic and no /effort_command."""
    for given in (params.get('command_interface'), custom.get('command_interface')):
        if given in tp.COMMAND_TOPIC:
            return str(given)
    if counts.get(ARRAY_COMMANDS) and not counts.get(tp.COMMAND_TOPIC['joint_state']):
        return 'forward_command'
    return 'joint_state'


def scrub(text: str, path: Path, shown: str) -> str:
    """``text`` with every spelling of ``path`` replaced by the name the user gave (never a temporary folder)."""
    for spelling in sorted({str(path), str(path.resolve())}, key=len, reverse=True):
        text = text.replace(spelling, shown)
    return text


def open_reader(bag: Path, shown: str | None = None):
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
        reader = AnyReader([bag], default_typestore=typestore())
        reader.open()
    except (AnyReaderError, ReaderError, OSError, KeyError, ValueError) as exc:
        detail = first_line(exc)
        raise ConfigError('bag', f'cannot open {shown}: {scrub(detail, bag, shown)}') from None
    return reader


def read_streams(bag: Path, require: bool = True, shown: str | None = None,
                 params: Mapping | None = None) -> tuple[Streams, dict[str, int], dict[str, str]]:
    """Decode and validate the replay topics of ``bag``: (streams, message count per topic, type per topic).

    Raises ConfigError naming ``shown`` (default: ``bag``) if the bag cannot be opened or read, lacks a required
    topic (with ``require``) or has a replay topic only in a wrong type. A single message that fails to decode or
    to validate is not an error: it is counted in ``streams.skipped``.
    """
    from rosbags.highlevel import AnyReaderError
    from rosbags.rosbag2 import ReaderError

    shown = str(bag) if shown is None else shown
    reader = open_reader(bag, shown)
    try:
        counts: dict[str, int] = {}
        types: dict[str, str] = {}
        for conn in reader.connections:
            counts[conn.topic] = counts.get(conn.topic, 0) + int(conn.msgcount)
            types.setdefault(conn.topic, conn.msgtype)
        custom = (bag_metadata(bag).get('custom_data') or {}) if (bag / 'metadata.yaml').is_file() else {}
        custom = custom if isinstance(custom, dict) else {}
        interface = _command_interface(params or {}, custom, counts)
        required = tp.replay_required(interface)
        missing = [name for name in required if name not in counts or counts[name] == 0]
        if missing and require:
            raise ConfigError('bag', f"bag {shown} lacks topics: {', '.join(missing)} "
                              f"(has: {', '.join(sorted(counts)) or 'nothing'})")
        streams = Streams(params, interface)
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
            detail = first_line(exc)
            raise ConfigError('bag', f'{shown}: cannot read {where}: {scrub(detail, bag, shown)}') from None
        streams.finish()
        return streams, counts, types
    finally:
        reader.close()
