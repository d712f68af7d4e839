"""Conversions between ROS 2 messages and numpy arrays.

Readers (``*_to_*``) only use field names, so they work on rclpy messages and on
the message objects that rosbags deserialises alike: the nodes and the bag
replay convert with the same functions. Writers build rclpy messages and import
the message packages lazily.

Quaternions are (x, y, z, w) as in geometry_msgs; rotations go through
Pinocchio's Quaternion.
"""

from __future__ import annotations

import array
import math

import numpy as np
import pinocchio as pin

# PointCloud2 layout of /landmarks and /vslam/map: float64 x, y, z (so lockstep stays exact) and int32 id.
FLOAT64 = 8
INT32 = 5
POINT_DTYPE = np.dtype({'names': ['x', 'y', 'z', 'id'], 'formats': ['<f8', '<f8', '<f8', '<i4'],
                        'offsets': [0, 8, 16, 24], 'itemsize': 32})
POINT_FIELDS = (('x', 0, FLOAT64), ('y', 8, FLOAT64), ('z', 16, FLOAT64), ('id', 24, INT32))


class MessageError(ValueError):
    """A message that cannot be converted (malformed or inconsistent)."""


# --------------------------------------------------------------------------- time
def ns_from_stamp(stamp) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def fill_stamp(stamp, ns: int) -> None:
    stamp.sec, stamp.nanosec = divmod(int(ns), 1_000_000_000)


# --------------------------------------------------------------------------- poses
def rotation_to_quaternion(R: np.ndarray) -> tuple[float, float, float, float]:
    q = pin.Quaternion(np.asarray(R, dtype=float))
    q.normalize()
    return float(q.x), float(q.y), float(q.z), float(q.w)


def quaternion_to_rotation(x: float, y: float, z: float, w: float) -> np.ndarray:
    """R of the unit quaternion (x, y, z, w)/‖·‖, the formula of pin.Quaternion.toRotationMatrix in scalar
    arithmetic: four floats in, one array out, so it costs one numpy call instead of two Pinocchio objects."""
    n2 = x * x + y * y + z * z + w * w
    if not math.isfinite(n2) or n2 < 1e-18:
        raise MessageError('quaternion is zero or not finite')
    s = 2.0 / n2
    xx, yy, zz = s * x * x, s * y * y, s * z * z
    xy, xz, yz, wx, wy, wz = s * x * y, s * x * z, s * y * z, s * w * x, s * w * y, s * w * z
    return np.array(((1.0 - yy - zz, xy - wz, xz + wy),
                     (xy + wz, 1.0 - xx - zz, yz - wx),
                     (xz - wy, yz + wx, 1.0 - xx - yy)))


def pose_to_arrays(pose) -> tuple[np.ndarray, np.ndarray]:
    """geometry_msgs/Pose → (R, p)."""
    o, t = pose.orientation, pose.position
    p = np.array((t.x, t.y, t.z), dtype=float)
    if not np.all(np.isfinite(p)):
        raise MessageError('pose position is not finite')
    return quaternion_to_rotation(o.x, o.y, o.z, o.w), p


def fill_pose(pose, R: np.ndarray, p: np.ndarray) -> None:
    pose.position.x, pose.position.y, pose.position.z = (float(v) for v in p)
    (pose.orientation.x, pose.orientation.y, pose.orientation.z,
     pose.orientation.w) = rotation_to_quaternion(R)


def make_pose_stamped(ns: int, frame_id: str, R: np.ndarray, p: np.ndarray, into=None):
    """A PoseStamped; ``into`` is filled instead of a new one (a publisher's reusable message, see
    node_common.CountedPublisher.message: building the nested message objects costs more than filling them)."""
    if into is None:
        from geometry_msgs.msg import PoseStamped
        into = PoseStamped()
    msg = into
    fill_stamp(msg.header.stamp, ns)
    msg.header.frame_id = frame_id
    fill_pose(msg.pose, R, p)
    return msg


