"""The camera path through ROS 2: lockstep equals the offline camera loop, the images in the bag are the offline
renders, the detector fed the bag's images republishes the recorded landmarks, images are decimated on request,
and 1,000 corrupted images and camera_infos never crash the detector or yield a non-finite landmark."""

import json
import os
import signal
import subprocess
import sys
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
import yaml

from vslam_control.recording.bag_replay import read_run_log
from vslam_control.scenario.components import build_camera_sensor
from vslam_control.scenario.schema import load_scenario
from vslam_control.world.offline_loop import run_closed_loop

# Runs while no other test of any suite on this machine runs (conftest.py): these runs judge a recorder that
# must keep up with a lockstep loop, kill times taken from it, or wall-clock behaviour.
pytestmark = pytest.mark.alone

ROOT = Path(__file__).resolve().parents[1]
RUN = [sys.executable, '-m', 'vslam_control.cli.run']
CAMERA = str(ROOT / 'config' / 'camera.yaml')
DURATION = 1.2          # 60 camera frames at 50 Hz


def vslam_run(*args, timeout=400):
    return subprocess.run([*RUN, '--config', CAMERA, *args], capture_output=True, text=True, timeout=timeout,
                          cwd=ROOT)


def bag_messages(bag: Path, topics: tuple[str, ...]) -> list[tuple[str, bytes, object]]:
    """(topic, raw CDR, decoded) of ``topics`` in bag order."""
    from rosbags.highlevel import AnyReader

    out = []
    with AnyReader([bag]) as reader:
        conns = [c for c in reader.connections if c.topic in topics]
        for c, _, raw in reader.messages(connections=conns):
            out.append((c.topic, bytes(raw), reader.deserialize(raw, c.msgtype)))
    return out


def cloud(msg):
    from vslam_control.contract.messages import point_cloud_to_arrays

    return point_cloud_to_arrays(msg)


@pytest.fixture(scope='module')
def camera_bag(tmp_path_factory):
    bag = tmp_path_factory.mktemp('bags') / 'camera'
    proc = vslam_run('--composed', '--duration', str(DURATION), '--bag', str(bag))
    assert proc.returncode == 0, proc.stderr
    return bag, proc


@pytest.fixture(scope='module')
def offline():
    scn = load_scenario(CAMERA, [f'simulator.duration_s={DURATION}'])
    return scn, run_closed_loop(scn)


def test_lockstep_camera_run_reproduces_the_offline_camera_loop(camera_bag, offline):
    bag, proc = camera_bag
    _, result = offline
    log, info = read_run_log(bag)
    off = result.log
    assert len(log.t) == len(off.t) == 1200
    for f in ('p_true', 'R_true', 'p_hat', 'R_hat', 'p_des', 'R_des', 'tau'):
        diff = float(np.max(np.abs(getattr(log, f) - getattr(off, f))))
        assert diff <= 1e-9, f'{f} differs by {diff}'
    assert np.array_equal(log.observer_jump_times, off.observer_jump_times)
    # The replay's metrics are the offline loop's metrics.
    from vslam_control.recording.metrics import compute_metrics

    mine, theirs = compute_metrics(log), compute_metrics(off)
    for group in ('tracking', 'estimation'):
        for key, value in theirs[group].items():
            if isinstance(value, float):
                assert abs(mine[group][key] - value) <= 1e-9, (group, key)
    counts = info['message_counts']
    assert counts['/camera/image_raw'] == counts['/camera/camera_info'] == counts['/landmarks'] == 60
    # The observer converged from the paper's 120 deg start through the images.
    assert np.linalg.norm(log.p_hat[-1] - log.p_true[-1]) < 0.1 < np.linalg.norm(log.p_hat[0] - log.p_true[0])
    report = json.loads((bag / 'vslam_run_report.json').read_text())
    assert report['lost'] == {} and 'bag complete' in proc.stderr
    # zstd chunks: smaller than the raw images alone (60 x 1280 x 960 bytes)
    assert 0 < report['bag_bytes'] < 60 * 1280 * 960
    assert yaml.safe_load((bag / 'params.yaml').read_text())['marker_detector_node']['ros__parameters'][
        'landmark_ids'] == list(range(20))


