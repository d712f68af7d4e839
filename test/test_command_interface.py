"""The ros2_control command interface (issue 15, part 3): /**.command_interface forward_command sends the torques as
std_msgs/Float64MultiArray on /effort_controller/commands in the order of /**.joints (what forward_command_controller
reads), and the controller reads /joint_states as joint_state_broadcaster publishes them (any order, extra joints
ignored).

- The pipeline (vslam_run, lockstep) with forward_command equals the default run and the offline loop to 1e-9, its
  bag holds the arrays (the applied torques, in the joints order) and no /effort_command, and the replay rebuilds the
  run from it.
- A bad /**.joints (unknown, missing, listed twice, locked) stops vslam_run, the offline tools and a node with one
  line naming the joint (exit 2).
- The simulator drops malformed arrays (length, NaN, Inf) and counts them; the valid ones are applied joint by joint
  (joints order -> model order); realtime uses the newest array and reports its age as unknown.
- The controller answers a shuffled joint state with an extra joint exactly as the model-order one; a state ahead of
  its answers (the simulator moved on with a command that was not its answer) is an intrusion.
- The replay's pairing of unstamped arrays with the controller's stamped desired poses; SourceGuard's unstamped rule.
"""

import json
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from conftest import ros_env

from vslam_control.errors import ConfigError
from vslam_control.recording.bag_replay import read_run_log
from vslam_control.scenario.components import build_controller, build_robot
from vslam_control.scenario.schema import load_scenario
from vslam_control.world.offline_loop import run_closed_loop

# Runs while no other test of any suite on this machine runs (conftest.py): pipeline runs judged by their recorder.
pytestmark = pytest.mark.alone

ROOT = Path(__file__).resolve().parents[1]
RUN = [sys.executable, '-m', 'vslam_control.cli.run']
ARRAY = '/effort_controller/commands'
NAMES = ['slew', 'lift', 'tilt', 'wrist_yaw', 'wrist_pitch', 'wrist_roll']           # the model's order
SHUFFLED = ['wrist_roll', 'tilt', 'slew', 'wrist_pitch', 'lift', 'wrist_yaw']        # a controllers.yaml order
ORDER = [NAMES.index(n) for n in SHUFFLED]           # array value i is the torque of model joint ORDER[i]
ROS_LIST = '[' + ','.join(SHUFFLED) + ']'
Q0 = np.array([0.0, -0.9, 1.2, 0.0, -0.3, 0.0])
MS = 1_000_000
DURATION = 2.0
FIELDS = ('t', 'p_true', 'R_true', 'p_hat', 'R_hat', 'p_des', 'R_des', 'tau')


def vslam_run(*args, timeout=300):
    return subprocess.run([*RUN, *args], capture_output=True, text=True, timeout=timeout, cwd=ROOT)


def _stamp(msg):
    return msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec


def _max_diffs(a, b) -> dict[str, float]:
    assert len(a.t) == len(b.t)
    return {f: float(np.max(np.abs(getattr(a, f) - getattr(b, f)))) for f in FIELDS}


# --------------------------------------------------------------------------- the pipeline
@pytest.fixture(scope='module')
def runs(tmp_path_factory):
    """Three lockstep runs of 2 s: the default (composed), forward_command with the model's joint order (separate
    processes: the done criterion), forward_command with a shuffled /**.joints (composed: the in-process bus)."""
    root = tmp_path_factory.mktemp('bags')
    bags = {'default': root / 'default', 'forward': root / 'forward', 'shuffled': root / 'shuffled'}
    args = {'default': ['--composed'],
            'forward': ['--set', '/**.command_interface=forward_command'],
            'shuffled': ['--composed', '--set', '/**.command_interface=forward_command',
                         '--set', f'/**.joints={ROS_LIST}']}
    for name, bag in bags.items():
        proc = vslam_run('--duration', str(DURATION), '--bag', str(bag), '--no-metrics', *args[name])
        assert proc.returncode == 0, f'{name}: {proc.stderr[-3000:]}'
        assert 'bag complete' in proc.stderr, proc.stderr[-3000:]
    return bags


