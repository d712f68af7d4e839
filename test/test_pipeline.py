"""The ROS 2 pipeline: lockstep equals the offline loop, realtime runs, recording, supervision, node CLI."""

import json
import os
import select
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from conftest import Proc, node_ready_line, ros_env

from vslam_control.contract.topics import OBSERVER_STATUS
from vslam_control.recording.bag_replay import read_run_log
from vslam_control.scenario.schema import load_scenario
from vslam_control.world.offline_loop import run_closed_loop

# Runs while no other test of any suite on this machine runs (conftest.py): these runs judge a recorder that
# must keep up with a lockstep loop, kill times taken from it, or wall-clock behaviour.
pytestmark = pytest.mark.alone

RUN = [sys.executable, '-m', 'vslam_control.cli.run']
ROOT = Path(__file__).resolve().parents[1]


def vslam_run(*args, timeout=240):
    return subprocess.run([*RUN, *args], capture_output=True, text=True, timeout=timeout, cwd=ROOT)


def assert_matches_offline(bag: Path, duration: float, tol: float = 1e-9, overrides: tuple[str, ...] = ()):
    log, info = read_run_log(bag)
    off = run_closed_loop(load_scenario('paper.yaml', [f'simulator.duration_s={duration}', *overrides])).log
    n = len(off.t)
    assert len(log.t) == n, info['message_counts']
    for f in ('t', 'p_true', 'R_true', 'p_hat', 'R_hat', 'p_des', 'R_des', 'tau'):
        diff = float(np.max(np.abs(getattr(log, f) - getattr(off, f))))
        assert diff <= tol, f'{f} differs by {diff}'
    assert np.array_equal(log.observer_jump_times, off.observer_jump_times)
    np.testing.assert_allclose(log.observer_potential, off.observer_potential, rtol=1e-6, atol=1e-12)
    return log, info


@pytest.fixture(scope='module')
def composed_bag(tmp_path_factory):
    bag = tmp_path_factory.mktemp('bags') / 'composed'
    proc = vslam_run('--composed', '--duration', '1.5', '--bag', str(bag))
    assert proc.returncode == 0, proc.stderr
    return bag, proc


def test_lockstep_composed_run_reproduces_the_offline_loop(composed_bag):
    bag, proc = composed_bag
    log, info = assert_matches_offline(bag, 1.5)
    counts = info['message_counts']
    for topic in ('/ground_truth/ee_pose', '/vslam/pose', '/effort_command', '/joint_states', '/ee_twist',
                  '/controller/desired_pose', '/clock'):
        assert counts[topic] == 1500, topic              # every message of every step is in the bag
    assert counts['/landmarks'] == counts['/vslam/status'] == 150
    assert 'tracking.rms_position_error_m' in proc.stdout   # the replay's metrics table is printed
    assert 'bag complete' in proc.stderr


def test_every_node_reports_its_health_on_diagnostics_and_a_plain_run_has_no_error(composed_bag):
    """Each node's heartbeat (vslam_control/recording/health.py) is in the bag: at 0 s and 1 s of the 1.5 s run (the simulator's
    first status is at its first camera step), OK but for the controller's start-up hold, never an ERROR."""
    from vslam_control.recording.health import OK, WARN
    from vslam_control.rehearsal.evidence import read_diagnostics

    bag, _ = composed_bag
    d = read_diagnostics(bag)
    got = sorted((b.node, round(b.t_s, 6), b.level) for b in d['heartbeats'])
    assert got == [('controller_node', 0.0, WARN), ('controller_node', 1.0, WARN), ('landmark_node', 0.0, OK),
                   ('landmark_node', 1.0, OK), ('observer_node', 0.0, OK), ('observer_node', 1.0, OK),
                   ('simulator_node', 0.01, OK), ('simulator_node', 1.0, OK)], got
    assert all(b.message.startswith('start-up hold') for b in d['heartbeats'] if b.node == 'controller_node')
    assert d['intrusion_reports'] == [] and d['controller_safe_mode'] == []
    assert_bag_complete(bag)                         # /diagnostics too: recorded = what the nodes published