def test_the_camera_path_reports_its_health_on_diagnostics(camera_bag):
    """The camera path's nodes (camera_node, marker_detector_node instead of landmark_node) send their heartbeats
    (vslam_control/recording/health.py) at 0 s and 1 s of the 1.2 s run; the detector finds markers in every frame (OK)."""
    from vslam_control.recording.health import ERROR, OK
    from vslam_control.rehearsal.evidence import read_diagnostics

    bag, _ = camera_bag
    beats = read_diagnostics(bag)['heartbeats']
    got = {}
    for b in beats:
        got.setdefault(b.node, []).append(round(b.t_s, 6))
    assert sorted(got) == ['camera_node', 'controller_node', 'marker_detector_node', 'observer_node',
                           'simulator_node'], sorted(got)
    for node in ('camera_node', 'marker_detector_node', 'observer_node'):
        assert got[node] == [0.0, 1.0], (node, got[node])
    assert all(b.level == OK for b in beats if b.node in ('camera_node', 'marker_detector_node')), beats
    assert all(b.level < ERROR for b in beats)
    det = [b for b in beats if b.node == 'marker_detector_node']
    assert det[-1].values['frames_without_markers'] == '0' and int(det[-1].values['markers']) > 0, det[-1]


def test_images_in_the_bag_are_the_offline_renders_and_markers_are_detected(camera_bag, offline):
    from vslam_control.contract.messages import image_to_array

    bag, _ = camera_bag
    scn, result = offline
    sensor = build_camera_sensor(scn)
    images = [msg for _, _, msg in bag_messages(bag, ('/camera/image_raw',))]
    assert len(images) == 60
    for j, msg in enumerate(images[:: 10]):
        k = 10 * j * scn.camera_every
        assert msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec == k * 1_000_000
        sensor.observe(k, result.log.R_true[k], result.log.p_true[k])
        np.testing.assert_array_equal(image_to_array(msg), sensor.camera.image(k))   # bit for bit
    n_points = [len(cloud(msg)[0]) for _, _, msg in bag_messages(bag, ('/landmarks',))]
    assert min(n_points) >= 12, n_points                 # most of the 24 markers are seen in every frame