def test_forward_command_runs_equal_the_default_run_and_the_offline_loop(runs):
    default, _ = read_run_log(runs['default'])
    off = run_closed_loop(load_scenario('paper.yaml', [f'simulator.duration_s={DURATION}'])).log
    assert len(default.t) == len(off.t) == int(DURATION * 1000)
    for name in ('forward', 'shuffled'):
        log, info = read_run_log(runs[name])
        assert info['command_topic'] == ARRAY and info['skipped_messages'] == {} and info['warnings'] == []
        assert info['held_samples'] == {'/controller/desired_pose': 0, '/vslam/pose': 0, ARRAY: 0}
        for ref_name, ref in (('default run', default), ('offline loop', off)):
            diffs = _max_diffs(log, ref)
            print(f'{name} vs {ref_name}: max differences {diffs}')
            assert max(diffs.values()) <= 1e-9, (name, ref_name, diffs)
        assert log.joint_names == NAMES
        assert np.array_equal(log.observer_jump_times, off.observer_jump_times)


def _bag_topics(bag: Path) -> dict[str, dict]:
    import yaml

    meta = yaml.safe_load((bag / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
    return {t['topic_metadata']['name']: {**t['topic_metadata'], 'count': t['message_count']}
            for t in meta['topics_with_message_count']}


def _arrays(bag: Path) -> np.ndarray:
    from rosbags.highlevel import AnyReader

    with AnyReader([bag]) as reader:
        conns = [c for c in reader.connections if c.topic == ARRAY]
        return np.array([np.asarray(reader.deserialize(raw, c.msgtype).data, dtype=float)
                         for c, _, raw in reader.messages(connections=conns)])


@pytest.mark.parametrize('name,order', [('forward', list(range(6))), ('shuffled', ORDER)])
def test_the_bag_holds_the_arrays_in_the_joints_order_and_no_effort_command(runs, name, order):
    bag = runs[name]
    topics = _bag_topics(bag)
    assert '/effort_command' not in topics
    assert topics[ARRAY]['type'] == 'std_msgs/msg/Float64MultiArray'
    assert topics[ARRAY]['count'] == int(DURATION * 1000)
    report = json.loads((bag / 'vslam_run_report.json').read_text())
    assert report['published'][ARRAY] == report['recorded'][ARRAY] == int(DURATION * 1000) and report['lost'] == {}
    assert report['intrusions'] == []
    arrays = _arrays(bag)
    assert arrays.shape == (int(DURATION * 1000), 6)
    default, _ = read_run_log(runs['default'])
    # array i is the answer to step i (one controller, in order): the torques of the default run, per joint of
    # /**.joints; and the controller status says which order that is
    assert np.array_equal(arrays, default.tau[:, order])
    log, _ = read_run_log(bag)
    assert np.array_equal(log.tau, default.tau)


# --------------------------------------------------------------------------- bad /**.joints
BAD_JOINTS = [
    ('[slew, lift, tilt, wrist_yaw, wrist_pitch, gripper]', "unknown joint 'gripper'"),
    ('[slew, lift, tilt, wrist_yaw, wrist_pitch]', "joint 'wrist_roll' is missing"),
    ('[slew, lift, tilt, wrist_yaw, wrist_pitch, wrist_roll, tilt]', "joint 'tilt' is listed twice"),
]


@pytest.mark.parametrize('value,text', BAD_JOINTS)
def test_a_bad_joints_list_is_refused_where_the_robot_is_built(value, text):
    with pytest.raises(ConfigError) as exc:
        build_robot(load_scenario('paper.yaml', [f'/**.joints={value}']))
    assert exc.value.param == '/**.joints' and text in exc.value.message


def test_a_locked_joint_in_the_joints_list_is_refused():
    lock = ['locked_joints=[telescope_roll]', 'locked_positions=[0.3]', 'simulator.q0=[0.0, -0.9, 1.2, 0.0, -0.3, 0.0]']
    assert build_robot(load_scenario('redundant.yaml', [*lock, f'/**.joints={ROS_LIST}'])).joint_names == NAMES
    with pytest.raises(ConfigError) as exc:
        build_robot(load_scenario('redundant.yaml', [*lock, '/**.joints=[' + ','.join(NAMES) + ',telescope_roll]']))
    assert exc.value.param == '/**.joints' and "joint 'telescope_roll' is locked" in exc.value.message


@pytest.mark.parametrize('value,text', BAD_JOINTS)
def test_vslam_run_refuses_a_bad_joints_list_in_one_line(tmp_path, value, text):
    proc = vslam_run('--set', '/**.command_interface=forward_command', '--set', f'/**.joints={value}',
                     '--duration', '0.1', '--bag', str(tmp_path / 'bag'), timeout=120)
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2 and len(lines) == 1, proc.stderr
    assert lines[0].startswith('vslam_run: error: /**.joints: ') and text in lines[0]
    assert not (tmp_path / 'bag').exists()


def test_a_node_refuses_a_bad_joints_list_in_one_line(ros_domain):
    proc = subprocess.run([sys.executable, '-m', 'vslam_control.ros.controller_node', '--ros-args', '--params-file',
                           str(ROOT / 'config' / 'paper.yaml'), '-p', 'joints:=[slew,lift,tilt,wrist_yaw,gripper,'
                           'wrist_roll]'], capture_output=True, text=True, timeout=120, env=ros_env(ros_domain))
    lines = [ln for ln in proc.stderr.strip().splitlines() if 'error' in ln]
    assert proc.returncode == 2, proc.stderr
    assert lines == [lines[0]] and "controller_node: error: /**.joints: unknown joint 'gripper'" in lines[0]


def test_vslam_run_refuses_to_restart_the_controller_of_a_lockstep_forward_command_run(tmp_path):
    proc = vslam_run('--set', '/**.command_interface=forward_command', '--restart', 'controller_node',
                     '--duration', '0.1', '--bag', str(tmp_path / 'bag'), timeout=120)
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2 and len(lines) == 1 and 'no stamp' in lines[0], proc.stderr


# --------------------------------------------------------------------------- simulator_node (a probe plays the rest)
def _status(m, msg, name):
    vals = m.status_values(msg, name)
    assert vals is not None
    return vals


def _drops(m, vals):
    return m.parse_drops(vals['drops'])


def test_simulator_drops_malformed_arrays_and_applies_the_valid_ones_by_joint(probe, subtests):
    """lockstep, /**.joints shuffled: each malformed array is dropped and counted once under malformed, never
    applied; each valid one is the answer to the step the simulator waits for, applied joint by joint."""
    m = probe.m
    probe.start('simulator_node', '-p', 'command_interface:=forward_command', '-p', f'joints:={ROS_LIST}',
                '-p', 'simulator_node:duration_s:=1000.0')
    probe.wait_for('/joint_states', lambda x: _stamp(x) == 0)
    step = [0]
    taken = {}                          # step -> the torque applied over it (model order)
    rng = np.random.default_rng(5)

    def send(values):
        probe.pubs[ARRAY].publish(m.make_float64_array(values))

    def to_next_status():
        """Valid arrays up to the next status (every 10th step); that status's values."""
        while True:
            tau = np.round(rng.normal(size=6) * 50.0, 3)          # well inside the effort limits: not clipped
            send(tau[ORDER])
            taken[step[0]] = tau
            step[0] += 1
            if step[0] % 10 == 0:
                break
        return _status(m, probe.wait_for('/simulator/status', lambda x: _stamp(x) == step[0] * MS),
                       'vslam_simulator')

    before = _drops(m, to_next_status())
    nan, inf = np.zeros(6), np.zeros(6)
    nan[1], inf[4] = np.nan, -np.inf
    cases = [('five values for six joints', np.zeros(5)), ('seven values', np.zeros(7)), ('no values', np.zeros(0)),
             ('a NaN torque', nan), ('an infinite torque', inf)]
    for name, bad in cases:
        with subtests.test(msg=name):
            send(bad)
            vals = to_next_status()
            after = _drops(m, vals)
            moved = {k: after.get(k, 0) - before.get(k, 0) for k in set(after) | set(before)}
            assert {k: v for k, v in moved.items() if v} == {f'{ARRAY}:malformed': 1}
            assert vals['command_interface'] == 'forward_command' and vals['intrusions'] == '0'
            before = after
    with subtests.test(msg='every state carries the valid torque of the step before, per joint by name'):
        probe.wait_until(lambda: probe.received['/joint_states'] and _stamp(probe.received['/joint_states'][-1])
                         == step[0] * MS, f'joint state {step[0]}')
        states = {_stamp(js) // MS: js for js in probe.received['/joint_states']}
        assert sorted(states) == list(range(step[0] + 1))       # one state per valid array: no bad one applied
        for k in range(1, step[0] + 1):
            assert np.array_equal(m.joint_vector(states[k], 'effort', NAMES), taken[k - 1]), k


def test_realtime_simulator_uses_the_newest_array_and_reports_its_age_as_unknown(probe):
    m = probe.m
    probe.start('simulator_node', '-p', 'command_interface:=forward_command', '-p', f'joints:={ROS_LIST}',
                '-p', 'simulator_node:duration_s:=1000.0', '-p', 'simulator_node:mode:=realtime')
    probe.wait_matched(ARRAY)                # read latest-only (volatile): an array sent before the match is lost

    def applied(tau):
        return lambda js: np.array_equal(m.joint_vector(js, 'effort', NAMES), tau)

    a = np.array([10.0, -20.0, 30.0, -4.0, 5.0, -6.0])
    b = -2.0 * a
    probe.publish_until(ARRAY, m.make_float64_array(a[ORDER]), '/joint_states', applied(a))
    probe.publish_until(ARRAY, m.make_float64_array(b[ORDER]), '/joint_states', applied(b))
    nan = b[ORDER].copy()
    nan[0] = np.nan
    probe.publish_acked(ARRAY, m.make_float64_array(nan))
    st = probe.wait_for('/simulator/status', lambda x: _drops(m, _status(m, x, 'vslam_simulator')).get(
        f'{ARRAY}:malformed', 0) == 1)
    vals = _status(m, st, 'vslam_simulator')
    assert vals['command_interface'] == 'forward_command'
    assert vals['command_age_max_steps'] == 'nan' and vals['stale_command_steps'] == 'nan'   # no stamp: no age
    n = len(probe.received['/joint_states'])
    probe.wait_until(lambda: len(probe.received['/joint_states']) > n + 20, 'later joint states')
    later = probe.received['/joint_states'][n:]
    assert all(applied(b)(js) for js in later)           # the NaN array never applied: b stays the newest valid


# --------------------------------------------------------------------------- controller_node (a probe plays the rest)
def _intrusion(msg, node, topic):
    for st in msg.status:
        level = st.level[0] if isinstance(st.level, bytes) else int(st.level)
        vals = {kv.key: kv.value for kv in st.values}
        if st.name == node and level == 2 and vals.get('topic') == topic \
                and vals.get('intrusion_kind') == 'conflicting_message':
            return vals
    return None


def test_controller_reads_shuffled_joint_states_with_an_extra_joint_and_answers_in_the_joints_order(probe):
    """lockstep, forward_command, /**.joints shuffled. Odd steps list the joints shuffled, with a gripper finger the
    model does not have (NaN values, as joint_state_broadcaster writes them for a missing interface) and a NaN
    effort on an arm joint: every answer equals, bit for bit, the offline controller's torque for the model-order
    state, in the joints order. Last: a state ahead of the controller's answers is an intrusion (safe mode)."""
    from vslam_control.contract.topics import CONTROLLER_STATUS

    m = probe.m
    probe.start('controller_node', '-p', 'command_interface:=forward_command', '-p', f'joints:={ROS_LIST}')
    scn = load_scenario('paper.yaml')
    robot = build_robot(scn)
    dt = scn.control_dt
    ctl = None
    rng = np.random.default_rng(7)
    extra = ['finger_joint']
    n_steps = 25

    def state(k, q, dq, effort):
        if k % 2 == 0:
            return m.make_joint_state(k * MS, NAMES, q, dq, effort)
        names = [NAMES[i] for i in ORDER][::-1]
        idx = [NAMES.index(n) for n in names]
        eff = effort[idx].copy()
        eff[2] = np.nan                              # "not reported" for one arm joint
        return m.make_joint_state(k * MS, names[:3] + extra + names[3:], np.r_[q[idx][:3], np.nan, q[idx][3:]],
                                  np.r_[dq[idx][:3], np.nan, dq[idx][3:]], np.r_[eff[:3], np.nan, eff[3:]])

    for k in range(n_steps):
        q = Q0 + rng.normal(size=6) * 0.01
        dq = rng.normal(size=6) * 0.01
        effort = rng.normal(size=6) * 100.0
        R, p = robot.camera_pose(q)
        p_hat = p + rng.normal(size=3) * 0.01
        if ctl is None:
            ctl = build_controller(scn, robot, q)
        if k % 10 == 0:
            ctl.note_observer_report(1e-9, 24)
            probe.pubs['/vslam/status'].publish(m.make_status(k * MS, 'vslam_observer',
                                                              {'potential': 1e-9, 'measurements': 24}))
        pose = m.make_pose_stamped(k * MS, 'base_link', R, p_hat)
        R_msg, p_msg = m.pose_to_arrays(pose.pose)           # what the node reads (through the quaternion)
        expected = ctl.step(k * dt, q, dq, R_msg, p_msg, dt, robot.kinematics(q, dq)).tau
        probe.pubs['/vslam/pose'].publish(pose)
        probe.pubs['/joint_states'].publish(state(k, q, dq, effort))
        # the next state only once this one is answered, as the simulator does
        probe.wait_until(lambda k=k: len(probe.received[ARRAY]) == k + 1, f"the answer to step {k}")
        got = np.asarray(probe.received[ARRAY][k].data)
        assert np.array_equal(got, expected[ORDER]), (k, got, expected[ORDER])
    st = probe.wait_for('/controller/status', lambda x: _stamp(x) == 20 * MS)
    vals = _status(m, st, CONTROLLER_STATUS)
    assert vals['drops'] == '' and vals['intrusions'] == '0' and vals['safe_mode'] == 'false'
    assert vals['command_interface'] == 'forward_command' and vals['command_joints'] == ','.join(SHUFFLED)

    # The simulator cannot have published step n_steps + 1 before this controller answered n_steps: a state ahead
    # means a command that was not its answer was applied.
    probe.pubs['/joint_states'].publish(m.make_joint_state((n_steps + 1) * MS, NAMES, Q0, np.zeros(6)))
    diag = probe.wait_for('/diagnostics', lambda x: _intrusion(x, 'controller_node', ARRAY) is not None)
    assert 'before this controller answered step' in _intrusion(diag, 'controller_node', ARRAY)['detail']
    R, p = robot.camera_pose(Q0)
    probe.pubs['/vslam/pose'].publish(m.make_pose_stamped(n_steps * MS, 'base_link', R, p))
    probe.pubs['/joint_states'].publish(m.make_joint_state(n_steps * MS, NAMES, Q0, np.zeros(6)))
    st = probe.wait_for('/controller/status', lambda x: _stamp(x) == n_steps * MS)
    vals = _status(m, st, CONTROLLER_STATUS)
    assert vals['safe_mode'] == 'true' and vals['intrusions'] == '1' and ARRAY in vals['intrusion']


# --------------------------------------------------------------------------- units: messages, guard, replay pairing
def _js(names, position, velocity=None, effort=None):
    return SimpleNamespace(name=list(names), position=list(position), velocity=list(velocity or []),
                           effort=list(effort or []))


def test_joint_vector_reads_by_name_ignores_extra_joints_and_refuses_missing_ones():
    from vslam_control.contract.messages import MessageError, joint_vector

    q = np.arange(6) * 0.1 + 0.05
    names = SHUFFLED[:3] + ['finger_joint'] + SHUFFLED[3:]
    values = np.r_[q[ORDER][:3], np.nan, q[ORDER][3:]]
    assert np.array_equal(joint_vector(_js(names, values), 'position', NAMES, ignore_extra=True), q)
    with pytest.raises(MessageError, match='unknown joints'):
        joint_vector(_js(names, values), 'position', NAMES)                 # a command: extra joints are refused
    with pytest.raises(MessageError, match='lacks joints'):
        joint_vector(_js(SHUFFLED[1:], q[ORDER][1:]), 'position', NAMES, ignore_extra=True)
    with pytest.raises(MessageError, match='duplicate'):
        joint_vector(_js(SHUFFLED + ['tilt'], np.r_[q[ORDER], 0.0]), 'position', NAMES, ignore_extra=True)
    with pytest.raises(MessageError, match='values for'):
        joint_vector(_js(names, values[:-1]), 'position', NAMES, ignore_extra=True)
    nan_arm = values.copy()
    nan_arm[0] = np.nan
    with pytest.raises(MessageError, match='not finite'):
        joint_vector(_js(names, nan_arm), 'position', NAMES, ignore_extra=True)
    assert np.isnan(joint_vector(_js(names, nan_arm), 'position', NAMES, ignore_extra=True, nan_ok=True)[ORDER[0]])
    inf_arm = values.copy()
    inf_arm[0] = np.inf
    with pytest.raises(MessageError, match='not finite'):
        joint_vector(_js(names, inf_arm), 'position', NAMES, ignore_extra=True, nan_ok=True)


def test_command_vector_maps_the_joints_order_to_the_model_and_refuses_bad_arrays():
    from vslam_control.contract.messages import MessageError, command_vector, make_float64_array

    tau = np.array([1.0, -2.0, 3.0, -4.0, 5.0, -6.0])
    order = np.array(ORDER)
    assert np.array_equal(command_vector(make_float64_array(tau[ORDER]), order), tau)
    for bad in (tau[:5], np.r_[tau, 0.0], np.zeros(0), np.r_[tau[:5], np.nan], np.r_[np.inf, tau[1:]]):
        with pytest.raises(MessageError):
            command_vector(make_float64_array(bad), order)


def test_an_ambiguous_source_is_not_used_on_an_unstamped_topic():
    """Two publisher endpoints with the controller's name (a restart's old one, within the grace): lockstep uses a
    stamped message (its step checks back it up), never an unstamped array."""
    from vslam_control.ros.intrusion import SourceGuard

    info = [SimpleNamespace(node_name='controller_node', node_namespace='/', endpoint_gid=bytes([i]) * 16)
            for i in (1, 2)]
    graph = SimpleNamespace(get_publishers_info_by_topic=lambda topic: info)
    topics = ('/effort_command', ARRAY)
    guard = SourceGuard(graph, {t: frozenset({'/controller_node'}) for t in topics}, 5.0, lambda i: None,
                        realtime=False)
    for t in topics:
        guard.watch(t, SimpleNamespace(get_publisher_count=lambda: 2, topic_name=t))
    guard.unstamped.add(ARRAY)
    assert guard.source_ok('/effort_command') and not guard.source_ok(ARRAY)
    assert guard.intrusions == []                       # ambiguous within the grace, not an intrusion yet


def _pose_msg(ns):
    header = SimpleNamespace(stamp=SimpleNamespace(sec=ns // 10**9, nanosec=ns % 10**9), frame_id='base_link')
    pose = SimpleNamespace(position=SimpleNamespace(x=1.0, y=2.0, z=3.0),
                           orientation=SimpleNamespace(x=0.0, y=0.0, z=0.0, w=1.0))
    return SimpleNamespace(header=header, pose=pose)


def _status_msg(ns, values):
    header = SimpleNamespace(stamp=SimpleNamespace(sec=0, nanosec=ns), frame_id='')
    st = SimpleNamespace(name='vslam_controller', values=[SimpleNamespace(key=k, value=v) for k, v in values.items()])
    return SimpleNamespace(header=header, status=[st])


def test_the_replay_gives_each_array_the_step_of_the_desired_pose_published_with_it():
    """The i-th array recorded takes the stamp of the i-th desired pose recorded; a controller that answers step 1
    again (a restart replaying its history) leaves a duplicate, a different array for it is a conflicting stamp, and
    arrays without a desired pose are skipped as unpaired with a warning."""
    from vslam_control.recording.bag_validation import ARRAY_COMMANDS, Streams

    assert ARRAY_COMMANDS == ARRAY
    streams = Streams({'control_rate_hz': 1000.0}, 'forward_command')
    status = {'joint_names': ','.join(NAMES), 'command_joints': ','.join(SHUFFLED), 'effort_limits': '1,1,1,1,1,1'}
    streams.add('/controller/status', b's', lambda: _status_msg(0, status))
    tau = {k: np.arange(6) + 10.0 * k for k in range(4)}
    sent = [(0, tau[0]), (1, tau[1]), (2, tau[2]), (1, tau[1]), (1, tau[1] + 1.0), (3, tau[3])]
    for k, t in sent:
        raw = t[ORDER].tobytes()
        streams.add(ARRAY, raw, lambda t=t: SimpleNamespace(data=t[ORDER]))
        streams.add('/controller/desired_pose', b'p%d' % k, lambda k=k: _pose_msg(k * MS))
    streams.add(ARRAY, b'x', lambda: SimpleNamespace(data=np.zeros(6)))       # an array no desired pose came with
    streams.finish()
    kept = streams.kept[ARRAY]
    assert [ns // MS for ns, _ in kept] == [0, 1, 2, 3]
    for (ns, got) in kept:
        assert np.array_equal(got, tau[ns // MS])       # model order again
    assert streams.skipped[ARRAY] == {'duplicate': 1, 'conflicting_stamp': 1, 'unpaired': 1}
    assert any('7 messages on /effort_controller/commands and 6 on /controller/desired_pose' in w
               for w in streams.warnings())
