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

from vslam_control.method.lie import matrix_from_quaternion, quaternion_from_matrix

# PointCloud2 layout of /landmarks and /vslam/map: float64 x, y, z (so lockstep stays exact) and int32 id.
FLOAT64 = 8
INT32 = 5
POINT_DTYPE = np.dtype({'names': ['x', 'y', 'z', 'id'], 'formats': ['<f8', '<f8', '<f8', '<i4'],
                        'offsets': [0, 8, 16, 24], 'itemsize': 32})
POINT_FIELDS = (('x', 0, FLOAT64), ('y', 8, FLOAT64), ('z', 16, FLOAT64), ('id', 24, INT32))


class MessageError(ValueError):
    """A message that cannot be converted (malformed or inconsistent); ``reason`` is the drop counter's key."""

    def __init__(self, text: str, reason: str = 'malformed'):
        super().__init__(text)
        self.reason = reason


# --------------------------------------------------------------------------- time
def ns_from_stamp(stamp) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def _finite(values) -> bool:
    """Every value of a short sequence of floats is finite: on a handful of values math.isfinite is about five
    times cheaper than np.isfinite(...).all() (per-step message checks)."""
    return all(map(math.isfinite, values))


def fill_stamp(stamp, ns: int) -> None:
    stamp.sec, stamp.nanosec = divmod(int(ns), 1_000_000_000)


# --------------------------------------------------------------------------- poses
def rotation_to_quaternion(R: np.ndarray) -> tuple[float, float, float, float]:
    return quaternion_from_matrix(R)


def quaternion_to_rotation(x: float, y: float, z: float, w: float) -> np.ndarray:
    try:
        return matrix_from_quaternion(x, y, z, w)
    except ValueError as exc:
        raise MessageError(str(exc)) from None


def pose_to_arrays(pose) -> tuple[np.ndarray, np.ndarray]:
    """geometry_msgs/Pose → (R, p)."""
    o, t = pose.orientation, pose.position
    xyz = (t.x, t.y, t.z)
    if not _finite(xyz):
        raise MessageError('pose position is not finite')
    return quaternion_to_rotation(o.x, o.y, o.z, o.w), np.array(xyz, dtype=float)


def fill_pose(pose, R: np.ndarray, p: np.ndarray) -> None:
    pose.position.x, pose.position.y, pose.position.z = np.asarray(p, dtype=float).tolist()
    (pose.orientation.x, pose.orientation.y, pose.orientation.z,
     pose.orientation.w) = rotation_to_quaternion(R)


def make_pose_stamped(ns: int, frame_id: str, R: np.ndarray, p: np.ndarray, into=None):
    """A PoseStamped; ``into`` is filled instead of a new one (a publisher's reusable message, see
    local_bus.CountedPublisher.message: building the nested message objects costs more than filling them)."""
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
    z = (a.x, a.y, a.z, v.x, v.y, v.z)
    if not _finite(z):
        raise MessageError('twist is not finite')
    return np.array(z, dtype=float)


def make_twist_stamped(ns: int, frame_id: str, z: np.ndarray, into=None):
    if into is None:
        from geometry_msgs.msg import TwistStamped
        into = TwistStamped()
    msg = into
    fill_stamp(msg.header.stamp, ns)
    msg.header.frame_id = frame_id
    t = msg.twist
    t.angular.x, t.angular.y, t.angular.z, t.linear.x, t.linear.y, t.linear.z = np.asarray(z, dtype=float).tolist()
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


def joint_vector(msg, field: str, names: list[str], ignore_extra: bool = False, nan_ok: bool = False) -> np.ndarray:
    """``msg.<field>`` ordered as ``names``; the message may list the joints in any order.

    ``ignore_extra``: joints the message has beyond ``names`` are ignored, values included (a robot's joint states
    as joint_state_broadcaster publishes them: every joint of the hardware, e.g. a gripper's fingers); otherwise
    they make the message malformed (a command for joints the model does not have). Missing or duplicate names and
    a value count that differs from the name count are malformed either way. ``nan_ok``: NaN stands for "not
    reported" (joint_state_broadcaster writes it for a joint without that state interface); infinities are still
    malformed.
    """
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
        if not ignore_extra:
            unknown = [n for n in msg_names if n not in set(names)]
            if unknown:
                raise MessageError(f'JointState has unknown joints {unknown}')
        out = values[[index[n] for n in names]]
    if not _finite(out.tolist()) and not (nan_ok and np.all(np.isfinite(out) | np.isnan(out))):
        raise MessageError(f'JointState {field} is not finite')
    return out


