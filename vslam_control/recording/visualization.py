"""Topics for the ROS tools, derived from the pipeline's own topics without ROS: the robot model, TF, markers,
paths and the true errors (the table is ``contract/topics.py: VIZ_TOPICS``).

:class:`DerivedTopics` is fed the raw CDR messages the recorder receives (``feed``) and returns the derived
messages, serialised with rosbags (which knows ``tf2_msgs/msg/TFMessage``; the PyPI wheels do not), for the
recorder to write into the bag at the log time of the message they come from and, where the message package is
importable, to publish live. ``start()`` gives what is published once (``/robot_description``, ``/tf_static``,
the anchors and the field of view), ``finish()`` what closes the bag (each path and the map with their last
sample). Nothing here is on the lockstep path: most messages cost one stamp read from their first bytes
(:func:`stamp_ns`), and only those on the TF grid (``tf_every`` control steps) or the path grid (``path_rate_hz``)
are decoded.

Frames (REP 105 / REP 103): ``world`` → ``base_frame`` (the URDF root) → every link (tf_tree.RobotTf) → the camera
frame (``camera_frame``); ``base_frame`` → ``vslam/camera`` (the estimate, /vslam/pose) and
``base_frame`` → ``controller/desired`` (the reference, /controller/desired_pose).
"""

from __future__ import annotations

import functools
import math
import struct
from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from vslam_control.contract import topics as tp
from vslam_control.contract.messages import joint_vector, point_cloud_to_arrays, quaternion_to_rotation
from vslam_control.method import lie
from vslam_control.recording.bag_writer import typestore
from vslam_control.recording.tf_tree import WORLD_FRAME, RobotTf, Transform

ESTIMATE_FRAME = 'vslam/camera'
DESIRED_FRAME = 'controller/desired'

TF = 'tf2_msgs/msg/TFMessage'
POSE = 'geometry_msgs/msg/PoseStamped'
PATH_TOPICS = {'/controller/desired_pose': '/visualization/path/desired',
               '/ground_truth/ee_pose': '/visualization/path/true',
               '/vslam/pose': '/visualization/path/estimated'}
TF_FRAMES = {'/vslam/pose': ESTIMATE_FRAME, '/controller/desired_pose': DESIRED_FRAME}
#: the pipeline topics the derived ones are computed from
SOURCES = ('/joint_states', *PATH_TOPICS, '/vslam/map', '/ground_truth/landmarks')
EVALUATION_STATUS = 'vslam_evaluation'

Output = tuple[str, bytes]          # (derived topic, CDR bytes)


_STAMP = struct.Struct('<iI')
_U32 = struct.Struct('<I')
_SEVEN = struct.Struct('<7d')
NS = 1_000_000_000


def stamp_ns(raw: bytes | memoryview) -> int | None:
    """The header stamp of a little-endian CDR message whose first field is a std_msgs/Header (every stamped
    message): sec and nanosec right after the 4-byte encapsulation header. None if it is not little-endian CDR."""
    if len(raw) < 12 or raw[1] != 1:
        return None
    sec, nsec = _STAMP.unpack_from(raw, 4)
    return sec * NS + nsec


# The two CDR layouts on the 100 Hz path, by hand (a struct call instead of building rosbags objects: a tenth of
# the cost); test_tf.py checks them byte for byte against rosbags. Plain CDR: each primitive aligned to its size
# from the start of the payload (after the 4-byte encapsulation header); a string is its uint32 length with the
# NUL, the bytes and the NUL; a sequence its uint32 count and the elements.
def pose_from_cdr(raw: bytes) -> tuple[int, str, tuple[float, ...]]:
    """(stamp ns, frame_id, (x, y, z, qx, qy, qz, qw)) of a CDR geometry_msgs/PoseStamped; ValueError if malformed."""
    ns = stamp_ns(raw)
    if ns is None or len(raw) < 16:
        raise ValueError('not a little-endian CDR message')
    (n,) = _U32.unpack_from(raw, 12)
    end = 16 + n
    if n < 1 or end > len(raw) or raw[end - 1] != 0:
        raise ValueError('malformed frame_id')
    off = end + (-(end - 4)) % 8
    if off + 56 > len(raw):
        raise ValueError('truncated pose')
    return ns, bytes(raw[16:end - 1]).decode(), _SEVEN.unpack_from(raw, off)


