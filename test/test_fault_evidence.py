"""evidence.read_fault_evidence on a synthetic bag: what a vslam_run bag says about its faults, read back exactly.

No run: a hand-written bag and run report with a known kill, observer rejoin, occlusion, torque clamps, late frames
and one non-finite torque command (which the replay itself refuses to load, so the evidence is read first).
"""

import json

import numpy as np
from rosbags.typesys import Stores, get_typestore

from vslam_control.contract import topics as tp
from vslam_control.recording.bag_writer import BagWriter
from vslam_control.rehearsal.evidence import read_fault_evidence
from vslam_control.rehearsal.fault_checks import dead_reckoning_runs, torque_clamps_between
from vslam_control.rehearsal.faults import FAULTS, fault_evidence

TS = get_typestore(Stores.ROS2_JAZZY)
T = TS.types
NS = 1_000_000_000


def header(ns):
    sec, nsec = divmod(int(ns), NS)
    return T['std_msgs/msg/Header'](stamp=T['builtin_interfaces/msg/Time'](sec=sec, nanosec=nsec), frame_id='base')


def status(ns, name, values):
    kv = [T['diagnostic_msgs/msg/KeyValue'](key=k, value=str(v)) for k, v in values.items()]
    st = T['diagnostic_msgs/msg/DiagnosticStatus'](level=0, name=name, message='', hardware_id='', values=kv)
    return TS.serialize_cdr(T['diagnostic_msgs/msg/DiagnosticArray'](header=header(ns), status=[st]),
                            'diagnostic_msgs/msg/DiagnosticArray')


def effort(ns, tau):
    msg = T['sensor_msgs/msg/JointState'](header=header(ns), name=['j1', 'j2'], position=np.zeros(0),
                                          velocity=np.zeros(0), effort=np.asarray(tau, dtype=float))
    return TS.serialize_cdr(msg, 'sensor_msgs/msg/JointState')


def write(path, frames, restart_at=None):
    """Frames at 100 Hz for 3 s (stamps = frames * 10 ms); an observer restarted at ``restart_at`` republishes
    the last 0.5 s; dead reckoning in [1.0, 1.5) s; torque clamps on steps of [2.0, 2.2) s; late frames 40 ms."""
    order = list(frames)
    if restart_at is not None:
        k = order.index(restart_at)
        order = order[:k + 1] + order[k - 50:]
    with BagWriter(path, tp.TOPICS) as bw:
        t_log = 0
        for i, f in enumerate(order):
            t_log += 1
            s = f * 0.01
            dr = 1.0 <= s < 1.5
            bw.write('/vslam/status', t_log, status(int(round((s + 0.04) * NS)), tp.OBSERVER_STATUS, {
                'frame_stamp_s': repr(s), 'measurements': 0 if dr else 24, 'latency_s': '0.04',
                'mode': 'dead_reckoning' if dr else 'corrected', 'late_frames_compensated': i + 1,
                'late_frames_uncompensated': 0}))
        for k in range(0, 3000, 10):
            clamps = min(max(k - 2000, 0), 200)
            bw.write('/simulator/status', t_log + k, status(k * NS // 1000, tp.SIMULATOR_STATUS,
                                                               {'torque_clamps': clamps}))
            bw.write('/controller/status', t_log + k, status(k * NS // 1000, tp.CONTROLLER_STATUS,
                                                                {'raw_nonfinite_torques': int(k >= 2500)}))
        for k in range(3000):
            bw.write('/effort_command', t_log + 3000 + k,
                     effort(k * NS // 1000, [np.nan if k == 1234 else 1.0, np.inf if k == 1234 else 0.5]))
    report = {'events': ['killed observer_node (SIGKILL) at simulated t = 2.003 s',
                         'observer_node exited with code -9; restarted at simulated t = 2.004 s'],
              'published': {'/vslam/pose': 1000, '/vslam/status': 100}, 'recorded': {'/vslam/pose': 3000,
                                                                                    '/vslam/status': 351},
              'lost': {}}
    (path / 'vslam_run_report.json').write_text(json.dumps(report))
    return report


def test_bag_evidence_is_read_back(tmp_path):
    write(tmp_path / 'bag', range(300), restart_at=200)
    ev = read_fault_evidence(tmp_path / 'bag')
    assert ev['kills'] == [('observer_node', 2.003)]
    assert ev['restarts'] == [('observer_node', -9, 2.004)]
    assert ev['killed_instance_messages'] == {'observer_node': {'/vslam/pose': 2000, '/vslam/status': 251}}
    assert ev['foreign_messages'] == {}
    assert ev['observer_rejoins_s'] == [1.5]                  # republished from 1.5 s after the kill at 2.0 s
    assert ev['nonfinite_torque_values'] == 2                 # NaN and Inf in one recorded command
    assert ev['raw_nonfinite_torques'] == 1                   # the controller's last reported count
    assert ev['late_frames_compensated'] == 351 and ev['late_frames_uncompensated'] == 0
    assert [(round(a, 3), round(b, 3)) for a, b in dead_reckoning_runs(ev)] == [(1.0, 1.49)]
    assert torque_clamps_between(ev, 2.0, 2.2) == 200
    assert torque_clamps_between(ev, 0.0, 2.0) == 0 and torque_clamps_between(ev, 2.2, 3.0) == 0


def test_bag_evidence_against_the_fault_definitions(tmp_path):
    """The observer_restart row accepts a kill at its own time only; the latency row sees the late frames."""
    import dataclasses

    write(tmp_path / 'bag', range(300), restart_at=200)
    result = {'evidence': read_fault_evidence(tmp_path / 'bag')}
    obs = next(f for f in FAULTS if f.name == 'observer_restart')
    at_2 = dataclasses.replace(obs, duration=3.0, run_args=('--kill', 'observer_node@2', '--restart', 'observer_node'))
    kill_problems = [p for p in fault_evidence(at_2, result) if 'observer' in p]
    assert kill_problems == []
    at_5 = dataclasses.replace(at_2, run_args=('--kill', 'observer_node@5', '--restart', 'observer_node'))
    assert any('expected once at 5 s' in p for p in fault_evidence(at_5, result))
    # no kill in the definition: the kill, the restart and the rejoin are all "not injected by this fault"
    plain = dataclasses.replace(at_2, run_args=())
    problems = fault_evidence(plain, result)
    assert any("unexpected SIGKILL of ['observer_node']" in p for p in problems), problems
    assert any('without a kill' in p for p in problems), problems


def test_messages_from_outside_the_run_are_flagged(tmp_path):
    """More messages in the bag than a node that ran once published: another pipeline shared the ROS domain."""
    report = write(tmp_path / 'bag', range(300), restart_at=200)
    report['published']['/effort_command'] = 1000             # the controller ran once and says 1000,
    report['recorded']['/effort_command'] = 3000              # the bag holds 3000
    (tmp_path / 'bag' / 'vslam_run_report.json').write_text(json.dumps(report))
    ev = read_fault_evidence(tmp_path / 'bag')
    assert ev['foreign_messages'] == {'/effort_command': 2000}
    obs = next(f for f in FAULTS if f.name == 'observer_restart')
    assert any('outside the run' in p for p in fault_evidence(obs, {'evidence': ev}))
