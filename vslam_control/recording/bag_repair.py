"""Damaged bags (recorder killed: no metadata.yaml, or a truncated .mcap): read what the MCAP file still holds,
rebuild it as a complete bag, repair a bag in place."""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path

import yaml

from vslam_control.contract import topics as tp
from vslam_control.errors import ConfigError, first_line
from vslam_control.recording.bag_reader import bag_metadata, read_streams, scrub
from vslam_control.recording.bag_writer import BagWriter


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


def single_mcap(bag: Path) -> Path | None:
    """The bag's .mcap file if it has exactly one, else None."""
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
    mcap_path = single_mcap(bag)
    if mcap_path is None:
        raise ConfigError('bag', f'{shown}: no single .mcap file to repair')
    if (bag / 'metadata.yaml').is_file():
        try:
            read_streams(bag, require=False, shown=shown)
            return {'repaired': False, 'reason': 'the bag is readable as it is'}
        except ConfigError:
            pass
    custom = {str(k): str(v) for k, v in (bag_metadata(bag).get('custom_data') or {}).items()} \
        if (bag / 'metadata.yaml').is_file() else None
    with tempfile.TemporaryDirectory(dir=bag.parent, prefix='.repair_') as tmp:
        new = Path(tmp) / 'bag'
        try:
            info = rebuild_bag(mcap_path, new, custom)
        except (ConfigError, KeyError, ValueError, OSError) as exc:      # never name the temporary copy
            detail = scrub(first_line(exc), new, shown)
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