def tf_cdr(ns: int, items: Iterable[tuple[str, str, tuple[float, ...]]]) -> bytes:
    """CDR tf2_msgs/TFMessage: every transform stamped ``ns``; ``items``: (parent, child, (x, y, z, qx, qy, qz, qw))."""
    items = list(items)
    sec, nsec = divmod(int(ns), NS)
    buf = bytearray(b'\x00\x01\x00\x00')
    buf += _U32.pack(len(items))
    for parent, child, values in items:
        buf += b'\x00' * ((-(len(buf) - 4)) % 4)
        buf += _STAMP.pack(sec, nsec)
        for name in (parent, child):
            text = name.encode() + b'\x00'
            buf += b'\x00' * ((-(len(buf) - 4)) % 4)
            buf += _U32.pack(len(text))
            buf += text
        buf += b'\x00' * ((-(len(buf) - 4)) % 8)
        buf += _SEVEN.pack(*values)
    return bytes(buf)


def _cdr_string(buf: bytearray, text: str) -> None:
    data = text.encode() + b'\x00'
    buf += b'\x00' * ((-(len(buf) - 4)) % 4)
    buf += _U32.pack(len(data))
    buf += data


def path_cdr(ns: int, frame: str, poses: Iterable[tuple[int, str, tuple[float, ...]]]) -> bytes:
    """CDR nav_msgs/Path stamped ``ns`` in ``frame``; ``poses``: (stamp ns, frame_id, (x, y, z, qx, qy, qz, qw))."""
    poses = list(poses)
    buf = bytearray(b'\x00\x01\x00\x00')
    buf += _STAMP.pack(*divmod(int(ns), NS))
    _cdr_string(buf, frame)
    buf += b'\x00' * ((-(len(buf) - 4)) % 4)
    buf += _U32.pack(len(poses))
    for stamp, pose_frame, values in poses:
        buf += b'\x00' * ((-(len(buf) - 4)) % 4)
        buf += _STAMP.pack(*divmod(int(stamp), NS))
        _cdr_string(buf, pose_frame)
        buf += b'\x00' * ((-(len(buf) - 4)) % 8)
        buf += _SEVEN.pack(*values)
    return bytes(buf)


def transform_values(t: Transform) -> tuple[float, ...]:
    return (float(t.p[0]), float(t.p[1]), float(t.p[2]), *lie.quaternion_from_matrix(t.R))


# --------------------------------------------------------------------------- configuration
@dataclass(frozen=True)
class VizConfig:
    tf_every: int = 10                 # /tf every this many control steps (10: 100 Hz at 1 kHz)
    path_rate_hz: float = 10.0         # samples per second of each path, of the map markers and of the errors
    path_publish_s: float = 1.0        # a Path message (the history so far) this often, and one at the end
    path_max_poses: int = 1000         # the last poses kept in each path (100 s at 10 Hz)

    def __post_init__(self):
        if self.tf_every < 1:
            raise ValueError(f'tf_every must be >= 1 (got {self.tf_every})')
        if not self.path_rate_hz > 0 or not self.path_publish_s > 0 or self.path_max_poses < 1:
            raise ValueError('path_rate_hz and path_publish_s must be > 0, path_max_poses >= 1')


