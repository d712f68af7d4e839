"""Bag recording and replay: a synthetic run with known errors survives BagWriter → read_run_log → metrics."""

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml
from rosbags.typesys import Stores, get_typestore

from vslam_control.contract import topics as tp
from vslam_control.contract.messages import POINT_DTYPE, POINT_FIELDS, quaternion_to_rotation
from vslam_control.errors import ConfigError
from vslam_control.recording.bag_replay import read_run_log
from vslam_control.recording.bag_writer import BagWriter
from vslam_control.recording.metrics import compute_metrics, error_series

TS = get_typestore(Stores.ROS2_JAZZY)
T = TS.types

N = 2000
DT_NS = 1_000_000
T0_NS = 1_000_000_000            # start at 1 s so sec and nanosec both matter
STAMPS = T0_NS + DT_NS * np.arange(N, dtype=np.int64)
TIMES = STAMPS / 1e9
JOINTS = [f'joint{j}' for j in range(1, 7)]
TAU_MAX = np.array([10.0, 20.0, 30.0, 5.0, 5.0, 5.0])
P_OFFSET = np.array([0.001, 0.0, 0.0])      # true = desired + 1 mm
ROT_TRACK = 0.002                           # rad about z between desired and true
P_EST = np.array([0.0, 0.002, 0.0])         # estimate = true + 2 mm
ROT_EST = 0.01                              # rad about x between true and estimate
WINDOW = (1.5, 2.5)
OBS_JUMP_K, CTL_JUMP_K, HOLD_K = 700, 1200, 300
SAT = slice(500, 510)                       # joint 1 at its limit on these 10 samples
MAP_IDS = np.array([7, 3, 5, 1])
MAP_PTS = np.array([[1.0, 2.0, 3.0], [0.5, -0.5, 0.25], [0.0, 1e-3, 2.0], [-1.0, 0.0, 0.5]])


def quat_z(a):
    return np.stack([np.zeros_like(a), np.zeros_like(a), np.sin(a / 2), np.cos(a / 2)], axis=-1)


def quat_mul(q, r):
    """Hamilton product of (x, y, z, w) quaternions."""
    x1, y1, z1, w1 = np.moveaxis(q, -1, 0)
    x2, y2, z2, w2 = np.moveaxis(r, -1, 0)
    return np.stack([w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2, w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
                     w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2, w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2], axis=-1)


def trajectory():
    theta = 0.3 * TIMES
    p_des = np.column_stack([0.4 + 0.1 * np.sin(TIMES), 0.1 * np.cos(TIMES), np.full(N, 0.5)])
    q_des = quat_z(theta)
    q_true = quat_z(theta + ROT_TRACK)
    q_hat = quat_mul(q_true, np.array([math.sin(ROT_EST / 2), 0.0, 0.0, math.cos(ROT_EST / 2)]))
    tau = 0.5 * np.sin(0.01 * np.arange(N)[:, None] + np.arange(6)[None, :])
    tau[SAT, 0] = TAU_MAX[0]
    return {'p_des': p_des, 'q_des': q_des, 'p_true': p_des + P_OFFSET, 'q_true': q_true,
            'p_hat': p_des + P_OFFSET + P_EST, 'q_hat': q_hat, 'tau': tau}


def header(ns):
    sec, nsec = divmod(int(ns), 1_000_000_000)
    return T['std_msgs/msg/Header'](stamp=T['builtin_interfaces/msg/Time'](sec=sec, nanosec=nsec), frame_id='base')


def pose_cdr(ns, p, q):
    msg = T['geometry_msgs/msg/PoseStamped'](
        header=header(ns),
        pose=T['geometry_msgs/msg/Pose'](position=T['geometry_msgs/msg/Point'](x=p[0], y=p[1], z=p[2]),
                                         orientation=T['geometry_msgs/msg/Quaternion'](x=q[0], y=q[1], z=q[2], w=q[3])))
    return TS.serialize_cdr(msg, 'geometry_msgs/msg/PoseStamped')


def effort_cdr(ns, tau, names=JOINTS):
    msg = T['sensor_msgs/msg/JointState'](header=header(ns), name=list(names), position=np.zeros(0),
                                          velocity=np.zeros(0), effort=np.asarray(tau, dtype=float))
    return TS.serialize_cdr(msg, 'sensor_msgs/msg/JointState')