@contextmanager
def detector_alone(params: Path, *extra):
    """marker_detector_node in its own process on a free domain, and a probe node that feeds it."""
    import rclpy
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node

    from vslam_control.cli.dds import DomainLock
    from vslam_control.contract import messages as m
    from vslam_control.ros.qos import topic_qos

    lock = DomainLock()
    ctx = Context()
    rclpy.init(context=ctx, domain_id=lock.domain)
    node = Node('probe', context=ctx)
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    got: dict[str, list] = {'/landmarks': [], '/detector/status': [], '/camera/detections': []}
    for topic, cls in (('/landmarks', 'PointCloud2'), ('/detector/status', 'DiagnosticArray'),
                       ('/camera/detections', 'Image')):
        node.create_subscription(m.msg_class(cls), topic, got[topic].append, topic_qos(topic))
    pubs = {t: node.create_publisher(m.msg_class(c), t, topic_qos(t))
            for t, c in (('/camera/image_raw', 'Image'), ('/camera/camera_info', 'CameraInfo'))}
    env = dict(os.environ, ROS_DOMAIN_ID=str(lock.domain), ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST')
    proc = subprocess.Popen([sys.executable, '-m', 'vslam_control.ros.marker_detector_node', '--ros-args',
                             '--params-file', str(params), '-p', 'use_sim_time:=false', *extra], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)

    def spin_until(pred, timeout=120.0, what='the detector', detail=lambda: ''):
        t0 = time.monotonic()
        while not pred():
            assert proc.poll() is None, proc.communicate()[1]
            last = status(got['/detector/status'][-1]) if got['/detector/status'] else None
            assert time.monotonic() - t0 < timeout, f'timed out waiting for {what}; last status {last} {detail()}'
            ex.spin_once(timeout_sec=0.05)

    def matched():
        return all(p.get_subscription_count() >= 1 for p in pubs.values()) and \
            node.count_publishers('/landmarks') >= 1

    try:
        spin_until(matched, what='the detector to match')
        yield pubs, got, spin_until, proc
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            _, err = proc.communicate(timeout=30)
            assert proc.returncode == 0, err
        ex.shutdown()
        node.destroy_node()
        rclpy.shutdown(context=ctx)
        lock.release()


def status(msg) -> dict:
    from vslam_control.contract.messages import status_values
    from vslam_control.contract.topics import DETECTOR_STATUS

    return status_values(msg, DETECTOR_STATUS)


def test_detector_fed_the_bags_images_publishes_the_recorded_landmarks(camera_bag, tmp_path):
    """As a real camera driver would: images and camera_info from a bag, not from camera_node."""
    from rclpy.serialization import deserialize_message
    from sensor_msgs.msg import CameraInfo, Image

    bag, _ = camera_bag
    params = tmp_path / 'params.yaml'
    params.write_text((bag / 'params.yaml').read_text())
    frames = bag_messages(bag, ('/camera/image_raw', '/camera/camera_info'))
    recorded = [msg for _, _, msg in bag_messages(bag, ('/landmarks',))]
    info = next(raw for topic, raw, _ in frames if topic == '/camera/camera_info')
    with detector_alone(params) as (pubs, got, spin_until, _):
        # A volatile camera_info can be lost while the detector's reader is still matching our writer (seen once: 20
        # images and no camera_info arrived). A driver republishes it with every frame; here the first one is sent
        # until the detector's status counts it, then the bag is streamed.
        def info_arrived() -> bool:
            if got['/detector/status'] and int(status(got['/detector/status'][-1]).get('camera_info_received', 0)) >= 1:
                return True
            pubs['/camera/camera_info'].publish(deserialize_message(info, CameraInfo))
            return False
        spin_until(info_arrived, what='the first camera_info to arrive')
        for i, (topic, raw, _) in enumerate(frames):
            pubs[topic].publish(deserialize_message(raw, Image if topic == '/camera/image_raw' else CameraInfo))
            if i % 20 == 19:     # a reliable publisher keeps 100 samples: let the detector catch up
                spin_until(lambda i=i: len(got['/landmarks']) >= (i + 1) // 2 - 2)
        spin_until(lambda: len(got['/landmarks']) >= len(recorded))
    assert len(got['/landmarks']) == len(recorded) == 60
    for live, again in zip(recorded, got['/landmarks']):
        assert (live.header.stamp.sec, live.header.stamp.nanosec) == (again.header.stamp.sec,
                                                                        again.header.stamp.nanosec)
        ids0, pts0 = cloud(live)
        ids1, pts1 = cloud(again)
        np.testing.assert_array_equal(ids0, ids1)
        np.testing.assert_array_equal(pts0, pts1)


def test_detector_alone_on_the_scenario_file_knows_the_map_marker_ids():
    """`marker_detector_node --ros-args --params-file config/camera.yaml`: the ids listed under landmark_node reach
    the detector (it borrows them), so a frame of the start pose yields map markers as well as anchors."""
    from vslam_control.contract import messages as m
    from vslam_control.scenario.components import build_robot

    scn = load_scenario(CAMERA)
    sensor = build_camera_sensor(scn)
    R, p = build_robot(scn).camera_pose(np.array(scn.value('simulator_node', 'q0')))
    sensor.observe(0, R, p)
    expected, _ = sensor.measure(R, p, 0.0)
    with detector_alone(Path(CAMERA), '-p', 'marker_detector_node:debug_image_every:=1') as (pubs, got, spin_until, _):
        pubs['/camera/camera_info'].publish(m.make_camera_info(0, 'camera', sensor.intrinsics))
        pubs['/camera/image_raw'].publish(m.make_image(0, 'camera', sensor.camera.image(0)))
        spin_until(lambda: got['/landmarks'] and got['/camera/detections'])
    ids, _ = cloud(got['/landmarks'][0])
    np.testing.assert_array_equal(ids, expected)
    assert np.sum(ids < 100) >= 10 and np.sum(ids >= 100) == 4
    # The debug image: the frame in colour, the kept markers drawn (green outlines: pixels no grey frame has).
    debug = got['/camera/detections'][0]
    assert (debug.encoding, debug.width, debug.height) == ('bgr8', sensor.intrinsics.width, sensor.intrinsics.height)
    pix = np.frombuffer(bytes(debug.data), dtype=np.uint8).reshape(debug.height, debug.width, 3).astype(int)
    assert np.sum((pix[..., 1] > 200) & (pix[..., 0] < 50) & (pix[..., 2] < 50)) > 100


def test_separate_processes_record_every_kth_image(tmp_path):
    bag = tmp_path / 'every4'
    proc = vslam_run('--duration', '0.6', '--image-every', '4', '--bag', str(bag), '--no-metrics')
    assert proc.returncode == 0, proc.stderr
    log, info = read_run_log(bag)
    off = run_closed_loop(load_scenario(CAMERA, ['simulator.duration_s=0.6'])).log
    assert float(np.max(np.abs(log.p_hat - off.p_hat))) <= 1e-9
    counts = info['message_counts']
    assert counts['/landmarks'] == 30 and counts['/camera/image_raw'] == 8      # frames 0, 4, ..., 28
    report = json.loads((bag / 'vslam_run_report.json').read_text())
    assert report['published']['/camera/image_raw'] == 30 and report['lost'] == {}
    assert len(report['reporting_nodes']) == 5


# --------------------------------------------------------------------------- bad input and fuzz
N_FUZZ = 1000


def _fuzz_message(m, rng, i, cam, good, last_image_ns):
    """One corrupted (or, sometimes, valid) image or camera_info; returns (topic, msg, what it is)."""
    ns = (i + 1) * 20_000_000
    if rng.random() < 0.3:
        info = m.make_camera_info(ns, 'camera', cam)
        r = rng.random()
        if r < 0.25:
            info.k[0] = float(rng.choice([0.0, np.nan, np.inf, -300.0]))
            kind = 'bad_camera_info'
        elif r < 0.45:
            info.k[4] = 310.0                                   # a different calibration mid-run
            kind = 'camera_info_changed'
        elif r < 0.6:
            info.distortion_model = 'equidistant'
            kind = 'bad_camera_info'
        elif r < 0.7:
            info.header.frame_id = 'map'
            kind = 'wrong_frame'
        else:
            kind = 'valid_info'
        return '/camera/camera_info', info, kind
    r = rng.random()
    img = good
    if r < 0.12:
        msg = m.make_image(ns, 'camera', img)
        msg.encoding = str(rng.choice(['mono16', '32FC1', 'yuv422', '', 'bayer_rggb8']))
        kind = 'bad_encoding'
    elif r < 0.24:
        msg = m.make_image(ns, 'camera', img)
        msg.data = bytes(msg.data)[: int(rng.integers(0, len(msg.data)))]
        kind = 'truncated'
    elif r < 0.34:
        msg = m.make_image(ns, 'camera', img)
        msg.step = int(rng.integers(0, 640))
        kind = 'bad_size'
    elif r < 0.46:
        h, w = int(rng.integers(8, 120)), int(rng.integers(8, 160))
        msg = m.make_image(ns, 'camera', rng.integers(0, 256, (h, w), dtype=np.uint8))
        kind = 'wrong_size'
    elif r < 0.58:
        msg = m.make_image(ns, 'camera', np.full_like(img, rng.choice([0, 255])))
        kind = 'blank_image'
    elif r < 0.7:
        msg = m.make_image(ns, 'camera', rng.integers(0, 256, img.shape, dtype=np.uint8))
        kind = 'noise'
    elif r < 0.78:
        msg = m.make_image(last_image_ns - 20_000_000 * int(rng.integers(0, 3)), 'camera', img)
        kind = 'old_stamp'                                   # a duplicate or older stamp
    elif r < 0.85:
        msg = m.make_image(ns, 'camera', img)
        msg.height, msg.width = 0, 0
        kind = 'bad_size'
    else:
        # A grazing, shifted or darkened view of the good frame: still an image, not always detectable.
        shift = np.roll(img, int(rng.integers(-200, 200)), axis=int(rng.integers(0, 2)))
        msg = m.make_image(ns, 'camera', (shift * rng.uniform(0.1, 1.0)).astype(np.uint8))
        kind = 'valid_image'
    return '/camera/image_raw', msg, kind


def test_detector_survives_1000_corrupted_images_and_camera_infos(tmp_path):
    from vslam_control.cli.node_options import write_params
    from vslam_control.contract import messages as m

    # VGA frames keep the 1,000 messages light (the detector's checks do not depend on the size)
    scn = load_scenario(CAMERA, ['camera.image_width=640', 'camera.image_height=480', 'camera.fx=300',
                                 'camera.fy=300', 'camera.cx=319.5', 'camera.cy=239.5'])
    (tmp_path / 'reports').mkdir()
    params = tmp_path / 'params.yaml'
    write_params(scn, 'lockstep', params, tmp_path / 'reports')
    sensor = build_camera_sensor(scn)
    from vslam_control.scenario.components import build_robot

    R, p = build_robot(scn).camera_pose(np.array(scn.value('simulator_node', 'q0')))
    sensor.observe(0, R, p)
    good = sensor.camera.image(0)
    cam = sensor.intrinsics
    rng = np.random.default_rng(7)
    kinds: dict[str, int] = {}
    with detector_alone(params) as (pubs, got, spin_until, proc):
        # Images before any camera_info: held, the oldest dropped beyond the hold.
        for i in range(12):
            pubs['/camera/image_raw'].publish(m.make_image((i + 1) * 1_000_000, 'camera', good))
        spin_until(lambda: got['/detector/status'] and
                   int(status(got['/detector/status'][-1])['images_received']) == 12, what='12 held images')
        pubs['/camera/camera_info'].publish(m.make_camera_info(13 * 1_000_000, 'camera', cam))
        spin_until(lambda: len(got['/landmarks']) >= 10, what='the held images')
        sent = {'images': 12, 'camera_info': 1}
        last_ns = 12 * 1_000_000
        for i in range(N_FUZZ):
            topic, msg, kind = _fuzz_message(m, rng, i, cam, good, last_ns)
            if topic == '/camera/image_raw' and kind != 'old_stamp':
                last_ns = msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec
            kinds[kind] = kinds.get(kind, 0) + 1
            pubs[topic].publish(msg)
            sent['images' if topic == '/camera/image_raw' else 'camera_info'] += 1
            if i % 25 == 24:       # the publisher keeps 100 samples: never get more than that ahead
                n, n_info = sent['images'], sent['camera_info']
                spin_until(lambda n=n, n_info=n_info: got['/detector/status'] and
                           int(status(got['/detector/status'][-1])['images_received']) >= n - 25 and
                           int(status(got['/detector/status'][-1])['camera_info_received']) >= n_info - 25,
                           detail=lambda i=i: f'in the loop at {i}: sent {sent}, {kinds}')
        # One last valid frame, so that the final status counts everything that was sent.
        pubs['/camera/image_raw'].publish(m.make_image((N_FUZZ + 5) * 20_000_000, 'camera', good))
        sent['images'] += 1
        spin_until(lambda: got['/detector/status'] and
                   int(status(got['/detector/status'][-1])['images_received']) == sent['images'] and
                   int(status(got['/detector/status'][-1])['camera_info_received']) == sent['camera_info'],
                   detail=lambda: f'at the end: sent {sent}, {kinds}')
        assert proc.poll() is None
    final = status(got['/detector/status'][-1])
    from vslam_control.contract.messages import parse_drops

    drops = parse_drops(final['drops'])
    # Every kind of bad input was sent, and every one was dropped and counted under its own reason.
    assert drops['/camera/image_raw:no_camera_info'] == 2
    for reason in ('bad_encoding', 'truncated', 'bad_size', 'wrong_size', 'blank_image'):
        assert drops.get(f'/camera/image_raw:{reason}', 0) >= kinds[reason], (reason, drops, kinds)
    # An older or repeated stamp: stale if the detector no longer remembers that step, else a duplicate (the same
    # image) or a conflicting message (another image for a step already taken: an intrusion).
    assert sum(drops.get(f'/camera/image_raw:{r}', 0) for r in ('stale', 'duplicate', 'conflicting_message')) \
        == kinds['old_stamp']
    assert drops['/camera/camera_info:bad_camera_info'] == kinds['bad_camera_info']
    assert drops['/camera/camera_info:camera_info_changed'] == kinds['camera_info_changed']
    assert drops['/camera/camera_info:wrong_frame'] == kinds['wrong_frame']
    # Never a non-finite landmark; the good frames still give their markers.
    n_points = []
    for msg in got['/landmarks']:
        ids, pts = cloud(msg)                                   # raises on non-finite points or duplicate ids
        n_points.append(len(ids))
    assert max(n_points) >= 12
    assert int(final['frames']) == sent['images'] - kinds['old_stamp'] - 2
