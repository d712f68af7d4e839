"""The topics for the ROS tools in a recorded bag (issue 15): robot description, TF, markers, paths, errors.

One short lockstep run is read back with rosbags. The TF chain is composed here with its own arithmetic (the
quaternion → matrix formula written out with numpy, no package code), and must give /ground_truth/ee_pose.
"""

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

ROOT = Path(__file__).resolve().parents[1]
DURATION = 2.0
BASE, WORLD, CAMERA = 'base_link', 'world', 'camera'


def quat_matrix(x, y, z, w):
    """Rotation matrix of a unit quaternion (x, y, z, w), Hamilton convention, written out (independent of lie.py)."""
    n = math.sqrt(x * x + y * y + z * z + w * w)
    x, y, z, w = x / n, y / n, z / n, w / n
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def homogeneous(translation, rotation):
    T = np.eye(4)
    T[:3, :3] = quat_matrix(rotation.x, rotation.y, rotation.z, rotation.w)
    T[:3, 3] = (translation.x, translation.y, translation.z)
    return T


def ns_of(stamp):
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def read_bag(bag: Path) -> dict[str, list[tuple[int, object]]]:
    """Every message of the bag, decoded, per topic: [(log time, message)] in the order of the file."""
    from rosbags.highlevel import AnyReader

    out: dict[str, list] = {}
    with AnyReader([bag]) as reader:
        for conn, t, raw in reader.messages():
            out.setdefault(conn.topic, []).append((t, reader.deserialize(raw, conn.msgtype)))
    return out


