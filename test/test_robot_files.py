"""Robot files are checked when they are loaded (robot.py): each bad URDF is one ConfigError naming the key and the
reason, never a numpy error mid-run. Every case is a copy of long_arm.urdf with one defect, written to tmp_path;
some go through the vslam_sim command line (exit 2, exactly one stderr line, no traceback), the rest through
RobotModel / build_robot directly. Also: an empty or all-comments scenario file is an error, and every shipped
scenario and robot file still loads."""

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from vslam_control.errors import ConfigError
from vslam_control.method.robot import RobotModel
from vslam_control.scenario.components import build_robot
from vslam_control.scenario.schema import load_scenario

ROOT = Path(__file__).resolve().parents[1]
LONG_ARM = ROOT / 'config' / 'robots' / 'long_arm.urdf'
TEXT = LONG_ARM.read_text()
YAW_LIMIT = '<limit lower="-2" upper="2" effort="400" velocity="1.5"/>'
PITCH_INERTIA = '<inertia ixx="0.01" ixy="0" ixz="0" iyy="0.0146" iyz="0" izz="0.0146"/>'
PITCH_MASS = '<mass value="8"/>'


def edit(old: str, new: str, text: str = TEXT) -> str:
    assert text.count(old) == 1, old
    return text.replace(old, new)


def write(tmp_path: Path, text: str, name: str = 'bad.urdf') -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def load_error(tmp_path: Path, text: str, **kw) -> ConfigError:
    with pytest.raises(ConfigError) as err:
        RobotModel(write(tmp_path, text), kw.pop('ee_frame', 'tool0'), **kw)
    assert '\n' not in str(err.value)
    return err.value


def drop_inertial(text: str, link: str) -> str:
    head, rest = text.split(f'<link name="{link}">', 1)
    body, tail = rest.split('</link>', 1)
    start, end = body.index('<inertial>'), body.index('</inertial>') + len('</inertial>')
    return head + f'<link name="{link}">' + body[:start] + body[end:] + '</link>' + tail


