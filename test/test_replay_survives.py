"""Replay that survives (issue 13): messages an outside publisher or a restarted node left in a bag are skipped and
counted, never fatal; of several messages with one stamp the first recorded is used.

One short lockstep run (composed, 0.3 s) is the reference. Copies of its bag get rogue messages injected, each with
the one reason the replay must count it under; the replay of a copy must equal the reference's, with exactly the
injected counts. No sleeps: every bag is written before it is read.
"""

import json
import math
import os
import shutil
import subprocess
import sys
from collections import Counter
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore

from vslam_control.contract import topics as tp
from vslam_control.contract.messages import POINT_DTYPE
from vslam_control.errors import ConfigError
from vslam_control.recording.bag_replay import read_run_log
from vslam_control.recording.bag_writer import BagWriter
from vslam_control.recording.metrics import compute_metrics

# Runs while no other test of any suite on this machine runs (conftest.py): these runs judge a recorder that
# must keep up with a lockstep loop, kill times taken from it, or wall-clock behaviour.
pytestmark = pytest.mark.alone

ROOT = Path(__file__).resolve().parents[1]
TS = get_typestore(Stores.ROS2_JAZZY)
T = TS.types
DURATION = 0.3
STEP_NS = 1_000_000                      # config/paper.yaml: control_rate_hz 1000
NS = 1_000_000_000
LOG_FIELDS = ('t', 'p_true', 'R_true', 'p_des', 'R_des', 'p_hat', 'R_hat', 'tau', 'tau_max', 'observer_potential',
              'controller_potential', 'observer_jump_times', 'controller_jump_times', 'map_estimate', 'landmarks')