def joint_state_arrays(msg, names: list[str]) -> tuple[np.ndarray, np.ndarray]:
    """q and q̇ of a JointState in the order of ``names``, as every reader of /joint_states takes them.

    By name, in any order; joints the model does not have are ignored (joint_state_broadcaster publishes every joint
    of the hardware, e.g. a gripper's fingers), a missing one makes the state malformed. The effort is not used, but
    a state with a bad one is bad; NaN there is "not reported" (joint_state_broadcaster's value for a joint without an
    effort state interface). Raises MessageError."""
    q = joint_vector(msg, 'position', names, ignore_extra=True)
    dq = joint_vector(msg, 'velocity', names, ignore_extra=True)
    if len(msg.effort):
        joint_vector(msg, 'effort', names, ignore_extra=True, nan_ok=True)
    return q, dq


def command_vector(msg, order: np.ndarray) -> np.ndarray:
    """A std_msgs/Float64MultiArray command (one value per joint in the order of /**.joints) in model order:
    ``order[i]`` is the model index of the array's i-th joint. The layout is not read (forward_command_controller
    ignores it too). Raises MessageError for a length other than the joint count or a non-finite value."""
    data = np.asarray(msg.data, dtype=float)
    if data.shape != (len(order),):
        raise MessageError(f'command has {data.size} values for {len(order)} joints')
    if not _finite(data.tolist()):
        raise MessageError('command is not finite')
    out = np.empty(len(order))
    out[order] = data
    return out


def make_float64_array(values, into=None):
    """A std_msgs/Float64MultiArray with ``values`` as data and an empty layout (what forward_command_controller
    reads)."""
    if into is None:
        from std_msgs.msg import Float64MultiArray
        into = Float64MultiArray()
    into.data = _doubles(values)
    return into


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


# --------------------------------------------------------------------------- images and camera info
#: encodings the detector accepts (it works on grey levels; colour is converted)
IMAGE_ENCODINGS = {'mono8': 1, '8UC1': 1, 'bgr8': 3, 'rgb8': 3, 'bgra8': 4, 'rgba8': 4}


def make_image(ns: int, frame_id: str, image: np.ndarray, encoding: str = 'mono8', into=None):
    """sensor_msgs/Image of a uint8 (h, w) mono8 or (h, w, 3) bgr8 array."""
    if into is None:
        from sensor_msgs.msg import Image
        into = Image()
    msg = into
    img = np.ascontiguousarray(image, dtype=np.uint8)
    fill_stamp(msg.header.stamp, ns)
    msg.header.frame_id = frame_id
    msg.height, msg.width = int(img.shape[0]), int(img.shape[1])
    msg.encoding = encoding
    msg.is_bigendian = 0
    msg.step = int(img.strides[0])
    msg.data = img.tobytes()
    return msg


def image_to_array(msg) -> np.ndarray:
    """sensor_msgs/Image → uint8 (h, w) grey image (a view of the message's bytes for mono8).

    Raises MessageError (reasons: bad_encoding, bad_size, truncated) for an encoding other than 8-bit mono or
    colour, a zero size, a step shorter than a row, or fewer bytes than step × height.
    """
    channels = IMAGE_ENCODINGS.get(msg.encoding)
    if channels is None:
        raise MessageError(f"image encoding '{msg.encoding}' is not one of {', '.join(IMAGE_ENCODINGS)}",
                           'bad_encoding')
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    if h <= 0 or w <= 0 or h > 16384 or w > 16384:
        raise MessageError(f'image size {w}x{h} is not 1..16384 per side', 'bad_size')
    if step < w * channels:
        raise MessageError(f'image step {step} is shorter than a row ({w} px x {channels} bytes)', 'bad_size')
    data = msg.data
    buf = np.frombuffer(data, dtype=np.uint8) if not isinstance(data, np.ndarray) else data.reshape(-1)
    if buf.size < step * h:
        raise MessageError(f'image data has {buf.size} bytes, step x height needs {step * h}', 'truncated')
    img = buf[: step * h].reshape(h, step)[:, : w * channels]
    if channels == 1:
        return img
    import cv2

    img = img.reshape(h, w, channels)
    code = {('bgr8', 3): cv2.COLOR_BGR2GRAY, ('rgb8', 3): cv2.COLOR_RGB2GRAY, ('bgra8', 4): cv2.COLOR_BGRA2GRAY,
            ('rgba8', 4): cv2.COLOR_RGBA2GRAY}[(msg.encoding, channels)]
    return cv2.cvtColor(np.ascontiguousarray(img), code)