# --------------------------------------------------------------------------- twists ([ω; v] in the arrays)
def twist_to_array(twist) -> np.ndarray:
    """geometry_msgs/Twist → z = [ω; v] (spec §1 ordering; the message names its fields, no swap needed)."""
    a, v = twist.angular, twist.linear
    z = np.array((a.x, a.y, a.z, v.x, v.y, v.z), dtype=float)
    if not np.all(np.isfinite(z)):
        raise MessageError('twist is not finite')
    return z


def make_twist_stamped(ns: int, frame_id: str, z: np.ndarray, into=None):
    if into is None:
        from geometry_msgs.msg import TwistStamped
        into = TwistStamped()
    msg = into
    fill_stamp(msg.header.stamp, ns)
    msg.header.frame_id = frame_id
    t = msg.twist
    t.angular.x, t.angular.y, t.angular.z, t.linear.x, t.linear.y, t.linear.z = (float(v) for v in z)
    return msg


# --------------------------------------------------------------------------- joint states
def make_joint_state(ns: int, names: list[str], position=None, velocity=None, effort=None, into=None):
    if into is None:
        from sensor_msgs.msg import JointState
        into = JointState()
    msg = into
    fill_stamp(msg.header.stamp, ns)
    msg.name = list(names)
    msg.position = _doubles(position)
    msg.velocity = _doubles(velocity)
    msg.effort = _doubles(effort)
    return msg


def _doubles(values) -> array.array:
    """A float64[] field value: array.array is what rclpy stores, so the setter keeps it without a Python loop."""
    out = array.array('d')
    if values is not None:
        out.frombytes(np.ascontiguousarray(values, dtype=np.float64).tobytes())
    return out


def joint_vector(msg, field: str, names: list[str]) -> np.ndarray:
    """``msg.<field>`` ordered as ``names``; the message may list the joints in any order."""
    values = np.asarray(getattr(msg, field), dtype=float)
    msg_names = list(msg.name)
    if len(values) != len(msg_names):
        raise MessageError(f'JointState {field} has {len(values)} values for {len(msg_names)} names')
    if msg_names == list(names):
        out = values
    else:
        index = {n: i for i, n in enumerate(msg_names)}
        if len(index) != len(msg_names):
            raise MessageError('JointState has duplicate joint names')
        missing = [n for n in names if n not in index]
        if missing:
            raise MessageError(f'JointState lacks joints {missing}')
        unknown = [n for n in msg_names if n not in set(names)]
        if unknown:
            raise MessageError(f'JointState has unknown joints {unknown}')
        out = values[[index[n] for n in names]]
    if not np.all(np.isfinite(out)):
        raise MessageError(f'JointState {field} is not finite')
    return out


# --------------------------------------------------------------------------- point clouds with ids
def make_point_cloud(ns: int, frame_id: str, ids: np.ndarray, points: np.ndarray):
    from sensor_msgs.msg import PointCloud2, PointField

    msg = PointCloud2()
    fill_stamp(msg.header.stamp, ns)
    msg.header.frame_id = frame_id
    n = len(ids)
    arr = np.zeros(n, dtype=POINT_DTYPE)
    if n:
        pts = np.asarray(points, dtype=float).reshape(n, 3)
        arr['x'], arr['y'], arr['z'] = pts[:, 0], pts[:, 1], pts[:, 2]
        arr['id'] = ids
    msg.height = 1
    msg.width = n
    msg.fields = [PointField(name=name, offset=off, datatype=dt, count=1) for name, off, dt in POINT_FIELDS]
    msg.is_bigendian = False
    msg.point_step = POINT_DTYPE.itemsize
    msg.row_step = POINT_DTYPE.itemsize * n
    msg.data = arr.tobytes()
    msg.is_dense = True
    return msg