# --------------------------------------------------------------------------- the reference run and its messages
@pytest.fixture(scope='module')
def reference(tmp_path_factory):
    """A 0.3 s composed lockstep run (its bag, and the bag's messages in recording order)."""
    bag = tmp_path_factory.mktemp('reference') / 'ref'
    proc = subprocess.run([sys.executable, '-m', 'vslam_control.cli.run', '--composed', '--duration', str(DURATION),
                           '--bag', str(bag), '--no-metrics'], capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr
    with AnyReader([bag]) as reader:
        messages = [(c.topic, c.msgtype, int(ts), bytes(raw)) for c, ts, raw in reader.messages()]
    log, info = read_run_log(bag)
    assert info['skipped_messages'] == {} and info['conflicting_stamps'] == {}, info['warnings']
    assert info['checks'] == {'base_frame': 'base_link', 'base_frame_from': 'params.yaml', 'step_ns': STEP_NS,
                              'joint_names_from': 'controller status'}
    return {'bag': bag, 'messages': messages, 'log': log, 'info': info, 'metrics': compute_metrics(log)}


def stamp_of(msg) -> int:
    return int(msg.header.stamp.sec) * NS + int(msg.header.stamp.nanosec)


def real(reference, topic: str, k: int):
    """The reference message of ``topic`` stamped with step ``k`` (decoded) and its bytes."""
    if 'by_step' not in reference:
        reference['by_step'] = {}
        for name, msgtype, _, raw in reference['messages']:
            msg = TS.deserialize_cdr(raw, msgtype)
            # (/diagnostics has a writer per node, each reporting at stamp 0: no step key)
            if hasattr(msg, 'header') and name != '/diagnostics':
                assert (name, stamp_of(msg)) not in reference['by_step'], 'the reference has a duplicate stamp'
                reference['by_step'][(name, stamp_of(msg))] = (msg, raw)
    assert (topic, k * STEP_NS) in reference['by_step'], f'no {topic} message at step {k}'
    return reference['by_step'][(topic, k * STEP_NS)]


def encode(msg) -> bytes:
    return bytes(TS.serialize_cdr(msg, msg.__msgtype__))


def restamped(msg, ns: int):
    sec, nsec = divmod(ns, NS)
    return replace(msg, header=replace(msg.header, stamp=T['builtin_interfaces/msg/Time'](sec=sec, nanosec=nsec)))


def reframed(msg, frame: str):
    return replace(msg, header=replace(msg.header, frame_id=frame))


def with_effort(msg, effort=None, names=None):
    return replace(msg, effort=np.asarray(msg.effort if effort is None else effort, dtype=float),
                   name=list(msg.name if names is None else names))


def set_effort(index, value):
    def edit(msg):
        effort = np.array(msg.effort, dtype=float)
        effort[index] = value
        return with_effort(msg, effort)
    return edit


def with_position(msg, **xyz):
    return replace(msg, pose=replace(msg.pose, position=replace(msg.pose.position, **xyz)))


def with_orientation(msg, **xyzw):
    return replace(msg, pose=replace(msg.pose, orientation=replace(msg.pose.orientation, **xyzw)))


def with_status(msg, name=None, **values):
    """The DiagnosticArray with its (one) status renamed and/or some values replaced."""
    (st,) = msg.status
    kv = [T['diagnostic_msgs/msg/KeyValue'](key=v.key, value=values.get(v.key, v.value)) for v in st.values]
    return replace(msg, status=[replace(st, name=st.name if name is None else name, values=kv)])


def with_points(msg, edit):
    arr = np.frombuffer(bytes(msg.data), dtype=POINT_DTYPE).copy()
    edit(arr)
    return replace(msg, data=np.frombuffer(arr.tobytes(), dtype=np.uint8))


def with_nan_point(msg):
    def edit(arr):
        arr['x'][0] = math.nan
    return with_points(msg, edit)


def with_shifted_points(msg):
    def edit(arr):
        arr['z'] += 1.0
    return with_points(msg, edit)


def write_copy(reference, dst: Path, inject=(), edit_all=None, report_extra=None, leave_out=()):
    """The reference bag as a new bag ``dst``: every message in recording order, plus ``inject``: (topic, step,
    'before' | 'after' the reference message of that topic and step, bytes). ``edit_all(topic, msg)`` may replace
    the bytes of any message; ``leave_out`` names topics not to copy. params.yaml is copied; the run report without
    ``foreign_publishers`` plus ``report_extra``. Bag times strictly increase, so the recording order is the order
    written."""
    src = reference['bag']
    injections: dict[tuple[str, int, str], list[bytes]] = {}
    for topic, k, where, raw in inject:
        injections.setdefault((topic, k, where), []).append(raw)
    used = Counter()
    topics = {}
    for topic, msgtype, _, _ in reference['messages']:
        if topic not in leave_out:
            topics.setdefault(topic, tp.BY_NAME.get(topic) or tp.Topic(topic, msgtype, '', (), tp.Qos(), ''))
    with BagWriter(dst, list(topics.values()), custom_data=reference['info']['custom_data']) as bw:
        t_log = 0

        def put(topic, ts, raw):
            nonlocal t_log
            t_log = max(ts, t_log + 1)
            bw.write(topic, t_log, raw)

        for topic, msgtype, ts, raw in reference['messages']:
            if topic in leave_out:
                continue
            msg = TS.deserialize_cdr(raw, msgtype)
            key = (topic, stamp_of(msg) // STEP_NS if hasattr(msg, 'header') else None)
            for extra in injections.get((*key, 'before'), []):
                put(topic, ts, extra)
                used[(*key, 'before')] += 1
            if edit_all is not None:
                raw = edit_all(topic, msg) or raw
            put(topic, ts, raw)
            for extra in injections.get((*key, 'after'), []):
                put(topic, ts, extra)
                used[(*key, 'after')] += 1
    assert sum(used.values()) == len(inject), 'an injection found no reference message'
    shutil.copy(src / 'params.yaml', dst / 'params.yaml')
    report = json.loads((src / 'vslam_run_report.json').read_text())
    report.pop('foreign_publishers', None)
    report.update(report_extra or {})
    (dst / 'vslam_run_report.json').write_text(json.dumps(report))
    return dst


# --------------------------------------------------------------------------- the rogue messages
def rogue_injections(reference):
    """(topic, step, before/after, bytes, reason): every rogue message and the one reason it must be skipped for.

    The conflicting messages differ grossly from the real ones (0.5 m, 100 N·m): replayed instead of the real ones
    they would change the metrics far beyond 1e-9. Some invalid ones are recorded before the real message of their
    stamp, so that a check that let them through would also change what is replayed (first valid message wins)."""
    out = []

    def add(topic, k, where, reason, edit=None, raw=None):
        msg, real_raw = real(reference, topic, k)
        out.append((topic, k, where, raw if raw is not None else encode(edit(msg)) if edit else real_raw, reason))

    eff = '/effort_command'
    add(eff, 20, 'after', 'non_finite', set_effort(1, math.nan))
    add(eff, 21, 'before', 'non_finite', set_effort(0, math.inf))           # before the real one: invalid never wins
    add(eff, 22, 'after', 'non_finite', set_effort(5, -math.inf))
    add(eff, 30, 'before', 'wrong_names', lambda m: with_effort(m, names=[*m.name[:2], 'rogue_joint', *m.name[3:]]))
    add(eff, 31, 'after', 'wrong_names', lambda m: with_effort(m, names=[m.name[1], *m.name[1:]]))
    add(eff, 32, 'before', 'wrong_length', lambda m: with_effort(m, effort=np.asarray(m.effort)[:5]))
    add(eff, 40, 'after', 'negative_stamp', lambda m: restamped(m, -NS))
    add(eff, 41, 'after', 'off_grid', lambda m: restamped(m, 41 * STEP_NS + STEP_NS // 2))
    add(eff, 42, 'after', 'undecodable', raw=real(reference, eff, 42)[1][:40])
    add(eff, 50, 'after', 'duplicate')
    add(eff, 51, 'after', 'duplicate')
    add(eff, 60, 'after', 'conflicting_stamp', lambda m: with_effort(m, np.asarray(m.effort) + 100.0))
    add(eff, 61, 'after', 'conflicting_stamp', lambda m: with_effort(m, -np.asarray(m.effort)))

    est = '/vslam/pose'
    add(est, 70, 'before', 'non_finite', lambda m: with_position(m, x=math.nan))
    add(est, 71, 'after', 'non_finite', lambda m: with_orientation(m, w=math.nan))
    add(est, 72, 'after', 'bad_quaternion', lambda m: with_orientation(m, x=0.0, y=0.0, z=0.0, w=0.0))
    add(est, 73, 'before', 'wrong_frame', lambda m: reframed(with_position(m, x=0.3), 'camera'))
    add(est, 74, 'after', 'off_grid', lambda m: restamped(m, 74 * STEP_NS + 1))
    add(est, 80, 'after', 'conflicting_stamp', lambda m: with_position(m, x=m.pose.position.x + 0.5))
    add(est, 81, 'after', 'conflicting_stamp', lambda m: with_orientation(m, x=1.0, y=0.0, z=0.0, w=0.0))
    add(est, 82, 'after', 'duplicate')
    add(est, 83, 'after', 'undecodable', raw=b'\x00\x01\x00\x00' + b'\xff' * 40)

    gt = '/ground_truth/ee_pose'
    add(gt, 90, 'after', 'conflicting_stamp', lambda m: with_position(m, y=m.pose.position.y + 0.5))
    add(gt, 91, 'before', 'wrong_frame', lambda m: reframed(with_position(m, y=0.3), 'map'))
    add(gt, 92, 'after', 'non_finite', lambda m: with_position(m, z=math.inf))
    add(gt, 93, 'after', 'duplicate')
    add(gt, 94, 'after', 'off_grid', lambda m: restamped(m, 94 * STEP_NS + STEP_NS // 2))   # a new sample if kept
    add(gt, 95, 'after', 'negative_stamp', lambda m: restamped(m, -STEP_NS))

    add('/controller/desired_pose', 100, 'after', 'conflicting_stamp',
        lambda m: with_position(m, z=m.pose.position.z + 0.1))

    obs = '/vslam/status'
    add(obs, 110, 'after', 'no_status_entry', lambda m: with_status(m, name='rogue_observer'))
    add(obs, 120, 'before', 'unparsable', lambda m: with_status(m, potential='abc'))
    add(obs, 130, 'after', 'non_finite', lambda m: with_status(m, potential='inf'))
    add(obs, 140, 'after', 'conflicting_stamp', lambda m: with_status(m, potential='1000000.0'))

    ctl = '/controller/status'
    add(ctl, 150, 'before', 'wrong_names', lambda m: with_status(
        m, joint_names='slew,lift,tilt,wrist_yaw,wrist_pitch,rogue_joint'))
    add(ctl, 160, 'after', 'unparsable', lambda m: with_status(m, jumped='maybe'))
    add(ctl, 170, 'after', 'implausible', lambda m: with_status(m, effort_limits='-1.0,1,1,1,1,1'))

    cloud = '/vslam/map'
    add(cloud, 290, 'after', 'non_finite', with_nan_point)                   # the last map: used if it were valid
    add(cloud, 290, 'before', 'wrong_frame', lambda m: reframed(with_shifted_points(m), 'camera'))
    add(cloud, 280, 'after', 'undecodable', raw=real(reference, cloud, 280)[1][:60])
    return out


def expected_counts(injections) -> dict[str, dict[str, int]]:
    counts: dict[str, Counter] = {}
    for topic, _, _, _, reason in injections:
        counts.setdefault(topic, Counter())[reason] += 1
    return {topic: dict(sorted(c.items())) for topic, c in sorted(counts.items())}


FOREIGN = {'/effort_command': [{'node': 'rogue', 'namespace': '/', 'first_seen_s': 0.02}],
           '/vslam/pose': [{'node': 'spoof', 'namespace': '/outside', 'first_seen_s': 0.07},
                           {'node': 'rogue', 'namespace': '/', 'first_seen_s': 0.05}]}


@pytest.fixture(scope='module')
def rogue(reference, tmp_path_factory):
    injections = rogue_injections(reference)
    garbage = ('/joint_states', 10, 'after', b'\x00\x01\x00\x00garbage', None)      # a topic the replay does not read
    bag = write_copy(reference, tmp_path_factory.mktemp('rogue') / 'rogue_bag',
                     [i[:4] for i in (*injections, garbage)], report_extra={'foreign_publishers': FOREIGN})
    log, info = read_run_log(bag)
    return {'bag': bag, 'injections': injections, 'log': log, 'info': info}


def flat(d, prefix=''):
    for key, value in d.items():
        if isinstance(value, dict):
            yield from flat(value, f'{prefix}{key}.')
        else:
            yield f'{prefix}{key}', value


def assert_metrics_equal(m, ref, tol=1e-9):
    got, want = dict(flat(m)), dict(flat(ref))
    assert got.keys() == want.keys()
    for key, value in want.items():
        if isinstance(value, float) and math.isfinite(value):
            assert abs(got[key] - value) <= tol, (key, got[key], value)
        elif isinstance(value, list) and value and isinstance(value[0], float):
            np.testing.assert_allclose(got[key], value, rtol=0, atol=tol, err_msg=key)
        else:
            assert got[key] == value or (got[key] != got[key] and value != value), (key, got[key], value)


def assert_logs_equal(log, ref, tol=1e-9):
    for name in LOG_FIELDS:
        a, b = getattr(log, name), getattr(ref, name)
        if b is None:
            assert a is None, name
            continue
        assert np.shape(a) == np.shape(b), name
        np.testing.assert_allclose(a, b, rtol=0, atol=tol, err_msg=name)
    assert log.joint_names == ref.joint_names and log.window == ref.window
    assert log.hold_release_time == ref.hold_release_time


# --------------------------------------------------------------------------- the tests
def test_rogue_messages_leave_the_replay_of_the_reference_unchanged(reference, rogue):
    assert_logs_equal(rogue['log'], reference['log'])
    assert_metrics_equal(compute_metrics(rogue['log']), reference['metrics'])
    assert rogue['info']['samples'] == reference['info']['samples'] == int(round(DURATION * 1000))
    assert rogue['info']['held_samples'] == reference['info']['held_samples']
    assert rogue['info']['dropped_leading_samples'] == reference['info']['dropped_leading_samples']


def test_skipped_messages_are_counted_per_topic_and_reason_exactly(rogue):
    info = rogue['info']
    assert info['skipped_messages'] == expected_counts(rogue['injections'])
    # conflicting_stamps counts stamps (one conflicting message each here), on the topics that have any
    conflicting = Counter(topic for topic, _, _, _, reason in rogue['injections'] if reason == 'conflicting_stamp')
    assert info['conflicting_stamps'] == dict(sorted(conflicting.items()))


def test_each_topic_gets_one_aggregated_warning_line(rogue):
    warnings = rogue['info']['warnings']
    assert all('\n' not in w for w in warnings)
    expected = expected_counts(rogue['injections'])
    for topic, reasons in expected.items():
        n = sum(reasons.values())
        text = ', '.join(f'{r}: {c}' for r, c in reasons.items())
        head = f"skipped {n} message{'' if n == 1 else 's'} on {topic} ("
        assert sum(w.startswith(head) for w in warnings) == 1, (topic, warnings)
        assert f'{head}{text})' in warnings
    assert (f'{2} stamps of /effort_command have conflicting messages: the first recorded is used; the bag holds '
            'no publisher id per message, so they cannot be attributed') in warnings
    assert any(w.startswith('1 stamp of /ground_truth/ee_pose has conflicting messages') for w in warnings)
    assert not any('/joint_states' in w and 'skipped' in w for w in warnings)


def test_foreign_publishers_from_the_run_report_are_reported(rogue):
    info = rogue['info']
    assert info['foreign_publishers'] == FOREIGN
    warnings = info['warnings']
    assert ("messages on /effort_command recorded while an unexpected publisher 'rogue' (/) was in the graph cannot "
            'be attributed (first seen at 0.02 s)') in warnings
    assert ("messages on /vslam/pose recorded while unexpected publishers 'spoof' (/outside), 'rogue' (/) were in "
            'the graph cannot be attributed (first seen at 0.05 s)') in warnings


def test_vslam_replay_of_the_rogue_bag_exits_0_and_writes_the_counts(reference, rogue, tmp_path):
    out = tmp_path / 'out'
    proc = subprocess.run([sys.executable, '-m', 'vslam_control.cli.replay', str(rogue['bag']), '--out', str(out),
                           '--no-figures'], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr
    metrics = json.loads((out / 'metrics.json').read_text())
    run = metrics.pop('run')
    assert run['skipped_messages'] == expected_counts(rogue['injections'])
    assert run['foreign_publishers'] == FOREIGN
    assert run['conflicting_stamps'] == rogue['info']['conflicting_stamps']
    assert run['warnings'] == rogue['info']['warnings']
    assert_metrics_equal(metrics, reference['metrics'])
    lines = proc.stderr.splitlines()
    for warning in rogue['info']['warnings']:
        assert f'warning: {warning}' in lines
    assert 'Traceback' not in proc.stderr


def test_the_first_recorded_message_of_a_stamp_is_used(reference, tmp_path):
    """A valid rogue message recorded BEFORE the real one at a stamp is what a lockstep consumer used, so the replay
    uses it, and counts the real one (recorded later) as conflicting."""
    k_eff, k_est, k_gt = 150, 200, 250
    rogue_tau = np.asarray(real(reference, '/effort_command', k_eff)[0].effort) + 7.0
    est_msg = real(reference, '/vslam/pose', k_est)[0]
    rogue_x = est_msg.pose.position.x + 0.25
    gt_msg = real(reference, '/ground_truth/ee_pose', k_gt)[0]
    rogue_y = gt_msg.pose.position.y - 0.125
    bag = write_copy(reference, tmp_path / 'first', [
        ('/effort_command', k_eff, 'before', encode(with_effort(real(reference, '/effort_command', k_eff)[0],
                                                                rogue_tau))),
        ('/vslam/pose', k_est, 'before', encode(with_position(est_msg, x=rogue_x))),
        ('/ground_truth/ee_pose', k_gt, 'before', encode(with_position(gt_msg, y=rogue_y))),
    ])
    log, info = read_run_log(bag)
    ref = reference['log']
    i_eff, i_est, i_gt = (int(np.flatnonzero(np.rint(ref.t * 1000) == k)[0]) for k in (k_eff, k_est, k_gt))
    np.testing.assert_array_equal(log.tau[i_eff], rogue_tau)
    assert log.p_hat[i_est][0] == rogue_x and log.p_true[i_gt][1] == rogue_y
    for name, i in (('tau', i_eff), ('p_hat', i_est), ('p_true', i_gt)):       # every other sample is the reference's
        np.testing.assert_array_equal(np.delete(getattr(log, name), i, axis=0), np.delete(getattr(ref, name), i, axis=0))
    assert info['skipped_messages'] == {'/effort_command': {'conflicting_stamp': 1},
                                        '/ground_truth/ee_pose': {'conflicting_stamp': 1},
                                        '/vslam/pose': {'conflicting_stamp': 1}}
    assert info['conflicting_stamps'] == {'/effort_command': 1, '/ground_truth/ee_pose': 1, '/vslam/pose': 1}
    assert 'foreign_publishers' not in info                   # no key in the run report: nothing reported
    assert not any('unexpected publisher' in w for w in info['warnings'])


def all_efforts_non_finite(topic, msg):
    if topic == '/effort_command':
        return encode(set_effort(0, math.nan)(msg))
    return None


@pytest.fixture(scope='module')
def nothing_valid(reference, tmp_path_factory):
    """A bag whose every /effort_command is non-finite, at <tmp>/given/allbad."""
    base = tmp_path_factory.mktemp('nothing_valid')
    write_copy(reference, base / 'given' / 'allbad', edit_all=all_efforts_non_finite)
    return base


def replay_in(cwd: Path, given: str, out: str = 'out'):
    return subprocess.run([sys.executable, '-m', 'vslam_control.cli.replay', given, '--out', out, '--no-figures'],
                          capture_output=True, text=True, timeout=120, cwd=cwd,
                          env=dict(os.environ, PYTHONPATH=str(ROOT)))


def replay_here(capsys, given: str, out: str = 'out'):
    """vslam_replay's main in this process (the working directory set by the caller): what it exits with and prints."""
    from types import SimpleNamespace

    from vslam_control.cli.replay import main

    capsys.readouterr()
    code = main([given, '--out', out, '--no-figures'])
    captured = capsys.readouterr()
    return SimpleNamespace(returncode=code, stdout=captured.out, stderr=captured.err)


def assert_one_line_naming(proc, given: str, cwd: Path):
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and 'Traceback' not in proc.stderr, proc.stderr
    assert lines[0].startswith('vslam_replay: error: bag: ') and given in lines[0], lines[0]
    assert 'vslam_replay_' not in lines[0] and str(cwd) not in lines[0] and '/tmp' not in lines[0], lines[0]
    assert not (cwd / 'out').exists()
    return lines[0]


def test_a_bag_with_nothing_valid_left_is_a_one_line_error_naming_the_bag_as_given(reference, nothing_valid,
                                                                                    monkeypatch):
    n = reference['info']['message_counts']['/effort_command']
    line = assert_one_line_naming(replay_in(nothing_valid, 'given/allbad'), 'given/allbad', nothing_valid)
    assert line == (f'vslam_replay: error: bag: given/allbad: no valid message left on /effort_command ({n} skipped: '
                    f'non_finite: {n})')
    monkeypatch.chdir(nothing_valid)
    with pytest.raises(ConfigError) as exc:
        read_run_log('given/allbad/')                                      # as given: trailing slash and all
    assert str(exc.value).startswith('bag: given/allbad/: no valid message left on /effort_command')


def test_a_damaged_bag_never_names_the_temporary_copy(reference, nothing_valid, monkeypatch, capsys):
    """Without metadata.yaml the replay reads a temporary copy of what the MCAP file holds; its errors still name
    the bag as given: nothing valid left, and a required topic missing."""
    damaged = nothing_valid / 'given' / 'damaged'
    shutil.copytree(nothing_valid / 'given' / 'allbad', damaged)
    (damaged / 'metadata.yaml').unlink()
    nopose = write_copy(reference, nothing_valid / 'given' / 'nopose', leave_out=('/vslam/pose',))
    (nopose / 'metadata.yaml').unlink()
    monkeypatch.chdir(nothing_valid)
    line = assert_one_line_naming(replay_here(capsys, 'given/damaged'), 'given/damaged', nothing_valid)
    assert 'given/damaged: no valid message left on /effort_command' in line
    line = assert_one_line_naming(replay_here(capsys, 'given/nopose'), 'given/nopose', nothing_valid)
    assert 'bag given/nopose lacks topics: /vslam/pose' in line
