"""The topic contract of the pipeline: names, types, publishers, subscribers and QoS, in one table.

Plain data (no rclpy), so the recorder, the replay and the tests read the same table the nodes use.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace


@dataclass(frozen=True)
class Qos:
    """A QoS profile as plain data (rosbag2 stores it as YAML in metadata.yaml)."""

    reliability: str = 'reliable'        # 'reliable' | 'best_effort'
    durability: str = 'volatile'         # 'volatile' | 'transient_local'
    depth: int = 100


#: the publisher of a topic every pipeline node may publish on (/diagnostics)
ANY_PIPELINE_NODE = '*'


@dataclass(frozen=True)
class Topic:
    name: str
    msgtype: str          # ROS 2 type name, e.g. 'sensor_msgs/msg/JointState'
    publisher: str        # the one node that may publish on it (single writer), or ANY_PIPELINE_NODE
    subscribers: tuple[str, ...]
    qos: Qos
    meaning: str
    #: declared second writers besides ``publisher`` (the command watchdog on the command topic and /diagnostics)
    also_published_by: tuple[str, ...] = ()


# Lockstep needs every message delivered: RELIABLE everywhere, deep enough queues for the bag recorder to
# absorb bursts. Transient-local on the step-by-step topics means a subscriber that matches a little late
# still receives the first steps (discovery is asynchronous).
DATA = Qos('reliable', 'transient_local', 1000)
CLOCK = Qos('reliable', 'transient_local', 1000)   # late joiners still get the first second

TOPICS: tuple[Topic, ...] = (
    Topic('/clock', 'rosgraph_msgs/msg/Clock', 'simulator_node', (), CLOCK, 'simulated time'),
    Topic('/joint_states', 'sensor_msgs/msg/JointState', 'simulator_node', ('controller_node',), DATA,
          'q, q̇ and the torque applied over the previous step (encoders)'),
    Topic('/ee_twist', 'geometry_msgs/msg/TwistStamped', 'simulator_node', ('observer_node',), DATA,
          'measured body twist of the camera frame (velocity sensor)'),
    Topic('/ground_truth/ee_pose', 'geometry_msgs/msg/PoseStamped', 'simulator_node', ('landmark_node',), DATA,
          'true camera pose; only the landmark node and evaluation may use it'),
    Topic('/ground_truth/landmarks', 'sensor_msgs/msg/PointCloud2', 'landmark_node', (), Qos('reliable',
          'transient_local', 1), 'true base-frame landmark and anchor positions with ids, once (evaluation only)'),
    Topic('/landmarks', 'sensor_msgs/msg/PointCloud2', 'landmark_node', ('observer_node',), DATA,
          'camera-frame landmark positions (float64 x, y, z) and int32 id'),
    Topic('/vslam/pose', 'geometry_msgs/msg/PoseStamped', 'observer_node', ('controller_node',), DATA,
          'estimated camera pose in the base frame'),
    Topic('/vslam/map', 'sensor_msgs/msg/PointCloud2', 'observer_node', (), DATA,
          'estimated landmark positions in the base frame (lower rate)'),
    Topic('/vslam/status', 'diagnostic_msgs/msg/DiagnosticArray', 'observer_node', ('controller_node',), DATA,
          'observer potential U, jumps, visible count, staleness (every camera frame)'),
    Topic('/controller/desired_pose', 'geometry_msgs/msg/PoseStamped', 'controller_node', (), DATA,
          'the reference pose'),
    Topic('/controller/status', 'diagnostic_msgs/msg/DiagnosticArray', 'controller_node', (), DATA,
          'mode h, jumps, potential, saturation, hold (every camera frame and on every change)'),
    Topic('/effort_command', 'sensor_msgs/msg/JointState', 'controller_node', ('simulator_node',), DATA,
          'joint names + effort, stamped with the state it answers'),
    Topic('/simulator/status', 'diagnostic_msgs/msg/DiagnosticArray', 'simulator_node', (), DATA,
          'mode, step, deadline misses and command age (realtime)'),
    # The one topic with several writers, as diagnostic_aggregator and rqt_robot_monitor expect: every pipeline
    # node's heartbeat ('<node>: <what>', OK/WARN/ERROR, health.py) and its intrusion reports (level ERROR with an
    # intrusion_kind), on which the controller and vslam_run act.
    Topic('/diagnostics', 'diagnostic_msgs/msg/DiagnosticArray', ANY_PIPELINE_NODE, ('controller_node',),
          Qos('reliable', 'transient_local', 100), "each node's health at 1 Hz of simulated time and on a change of "
          'condition (health.py); intrusions (ERROR, intrusion_kind) reported by any pipeline node'),
)

# Realtime inputs whose backlog is worthless (issue 25, item 6): a subscriber keeps at most this many seconds of the
# topic's rate unread (KEEP_LAST depth ceil(s x rate), over DDS and on the composed bus alike; 0: the newest only), so
# a node that fell behind acts on recent data instead of working through a 1000-deep queue in order. Lockstep reads
# every message in order. The controller's joint states and the simulator's commands are read latest-only by their
# nodes (latest_only); /diagnostics (intrusion reports) and what the recorder reads keep their full depth.
REALTIME_BACKLOG_S = {
    '/joint_states': 0.01,         # the observer's twist source: integrated over the stamps' intervals
    '/ee_twist': 0.01,             # (a twist it skips is held over the longer interval)
    '/ground_truth/ee_pose': 0.01,  # the frame sensors: a frame of a pose long gone is worthless
    '/landmarks': 0.2,             # frames come up to ~150 ms late and are applied at their stamp
    '/vslam/pose': 0.0,            # the controller uses the newest estimate
    '/vslam/status': 0.05,
}
#: the topics of REALTIME_BACKLOG_S published at the camera rate (the others at the control rate)
CAMERA_RATE_TOPICS = frozenset({'/landmarks', '/vslam/status'})


def realtime_depth(topic: str, control_rate_hz: float, camera_rate_hz: float) -> int | None:
    """The KEEP_LAST depth a realtime subscriber of ``topic`` uses (REALTIME_BACKLOG_S), None if the topic keeps
    its table depth."""
    seconds = REALTIME_BACKLOG_S.get(topic)
    if seconds is None:
        return None
    rate = camera_rate_hz if topic in CAMERA_RATE_TOPICS else control_rate_hz
    return max(1, math.ceil(seconds * rate - 1e-9))


# The camera path (/**.sensor: camera): camera_node replaces landmark_node as the simulated sensor, and
# marker_detector_node, the front end, publishes /landmarks from the images. Images are large (300 kB at
# 640x480): volatile (the simulator starts only once every subscriber has matched, so nobody joins late) and a
# shorter history (2 s at 50 Hz) than the step topics, which bounds what a slow recorder costs in memory.
IMAGES = Qos('reliable', 'volatile', 100)
CAMERA_TOPICS: tuple[Topic, ...] = (
    Topic('/camera/image_raw', 'sensor_msgs/msg/Image', 'camera_node', ('marker_detector_node',), IMAGES,
          'mono8 image of the end-effector camera, stamped with its exposure'),
    Topic('/camera/camera_info', 'sensor_msgs/msg/CameraInfo', 'camera_node', ('marker_detector_node',), IMAGES,
          'calibration of each image (K, plumb_bob D), same stamp'),
    Topic('/ground_truth/landmarks', 'sensor_msgs/msg/PointCloud2', 'camera_node', (), Qos('reliable',
          'transient_local', 1), 'true base-frame landmark points (marker centres or corners) with ids, once'),
    Topic('/landmarks', 'sensor_msgs/msg/PointCloud2', 'marker_detector_node', ('observer_node',), DATA,
          'camera-frame landmark points measured in the images (float64 x, y, z) and int32 id'),
    Topic('/camera/detections', 'sensor_msgs/msg/Image', 'marker_detector_node', (), IMAGES,
          'debug image: detected corners and ids (bgr8, every debug_image_every frames)'),
    Topic('/detector/status', 'diagnostic_msgs/msg/DiagnosticArray', 'marker_detector_node', (), DATA,
          'detections per frame, drops by reason, time per frame (every frame)'),
)
SENSOR_NODES = {'ideal': ('landmark_node',), 'camera': ('camera_node', 'marker_detector_node')}

# The command interface (/**.command_interface, issue 15): joint_state sends the torques as above, a JointState on
# /effort_command stamped with the state it answers; forward_command sends them as ros2_control's
# forward_command_controller (or its effort form, effort_controllers/JointGroupEffortController) reads them: a
# Float64MultiArray on /effort_controller/commands, one effort per joint in the order of /**.joints, with no header.
# The same QoS as the step topics (a reliable, volatile subscriber, which is what forward_command_controller
# creates, matches it).
COMMAND_INTERFACES = ('joint_state', 'forward_command')
#: Where the observer takes the camera's body twist from: the simulator's velocity sensor (/ee_twist), or J(q)q̇ of
#: the joint states (an arm has encoders, rarely an end-effector velocity sensor).
TWIST_SOURCES = ('ee_twist', 'joint_states')
FORWARD_COMMAND_TOPICS: tuple[Topic, ...] = (
    Topic('/effort_controller/commands', 'std_msgs/msg/Float64MultiArray', 'controller_node', ('simulator_node',),
          DATA, 'effort per joint in the order of /**.joints, no stamp (ros2_control forward_command_controller)'),
)
#: the topic that carries the torques, per command interface
COMMAND_TOPIC = {'joint_state': '/effort_command', 'forward_command': '/effort_controller/commands'}

# The command watchdog (issue 25, item 4; /**.command_watchdog, realtime forward_command only):
# forward_command_controller has no command timeout, so beside the controller a watchdog reads /joint_states and the
# command topic and, after command_timeout_s without a command, sends the safe-hold torque on the command topic itself
# until the commands resume. It is that topic's declared second writer (and a /diagnostics writer), so intrusion
# detection accepts it and still flags anyone else.
WATCHDOG = 'command_watchdog_node'


def topics_for(sensor: str, command_interface: str = 'joint_state',
               twist_source: str = 'ee_twist', command_watchdog: bool = False) -> tuple[Topic, ...]:
    """The topic table of a pipeline whose landmark sensor is ``sensor`` (ideal or camera), whose torques go out
    through ``command_interface`` (joint_state: /effort_command; forward_command: /effort_controller/commands),
    whose observer takes its twist from ``twist_source`` (ee_twist, or joint_states: /joint_states has the observer
    as a second subscriber and /ee_twist none) and, with ``command_watchdog`` (forward_command only), with the
    command watchdog as a reader of /joint_states and of the command topic and a second writer of the command topic
    and /diagnostics."""
    if twist_source not in TWIST_SOURCES:
        raise ValueError(f"unknown twist source '{twist_source}' ({' or '.join(TWIST_SOURCES)})")
    table = _for_sensor_and_interface(sensor, command_interface)
    if twist_source == 'joint_states':
        readers = {'/joint_states': ('controller_node', 'observer_node'), '/ee_twist': ()}
        table = tuple(replace(t, subscribers=readers[t.name]) if t.name in readers else t for t in table)
    if not command_watchdog:
        return table
    if command_interface != 'forward_command':
        raise ValueError('the command watchdog needs the forward_command interface')
    command = COMMAND_TOPIC[command_interface]

    def watched(t: Topic) -> Topic:
        if t.name == command:
            return replace(t, subscribers=(*t.subscribers, WATCHDOG), also_published_by=(WATCHDOG,))
        if t.name == '/joint_states':
            return replace(t, subscribers=(*t.subscribers, WATCHDOG))
        if t.name == '/diagnostics':
            return replace(t, also_published_by=(WATCHDOG,))
        return t
    return tuple(watched(t) for t in table)


def _for_sensor_and_interface(sensor: str, command_interface: str) -> tuple[Topic, ...]:
    if sensor == 'ideal':
        table = TOPICS
    elif sensor == 'camera':
        replaced = {t.name for t in CAMERA_TOPICS}
        table = tuple(t for t in TOPICS if t.name not in replaced) + CAMERA_TOPICS
    else:
        raise ValueError(f"unknown sensor '{sensor}' (ideal or camera)")
    if command_interface == 'joint_state':
        return table
    if command_interface == 'forward_command':
        return tuple(t for t in table if t.name != COMMAND_TOPIC['joint_state']) + FORWARD_COMMAND_TOPICS
    raise ValueError(f"unknown command interface '{command_interface}' ({' or '.join(COMMAND_INTERFACES)})")


def pipeline_nodes(sensor: str) -> tuple[str, ...]:
    """The nodes of the pipeline, in the order vslam_run starts them."""
    return ('simulator_node', *SENSOR_NODES[sensor], 'observer_node', 'controller_node')


def allowed_publishers(topic: Topic, sensor: str) -> frozenset[str]:
    """Node names that may publish on ``topic``: its one writer, or every pipeline node (/diagnostics), and its
    declared second writers (the command watchdog)."""
    if topic.publisher == ANY_PIPELINE_NODE:
        return frozenset(pipeline_nodes(sensor)) | frozenset(topic.also_published_by)
    return frozenset((topic.publisher, *topic.also_published_by))


# Derived topics for the ROS tools (RViz, Foxglove, tf2): the robot model, TF, markers, paths and the true errors.
# They are computed from the pipeline's own topics by vslam_control/recording/visualization.py in the recorder
# (ros/recorder.py), which writes them into every bag at the log time of the message they come from, and also
# publishes them live where their message package is importable (tf2_msgs is not in the PyPI wheels: /tf and
# /tf_static are then in the bag only); without vslam_run (ros2 launch) vslam_viz (ros/viz_node.py) publishes them
# live. No pipeline node publishes or reads them, so the simulator does not wait
# for them and vslam_run's completeness check does not count them. QoS as the ROS tools publish them: /tf_static
# and /robot_description transient-local depth 1 (tf2's StaticTransformBroadcaster, robot_state_publisher), /tf
# volatile depth 100 (TransformBroadcaster); what is published once or is a whole history (the scene markers,
# the paths) transient-local depth 1, so a viewer that joins later still gets the latest.
RECORDER = 'vslam_recorder'
LATCHED = Qos('reliable', 'transient_local', 1)
VIZ_TOPICS: tuple[Topic, ...] = (
    Topic('/robot_description', 'std_msgs/msg/String', RECORDER, (), LATCHED,
          'the URDF text of robot_file, as loaded (locked joints are held fixed on /tf_static)'),
    Topic('/tf_static', 'tf2_msgs/msg/TFMessage', RECORDER, (), LATCHED,
          'world -> base link, fixed and locked joints, the camera mount on ee_frame (once)'),
    Topic('/tf', 'tf2_msgs/msg/TFMessage', RECORDER, (), Qos('reliable', 'volatile', 100),
          'every actuated joint from /joint_states, vslam/camera from /vslam/pose, controller/desired from '
          '/controller/desired_pose (every tf_every-th control step)'),
    Topic('/visualization/anchors', 'visualization_msgs/msg/MarkerArray', RECORDER, (), LATCHED,
          'the calibrated anchors (spheres) with their ids (text), base frame, once'),
    Topic('/visualization/landmarks', 'visualization_msgs/msg/MarkerArray', RECORDER, (), LATCHED,
          'the true landmark points of /ground_truth/landmarks, base frame, once'),
    Topic('/visualization/map', 'visualization_msgs/msg/MarkerArray', RECORDER, (), Qos('reliable', 'volatile', 10),
          'the estimated map of /vslam/map (spheres and ids), base frame, at the path rate'),
    Topic('/visualization/camera_fov', 'visualization_msgs/msg/MarkerArray', RECORDER, (), LATCHED,
          'the field of view of the camera (LINE_LIST frustum) in the camera frame and in vslam/camera, once'),
    Topic('/visualization/path/desired', 'nav_msgs/msg/Path', RECORDER, (), LATCHED,
          'the desired camera trajectory (/controller/desired_pose at the path rate)'),
    Topic('/visualization/path/true', 'nav_msgs/msg/Path', RECORDER, (), LATCHED,
          'the true camera trajectory (/ground_truth/ee_pose at the path rate)'),
    Topic('/visualization/path/estimated', 'nav_msgs/msg/Path', RECORDER, (), LATCHED,
          'the estimated camera trajectory (/vslam/pose at the path rate)'),
    Topic('/evaluation/errors', 'diagnostic_msgs/msg/DiagnosticArray', RECORDER, (), Qos('reliable', 'volatile', 100),
          'true tracking (true vs desired) and estimation (estimate vs true) errors, position [m] and rotation '
          '[deg], at the path rate (evaluation only: it reads the ground truth)'),
)

#: every topic either pipeline has (QoS lookup, bag repair); a name has the same type and QoS in both
BY_NAME = {t.name: t for t in TOPICS + CAMERA_TOPICS + FORWARD_COMMAND_TOPICS + VIZ_TOPICS}
DETECTOR_STATUS = 'vslam_marker_detector'

# DiagnosticStatus names and KeyValue keys written by the nodes and read by the replay.
OBSERVER_STATUS = 'vslam_observer'
CONTROLLER_STATUS = 'vslam_controller'
SIMULATOR_STATUS = 'vslam_simulator'

# Topics the replay needs to rebuild a RunLog (a forward_command bag has its command topic instead of
# /effort_command: replay_required).
REPLAY_REQUIRED = ('/ground_truth/ee_pose', '/controller/desired_pose', '/vslam/pose', '/effort_command',
                   '/vslam/status', '/controller/status')


def replay_required(command_interface: str = 'joint_state') -> tuple[str, ...]:
    """The topics the replay needs from a bag of a pipeline with ``command_interface``."""
    return tuple(COMMAND_TOPIC[command_interface] if name == COMMAND_TOPIC['joint_state'] else name
                 for name in REPLAY_REQUIRED)