def point_cloud_to_arrays(msg) -> tuple[np.ndarray, np.ndarray]:
    """PointCloud2 with float64 x, y, z and an integer id → (ids (k,), points (k,3)).

    Raises MessageError for missing fields, wrong datatypes, a size mismatch, non-finite points or
    duplicate ids.
    """
    fields = {f.name: f for f in msg.fields}
    for name, dt in (('x', FLOAT64), ('y', FLOAT64), ('z', FLOAT64)):
        if name not in fields:
            raise MessageError(f"PointCloud2 has no field '{name}'")
        if fields[name].datatype != dt:
            raise MessageError(f"PointCloud2 field '{name}' is not float64")
    if 'id' not in fields or fields['id'].datatype not in (INT32, 6):      # int32 or uint32
        raise MessageError("PointCloud2 has no int32 field 'id'")
    if msg.is_bigendian:
        raise MessageError('PointCloud2 is big-endian')
    n = int(msg.width) * int(msg.height)
    step = int(msg.point_step)
    data = bytes(msg.data) if not isinstance(msg.data, (bytes, bytearray)) else msg.data
    if n == 0:
        return np.zeros(0, dtype=np.int64), np.zeros((0, 3))
    if step <= 0 or len(data) < n * step:
        raise MessageError(f'PointCloud2 data has {len(data)} bytes for {n} points of {step} bytes')
    off = {k: int(fields[k].offset) for k in ('x', 'y', 'z', 'id')}
    if max(off['x'], off['y'], off['z']) + 8 > step or off['id'] + 4 > step:
        raise MessageError('PointCloud2 field offsets exceed point_step')
    id_fmt = '<i4' if fields['id'].datatype == INT32 else '<u4'
    dtype = np.dtype({'names': ['x', 'y', 'z', 'id'], 'formats': ['<f8', '<f8', '<f8', id_fmt],
                      'offsets': [off['x'], off['y'], off['z'], off['id']], 'itemsize': step})
    arr = np.frombuffer(data[: n * step], dtype=dtype, count=n)
    pts = np.column_stack((arr['x'], arr['y'], arr['z'])).astype(float)
    ids = arr['id'].astype(np.int64)
    if not np.all(np.isfinite(pts)):
        raise MessageError('PointCloud2 has non-finite points')
    if len(np.unique(ids)) != len(ids):
        raise MessageError('PointCloud2 has duplicate landmark ids')
    return ids, pts


# --------------------------------------------------------------------------- diagnostics
def make_status(ns: int, name: str, values: dict, level: int = 0, message: str = ''):
    """A DiagnosticArray with one DiagnosticStatus; floats are written with repr (exact round trip)."""
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

    arr = DiagnosticArray()
    fill_stamp(arr.header.stamp, ns)
    st = DiagnosticStatus()
    st.level = bytes([level]) if isinstance(st.level, bytes) else level
    st.name = name
    st.message = message
    st.values = [KeyValue(key=str(k), value=_format_value(v)) for k, v in values.items()]
    arr.status = [st]
    return arr


def _format_value(v) -> str:
    if isinstance(v, bool):
        return 'true' if v else 'false'
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, (list, tuple, np.ndarray)):
        return ','.join(_format_value(float(x)) for x in v)
    return str(v)


def status_values(msg, name: str) -> dict[str, str] | None:
    """The KeyValues of the DiagnosticStatus called ``name`` in a DiagnosticArray, or None."""
    for st in msg.status:
        if st.name == name:
            return {kv.key: kv.value for kv in st.values}
    return None


def parse_float(text: str) -> float:
    try:
        return float(text)
    except (TypeError, ValueError):
        return math.nan


def parse_floats(text: str) -> np.ndarray:
    return np.array([parse_float(x) for x in text.split(',')]) if text else np.zeros(0)


def msg_class(name: str):
    """Message classes by short name, imported on first use."""
    from diagnostic_msgs.msg import DiagnosticArray
    from geometry_msgs.msg import PoseStamped, TwistStamped
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import JointState, PointCloud2
    return {'JointState': JointState, 'TwistStamped': TwistStamped, 'PoseStamped': PoseStamped,
            'DiagnosticArray': DiagnosticArray, 'PointCloud2': PointCloud2, 'Clock': Clock}[name]