def test_bag_is_rosbag2_v9_mcap_with_qos(composed_bag):
    bag, _ = composed_bag
    meta = yaml.safe_load((bag / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
    assert meta['version'] == 9 and meta['storage_identifier'] == 'mcap'
    topics = {t['topic_metadata']['name']: t['topic_metadata'] for t in meta['topics_with_message_count']}
    assert topics['/landmarks']['type'] == 'sensor_msgs/msg/PointCloud2'
    assert 'reliable' in str(topics['/effort_command']['offered_qos_profiles'])
    assert list(bag.glob('*.mcap'))


def test_replay_writes_metrics_and_figures(composed_bag, tmp_path):
    bag, _ = composed_bag
    out = tmp_path / 'replay'
    proc = subprocess.run([sys.executable, '-m', 'vslam_control.cli.replay', str(bag), '--out', str(out), '--csv'],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert (out / 'metrics.json').is_file() and (out / 'timeseries.csv').is_file()
    assert len(list(out.glob('fig*.png'))) == 5


def test_lockstep_with_the_twist_from_the_joint_states_reproduces_the_offline_loop(tmp_path):
    """``twist_source: joint_states``: the observer takes J(q)q̇ of /joint_states (a biased velocity sensor on
    /ee_twist is read by nobody), and the composed lockstep loop still equals the offline loop run so, to 1e-9."""
    overrides = ('twist_source=joint_states', 'simulator_node.twist_bias_linear=[0.02,0,0]')
    bag = tmp_path / 'joints'
    proc = vslam_run('--composed', '--duration', '1.0', '--bag', str(bag), '--no-metrics',
                     *[a for o in overrides for a in ('--set', o)])
    assert proc.returncode == 0, proc.stderr
    log, info = assert_matches_offline(bag, 1.0, overrides=overrides)
    with_bias_read = run_closed_loop(load_scenario('paper.yaml', ['simulator.duration_s=1.0', overrides[1]])).log
    assert np.max(np.abs(log.p_hat - with_bias_read.p_hat)) > 1e-4      # the twist did not come from /ee_twist


def test_lockstep_separate_processes_reproduce_the_offline_loop(tmp_path):
    bag = tmp_path / 'separate'
    proc = vslam_run('--duration', '2.0', '--bag', str(bag), '--no-metrics')
    assert proc.returncode == 0, proc.stderr
    assert_matches_offline(bag, 2.0)
    assert_bag_complete(bag)


def assert_bag_complete(bag: Path) -> dict:
    """Per topic, the bag holds exactly what its node reports it published; returns the run report."""
    report = json.loads((bag / 'vslam_run_report.json').read_text())
    assert len(report['reporting_nodes']) == 4
    _, info = read_run_log(bag)
    for topic, n in report['published'].items():
        assert info['message_counts'].get(topic, 0) == n, topic
    assert report['lost'] == {}
    return report


def messages_in_file(bag: Path) -> dict[str, int]:
    """Messages per topic as read back from the MCAP file (not the counts metadata.yaml claims)."""
    from rosbags.highlevel import AnyReader

    counts: dict[str, int] = {}
    with AnyReader([bag]) as reader:
        for conn, _, _ in reader.messages():
            counts[conn.topic] = counts.get(conn.topic, 0) + 1
    return counts


def test_composed_bag_is_complete_and_decodes_with_rosbags_and_mcap(composed_bag):
    from mcap_ros2.reader import read_ros2_messages
    from rosbags.highlevel import AnyReader

    bag, _ = composed_bag
    assert_bag_complete(bag)
    with AnyReader([bag]) as reader:
        n_rosbags = sum(1 for c, _, raw in reader.messages() if reader.deserialize(raw, c.msgtype) is not None)
    mcap_file = next(bag.glob('*.mcap'))
    n_mcap = sum(1 for msg in read_ros2_messages(str(mcap_file)) if msg.ros_msg is not None)
    total = sum(yaml.safe_load((bag / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
                ['message_count'] for _ in [0])
    assert n_rosbags == n_mcap == total > 10000


def test_replay_metrics_and_figures_equal_the_offline_tool(composed_bag, tmp_path):
    from matplotlib.image import imread

    from vslam_control.recording.metrics import compute_metrics
    from vslam_control.recording.plots import make_figures

    bag, _ = composed_bag
    log, _ = read_run_log(bag)
    off = run_closed_loop(load_scenario('paper.yaml', ['simulator.duration_s=1.5'])).log
    m_bag, m_off = compute_metrics(log), compute_metrics(off)

    def flat(d, prefix=''):
        for k, v in d.items():
            if isinstance(v, dict):
                yield from flat(v, prefix + k + '.')
            else:
                yield prefix + k, v
    a, b = dict(flat(m_bag)), dict(flat(m_off))
    assert a.keys() == b.keys()
    for k in a:
        if isinstance(a[k], float) and isinstance(b[k], float):
            assert abs(a[k] - b[k]) <= 1e-9, k
        else:
            assert a[k] == b[k], k
    fa = make_figures(log, tmp_path / 'bag')
    fb = make_figures(off, tmp_path / 'off')
    for x, y in zip(fa, fb):
        ia, ib = imread(x), imread(y)
        assert ia.shape == ib.shape
        assert np.mean(np.any(ia != ib, axis=-1)) < 1e-4, x.name


def test_realtime_mode_runs_and_reports_deadlines(tmp_path):
    """Properties of a realtime run that hold at any speed of the machine (no threshold on misses or samples)."""
    from rosbags.highlevel import AnyReader

    from vslam_control.contract.messages import status_values
    bag = tmp_path / 'rt'
    proc = vslam_run('--composed', '--mode', 'realtime', '--duration', '1.0', '--bag', str(bag), '--no-metrics')
    assert proc.returncode == 0, proc.stderr          # 0 also means the bag is complete (checked by vslam_run)
    statuses, js_steps, cmd_steps, controller = [], [], [], []
    with AnyReader([bag]) as reader:
        conns = [c for c in reader.connections if c.topic in ('/simulator/status', '/joint_states', '/effort_command',
                                                              '/controller/status')]
        for c, _, raw in reader.messages(connections=conns):
            msg = reader.deserialize(raw, c.msgtype)
            if c.topic == '/simulator/status':
                statuses.append(status_values(msg, 'vslam_simulator'))
            elif c.topic == '/controller/status':
                controller.append(status_values(msg, 'vslam_controller'))
            else:
                k = (msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec) // 10**6
                (js_steps if c.topic == '/joint_states' else cmd_steps).append(k)
    *running, last = statuses
    assert last['mode'] == 'realtime' and last['done'] == 'true' and running
    ticks, steps, misses = int(last['ticks']), int(last['step']), int(last['deadline_misses'])
    # One state per tick (the first at the start, none after the last, which ends the run), on the step grid.
    js = np.sort(np.array(js_steps))
    assert len(js) == ticks and js[0] == 0 and np.all(np.diff(js) >= 1) and js[-1] < steps
    # Every period of the wall clock is a step: its tick's own, or a missed one integrated at the next tick. At each
    # status along the way exactly: step = ticks so far + misses so far (ticks so far = states published after 0).
    for st in running:
        k = int(st['step'])
        assert k == int(np.count_nonzero((js > 0) & (js <= k))) + int(st['deadline_misses']), st
    # At the end the last tick may have been due for more periods than the run had left: the excess is bounded by
    # how late the run ended (wall_lag_s; negative when the last tick fired a fraction of a period early, seen
    # once in a suite run: -0.49 ms), plus that one period.
    assert steps == 1000 and ticks <= steps <= ticks + misses
    assert ticks + misses - steps <= max(float(last['wall_lag_s']) / 1e-3, 0.0) + 1.0
    # Commands are answers: each stamped with a state that was published; every state after the first is answered
    # (the first comes before any estimate, composed).
    assert set(js[1:]) <= set(cmd_steps) <= set(js) and len(cmd_steps) == len(set(cmd_steps))
    # composed, the command answering state k can be in before tick k (age 0); percentiles are ordered
    p50, p99, amax = float(last['command_age_p50_steps']), float(last['command_age_p99_steps']), \
        int(last['command_age_max_steps'])
    assert 0 <= p50 <= p99 <= amax
    assert float(last['tick_late_p50_s']) <= float(last['tick_late_p99_s'])
    report = json.loads((bag / 'vslam_run_report.json').read_text())
    assert report['lost'] == {} and report['published']['/joint_states'] == ticks
    (proc_cpu,) = report['cpu_per_process']            # composed: one process for the four nodes
    assert sorted(proc_cpu['nodes']) == ['controller_node', 'landmark_node', 'observer_node', 'simulator_node']
    assert 0 < proc_cpu['cpu_s'] and 0 < proc_cpu['cpu_fraction'] < 2.5     # 2 cores (and DDS threads)
    assert 0 < report['recorder_cpu']['cpu_s']
    log, info = read_run_log(bag)
    # the replay samples the states that were answered, whatever their number, at times from the controller's
    # origin (the first state it answered)
    origin = info['time_origin_ns'] // 1_000_000
    assert origin in set(js[1:]) and origin == int(controller[-1]['time_origin_ns']) // 1_000_000
    assert np.all(np.isfinite(log.tau)) and set(np.rint(log.t * 1000).astype(int) + origin) <= set(js)
    assert len(log.t) >= len(js) - 1


@pytest.mark.parametrize('composed', [False, True], ids=['separate', 'composed'])
def test_realtime_scheduling_is_applied_once_per_node_process(tmp_path, composed):
    """``realtime_priority``, ``realtime_lock_memory``, ``realtime_gc``: each node process of a realtime run says
    once what it got (here, as root: SCHED_FIFO 50 for every thread, locked memory, the collector idle-only), the
    recorder runs at FIFO just below, no message is lost, every process exits 0 (the teardown runs after leaving
    the realtime part), and the nodes report how late they act on their inputs."""
    from rosbags.highlevel import AnyReader

    from vslam_control.contract.messages import status_values
    from vslam_control.contract.topics import CONTROLLER_STATUS
    from vslam_control.ros import realtime_process as rp

    bag = tmp_path / 'rt_sched'
    # 2 s: the controller answers (and reports) only once the observer's first estimate is in, which took more
    # than 1 s of a 1 s run once on a loaded CI machine (no controller status in the bag)
    proc = vslam_run('--mode', 'realtime', '--duration', '2.0', '--bag', str(bag), '--no-metrics',
                     *(['--composed'] if composed else []),
                     '--set', 'realtime_priority=50', '--set', 'realtime_lock_memory=true', '--set', 'realtime_gc=idle')
    assert proc.returncode == 0, proc.stderr
    logs = {p.stem: p.read_text() for p in (bag / 'logs').glob('*.log')}
    processes = ('composed',) if composed else ('simulator_node', 'landmark_node', 'observer_node', 'controller_node')
    for name in processes:
        summary = [line for line in logs[name].splitlines() if 'realtime: ' in line and ', gc ' in line]
        assert len(summary) == 1, (name, summary)
        # a machine that refuses SCHED_FIFO or mlockall says so in one warning line and runs on without it
        refused = 'realtime: SCHED_FIFO priority 50 refused' in logs[name] or 'mlockall refused' in logs[name]
        assert ('SCHED_FIFO 50 (' in summary[0] and ', memory locked, gc idle' in summary[0]) or refused, summary[0]
        assert 'malloc' not in logs[name] and 'Abort' not in logs[name], logs[name][-2000:]
    report = json.loads((bag / 'vslam_run_report.json').read_text())
    assert report['lost'] == {}
    assert report['recorder_policy'] in (f'SCHED_FIFO {50 - rp.RECORDER_BELOW}', 'normal')
    late = {}
    with AnyReader([bag]) as reader:
        conns = [c for c in reader.connections if c.topic in ('/controller/status', '/vslam/status')]
        for c, _, raw in reader.messages(connections=conns):
            name = CONTROLLER_STATUS if c.topic == '/controller/status' else OBSERVER_STATUS
            vals = status_values(reader.deserialize(raw, c.msgtype), name)
            if vals is not None and 'input_late_p99_ms' in vals:
                late[c.topic] = vals
    for topic in ('/controller/status', '/vslam/status'):
        assert topic in late, (f'no {topic} with input lateness in the bag', {k: v[-1500:] for k, v in logs.items()})
        vals = late[topic]
        p50, p99, top = (float(vals[f'input_late_{q}_ms']) for q in ('p50', 'p99', 'max'))
        assert 0 <= p50 <= p99 <= top and vals['input_late_worst'].startswith('/'), vals


def test_bad_configuration_exits_2_before_anything_starts(tmp_path):
    bag = tmp_path / 'never'
    proc = vslam_run('--set', 'observer.k_o=-1', '--bag', str(bag))
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == [proc.stderr.strip()] and 'observer_node.k_o' in proc.stderr
    assert not bag.exists()


_HALF_STARTED = """
import os, signal, sys
import rclpy
from vslam_control.cli import run
from vslam_control.ros import lifecycle_manager

def refuse(self, name):
    raise RuntimeError('bring-up refused (test)')

lifecycle_manager.LifecycleManager.bring_up = refuse
before = signal.getsignal(signal.SIGINT)
try:
    run.main(sys.argv[1:])
except RuntimeError as exc:
    print('raised', exc)
children = [p for p in os.listdir('/proc') if p.isdigit() and open(f'/proc/{p}/stat').read().split(') ')[1].split()[1]
            == str(os.getpid()) and open(f'/proc/{p}/stat').read().split(') ')[1].split()[0] != 'Z']
print('children', len(children))
print('handler restored', signal.getsignal(signal.SIGINT) is before)
print('rclpy ok', rclpy.ok())
"""


def test_a_start_that_fails_half_way_leaves_nothing_running(tmp_path):
    """The node processes are started, then bringing them up fails: vslam_run stops the processes it started, shuts
    rclpy down and gives its signal handlers back (main() runs in-process in the tests and the harnesses)."""
    proc = subprocess.run([sys.executable, '-c', _HALF_STARTED, '--composed', '--duration', '0.3', '--bag',
                           str(tmp_path / 'bag'), '--no-metrics'], capture_output=True, text=True, timeout=120,
                          cwd=ROOT)
    out = proc.stdout.splitlines()
    assert 'raised bring-up refused (test)' in out, proc.stdout + proc.stderr
    assert 'children 0' in out and 'handler restored True' in out and 'rclpy ok False' in out, proc.stdout


def _children(pid: int) -> dict[int, str]:
    out = {}
    for d in Path('/proc').iterdir():
        if not d.name.isdigit():
            continue
        try:
            status = (d / 'status').read_text()
            cmd = (d / 'cmdline').read_bytes().replace(b'\0', b' ').decode()
        except OSError:
            continue
        ppid = int(next(line.split()[1] for line in status.splitlines() if line.startswith('PPid:')))
        if ppid == pid:
            out[int(d.name)] = cmd
    return out


def start_run(bag: Path, *args) -> Proc:
    """vslam_run in the background, returned once its SIGINT/SIGTERM handlers are in place (its first line, which
    names the domain and the bag, comes after them)."""
    proc = Proc([*RUN, *args, '--bag', str(bag), '--no-metrics'], cwd=ROOT)
    proc.wait_for_line('ROS_DOMAIN_ID=')
    return proc


CHUNK = 2**20          # the MCAP writer puts a chunk in the file once it holds more than 1 MiB


def wait_until_recorded(proc: Proc, bag: Path, size: int = CHUNK + 1, timeout: float = 90.0) -> int:
    """Until the bag's .mcap file has reached ``size`` bytes: recording, and the pipeline stepping (a chunk holds
    about a thousand steps). Returns the size seen."""
    def size_now():
        f = next(bag.glob('*.mcap'), None)
        n = f.stat().st_size if f is not None else 0
        return n if n >= size else 0
    return proc.wait_until(size_now, f'{size} bytes in {bag}/*.mcap', timeout)


def test_a_dying_node_is_named_and_the_bag_is_closed(tmp_path):
    bag = tmp_path / 'crash'
    proc = start_run(bag, '--duration', '600')
    try:
        wait_until_recorded(proc, bag)
        victims = [p for p, cmd in _children(proc.pid).items() if 'observer_node' in cmd]
        assert victims
        os.kill(victims[0], signal.SIGKILL)
        _, err = proc.communicate(timeout=60)
    finally:
        proc.kill()
    assert proc.returncode == 1
    assert 'observer_node exited with code -9' in err
    assert (bag / 'metadata.yaml').is_file()


# cli/pipeline_run.py: 130 after SIGINT (as a shell reports Ctrl-C), 1 after SIGTERM (a failure like any other)
@pytest.mark.parametrize('sig, code', [(signal.SIGINT, 130), (signal.SIGTERM, 1)], ids=['SIGINT', 'SIGTERM'])
def test_a_signal_stops_the_run_cleanly_and_the_bag_is_complete(tmp_path, sig, code):
    bag = tmp_path / 'interrupted'
    proc = start_run(bag, '--composed', '--duration', '600')
    try:
        wait_until_recorded(proc, bag)
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=90)
    finally:
        proc.kill()
    assert proc.returncode == code, err
    assert f'vslam_run: error: stopped by {sig.name}' in err and 'Traceback' not in err
    assert 'bag complete' in err and (bag / 'metadata.yaml').is_file()
    report = assert_bag_complete(bag)          # 4 nodes reported; per topic published == in metadata; lost == {}
    assert sorted(report['reporting_nodes']) == ['controller_node', 'landmark_node', 'observer_node',
                                                 'simulator_node']
    in_file = messages_in_file(bag)                 # and in the file; besides them, what the recorder derived
    derived = report.get('derived', {})
    assert {t: n for t, n in in_file.items() if t not in derived} == {t: n for t, n in report['published'].items()
                                                                      if n}
    assert {t: n for t, n in in_file.items() if t in derived} == derived
    log, info = read_run_log(bag)
    n = report['published']['/ground_truth/ee_pose']
    assert n > 100 and info['message_counts']['/ground_truth/ee_pose'] == n
    # every step from the first to the one the signal stopped, none missing (lockstep answers them all)
    assert np.array_equal(np.rint(log.t * 1000).astype(np.int64), np.arange(len(log.t)))
    assert len(log.t) in (n - 1, n) and report['published']['/effort_command'] in (n - 1, n)


@pytest.mark.parametrize('module', ['simulator_node', 'landmark_node', 'observer_node', 'controller_node'])
def test_each_node_runs_alone_and_stops_on_ctrl_c(module, ros_domain):
    proc = Proc([sys.executable, '-m', f'vslam_control.ros.{module}', '--ros-args', '--params-file',
                 str(ROOT / 'config' / 'paper.yaml')], env=ros_env(ros_domain))
    try:
        proc.wait_for_line(node_ready_line(module))     # from here on SIGINT is the node's own, not a traceback
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=20)
    finally:
        proc.kill()
    assert proc.returncode == 0, err
    assert 'Traceback' not in err
    assert f'[{module}]: published ' in err                      # the shutdown path ran (flush, counts)


def test_a_node_with_a_bad_parameter_exits_2_with_one_line(ros_domain):
    proc = subprocess.run([sys.executable, '-m', 'vslam_control.ros.observer_node', '--ros-args', '--params-file',
                           str(ROOT / 'config' / 'paper.yaml'), '-p', 'observer_node:variant:=fancy'],
                          capture_output=True, text=True, timeout=60, env=ros_env(ros_domain))
    assert proc.returncode == 2
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and 'observer_node.variant' in lines[0]


def test_observer_status_is_published_on_camera_frames(composed_bag):
    from rosbags.highlevel import AnyReader

    from vslam_control.contract.messages import status_values
    bag, _ = composed_bag
    with AnyReader([bag]) as reader:
        conns = [c for c in reader.connections if c.topic == '/vslam/status']
        vals = [status_values(reader.deserialize(raw, c.msgtype), OBSERVER_STATUS)
                for c, _, raw in reader.messages(connections=conns)]
    assert {'potential', 'jumps', 'visible_map', 'staleness_s', 'mode'} <= set(vals[0])
    assert int(vals[-1]['visible_map']) > 0 and vals[-1]['mode'] == 'corrected'


def test_truncated_recording_gives_its_readable_prefix(composed_bag, tmp_path):
    import shutil
    bag, _ = composed_bag
    full, _ = read_run_log(bag)
    damaged = tmp_path / 'truncated'
    shutil.copytree(bag, damaged)
    f = next(damaged.glob('*.mcap'))
    data = f.read_bytes()
    f.write_bytes(data[: int(len(data) * 0.6)])
    log, info = read_run_log(damaged)
    assert 0 < len(log.t) < len(full.t)
    assert np.array_equal(log.t, full.t[: len(log.t)])        # a prefix of the real run
    assert info['recovered']['complete_file'] is False


def _wait_for_exit(pids: list[int], timeout: float) -> list[int]:
    """Wait until every process in ``pids`` has ended (pidfds: they are not our children); returns those still
    running at the timeout."""
    fds = {}
    for pid in pids:
        try:
            fds[os.pidfd_open(pid)] = pid
        except ProcessLookupError:
            pass                                  # already gone
    try:
        pending = set(fds)
        if pending:
            deadline = time.monotonic() + timeout
            while pending and (left := deadline - time.monotonic()) > 0:
                ready, _, _ = select.select(list(pending), [], [], left)
                pending -= set(ready)
        return [fds[fd] for fd in pending]
    finally:
        for fd in fds:
            os.close(fd)


def test_sigkill_of_vslam_run_leaves_a_bag_replay_can_read_and_repair(tmp_path):
    from vslam_control.recording.bag_repair import repair_bag
    bag = tmp_path / 'killed'
    proc = start_run(bag, '--composed', '--duration', '600')
    try:
        wait_until_recorded(proc, bag)                   # past the first 1 MiB chunk of the recording
        children = list(_children(proc.pid))
        assert children
        proc.kill()
        proc.wait(timeout=30)
    finally:
        proc.kill()
    # the nodes die with their parent (PR_SET_PDEATHSIG): wait for their ends, not for a time
    assert _wait_for_exit(children, timeout=30) == []
    assert not (bag / 'metadata.yaml').exists()
    log, info = read_run_log(bag)
    assert len(log.t) > 100 and info['recovered'] is not None
    assert repair_bag(bag)['repaired'] and (bag / 'metadata.yaml').is_file()
    log2, _ = read_run_log(bag)
    assert np.array_equal(log2.t, log.t)