@pytest.fixture(scope='module')
def run(tmp_path_factory):
    bag = tmp_path_factory.mktemp('tf') / 'bag'
    proc = subprocess.run([sys.executable, '-m', 'vslam_control.cli.run', '--composed', '--duration', str(DURATION),
                           '--bag', str(bag), '--no-metrics'], capture_output=True, text=True, timeout=240, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr
    return bag, read_bag(bag), proc


def tf_tree(messages):
    """child → (parent, 4x4) of a list of TFMessages (later ones win)."""
    tree = {}
    for msg in messages:
        for t in msg.transforms:
            tree[t.child_frame_id] = (t.header.frame_id, homogeneous(t.transform.translation, t.transform.rotation))
    return tree


def chain(tree_static, tree_moving, child, root):
    """T_root_child composed along the tree; the frames on the way."""
    T, frames = np.eye(4), [child]
    while child != root:
        parent, T_pc = tree_moving.get(child) or tree_static[child]
        T = T_pc @ T
        child = parent
        frames.append(child)
    return T, frames


# --------------------------------------------------------------------------- TF
def test_the_tf_chain_gives_the_true_camera_pose(run):
    bag, msgs, proc = run
    static = tf_tree(m for _, m in msgs['/tf_static'])
    assert static[BASE][0] == WORLD and np.array_equal(static[BASE][1], np.eye(4))   # REP 105: world → base_link
    assert static[CAMERA][0] == 'tool0'                                             # the mount on the flange
    truth = {ns_of(m.header.stamp): m.pose for _, m in msgs['/ground_truth/ee_pose']}
    joint_tfs = [m for _, m in msgs['/tf'] if m.transforms[0].child_frame_id not in ('vslam/camera',
                                                                                     'controller/desired')]
    step_ns = 1_000_000
    assert len(joint_tfs) == int(DURATION * 1000) // 10                  # every 10th control step
    worst_p = worst_r = 0.0
    for msg in joint_tfs:
        ns = ns_of(msg.transforms[0].header.stamp)
        assert ns % (10 * step_ns) == 0 and all(ns_of(t.header.stamp) == ns for t in msg.transforms)
        T, frames = chain(static, tf_tree([msg]), CAMERA, BASE)
        if ns == 0:
            assert frames == ['camera', 'tool0', 'wrist_roll_link', 'wrist_pitch_link', 'wrist_yaw_link', 'telescope',
                              'tilt_boom', 'lift_boom', 'slew_link', 'base_link']
        gt = truth[ns]
        worst_p = max(worst_p, float(np.max(np.abs(T[:3, 3] - (gt.position.x, gt.position.y, gt.position.z)))))
        R = quat_matrix(gt.orientation.x, gt.orientation.y, gt.orientation.z, gt.orientation.w)
        worst_r = max(worst_r, float(np.max(np.abs(T[:3, :3] - R))))
    print(f'TF chain vs /ground_truth/ee_pose over {len(joint_tfs)} stamps: max |dp| {worst_p:.2e} m, '
          f'max |dR| {worst_r:.2e}')
    assert worst_p <= 1e-9 and worst_r <= 1e-9


def test_estimate_and_reference_frames_equal_their_poses(run):
    _, msgs, _ = run
    for topic, frame in (('/vslam/pose', 'vslam/camera'), ('/controller/desired_pose', 'controller/desired')):
        poses = {ns_of(m.header.stamp): m.pose for _, m in msgs[topic]}
        tfs = [t for _, m in msgs['/tf'] for t in m.transforms if t.child_frame_id == frame]
        assert len(tfs) == int(DURATION * 1000) // 10
        for t in tfs:
            assert t.header.frame_id == BASE
            p, q = poses[ns_of(t.header.stamp)].position, poses[ns_of(t.header.stamp)].orientation
            tr, ro = t.transform.translation, t.transform.rotation
            assert (tr.x, tr.y, tr.z, ro.x, ro.y, ro.z, ro.w) == (p.x, p.y, p.z, q.x, q.y, q.z, q.w)   # copied


def test_every_urdf_link_is_in_the_tree_and_the_model_text_is_the_file(run):
    from vslam_control.recording.tf_tree import urdf_joints

    _, msgs, _ = run
    urdf = (ROOT / 'config' / 'robots' / 'long_arm.urdf').read_text()
    (_, desc), = msgs['/robot_description']
    assert desc.data == urdf
    static = tf_tree(m for _, m in msgs['/tf_static'])
    moving = tf_tree(m for _, m in msgs['/tf'])
    for joint in urdf_joints(urdf):
        parent, _ = moving.get(joint.child) or static[joint.child]
        assert parent == joint.parent, joint
        assert (joint.child in moving) == (joint.kind != 'fixed'), joint
        _, frames = chain(static, moving, joint.child, WORLD)               # every link reaches world


def test_derived_topics_have_the_tools_qos_and_are_not_counted_as_recorded(run):
    from vslam_control.contract.topics import VIZ_TOPICS

    bag, msgs, proc = run
    meta = yaml.safe_load((bag / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
    qos = {t['topic_metadata']['name']: t['topic_metadata']['offered_qos_profiles']
           for t in meta['topics_with_message_count']}
    assert 'transient_local' in str(qos['/tf_static']) and 'volatile' in str(qos['/tf'])
    report = json.loads((bag / 'vslam_run_report.json').read_text())
    assert report['lost'] == {} and 'bag complete' in proc.stderr
    assert set(report['derived']) == {t.name for t in VIZ_TOPICS}
    assert not set(report['derived']) & set(report['recorded'])
    for name, n in report['derived'].items():
        assert len(msgs[name]) == n, name


def test_hand_written_cdr_equals_rosbags():
    from vslam_control.recording.visualization import deserialize, pose_from_cdr, serialize, tf_cdr, typestore

    rng = np.random.default_rng(3)
    T = typestore().types
    for frames in ((('base_link', 'a'),), (('w', 'bc'), ('abc', 'defg'), ('', 'x' * 7))):
        ns = int(rng.integers(0, 10**12))
        items = [(p, c, tuple(float(v) for v in rng.normal(size=7))) for p, c in frames]
        msg = T['tf2_msgs/msg/TFMessage'](transforms=[T['geometry_msgs/msg/TransformStamped'](
            header=T['std_msgs/msg/Header'](stamp=T['builtin_interfaces/msg/Time'](sec=ns // 10**9,
                                                                                  nanosec=ns % 10**9), frame_id=p),
            child_frame_id=c, transform=T['geometry_msgs/msg/Transform'](
                translation=T['geometry_msgs/msg/Vector3'](x=v[0], y=v[1], z=v[2]),
                rotation=T['geometry_msgs/msg/Quaternion'](x=v[3], y=v[4], z=v[5], w=v[6])))
            for p, c, v in items])
        assert tf_cdr(ns, items) == serialize(msg, 'tf2_msgs/msg/TFMessage')
    for frame in ('', 'b', 'base_link', 'x' * 8):
        v = rng.normal(size=7)
        pose = T['geometry_msgs/msg/PoseStamped'](
            header=T['std_msgs/msg/Header'](stamp=T['builtin_interfaces/msg/Time'](sec=5, nanosec=7), frame_id=frame),
            pose=T['geometry_msgs/msg/Pose'](position=T['geometry_msgs/msg/Point'](x=v[0], y=v[1], z=v[2]),
                                             orientation=T['geometry_msgs/msg/Quaternion'](x=v[3], y=v[4], z=v[5],
                                                                                           w=v[6])))
        raw = serialize(pose, 'geometry_msgs/msg/PoseStamped')
        assert pose_from_cdr(raw) == (5_000_000_007, frame, tuple(v))
        assert deserialize(raw, 'geometry_msgs/msg/PoseStamped').header.frame_id == frame
        with pytest.raises(ValueError):
            pose_from_cdr(raw[:-1])


# --------------------------------------------------------------------------- markers, paths, errors
def last(msgs, topic):
    return msgs[topic][-1][1]


def test_anchor_markers_are_the_configured_anchors_with_their_ids(run):
    _, msgs, _ = run
    shared = yaml.safe_load((ROOT / 'config' / 'paper.yaml').read_text())['/**']['ros__parameters']
    anchors = np.array(shared['anchor_positions'], dtype=float).reshape(-1, 3)
    markers = last(msgs, '/visualization/anchors').markers
    spheres = [m for m in markers if m.ns == 'anchors']
    labels = [m for m in markers if m.ns == 'anchor_ids']
    assert [m.id for m in spheres] == shared['anchor_ids'] and all(m.type == 2 for m in spheres)
    pos = np.array([(m.pose.position.x, m.pose.position.y, m.pose.position.z) for m in spheres])
    assert np.array_equal(pos, anchors)
    assert [m.text for m in labels] == [str(i) for i in shared['anchor_ids']] and all(m.type == 9 for m in labels)
    assert all(m.header.frame_id == BASE for m in markers)


def cloud_points(cloud):
    from vslam_control.contract.messages import point_cloud_to_arrays

    return point_cloud_to_arrays(cloud)


def test_landmark_and_map_markers_are_the_true_and_the_last_estimated_points(run):
    _, msgs, _ = run
    _, true_pts = cloud_points(last(msgs, '/ground_truth/landmarks'))
    lm = [m for m in last(msgs, '/visualization/landmarks').markers if m.ns == 'true_landmarks']
    assert len(lm) == 1 and lm[0].type == 7
    assert np.array_equal([(p.x, p.y, p.z) for p in lm[0].points], true_pts)
    maps = sorted((ns_of(m.header.stamp), m) for _, m in msgs['/vslam/map'])
    _, est = cloud_points(maps[-1][1])
    (marker,) = last(msgs, '/visualization/map').markers
    assert ns_of(marker.header.stamp) == maps[-1][0]
    assert np.array_equal([(p.x, p.y, p.z) for p in marker.points], est)


def test_field_of_view_is_a_frustum_locked_to_the_camera_frames(run):
    _, msgs, _ = run
    fov = {m.header.frame_id: m for m in last(msgs, '/visualization/camera_fov').markers}
    assert set(fov) == {CAMERA, 'vslam/camera'}
    for m in fov.values():
        assert m.type == 5 and m.frame_locked and len(m.points) % 2 == 0 and len(m.points) > 8
        pts = np.array([(p.x, p.y, p.z) for p in m.points])
        off = pts[np.linalg.norm(pts, axis=1) > 0]                    # the apex is the origin
        r = np.linalg.norm(off, axis=1)
        assert np.allclose(np.degrees(np.arccos(off[:, 2] / r)), 50.0)  # paper.yaml: fov_deg 100 (the cone's edge)
        assert set(np.round(r, 9)) == {8.0, 0.1}                       # max_range_m 8, min_range_m 0.1


def test_paths_end_at_the_last_pose_of_their_topic(run):
    _, msgs, _ = run
    for source, path_topic in (('/ground_truth/ee_pose', '/visualization/path/true'),
                               ('/controller/desired_pose', '/visualization/path/desired'),
                               ('/vslam/pose', '/visualization/path/estimated')):
        final = max(((ns_of(m.header.stamp), m) for _, m in msgs[source]), key=lambda item: item[0])
        path = last(msgs, path_topic)
        stamps = [ns_of(p.header.stamp) for p in path.poses]
        assert stamps[-1] == final[0] == int(DURATION * 1000 - 1) * 1_000_000
        assert path.poses[-1].pose == final[1].pose
        assert stamps[:-1] == list(range(0, stamps[-1], 100_000_000))          # 10 Hz, then the last one
        assert path.header.frame_id == BASE and len(msgs[path_topic]) == int(DURATION) + 1   # 1 Hz + the final


def test_evaluation_errors_are_the_true_tracking_and_estimation_errors(run):
    _, msgs, _ = run
    poses = {topic: {ns_of(m.header.stamp): m.pose for _, m in msgs[topic]}
             for topic in ('/ground_truth/ee_pose', '/controller/desired_pose', '/vslam/pose')}

    def p(topic, ns):
        q = poses[topic][ns].position
        return np.array((q.x, q.y, q.z))
    assert len(msgs['/evaluation/errors']) == int(DURATION * 10)
    for _, msg in msgs['/evaluation/errors']:
        ns = ns_of(msg.header.stamp)
        values = {kv.key: float(kv.value) for kv in msg.status[0].values}
        assert values['tracking_position_error_m'] == pytest.approx(
            np.linalg.norm(p('/ground_truth/ee_pose', ns) - p('/controller/desired_pose', ns)), abs=1e-12)
        assert values['estimation_position_error_m'] == pytest.approx(
            np.linalg.norm(p('/vslam/pose', ns) - p('/ground_truth/ee_pose', ns)), abs=1e-12)


def test_derived_bytes_are_what_rclpy_decodes(run):
    """What the recorder publishes live is these bytes: rclpy must read them as its own messages."""
    from rclpy.serialization import deserialize_message
    from rosbags.highlevel import AnyReader

    from vslam_control.contract.topics import VIZ_TOPICS
    from vslam_control.ros.recorder import _message_class

    bag, _, _ = run
    wanted = {t.name: t.msgtype for t in VIZ_TOPICS if _message_class(t.msgtype) is not None}
    assert '/visualization/anchors' in wanted and '/robot_description' in wanted
    seen = set()
    with AnyReader([bag]) as reader:
        conns = [c for c in reader.connections if c.topic in wanted]
        for conn, _, raw in reader.messages(connections=conns):
            if conn.topic not in seen:
                deserialize_message(raw, _message_class(wanted[conn.topic]))
                seen.add(conn.topic)
    assert seen == set(wanted)


def test_the_recorder_publishes_the_derived_topics_live_where_their_types_exist(tmp_path, ros_domain):
    import rclpy
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from std_msgs.msg import String
    from visualization_msgs.msg import MarkerArray

    from vslam_control.contract.topics import BY_NAME, TOPICS
    from vslam_control.recording.visualization import DerivedTopics
    from vslam_control.ros.qos import qos_profile
    from vslam_control.ros.recorder import BagRecorder, _message_class
    from vslam_control.scenario.schema import load_scenario

    ctx = Context()
    rclpy.init(context=ctx, domain_id=ros_domain)
    try:
        derived = DerivedTopics.from_scenario(load_scenario('paper.yaml'))
        recorder = BagRecorder(tmp_path / 'bag', TOPICS, derived=derived, context=ctx)
        probe = Node('viewer', context=ctx)
        got: dict[str, list] = {'/robot_description': [], '/visualization/anchors': []}
        for name, cls in (('/robot_description', String), ('/visualization/anchors', MarkerArray)):
            probe.create_subscription(cls, name, got[name].append, qos_profile(BY_NAME[name].qos))
        ex = SingleThreadedExecutor(context=ctx)
        ex.add_node(recorder)
        ex.add_node(probe)
        for _ in range(400):                       # transient-local: the viewer joins after the publication
            ex.spin_once(timeout_sec=0.05)
            if all(got.values()):
                break
        assert got['/robot_description'][0].data == derived.scene.urdf_text
        assert [m.text for m in got['/visualization/anchors'][0].markers if m.ns == 'anchor_ids'] == \
            ['100', '101', '102', '103']
        assert set(recorder.bag_only) == {t for t in derived.counts if _message_class(BY_NAME[t].msgtype) is None}
        recorder.close()
        ex.shutdown()
    finally:
        rclpy.try_shutdown(context=ctx)


def test_the_viewer_configs_name_what_the_bag_holds(run):
    """config/foxglove_layout.json and config/vslam.rviz: every topic they name is in the bag, every plotted status
    key is in its topic's messages, and RViz asks for each topic's QoS."""
    import re

    from vslam_control.contract.topics import BY_NAME

    _, msgs, _ = run
    layout = json.loads((ROOT / 'config' / 'foxglove_layout.json').read_text())
    named, plotted = set(), []
    for cfg in layout['configById'].values():
        named |= set(cfg.get('topics', {}))
        named |= {layer['topic'] for layer in cfg.get('layers', {}).values() if layer.get('sourceType') == 'topic'}
        named |= {cfg['topicPath']} if 'topicPath' in cfg else set()
        for series in cfg.get('paths', []):
            topic, key = re.fullmatch(r'(/[\w/]+)\.status\[0\]\.values\[:\]\{key=="(\w+)"\}\.value',
                                      series['value']).groups()
            named.add(topic)
            plotted.append((topic, key))
    assert named <= set(msgs), named - set(msgs)
    assert len(plotted) == 4
    for topic, key in plotted:
        assert any(kv.key == key for kv in last(msgs, topic).status[0].values), (topic, key)
    assert any(layer['layerId'] == 'foxglove.Urdf' for cfg in layout['configById'].values()
               for layer in cfg.get('layers', {}).values())

    rviz = yaml.safe_load((ROOT / 'config' / 'vslam.rviz').read_text())['Visualization Manager']
    assert rviz['Global Options']['Fixed Frame'] == WORLD
    displays = {d['Class'].split('/')[-1] for d in rviz['Displays']}
    assert {'RobotModel', 'TF', 'MarkerArray', 'Path'} <= displays
    topics = [d[k] for d in rviz['Displays'] for k in ('Topic', 'Description Topic') if k in d]
    assert {t['Value'] for t in topics} <= set(msgs)
    for t in topics:
        assert t['Durability Policy'].lower().replace(' ', '_') == BY_NAME[t['Value']].qos.durability, t


# --------------------------------------------------------------------------- other robots (no ROS run)
def composed_camera(robot_tf, q):
    """T_root_camera from RobotTf's transforms, by matrix products here."""
    tree = {t.child: (t.parent, t.R, t.p) for t in robot_tf.static_transforms + robot_tf.moving_transforms(q)}
    T, frame = np.eye(4), robot_tf.camera_frame
    while frame in tree and frame != robot_tf.root_link:
        parent, R, p = tree[frame]
        T_pc = np.eye(4)
        T_pc[:3, :3], T_pc[:3, 3] = R, p
        T, frame = T_pc @ T, parent
    return T, frame


def check_robot(overrides, config='paper.yaml', n=20):
    from vslam_control.recording.tf_tree import RobotTf
    from vslam_control.scenario.components import build_robot
    from vslam_control.scenario.schema import load_scenario

    scn = load_scenario(config, overrides)
    robot = build_robot(scn)
    robot_tf = RobotTf(robot, scn.resolve(scn.sections['/**']['robot_file']).read_text(), 'camera')
    rng = np.random.default_rng(7)
    for _ in range(n):
        q = rng.uniform(robot.q_lower, robot.q_upper)
        T, root = composed_camera(robot_tf, q)
        R, p = robot.camera_pose(q)
        assert root == robot_tf.root_link
        assert np.abs(T[:3, :3] - R).max() < 1e-12 and np.abs(T[:3, 3] - p).max() < 1e-12
    return robot_tf


def test_locked_joints_are_static_at_their_locked_position():
    robot_tf = check_robot(['locked_joints=[telescope_roll]', 'locked_positions=[0.3]',
                            'simulator.q0=[0.0, -0.9, 1.2, 0.0, -0.3, 0.0]'], config='redundant.yaml')
    static = {t.child: t for t in robot_tf.static_transforms}
    assert static['rotator_link'].parent == 'telescope'
    assert 'telescope_roll' not in [j.name for j in robot_tf.moving_joints]
    t = static['rotator_link']                                       # origin 1.2 m along x, axis x: a roll of 0.3
    c, s = math.cos(0.3), math.sin(0.3)
    assert np.allclose(t.R, [[1, 0, 0], [0, c, -s], [0, s, c]], atol=1e-14) and np.allclose(t.p, [1.2, 0, 0])


def test_a_urdf_with_its_own_world_link_gets_no_second_one():
    import sysconfig

    urdf = (Path(sysconfig.get_paths()['purelib']) / 'cmeel.prefix' / 'share' / 'example-robot-data' / 'robots'
            / 'ur_description' / 'urdf' / 'ur5_robot.urdf')
    if not urdf.is_file():
        pytest.skip('example-robot-data is not installed')
    robot_tf = check_robot([f'robot_file={urdf}', 'ee_frame=tool0', 'camera_rpy=[0, 0, -1.5707963]',
                            'simulator.q0=[0, -1.2, 1.6, -0.4, 1.5708, 0]'])
    assert robot_tf.root_link == WORLD
    assert [t.child for t in robot_tf.static_transforms].count(BASE) == 1     # the URDF's world_joint only


def test_an_outsiders_messages_neither_crash_nor_starve_the_derived_topics():
    """A far-future stamp, garbage bytes and a replayed step: later real messages are still derived, once each."""
    from vslam_control.recording.visualization import DerivedTopics, serialize, typestore
    from vslam_control.scenario.schema import load_scenario

    T = typestore().types
    derived = DerivedTopics.from_scenario(load_scenario('paper.yaml'))
    names = derived.robot_tf.joint_names

    def joint_state(ns):
        return serialize(T['sensor_msgs/msg/JointState'](
            header=T['std_msgs/msg/Header'](stamp=T['builtin_interfaces/msg/Time'](sec=ns // 10**9,
                                                                                  nanosec=ns % 10**9), frame_id=''),
            name=names, position=np.array([0.0, -0.9, 1.2, 0.0, -0.3, 0.0]), velocity=np.zeros(6),
            effort=np.zeros(6)), 'sensor_msgs/msg/JointState')

    assert len(derived.feed('/joint_states', joint_state(10**15))) == 1          # far future, on the grid
    for garbage in (b'', b'\x00\x01\x00\x00', b'\x00\x01\x00\x00' + bytes(range(40)), b'\x00' * 100):
        for topic in ('/joint_states', '/vslam/pose', '/vslam/map', '/ground_truth/landmarks'):
            assert derived.feed(topic, garbage) == []
    assert len(derived.feed('/joint_states', joint_state(10_000_000))) == 1
    assert derived.feed('/joint_states', joint_state(10_000_000)) == []          # the same step again
    assert derived.feed('/joint_states', joint_state(11_000_000)) == []          # off the TF grid
    assert len(derived.feed('/joint_states', joint_state(20_000_000))) == 1


def test_vslam_viz_publishes_the_derived_topics_of_a_launched_pipeline(ros_domain, tmp_path):
    """vslam_viz (started by the launch file) fed a pose as the simulator sends it: the robot description, the
    anchors and the true path arrive at a viewer that joins later (transient-local)."""
    import signal
    import time

    import rclpy
    from conftest import Proc, node_ready_line, ros_env
    from nav_msgs.msg import Path as PathMsg
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from std_msgs.msg import String
    from visualization_msgs.msg import MarkerArray

    from vslam_control.contract import messages as m
    from vslam_control.contract.topics import BY_NAME
    from vslam_control.ros.qos import qos_profile

    exe = Path(sys.executable).parent / 'vslam_viz'
    if not exe.exists():
        pytest.skip('vslam_viz is not installed in this environment (pip install -e .)')
    proc = Proc([str(exe), '--ros-args', '-p', 'scenario:=paper.yaml'], env=ros_env(ros_domain), cwd=tmp_path)
    ctx = Context()
    rclpy.init(context=ctx, domain_id=ros_domain)
    try:
        proc.wait_for_line(node_ready_line('vslam_viz'))
        node = Node('viewer', context=ctx)
        pub = node.create_publisher(m.msg_class('PoseStamped'), '/ground_truth/ee_pose',
                                    qos_profile(BY_NAME['/ground_truth/ee_pose'].qos))
        got = {'/robot_description': [], '/visualization/anchors': [], '/visualization/path/true': []}
        for name, cls in zip(got, (String, MarkerArray, PathMsg)):
            node.create_subscription(cls, name, got[name].append, qos_profile(BY_NAME[name].qos))
        ex = SingleThreadedExecutor(context=ctx)
        ex.add_node(node)
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and pub.get_subscription_count() < 1:
            ex.spin_once(timeout_sec=0.05)
        pub.publish(m.make_pose_stamped(0, BASE, np.eye(3), np.array([1.0, 2.0, 3.0])))
        while time.monotonic() < deadline and not all(got.values()):
            ex.spin_once(timeout_sec=0.05)
        assert got['/robot_description'][0].data == (ROOT / 'config' / 'robots' / 'long_arm.urdf').read_text()
        assert len([mk for mk in got['/visualization/anchors'][0].markers if mk.ns == 'anchors']) == 4
        (pose,) = got['/visualization/path/true'][-1].poses
        assert (pose.pose.position.x, pose.pose.position.y, pose.pose.position.z) == (1.0, 2.0, 3.0)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=30)
        assert proc.returncode == 0 and 'Traceback' not in err, err
        from vslam_control.ros.recorder import _message_class
        if _message_class('tf2_msgs/msg/TFMessage') is None:           # the PyPI wheels: said, not hidden
            assert 'not published (message package not installed): /tf_static, /tf' in err
    finally:
        proc.kill()
        rclpy.try_shutdown(context=ctx)