def status_cdr(ns, name, values):
    kv = [T['diagnostic_msgs/msg/KeyValue'](key=k, value=v) for k, v in values.items()]
    st = T['diagnostic_msgs/msg/DiagnosticStatus'](level=0, name=name, message='', hardware_id='', values=kv)
    msg = T['diagnostic_msgs/msg/DiagnosticArray'](header=header(ns), status=[st])
    return TS.serialize_cdr(msg, 'diagnostic_msgs/msg/DiagnosticArray')


def map_cdr(ns, ids, pts):
    arr = np.zeros(len(ids), dtype=POINT_DTYPE)
    arr['x'], arr['y'], arr['z'], arr['id'] = pts[:, 0], pts[:, 1], pts[:, 2], ids
    fields = [T['sensor_msgs/msg/PointField'](name=n, offset=o, datatype=d, count=1) for n, o, d in POINT_FIELDS]
    msg = T['sensor_msgs/msg/PointCloud2'](header=header(ns), height=1, width=len(ids), fields=fields,
                                           is_bigendian=False, point_step=POINT_DTYPE.itemsize,
                                           row_step=POINT_DTYPE.itemsize * len(ids),
                                           data=np.frombuffer(arr.tobytes(), dtype=np.uint8), is_dense=True)
    return TS.serialize_cdr(msg, 'sensor_msgs/msg/PointCloud2')


def observer_potential(k):
    return 1.0 / (1.0 + k)


def controller_potential(k):
    return 2.0 / (1.0 + k) if k >= HOLD_K else math.nan


def controller_values(k):
    holding = k < HOLD_K
    return {'potential': repr(controller_potential(k)), 'mode': '1' if k < CTL_JUMP_K else '2',
            'jumped': 'true' if k == CTL_JUMP_K else 'false', 'jumps': str(int(k >= CTL_JUMP_K)),
            'holding': 'true' if holding else 'false',
            'hold_release_time_s': 'nan' if holding else repr(float(TIMES[HOLD_K])), 'saturated': 'false',
            'window_start_s': repr(WINDOW[0]), 'window_end_s': repr(WINDOW[1]),
            'effort_limits': ','.join(repr(float(v)) for v in TAU_MAX), 'joint_names': ','.join(JOINTS)}


CTL_KS = sorted(set(range(0, N, 10)) | {HOLD_K + 5, CTL_JUMP_K})    # camera frames + "on every change"


def write_bag(path, skip=(), drop_pose_k=(), scenario='synthetic_square'):
    """The synthetic run as a bag; ``skip`` leaves topics out, ``drop_pose_k`` drops /vslam/pose steps."""
    tr = trajectory()
    topics = [t for t in tp.TOPICS if t.name not in skip]
    with BagWriter(path, topics, custom_data={'scenario': scenario}) as bw:
        names = set(bw.topics)

        def put(topic, ns, raw):
            if topic in names:
                bw.write(topic, int(ns), raw)

        for k, ns in enumerate(STAMPS):
            put('/ground_truth/ee_pose', ns, pose_cdr(ns, tr['p_true'][k], tr['q_true'][k]))
            if k not in drop_pose_k:
                put('/vslam/pose', ns, pose_cdr(ns, tr['p_hat'][k], tr['q_hat'][k]))
            put('/controller/desired_pose', ns, pose_cdr(ns, tr['p_des'][k], tr['q_des'][k]))
            put('/effort_command', ns, effort_cdr(ns, tr['tau'][k]))
            if k % 10 == 0:
                put('/vslam/status', ns, status_cdr(ns, tp.OBSERVER_STATUS, {
                    'potential': repr(observer_potential(k)), 'jumped': 'true' if k == OBS_JUMP_K else 'false',
                    'jumps': str(int(k >= OBS_JUMP_K)), 'visible_map': '4', 'mode': '1', 'staleness_s': '0.0'}))
            if k in CTL_KS:
                put('/controller/status', ns, status_cdr(ns, tp.CONTROLLER_STATUS, controller_values(k)))
            if k == N // 2 or k == N - 1:
                put('/vslam/map', ns, map_cdr(ns, MAP_IDS, MAP_PTS + (0.0 if k == N - 1 else 1.0)))
    return path