@dataclass(frozen=True)
class FieldOfView:
    """What the camera can see, in its optical frame (x right, y down, z forward)."""

    far_m: float
    near_m: float = 0.0
    half_angle_rad: float | None = None          # the ideal sensor: a cone about +z
    pinhole: tuple[int, int, float, float, float, float] | None = None   # width, height, fx, fy, cx, cy

    def line_list(self, segments: int = 32) -> np.ndarray:
        """(2k, 3) end points of the frustum's edges, in pairs (a LINE_LIST)."""
        if self.pinhole is not None:
            w, h, fx, fy, cx, cy = self.pinhole
            rays = np.array([((u - cx) / fx, (v - cy) / fy, 1.0) for u, v in ((0, 0), (w, 0), (w, h), (0, h))])
            far, near = rays * self.far_m, rays * self.near_m
            lines = [(np.zeros(3), far[i]) for i in range(4)]
            lines += [(far[i], far[(i + 1) % 4]) for i in range(4)]
            if self.near_m > 0:
                lines += [(near[i], near[(i + 1) % 4]) for i in range(4)]
        else:
            a = min(float(self.half_angle_rad), math.radians(89.0))
            phi = np.linspace(0.0, 2 * math.pi, segments, endpoint=False)
            ring = np.column_stack((np.sin(a) * np.cos(phi), np.sin(a) * np.sin(phi), np.full(segments, np.cos(a))))
            lines = [(np.zeros(3), self.far_m * ring[i]) for i in range(0, segments, segments // 8)]
            lines += [(self.far_m * ring[i], self.far_m * ring[(i + 1) % segments]) for i in range(segments)]
            if self.near_m > 0:
                lines += [(self.near_m * ring[i], self.near_m * ring[(i + 1) % segments]) for i in range(segments)]
        return np.array([p for pair in lines for p in pair], dtype=float)


@dataclass(frozen=True)
class Scene:
    """What the derived topics need to know of a run besides its topics."""

    base_frame: str
    camera_frame: str
    urdf_text: str
    anchor_ids: tuple[int, ...]
    anchor_positions: np.ndarray            # (n, 3), base frame
    fov: FieldOfView
    world_frame: str = WORLD_FRAME
    anchor_diameter_m: float = 0.15
    landmark_diameter_m: float = 0.08

    @classmethod
    def from_scenario(cls, scn) -> Scene:
        from vslam_control.scenario.schema import SHARED, xyz_rows

        s = scn.sections[SHARED]
        lm = scn.sections['landmark_node']
        if s['sensor'] == 'camera':
            from vslam_control.scenario.components import build_intrinsics

            cam = build_intrinsics(scn)
            fov = FieldOfView(far_m=float(lm['max_range_m']), near_m=float(lm['min_range_m']),
                              pinhole=(cam.width, cam.height, cam.fx, cam.fy, cam.cx, cam.cy))
        else:
            fov = FieldOfView(far_m=float(lm['max_range_m']), near_m=float(lm['min_range_m']),
                              half_angle_rad=math.radians(float(lm['fov_deg'])) / 2)
        return cls(base_frame=s['base_frame'], camera_frame=s['camera_frame'],
                   urdf_text=scn.resolve(s['robot_file']).read_text(),
                   anchor_ids=tuple(int(i) for i in s['anchor_ids']), anchor_positions=xyz_rows(s['anchor_positions']),
                   fov=fov)


# --------------------------------------------------------------------------- message builders (rosbags objects)
def _time(ns: int):
    sec, nsec = divmod(int(ns), 1_000_000_000)
    return typestore().types['builtin_interfaces/msg/Time'](sec=sec, nanosec=nsec)


def _header(ns: int, frame: str):
    return typestore().types['std_msgs/msg/Header'](stamp=_time(ns), frame_id=frame)


def _point(p):
    return typestore().types['geometry_msgs/msg/Point'](x=float(p[0]), y=float(p[1]), z=float(p[2]))


def _pose(p=(0.0, 0.0, 0.0), q=(0.0, 0.0, 0.0, 1.0)):
    t = typestore().types
    return t['geometry_msgs/msg/Pose'](position=_point(p), orientation=t['geometry_msgs/msg/Quaternion'](
        x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])))


def _color(rgba):
    return typestore().types['std_msgs/msg/ColorRGBA'](r=float(rgba[0]), g=float(rgba[1]), b=float(rgba[2]),
                                                        a=float(rgba[3]))