# --------------------------------------------------------------------------- through the command line
def run_sim(tmp_path: Path, urdf_text: str) -> subprocess.CompletedProcess:
    """vslam_sim on paper.yaml with robot_file: bad.urdf beside the scenario (resolved relative to it)."""
    write(tmp_path, urdf_text)
    scenario = tmp_path / 'scenario.yaml'
    scenario.write_text(edit('robot_file: robots/long_arm.urdf', 'robot_file: bad.urdf',
                             (ROOT / 'config' / 'paper.yaml').read_text()))
    out = tmp_path / 'out'
    proc = subprocess.run([sys.executable, '-m', 'vslam_control.cli.sim', '--config', str(scenario), '--out', str(out),
                           '--quiet'], capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert proc.returncode == 2, proc.stderr
    assert 'Traceback' not in proc.stderr and not out.exists()
    return proc


def test_cli_missing_effort_is_one_line(tmp_path):
    """urdfdom refuses a <limit> without effort with three lines of C++ diagnostics and 'not a valid URDF model';
    the check reads the XML first and names the joint and the attribute."""
    proc = run_sim(tmp_path, edit(YAW_LIMIT, '<limit lower="-2" upper="2" velocity="1.5"/>'))
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith('vslam_sim: error: /**.robot_file: ')
    assert "joint 'wrist_yaw'" in lines[0] and 'no effort attribute' in lines[0]


def test_cli_indefinite_inertia_is_one_line(tmp_path):
    proc = run_sim(tmp_path, edit(PITCH_INERTIA, PITCH_INERTIA.replace('ixy="0"', 'ixy="0.05"')))
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert '/**.robot_file' in lines[0] and "link 'wrist_pitch_link'" in lines[0]
    assert 'not positive definite' in lines[0]


def test_cli_empty_scenario_file_is_one_line(tmp_path):
    scenario = tmp_path / 'empty.yaml'
    scenario.write_text('# nothing but a comment\n\n# and another\n')
    proc = subprocess.run([sys.executable, '-m', 'vslam_control.cli.sim', '--config', str(scenario), '--out',
                           str(tmp_path / 'out')], capture_output=True, text=True, timeout=120)
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2 and len(lines) == 1 and 'empty' in lines[0] and '--config' in lines[0]


BASE_MASS = '<mass value="500"/>'
BASE_IXX = 'ixx="28.3333"'


@pytest.mark.parametrize('text,needle', [
    (edit(PITCH_MASS, ''), "link 'wrist_pitch_link': <inertial> has no <mass>"),
    (edit(BASE_MASS, ''), "link 'base_link': <inertial> has no <mass>"),          # a link that does not move too
    (edit(PITCH_INERTIA, PITCH_INERTIA.replace('ixx="0.01"', 'ixx="nan"')),
     "link 'wrist_pitch_link': ixx='nan' is not finite"),
    (edit(BASE_IXX, 'ixx="nan"'), "link 'base_link': ixx='nan' is not finite"),
    (edit(BASE_MASS, '<mass value="inf"/>'), "link 'base_link': value='inf' is not finite"),
    # a zero-mass, zero-inertia end of the chain: the last joint moves nothing, M(q) is singular everywhere
    (drop_inertial(drop_inertial(TEXT, 'wrist_roll_link'), 'camera_payload').replace(
        '<link name="tool0"/>', '<link name="tool0"><inertial><mass value="0"/><inertia ixx="0" ixy="0" ixz="0" '
        'iyy="0" iyz="0" izz="0"/></inertial></link>'), "joint 'wrist_roll' moves no mass"),
])
def test_cli_missing_mass_non_finite_inertia_and_singular_mass_matrix_are_one_line(tmp_path, text, needle):
    """Issue 28: each is exactly one stderr line naming the robot file's key, exit 2 (run_sim), never urdfdom's
    own lines or a traceback."""
    lines = run_sim(tmp_path, text).stderr.strip().splitlines()
    assert len(lines) == 1, lines
    assert lines[0].startswith('vslam_sim: error: /**.robot_file: ') and needle in lines[0], lines[0]


# --------------------------------------------------------------------------- directly
@pytest.mark.parametrize('text,needles', [
    (edit(YAW_LIMIT, ''), ["joint 'wrist_yaw'", 'has no <limit>']),
    (edit(YAW_LIMIT, '<limit lower="-2" upper="2" effort="400"/>'), ["joint 'wrist_yaw'", 'no velocity attribute']),
    (edit(YAW_LIMIT, '<limit lower="-2" upper="2" effort="0" velocity="1.5"/>'),
     ["joint 'wrist_yaw'", 'effort limit 0 must be > 0']),
    (edit(YAW_LIMIT, '<limit lower="-2" upper="2" effort="400" velocity="0"/>'),
     ["joint 'wrist_yaw'", 'velocity limit 0 must be > 0']),
    (edit(YAW_LIMIT, '<limit lower="-2" upper="2" effort="abc" velocity="1.5"/>'), ["effort='abc' is not a number"]),
    (edit(YAW_LIMIT, '<limit effort="400" velocity="1.5"/>'), ["joint 'wrist_yaw'", 'position limits [0, 0]']),
    (edit(PITCH_INERTIA, ''), ["link 'wrist_pitch_link'", 'has no <inertia>']),
    (edit(PITCH_INERTIA, PITCH_INERTIA.replace('ixx="0.01"', 'ixx="-0.01"')),
     ["link 'wrist_pitch_link'", 'not positive definite']),
    (edit(PITCH_INERTIA, PITCH_INERTIA.replace('ixx="0.01"', 'ixx="0"')),
     ["link 'wrist_pitch_link'", 'not positive definite']),
    (edit(PITCH_MASS, '<mass value="-8"/>'), ["link 'wrist_pitch_link'", 'negative mass']),
    (edit(PITCH_MASS, '<mass value="0"/>'), ["link 'wrist_pitch_link'", 'zero mass with a non-zero']),
    (drop_inertial(drop_inertial(TEXT, 'wrist_roll_link'), 'camera_payload'),
     ["joint 'wrist_roll' moves no mass", 'wrist_roll_link', 'camera_payload']),
    ('<robot name="x"><link name="a"/>', ['not valid XML']),
    ('<sdf version="1.6"/>', ['root element is <sdf>']),
])
def test_bad_robot_file_is_one_config_error(tmp_path, text, needles):
    err = load_error(tmp_path, text)
    assert err.param == 'robot_file'
    for needle in needles:
        assert needle in str(err), str(err)


def test_urdfdom_diagnostics_go_into_the_one_line(tmp_path, capfd):
    """A defect only urdfdom finds (a joint to a link that does not exist): its C++ stderr lines are captured and
    the first reason is put into the error, so nothing else reaches stderr."""
    text = edit('<child link="wrist_pitch_link"/>', '<child link="no_such_link"/>')
    err = load_error(tmp_path, text)
    assert err.param == 'robot_file' and 'cannot parse URDF' in str(err)
    captured = capfd.readouterr()
    assert captured.err == '' and captured.out == ''


def test_what_does_not_move_is_not_checked(tmp_path):
    """The base plate never enters the dynamics: a bad inertia there is accepted; massless links (no <inertial>,
    or an all-zero one as in the UR URDFs) are fine while the body they belong to has mass."""
    base = '<inertia ixx="28.3333" ixy="0" ixz="0" iyy="28.3333" iyz="0" izz="53.3333"/>'
    text = edit(base, base.replace('ixx="28.3333"', 'ixx="-1"'))
    text = edit('<link name="tool0"/>', '<link name="tool0"><inertial><mass value="0"/>'
                '<inertia ixx="0" ixy="0" ixz="0" iyy="0" iyz="0" izz="0"/></inertial></link>', text)
    robot = RobotModel(write(tmp_path, text), 'tool0')
    assert robot.nv == 6


@pytest.mark.parametrize('kw,param,needle', [
    ({'ee_frame': 'base_link'}, 'ee_frame', 'fixed to the base'),
    ({'base_frame': 'no_such_base'}, 'base_frame', "unknown frame 'no_such_base'"),
    ({'base_frame': 'tool0'}, 'base_frame', 'moves with a joint'),
])
def test_bad_frames_are_config_errors(tmp_path, kw, param, needle):
    err = load_error(tmp_path, TEXT, **kw)
    assert err.param == param and needle in str(err), str(err)


def test_base_frame_offset_from_the_root_is_rejected(tmp_path):
    text = edit('</robot>', '<joint name="plate_top_fixed" type="fixed"><parent link="base_link"/>'
                '<child link="plate_top"/><origin xyz="0 0 0.2"/></joint><link name="plate_top"/></robot>')
    err = load_error(tmp_path, text, base_frame='plate_top')
    assert err.param == 'base_frame' and 'offset from the root' in str(err) and 'base_link' in str(err)


def test_scenario_errors_carry_the_shared_section(tmp_path):
    path = write(tmp_path, edit(YAW_LIMIT, '<limit lower="-2" upper="2" effort="-5" velocity="1.5"/>'))
    with pytest.raises(ConfigError) as err:
        build_robot(load_scenario('paper.yaml', [f'robot_file={path}']))
    assert err.value.param == '/**.robot_file' and 'effort limit -5' in str(err.value)
    with pytest.raises(ConfigError) as err:
        build_robot(load_scenario('paper.yaml', ['base_frame=world']))
    assert err.value.param == '/**.base_frame'


@pytest.mark.parametrize('content', ['', '\n\n', '# only a comment\n', '---\n# comment\n'])
def test_empty_scenario_file_is_an_error(tmp_path, content):
    path = tmp_path / 'empty.yaml'
    path.write_text(content)
    with pytest.raises(ConfigError, match='empty') as err:
        load_scenario(path)
    assert err.value.param == '--config'


@pytest.mark.parametrize('name,nv', [('paper.yaml', 6), ('camera.yaml', 6), ('realistic.yaml', 6),
                                     ('redundant.yaml', 7)])
def test_shipped_scenarios_and_robots_still_load(name, nv):
    robot = build_robot(load_scenario(name))
    assert robot.nv == nv and np.all(robot.tau_max > 0) and np.all(robot.v_max > 0)
    assert np.all(robot.q_lower < robot.q_upper)