def make_camera_info(ns: int, frame_id: str, cam):
    """sensor_msgs/CameraInfo of a perception.camera_model.CameraIntrinsics (plumb_bob, no rectification)."""
    from sensor_msgs.msg import CameraInfo

    msg = CameraInfo()
    fill_stamp(msg.header.stamp, ns)
    msg.header.frame_id = frame_id
    msg.height, msg.width = int(cam.height), int(cam.width)
    msg.distortion_model = 'plumb_bob'
    msg.d = [float(v) for v in cam.D]
    msg.k = [float(v) for v in cam.K.reshape(-1)]
    msg.r = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
    msg.p = [float(cam.fx), 0.0, float(cam.cx), 0.0, 0.0, float(cam.fy), float(cam.cy), 0.0, 0.0, 0.0, 1.0, 0.0]
    return msg


def camera_info_to_intrinsics(msg):
    """sensor_msgs/CameraInfo → CameraIntrinsics; MessageError (reason bad_camera_info) for a distortion model
    other than plumb_bob / rational_polynomial, a zero or non-finite focal length, or inconsistent sizes."""
    from vslam_control.perception.camera_model import CameraIntrinsics, CameraModelError

    model = msg.distortion_model
    d = np.asarray(msg.d, dtype=float)
    if model not in ('plumb_bob', 'rational_polynomial', ''):
        raise MessageError(f"distortion model '{model}' is not plumb_bob or rational_polynomial",
                           'bad_camera_info')
    if model == '' and d.size:
        raise MessageError('camera_info has distortion coefficients but no distortion model', 'bad_camera_info')
    try:
        return CameraIntrinsics.from_matrix(int(msg.width), int(msg.height), np.asarray(msg.k, dtype=float), d)
    except CameraModelError as exc:
        raise MessageError(f'camera_info: {exc}', 'bad_camera_info') from None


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
    if isinstance(v, (bool, np.bool_)):
        return 'true' if v else 'false'
    if isinstance(v, (float, np.floating)):
        return repr(float(v))             # numpy 2 would write 'np.float64(...)', which parse_float reads as NaN
    if isinstance(v, np.integer):
        return str(int(v))
    if isinstance(v, (list, tuple, np.ndarray)):
        return ','.join(_format_value(float(x)) for x in v)
    return str(v)


def status_values(msg, name: str) -> dict[str, str] | None:
    """The KeyValues of the DiagnosticStatus called ``name`` in a DiagnosticArray, or None."""
    for st in msg.status:
        if st.name == name:
            return {kv.key: kv.value for kv in st.values}
    return None


def parse_drops(text: str) -> dict[str, int]:
    """A status's ``drops`` value ('topic:reason=n;...', input_gate.InputGate.summary) as a dict."""
    out: dict[str, int] = {}
    for item in filter(None, (text or '').split(';')):
        key, _, n = item.rpartition('=')
        out[key] = int(n)
    return out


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
    from sensor_msgs.msg import CameraInfo, Image, JointState, PointCloud2
    from std_msgs.msg import Float64MultiArray
    return {'JointState': JointState, 'TwistStamped': TwistStamped, 'PoseStamped': PoseStamped,
            'DiagnosticArray': DiagnosticArray, 'PointCloud2': PointCloud2, 'Clock': Clock, 'Image': Image,
            'CameraInfo': CameraInfo, 'Float64MultiArray': Float64MultiArray}[name]
