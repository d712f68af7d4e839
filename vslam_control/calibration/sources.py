"""The views of a calibration, as grey images: the image files of a directory, or the ``sensor_msgs/Image``
messages on one topic of a rosbag2 bag (MCAP or SQLite, read with the package's bag reader).

Each source yields ``(name, image or None, why not)`` lazily, one view at a time (a bag of a few minutes at
50 Hz does not fit in memory). A view that cannot be decoded is yielded as None with its reason, so the caller
reports it among the rejected views; a source that cannot be opened at all, or holds no view, is a ConfigError
naming it.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np

from vslam_control.contract.messages import MessageError, image_to_array
from vslam_control.errors import ConfigError, first_line

IMAGE_SUFFIXES = ('.png', '.jpg', '.jpeg', '.bmp', '.tif', '.tiff', '.pgm')
IMAGE_TYPE = 'sensor_msgs/msg/Image'
DEFAULT_TOPIC = '/camera/image_raw'

Views = Iterator[tuple[str, 'np.ndarray | None', str]]


def is_bag(path: Path) -> bool:
    return path.is_dir() and (path / 'metadata.yaml').is_file()


def open_views(source: str, topic: str = DEFAULT_TOPIC, every: int = 1) -> Views:
    """The views of ``source`` (checked now, read lazily); ``every``: one view in so many."""
    path = Path(source)
    if not path.exists():
        raise ConfigError('SOURCE', f'{source} does not exist')
    if is_bag(path):
        return _bag_views(path, source, topic, every)
    if path.is_dir():
        files = sorted(p for p in path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file())
        if not files:
            raise ConfigError('SOURCE', f'{source} holds no images ({", ".join(IMAGE_SUFFIXES)}) and is not a '
                              'rosbag2 bag (no metadata.yaml)')
        return _file_views(files[::every])
    raise ConfigError('SOURCE', f'{source} is neither a directory of images nor a rosbag2 bag directory')


def _file_views(files: list[Path]) -> Views:
    for f in files:
        image = cv2.imread(str(f), cv2.IMREAD_GRAYSCALE)
        yield f.name, image, '' if image is not None else 'not a readable image'


def _bag_views(bag: Path, shown: str, topic: str, every: int) -> Views:
    from rosbags.highlevel import AnyReaderError
    from rosbags.rosbag2 import ReaderError

    from vslam_control.recording.bag_reader import open_reader, scrub

    reader = open_reader(bag, shown)
    conns = [c for c in reader.connections if c.topic == topic]
    if not conns or all(c.msgtype != IMAGE_TYPE for c in conns):
        images = sorted({c.topic for c in reader.connections if c.msgtype == IMAGE_TYPE})
        found = f'{conns[0].msgtype}, not {IMAGE_TYPE}' if conns else 'not in the bag'
        reader.close()
        raise ConfigError('--topic', f'{topic} is {found} (image topics of {shown}: '
                          f'{", ".join(images) or "none"})')
    conns = [c for c in conns if c.msgtype == IMAGE_TYPE]
    if sum(int(c.msgcount) for c in conns) == 0:
        reader.close()
        raise ConfigError('--topic', f'{topic} has no messages in {shown}')

    def views() -> Views:
        where = 'before the first message'
        try:
            for n, (conn, ts, raw) in enumerate(reader.messages(connections=conns)):
                if n % every:
                    continue
                where = f'at bag time {ts} ns'
                name = f'{topic}@{ts}'
                try:
                    msg = reader.deserialize(raw, conn.msgtype)
                    yield name, np.array(image_to_array(msg)), ''
                except MessageError as exc:
                    yield name, None, first_line(exc)
                except Exception as exc:        # a message rosbags cannot deserialise: that view, not the run
                    yield name, None, f'cannot decode: {first_line(exc)}'
        except (AnyReaderError, ReaderError, OSError) as exc:
            raise ConfigError('SOURCE', f'{shown}: cannot read {where}: {scrub(first_line(exc), bag, shown)}'
                              ) from None
        finally:
            reader.close()
    return views()