# marker colours (RGBA)
ANCHOR_COLOR = (1.0, 0.55, 0.0, 1.0)
LANDMARK_COLOR = (0.2, 0.8, 0.2, 1.0)
MAP_COLOR = (0.2, 0.4, 1.0, 0.9)
FOV_COLOR = (1.0, 1.0, 0.0, 0.8)
FOV_ESTIMATE_COLOR = (0.4, 0.6, 1.0, 0.6)
TEXT_COLOR = (1.0, 1.0, 1.0, 1.0)
MARKER = {name: i for i, name in enumerate(('ARROW', 'CUBE', 'SPHERE', 'CYLINDER', 'LINE_STRIP', 'LINE_LIST',
                                              'CUBE_LIST', 'SPHERE_LIST', 'POINTS', 'TEXT_VIEW_FACING'))}


def marker(ns: int, frame: str, namespace: str, ident: int, kind: str, *, position=(0.0, 0.0, 0.0),
           scale=(1.0, 1.0, 1.0), color=(1.0, 1.0, 1.0, 1.0), points=(), text: str = '', frame_locked: bool = False):
    """A visualization_msgs/Marker (action ADD, lifetime 0 = forever)."""
    t = typestore().types
    return t['visualization_msgs/msg/Marker'](
        header=_header(ns, frame), ns=namespace, id=int(ident), type=MARKER[kind], action=0, pose=_pose(position),
        scale=t['geometry_msgs/msg/Vector3'](x=float(scale[0]), y=float(scale[1]), z=float(scale[2])),
        color=_color(color), lifetime=t['builtin_interfaces/msg/Duration'](sec=0, nanosec=0),
        frame_locked=bool(frame_locked), points=[_point(p) for p in points], colors=[], texture_resource='',
        texture=t['sensor_msgs/msg/CompressedImage'](header=_header(0, ''), format='',
                                                     data=np.zeros(0, dtype=np.uint8)),
        uv_coordinates=[], text=text, mesh_resource='',
        mesh_file=t['visualization_msgs/msg/MeshFile'](filename='', data=np.zeros(0, dtype=np.uint8)),
        mesh_use_embedded_materials=False)


def marker_array(markers):
    return typestore().types['visualization_msgs/msg/MarkerArray'](markers=list(markers))


def serialize(msg, msgtype: str) -> bytes:
    return bytes(typestore().serialize_cdr(msg, msgtype))


def deserialize(raw: bytes, msgtype: str):
    return typestore().deserialize_cdr(raw, msgtype)


# --------------------------------------------------------------------------- the derived topics of a run
class _Seen:
    """The last ``n`` stamps derived from one topic: a stamp is derived once (a restarted node replays older steps),
    and no stamp, not even an outsider's far-future one, keeps later ones from being derived."""

    def __init__(self, n: int = 256):
        self._set: set[int] = set()
        self._order: deque[int] = deque()
        self._n = n

    def add(self, ns: int) -> bool:
        """True if ``ns`` is new (and remember it)."""
        if ns in self._set:
            return False
        self._set.add(ns)
        self._order.append(ns)
        if len(self._order) > self._n:
            self._set.discard(self._order.popleft())
        return True


class _PathState:
    """The last ``size`` poses of one path, as rows of preallocated arrays (stamp; x y z qx qy qz qw), sorted by
    stamp only when the path is published. A rosbags PoseStamped per pose cost 880 bytes of Python objects, so the
    recorder grew by 2.6 MB over the first thousand samples of the three paths (100 s at 10 Hz, several times that
    in a loaded realtime run, where many samples are missing): +20 MB/h of vslam_run in a 300 s realtime soak.
    These rows are written when made, so filling them grows nothing (issue 25, item 8)."""

    def __init__(self, size: int):
        self.size = int(size)
        self.stamps = np.full(self.size, -1, dtype=np.int64)
        self.values = np.empty((self.size, 7))
        self.values.fill(0.0)
        self.frames: list[str] = [''] * self.size
        self.count = 0
        self.last_raw: bytes | None = None             # the last message received (the final pose)

    def __len__(self) -> int:
        return self.count

    def __contains__(self, ns: int) -> bool:
        return bool((self.stamps[:self.count] == ns).any())     # (a few µs, once per path sample)

    def add(self, ns: int, frame: str, values: tuple[float, ...]) -> None:
        """Keep the pose of stamp ``ns``; when full, the one with the oldest stamp goes (this one, if it is older
        than every pose kept)."""
        if self.count < self.size:
            row = self.count
            self.count += 1
        else:
            row = int(np.argmin(self.stamps))
            if self.stamps[row] > ns:
                return
        if row and frame == self.frames[row - 1]:
            frame = self.frames[row - 1]               # one str for the run's one frame, not one per pose
        self.stamps[row] = ns
        self.values[row] = values
        self.frames[row] = frame

    def sorted_poses(self) -> list[tuple[int, str, tuple[float, ...]]]:
        order = np.argsort(self.stamps[:self.count], kind='stable')
        return [(int(self.stamps[i]), self.frames[i], tuple(self.values[i].tolist())) for i in order]