@pytest.fixture(scope='module')
def bag(tmp_path_factory):
    return write_bag(tmp_path_factory.mktemp('bags') / 'run1')


@pytest.fixture(scope='module')
def replayed(bag):
    return read_run_log(bag)


def rotations(q):
    return np.array([quaternion_to_rotation(*row) for row in q])


def test_run_log_equals_inputs(replayed):
    log, info = replayed
    tr = trajectory()
    assert log.n_samples == N
    np.testing.assert_array_equal(log.t, TIMES)
    for name in ('p_true', 'p_des', 'p_hat', 'tau'):
        np.testing.assert_array_equal(getattr(log, name), tr[name])
    for name, q in (('R_true', 'q_true'), ('R_des', 'q_des'), ('R_hat', 'q_hat')):
        np.testing.assert_allclose(getattr(log, name), rotations(tr[q]), rtol=0, atol=1e-12)
    assert log.joint_names == JOINTS
    np.testing.assert_array_equal(log.tau_max, TAU_MAX)
    assert log.window == WINDOW
    np.testing.assert_array_equal(log.observer_jump_times, [TIMES[OBS_JUMP_K]])
    np.testing.assert_array_equal(log.controller_jump_times, [TIMES[CTL_JUMP_K]])
    assert log.hold_release_time == TIMES[HOLD_K]
    assert log.scenario == 'synthetic_square' and info['scenario'] == 'synthetic_square'
    ks = np.arange(N)
    expect_obs = np.where(ks % 10 == 0, 1.0 / (1.0 + ks), np.nan)
    np.testing.assert_array_equal(log.observer_potential, expect_obs)
    last_ctl = np.array(CTL_KS)[np.searchsorted(CTL_KS, ks, side='right') - 1]
    np.testing.assert_array_equal(log.controller_potential, [controller_potential(k) for k in last_ctl])
    np.testing.assert_array_equal(log.map_estimate, MAP_PTS[np.argsort(MAP_IDS)])    # last map, sorted by id
    assert log.landmarks is None
    assert info['message_counts']['/ground_truth/ee_pose'] == N
    assert info['message_counts']['/vslam/status'] == N // 10
    assert info['held_samples'] == {'/controller/desired_pose': 0, '/vslam/pose': 0, '/effort_command': 0}
    assert info['dropped_leading_samples'] == 0 and info['warnings'] == []
    assert info['storage'] == 'mcap' and info['version'] == 9


def test_metrics_are_analytic(replayed):
    m = compute_metrics(replayed[0])
    tr, est = m['tracking'], m['estimation']
    assert m['samples'] == N and m['wall_time_s'] is None and m['real_time_factor'] is None
    assert m['duration_s'] == pytest.approx(N * 1e-3, rel=1e-12)
    assert tr['samples_in_window'] == 1001
    for key in ('rms_position_error_m', 'max_position_error_m', 'final_position_error_m'):
        assert tr[key] == pytest.approx(1e-3, rel=1e-9)
    for key in ('rms_orientation_error_deg', 'max_orientation_error_deg', 'final_orientation_error_deg'):
        assert tr[key] == pytest.approx(math.degrees(ROT_TRACK), rel=1e-6)
    assert est['window_start_time_s'] == pytest.approx(1.5, abs=1e-12)
    fro = 2.0 * math.sqrt(1.0 - math.cos(ROT_EST))                 # ‖I − R_x(a)‖_F
    for key in ('position_error_at_window_start_m', 'final_position_error_m'):
        assert est[key] == pytest.approx(2e-3, rel=1e-9)
    for key in ('rotation_error_at_window_start_fro', 'final_rotation_error_fro'):
        assert est[key] == pytest.approx(fro, rel=1e-8)
    assert m['jumps'] == {'observer': 1, 'controller': 1}
    assert m['torque']['max_abs_nm'] == TAU_MAX[0]
    assert m['torque']['saturated_fraction'] == pytest.approx(10 / N)
    assert m['startup_hold']['release_time_s'] == TIMES[HOLD_K]


