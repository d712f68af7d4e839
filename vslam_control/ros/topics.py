"""The topic contract of the pipeline: names, types, publishers, subscribers and QoS, in one table.

Plain data (no rclpy), so the recorder, the replay and the tests read the same table the nodes use.
"""

from __future__ import annotations

from dataclasses import dataclass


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
    # The one topic with several writers: any pipeline node reports an intrusion on it (level ERROR), as
    # diagnostic_aggregator and rqt_robot_monitor expect; the controller and vslam_run act on it.
    Topic('/diagnostics', 'diagnostic_msgs/msg/DiagnosticArray', ANY_PIPELINE_NODE, ('controller_node',),
          Qos('reliable', 'transient_local', 100), 'intrusions (ERROR) reported by any pipeline node'),
)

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


def topics_for(sensor: str) -> tuple[Topic, ...]:
    """The topic table of a pipeline whose landmark sensor is ``sensor`` (ideal or camera)."""
    if sensor == 'ideal':
        return TOPICS
    if sensor == 'camera':
        replaced = {t.name for t in CAMERA_TOPICS}
        return tuple(t for t in TOPICS if t.name not in replaced) + CAMERA_TOPICS
    raise ValueError(f"unknown sensor '{sensor}' (ideal or camera)")


def pipeline_nodes(sensor: str) -> tuple[str, ...]:
    """The nodes of the pipeline, in the order vslam_run starts them."""
    return ('simulator_node', *SENSOR_NODES[sensor], 'observer_node', 'controller_node')


def allowed_publishers(topic: Topic, sensor: str) -> frozenset[str]:
    """Node names that may publish on ``topic``: its one writer, or every pipeline node (/diagnostics)."""
    if topic.publisher == ANY_PIPELINE_NODE:
        return frozenset(pipeline_nodes(sensor))
    return frozenset((topic.publisher,))


#: every topic either pipeline has (QoS lookup, bag repair); a name has the same type and QoS in both
BY_NAME = {t.name: t for t in TOPICS + CAMERA_TOPICS}
DETECTOR_STATUS = 'vslam_marker_detector'

# DiagnosticStatus names and KeyValue keys written by the nodes and read by the replay.
OBSERVER_STATUS = 'vslam_observer'
CONTROLLER_STATUS = 'vslam_controller'
SIMULATOR_STATUS = 'vslam_simulator'

# Topics the replay needs to rebuild a RunLog.
REPLAY_REQUIRED = ('/ground_truth/ee_pose', '/controller/desired_pose', '/vslam/pose', '/effort_command',
                   '/vslam/status', '/controller/status')