class DerivedTopics:
    """The derived topics of one run (module docstring). Feed it every message of :data:`SOURCES`."""

    def __init__(self, scene: Scene, robot_tf: RobotTf, step_ns: int, config: VizConfig | None = None):
        self.scene = scene
        self.robot_tf = robot_tf
        self.config = config = config or VizConfig()
        self.step_ns = int(step_ns)
        self.tf_ns = config.tf_every * self.step_ns
        path_every = max(1, int(round(1e9 / config.path_rate_hz / self.step_ns)))
        self.path_ns = path_every * self.step_ns
        self.publish_ns = max(1, int(round(config.path_publish_s * 1e9 / self.path_ns))) * self.path_ns
        self.paths = {topic: _PathState(config.path_max_poses) for topic in PATH_TOPICS}
        self._pending: dict[int, dict[str, tuple[np.ndarray, np.ndarray]]] = {}     # errors: stamp → poses
        self._last_map: tuple[int, bytes] | None = None          # the last /vslam/map received
        self._map_seen = _Seen()
        self._tf_seen = {topic: _Seen() for topic in ('/joint_states', *TF_FRAMES)}
        self.counts = {t.name: 0 for t in tp.VIZ_TOPICS}
        #: the 1 kHz topics (feed()'s fast path) and the grid every derived stamp is on
        self._fast = {'/joint_states': None, **self.paths}
        self._grid_ns = math.gcd(self.tf_ns, self.path_ns)
        self._handlers = {'/joint_states': self._on_joint_state, '/vslam/map': self._on_map,
                          '/ground_truth/landmarks': self._on_true_landmarks,
                          **{topic: functools.partial(self._on_pose, topic) for topic in PATH_TOPICS}}

    @classmethod
    def from_scenario(cls, scn, config: VizConfig | None = None, robot=None) -> DerivedTopics:
        from vslam_control.scenario.components import build_robot
        from vslam_control.scenario.schema import SHARED

        scene = Scene.from_scenario(scn)
        robot = robot or build_robot(scn)
        step_ns = int(round(scn.control_dt * 1e9))
        return cls(scene, RobotTf(robot, scene.urdf_text, scn.sections[SHARED]['camera_frame'], scene.world_frame),
                   step_ns, config)

    @property
    def topics(self) -> tuple[tp.Topic, ...]:
        return tp.VIZ_TOPICS

    @property
    def sources(self) -> tuple[str, ...]:
        return SOURCES

    def _out(self, topic: str, msg, msgtype: str) -> Output:
        self.counts[topic] += 1
        return topic, serialize(msg, msgtype)

    def _static(self) -> Output:
        self.counts['/tf_static'] += 1
        return '/tf_static', tf_cdr(0, [(t.parent, t.child, transform_values(t))
                                         for t in self.robot_tf.static_transforms])

    # ------------------------------------------------------------------ once, at the start
    def start(self) -> list[Output]:
        sc = self.scene
        t = typestore().types
        out = [self._out('/robot_description', t['std_msgs/msg/String'](data=sc.urdf_text), 'std_msgs/msg/String'),
               self._static()]
        d = sc.anchor_diameter_m
        anchors = [marker(0, sc.base_frame, 'anchors', i, 'SPHERE', position=p, scale=(d, d, d), color=ANCHOR_COLOR)
                   for i, p in zip(sc.anchor_ids, sc.anchor_positions)]
        anchors += [marker(0, sc.base_frame, 'anchor_ids', i, 'TEXT_VIEW_FACING', position=p + (0.0, 0.0, 1.5 * d),
                           scale=(0.0, 0.0, d), color=TEXT_COLOR, text=str(i))
                    for i, p in zip(sc.anchor_ids, sc.anchor_positions)]
        out.append(self._out('/visualization/anchors', marker_array(anchors), 'visualization_msgs/msg/MarkerArray'))
        lines = sc.fov.line_list()
        fov = [marker(0, sc.camera_frame, 'fov', 0, 'LINE_LIST', scale=(0.01, 0.0, 0.0), color=FOV_COLOR,
                      points=lines, frame_locked=True),
               marker(0, ESTIMATE_FRAME, 'fov_estimated', 0, 'LINE_LIST', scale=(0.01, 0.0, 0.0),
                      color=FOV_ESTIMATE_COLOR, points=lines, frame_locked=True)]
        out.append(self._out('/visualization/camera_fov', marker_array(fov), 'visualization_msgs/msg/MarkerArray'))
        return out

    # ------------------------------------------------------------------ per message
    def feed(self, topic: str, raw: bytes) -> list[Output]:
        """The derived messages due with this message of ``topic`` (mostly none).

        The 1 kHz topics stop at the first test unless their stamp is on the TF or path grid: a stamp read and a
        modulo, in this one call (a chain of calls per message cost five times as much in the busy recorder)."""
        try:
            if topic in self._fast:
                if raw[1] != 1:
                    return []
                sec, nsec = _STAMP.unpack_from(raw, 4)
                ns = sec * NS + nsec
                state = self._fast[topic]
                if state is not None:
                    state.last_raw = raw
                if ns % self._grid_ns:
                    return []
            handler = self._handlers.get(topic)
            return handler(raw) if handler is not None else []
        except Exception:       # noqa: BLE001 - not a message the pipeline sends (corrupted, an outsider's): skip it
            return []

    def _tf_due(self, topic: str, ns: int) -> bool:
        """On the TF grid and newer than the last TF from ``topic`` (a restarted node replays older steps)."""
        return ns % self.tf_ns == 0 and self._tf_seen[topic].add(ns)

    def _on_joint_state(self, raw: bytes) -> list[Output]:
        ns = stamp_ns(raw)
        if ns is None or not self._tf_due('/joint_states', ns):
            return []
        msg = deserialize(raw, 'sensor_msgs/msg/JointState')
        q = joint_vector(msg, 'position', self.robot_tf.joint_names, ignore_extra=True)  # as robot_state_publisher
        items = [(t.parent, t.child, transform_values(t)) for t in self.robot_tf.moving_transforms(q)]
        self.counts['/tf'] += 1
        return [('/tf', tf_cdr(ns, items))]

    def _on_pose(self, topic: str, raw: bytes) -> list[Output]:
        ns = stamp_ns(raw)
        if ns is None:
            return []
        state = self.paths[topic]
        state.last_raw = raw                             # (feed() has done it already)
        tf_due = topic in TF_FRAMES and self._tf_due(topic, ns)
        path_due = ns % self.path_ns == 0 and ns not in state
        if not (tf_due or path_due):
            return []
        _, frame, values = pose_from_cdr(raw)
        rotation = quaternion_to_rotation(*values[3:])         # a valid pose, or MessageError: nothing derived
        out = []
        if tf_due:
            self.counts['/tf'] += 1
            out.append(('/tf', tf_cdr(ns, [(self.scene.base_frame, TF_FRAMES[topic], values)])))
        if path_due:
            self._add_pose(state, ns, frame, values)
            if ns % self.publish_ns == 0:
                out.append(self._path(topic))
            out += self._errors(topic, ns, rotation, np.array(values[:3]))
        return out

    def _add_pose(self, state: _PathState, ns: int, frame: str, values: tuple[float, ...]) -> None:
        state.add(ns, frame, values)

    def _path(self, topic: str) -> Output:
        poses = self.paths[topic].sorted_poses()
        self.counts[PATH_TOPICS[topic]] += 1
        return PATH_TOPICS[topic], path_cdr(poses[-1][0], self.scene.base_frame, poses)

    def _errors(self, topic: str, ns: int, rotation: np.ndarray, position: np.ndarray) -> list[Output]:
        """/evaluation/errors once the true, desired and estimated poses of a path sample are all in."""
        poses = self._pending.setdefault(ns, {})
        poses[topic] = (rotation, position)
        if len(poses) < len(PATH_TOPICS):
            while len(self._pending) > 100:                 # a stream that stopped: forget its oldest samples
                del self._pending[min(self._pending)]
            return []
        del self._pending[ns]
        (r_true, p_true), (r_des, p_des), (r_hat, p_hat) = (poses['/ground_truth/ee_pose'],
                                                              poses['/controller/desired_pose'], poses['/vslam/pose'])
        values = {'tracking_position_error_m': float(np.linalg.norm(p_true - p_des)),
                  'tracking_rotation_error_deg': math.degrees(lie.rotation_angle(r_des.T @ r_true)),
                  'estimation_position_error_m': float(np.linalg.norm(p_hat - p_true)),
                  'estimation_rotation_error_deg': math.degrees(lie.rotation_angle(r_true.T @ r_hat))}
        t = typestore().types
        status = t['diagnostic_msgs/msg/DiagnosticStatus'](
            level=0, name=EVALUATION_STATUS, message='true errors (ground truth)', hardware_id='',
            values=[t['diagnostic_msgs/msg/KeyValue'](key=k, value=repr(v)) for k, v in values.items()])
        arr = t['diagnostic_msgs/msg/DiagnosticArray'](header=_header(ns, ''), status=[status])
        return [self._out('/evaluation/errors', arr, 'diagnostic_msgs/msg/DiagnosticArray')]

    def _on_map(self, raw: bytes) -> list[Output]:
        ns = stamp_ns(raw)
        if ns is None:
            return []
        self._last_map = (ns, raw)
        if ns % self.path_ns or not self._map_seen.add(ns):
            return []
        return [self._map(ns, raw)]

    def _map(self, ns: int, raw: bytes) -> Output:
        ids, pts = point_cloud_to_arrays(deserialize(raw, 'sensor_msgs/msg/PointCloud2'))
        d = self.scene.landmark_diameter_m
        m = marker(ns, self.scene.base_frame, 'estimated_map', 0, 'SPHERE_LIST', scale=(d, d, d), color=MAP_COLOR,
                   points=pts)
        return self._out('/visualization/map', marker_array([m]), 'visualization_msgs/msg/MarkerArray')

    def _on_true_landmarks(self, raw: bytes) -> list[Output]:
        msg = deserialize(raw, 'sensor_msgs/msg/PointCloud2')
        ids, pts = point_cloud_to_arrays(msg)
        d = self.scene.landmark_diameter_m
        frame = str(msg.header.frame_id) or self.scene.base_frame
        markers = [marker(0, frame, 'true_landmarks', 0, 'SPHERE_LIST', scale=(d, d, d), color=LANDMARK_COLOR,
                          points=pts)]
        markers += [marker(0, frame, 'true_landmark_ids', int(i), 'TEXT_VIEW_FACING', position=p + (0.0, 0.0, 1.5 * d),
                           scale=(0.0, 0.0, 0.8 * d), color=LANDMARK_COLOR, text=str(int(i)))
                    for i, p in zip(ids, pts)]
        return [self._out('/visualization/landmarks', marker_array(markers), 'visualization_msgs/msg/MarkerArray')]

    # ------------------------------------------------------------------ at the end
    def finish(self) -> list[Output]:
        """Each path with the last pose received (the run's last step, also off the path grid), and the last map."""
        out = []
        for topic, state in self.paths.items():
            if state.last_raw is not None:
                try:
                    ns, frame, values = pose_from_cdr(state.last_raw)
                    quaternion_to_rotation(*values[3:])
                    if ns not in state:
                        self._add_pose(state, ns, frame, values)
                except Exception:       # noqa: BLE001 - as in feed()
                    pass
            if len(state):
                out.append(self._path(topic))
        if self._last_map is not None and self._map_seen.add(self._last_map[0]):
            try:
                out.append(self._map(*self._last_map))
            except Exception:           # noqa: BLE001 - as in feed()
                pass
        return out