def test_metadata_is_jazzy_mcap_with_qos(bag):
    meta = yaml.safe_load((bag / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
    assert meta['version'] == 9 and meta['storage_identifier'] == 'mcap'
    assert meta['custom_data'] == {'scenario': 'synthetic_square'}
    by_topic = {e['topic_metadata']['name']: e for e in meta['topics_with_message_count']}
    assert set(by_topic) == {t.name for t in tp.TOPICS}
    for topic in tp.TOPICS:
        qos = by_topic[topic.name]['topic_metadata']['offered_qos_profiles']
        assert qos and qos[0]['reliability'] == topic.qos.reliability
        assert qos[0]['durability'] == topic.qos.durability and qos[0]['depth'] == topic.qos.depth
        assert qos[0]['history'] == 'keep_last'
        assert by_topic[topic.name]['topic_metadata']['type_description_hash'].startswith('RIHS01_')


@pytest.mark.filterwarnings('ignore::DeprecationWarning')     # mcap_ros2.reader warns about its own module
def test_readable_by_mcap_ros2(bag):
    from mcap_ros2.reader import read_ros2_messages

    (mcap_file,) = bag.glob('*.mcap')
    msgs = list(read_ros2_messages(str(mcap_file), topics=['/vslam/pose', '/effort_command']))
    assert len(msgs) == 2 * N
    first = next(m.ros_msg for m in msgs if m.channel.topic == '/effort_command')
    assert list(first.name) == JOINTS


def test_sqlite3_bag_gives_the_same_log(bag, replayed, tmp_path):
    """Any rosbag2 bag works: the same messages copied into sqlite3 storage (what a Humble-era recorder writes)."""
    from rosbags.highlevel import AnyReader
    from rosbags.rosbag2 import StoragePlugin, Writer

    dst = tmp_path / 'as_sqlite3'
    with AnyReader([bag]) as reader, Writer(dst, version=8, storage_plugin=StoragePlugin.SQLITE3) as writer:
        conns = {c.id: writer.add_connection(c.topic, c.msgtype, typestore=TS) for c in reader.connections}
        for conn, ts, raw in reader.messages():
            writer.write(conns[conn.id], ts, raw)
    log, info = read_run_log(dst)
    assert info['storage'] == 'sqlite3' and log.scenario == 'as_sqlite3'        # no custom_data: directory name
    for name in ('t', 'p_true', 'R_hat', 'tau', 'observer_potential', 'controller_potential', 'map_estimate'):
        np.testing.assert_array_equal(getattr(log, name), getattr(replayed[0], name))


def test_realtime_gaps_use_zero_order_hold(tmp_path):
    dropped = {0, 1, 2, 50, 51}
    log, info = read_run_log(write_bag(tmp_path / 'rt', drop_pose_k=dropped))
    tr = trajectory()
    assert info['dropped_leading_samples'] == 3 and log.n_samples == N - 3
    np.testing.assert_array_equal(log.t, TIMES[3:])
    held = np.arange(3, N)
    held[np.isin(held, [50, 51])] = 49
    np.testing.assert_array_equal(log.p_hat, tr['p_hat'][held])
    assert info['held_samples']['/vslam/pose'] == 2


def test_missing_topic_is_named(tmp_path):
    with pytest.raises(ConfigError, match=r'lacks topics: /vslam/pose \(has: '):
        read_run_log(write_bag(tmp_path / 'nopose', skip=('/vslam/pose',)))


def test_not_a_bag(tmp_path):
    (tmp_path / 'junk').mkdir()
    (tmp_path / 'junk' / 'notes.txt').write_text('hello')
    with pytest.raises(ConfigError, match='not a rosbag2 directory'):
        read_run_log(tmp_path / 'junk')
    with pytest.raises(ConfigError, match='does not exist'):
        read_run_log(tmp_path / 'nothing')
    (tmp_path / 'broken').mkdir()
    (tmp_path / 'broken' / 'metadata.yaml').write_text('rosbag2_bagfile_information: {version: 9}\n')
    with pytest.raises(ConfigError, match='cannot open'):
        read_run_log(tmp_path / 'broken')


def test_writer_refuses_existing_directory(tmp_path):
    (tmp_path / 'exists').mkdir()
    with pytest.raises(ConfigError, match='exists already'):
        BagWriter(tmp_path / 'exists', tp.TOPICS)
    bw = BagWriter(tmp_path / 'new', tp.TOPICS[:1])
    with pytest.raises(ValueError, match='not registered'):
        bw.write('/nope', 0, b'')
    bw.close()
    bw.close()                                                   # idempotent
    assert (tmp_path / 'new' / 'metadata.yaml').is_file()


def run_replay(*args):
    return subprocess.run([sys.executable, '-m', 'vslam_control.cli.replay', *map(str, args)],
                          capture_output=True, text=True, cwd=Path(__file__).resolve().parents[1], timeout=120)


def test_replay_cli(bag, tmp_path):
    out = tmp_path / 'out'
    proc = run_replay(bag, '--out', out, '--csv', '--no-figures')
    assert proc.returncode == 0, proc.stderr
    metrics = json.loads((out / 'metrics.json').read_text())
    assert metrics['scenario'] == 'synthetic_square'
    assert metrics['tracking']['rms_position_error_m'] == pytest.approx(1e-3, rel=1e-9)
    assert 'tracking.rms_position_error_m' in proc.stdout
    lines = (out / 'timeseries.csv').read_text().splitlines()
    assert len(lines) == N + 1
    head = lines[0].split(',')
    assert head[:4] == ['t', 'p_true_x', 'p_true_y', 'p_true_z'] and head[-1] == 'tau_joint6'
    data = np.loadtxt(out / 'timeseries.csv', delimiter=',', skiprows=1)
    np.testing.assert_array_equal(data[:, 0], TIMES)
    err = error_series(read_run_log(bag)[0])
    np.testing.assert_array_equal(data[:, head.index('position_estimation_m')], err['position_estimation_m'])


def test_replay_cli_missing_bag(tmp_path):
    proc = run_replay(tmp_path / 'missing', '--out', tmp_path / 'out')
    assert proc.returncode == 2
    assert len(proc.stderr.strip().splitlines()) == 1 and 'Traceback' not in proc.stderr
    assert proc.stderr.startswith('vslam_replay: error: bag: ')
    assert not (tmp_path / 'out').exists()


# --------------------------------------------------------------------------- damaged bags (recorder killed)
def _damaged_copy(bag, tmp_path, how):
    import shutil
    dst = tmp_path / how
    shutil.copytree(bag, dst)
    if how == 'no_metadata':
        (dst / 'metadata.yaml').unlink()
    else:
        f = next(dst.glob('*.mcap'))
        data = f.read_bytes()
        f.write_bytes(data[: len(data) // 2])
    return dst


def test_bag_without_metadata_is_still_read_and_repair_writes_it(bag, tmp_path):
    from vslam_control.recording.bag_repair import repair_bag
    full, _ = read_run_log(bag)
    damaged = _damaged_copy(bag, tmp_path, 'no_metadata')
    log, info = read_run_log(damaged)
    assert np.array_equal(log.t, full.t) and info['recovered']['messages'] > 0
    assert any('damaged' in w for w in info['warnings'])
    result = repair_bag(damaged)
    assert result['repaired'] and (damaged / 'metadata.yaml').is_file()
    assert (damaged / result['kept_original_as']).is_file()            # nothing is lost
    log2, info2 = read_run_log(damaged)
    assert np.array_equal(log2.t, full.t) and info2['recovered'] is None
    assert repair_bag(damaged)['repaired'] is False                     # idempotent


def test_a_bag_with_nothing_readable_is_a_one_line_error(bag, tmp_path):
    damaged = _damaged_copy(bag, tmp_path, 'truncated')       # a single 1 MiB chunk, cut: nothing survives
    with pytest.raises(ConfigError, match='nothing readable'):
        read_run_log(damaged)


def test_replay_repair_cli(bag, tmp_path):
    damaged = _damaged_copy(bag, tmp_path, 'no_metadata')
    proc = subprocess.run([sys.executable, '-m', 'vslam_control.cli.replay', str(damaged), '--repair'],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0 and 'repaired' in proc.stdout, proc.stderr
    garbage = tmp_path / 'garbage'
    garbage.mkdir()
    (garbage / 'x.mcap').write_bytes(b'not an mcap file at all')
    proc = subprocess.run([sys.executable, '-m', 'vslam_control.cli.replay', str(garbage), '--out',
                           str(tmp_path / 'o')], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and len(proc.stderr.strip().splitlines()) == 1 and 'Traceback' not in proc.stderr
