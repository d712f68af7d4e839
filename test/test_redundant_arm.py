"""Redundant arms and locked joints (issue 14): the null-space posture task of the controller (spec §8) on the 7-joint
long arm, and joints removed from the model with ``locked_joints`` (pin.buildReducedModel).

The closed-loop runs are short (5 s simulated, the offline ClosedLoop): the observer starts at the truth, so the
start-up hold releases at once, and a 0.3 m square is drawn from 0.5 s to 4.5 s with 1 s per side.
"""

from pathlib import Path

import numpy as np
import pytest

from vslam_control.errors import ConfigError
from vslam_control.method.robot import RobotModel
from vslam_control.recording.metrics import compute_metrics
from vslam_control.scenario.components import build_controller, build_robot
from vslam_control.scenario.schema import load_scenario
from vslam_control.world.offline_loop import ClosedLoop

ROOT = Path(__file__).resolve().parents[1]
LONG_ARM = ROOT / 'config' / 'robots' / 'long_arm.urdf'
SHORT = ['simulator.duration_s=5', 'observer.initial_relative_to_truth=true', 'observer.initial_position=[0, 0, 0]',
         'observer.initial_rpy=[0, 0, 0]', 'controller.square_start_s=0.5', 'controller.side_duration_s=1.0',
         'controller.square_side_m=0.3']
Q6 = np.array([0.0, -0.9, 1.2, 0.0, -0.3, 0.0])
Q7 = np.array([0.0, -0.9, 1.2, 0.0, 0.0, -0.3, 0.0])      # redundant.yaml: telescope_roll = 0 after the tilt


def run(config: str, *overrides: str):
    """The run, its metrics and every joint configuration the controller was given."""
    loop = ClosedLoop(load_scenario(config, SHORT + list(overrides)))
    ctl = loop.controller
    real_step, qs = ctl.step, []

    def step(t, q, dq, *args, **kw):
        qs.append(np.array(q))
        return real_step(t, q, dq, *args, **kw)

    ctl.step = step
    res = loop.run()
    return res, compute_metrics(res.log, res.wall_time_s), np.array(qs), loop


def nullspace_distance(robot: RobotModel, qs: np.ndarray, q_posture: np.ndarray, every: int = 20) -> np.ndarray:
    """‖(I − J⁺J)(q − q_posture)‖ along the run (exact pseudo-inverse): how far the joints are from the posture
    along the self-motion, the part of q the camera task does not fix."""
    out = []
    for q in qs[::every]:
        J = robot.kinematics(q, np.zeros(robot.nv)).J
        n = np.eye(robot.nv) - np.linalg.pinv(J) @ J
        out.append(np.linalg.norm(n @ (q - q_posture)))
    return np.array(out)


@pytest.fixture(scope='module')
def six():
    return run('paper.yaml')


@pytest.fixture(scope='module')
def seven():
    return run('redundant.yaml')


@pytest.fixture(scope='module')
def seven_without_posture():
    return run('redundant.yaml', 'controller.nullspace_stiffness=0')


# --------------------------------------------------------------------------- the 7-joint arm
def test_seven_joint_arm_has_the_six_joint_geometry_at_q0():
    r6, r7 = build_robot(load_scenario('paper.yaml')), build_robot(load_scenario('redundant.yaml'))
    assert r7.nv == 7 and r7.joint_names[3] == 'telescope_roll'
    (R6, p6), (R7, p7) = r6.camera_pose(Q6), r7.camera_pose(Q7)
    assert np.abs(R6 - R7).max() < 1e-12 and np.abs(p6 - p7).max() < 1e-12
    s = np.linalg.svd(r7.kinematics(Q7, np.zeros(7)).J, compute_uv=False)
    assert len(s) == 6 and s[-1] > 0.5                     # full rank 6: a one-dimensional self-motion


def test_seven_joint_arm_tracks_the_square_as_well_as_the_six_joint_arm(six, seven):
    """Measured: RMS 2.62e-5 m (7 joints) against 2.74e-5 m (6 joints), orientation 0.0048° against 0.0051°."""
    m6, m7 = six[1]['tracking'], seven[1]['tracking']
    assert m7['rms_position_error_m'] <= max(1.5 * m6['rms_position_error_m'], 1e-6)
    assert m7['rms_position_error_m'] < 5e-5 and m7['max_position_error_m'] < 1e-4
    assert m7['rms_orientation_error_deg'] <= max(1.5 * m6['rms_orientation_error_deg'], 1e-4)
    assert m7['final_position_error_m'] < 1e-5
    loop = seven[3]
    assert loop.sim.velocity_clamps == 0 and loop.sim.limit_hits == 0 and loop.controller.saturated_steps == 0
    assert loop.controller.raw_nonfinite_count == 0


def test_posture_task_bounds_the_nullspace_drift(seven, seven_without_posture):
    """Along the square the minimum-norm q̈* = J⁺(a − J̇q̇) leaves the self-motion free: without the posture task
    the joints end the square 0.08 rad (along the self-motion) from where they started although the camera is
    back at its start corner, and were 0.10 rad away on the way. With it (k_p = 25, critically damped): 0.006 rad
    at most and back to the start posture at the end."""
    _, _, qs, loop = seven
    _, _, qs0, loop0 = seven_without_posture
    assert loop.controller.nullspace_gains == (25.0, 10.0) and loop0.controller.nullspace_gains is None
    d = nullspace_distance(loop.robot, qs, qs[0])
    d0 = nullspace_distance(loop0.robot, qs0, qs0[0])
    assert d.max() < 0.02 and d[-1] < 1e-3
    assert d0.max() > 0.05 and d0[-1] > 0.03
    assert d0.max() > 5 * d.max()
    assert np.linalg.norm(qs[-1] - qs[0]) < 1e-3 < 0.03 < np.linalg.norm(qs0[-1] - qs0[0])


@pytest.mark.parametrize('projector', ['damped', 'dynamic'])
def test_nullspace_acceleration_does_not_move_the_camera(projector):
    """J N q̈₀ = 0 for both projectors, so the posture task never changes the commanded camera acceleration."""
    scn = load_scenario('redundant.yaml', [f'controller.nullspace_projector={projector}'])
    robot = build_robot(scn)
    ctl = build_controller(scn, robot, Q7)
    ctl.q_posture = Q7 + 0.1
    rng = np.random.default_rng(7)
    for _ in range(5):
        q = Q7 + rng.uniform(-0.2, 0.2, 7)
        dq = rng.uniform(-0.1, 0.1, 7)
        J = robot.kinematics(q, dq).J
        a = ctl._nullspace_acceleration(q, dq, J, np.linalg.svd(J, compute_uv=False)[-1])
        assert np.linalg.norm(a) > 1e-2
        assert np.linalg.norm(J @ a) < 1e-10 * np.linalg.norm(a)


def test_posture_targets_and_default_damping():
    scn = load_scenario('redundant.yaml', ['controller.nullspace_posture=centre', 'controller.nullspace_stiffness=16'])
    robot = build_robot(scn)
    ctl = build_controller(scn, robot, Q7)
    assert ctl.nullspace_gains == (16.0, 8.0)                      # k_d = 2√k_p
    assert np.array_equal(ctl.q_posture, 0.5 * (robot.q_lower + robot.q_upper))
    ctl = build_controller(load_scenario('redundant.yaml', ['controller.nullspace_damping=3']), robot, Q7)
    assert ctl.nullspace_gains == (25.0, 3.0) and ctl.q_posture is None
    ctl.step(0.0, Q7 + 0.01, np.zeros(7), *robot.camera_pose(Q7), 1e-3)
    assert np.array_equal(ctl.q_posture, Q7 + 0.01)               # start: the first step's q


def test_six_joint_torques_are_bit_identical_whatever_the_posture_parameters():
    """A 6-joint arm has no null space: the task is not evaluated, so the torques do not change by a bit."""
    scn = load_scenario('paper.yaml', ['controller.startup_hold=false'])
    robot = build_robot(scn)
    other = load_scenario('paper.yaml', ['controller.startup_hold=false', 'controller.nullspace_stiffness=400',
                                         'controller.nullspace_damping=3', 'controller.nullspace_posture=centre',
                                         'controller.nullspace_projector=dynamic'])
    a, b = build_controller(scn, robot, Q6), build_controller(other, robot, Q6)
    assert a.nullspace_gains is None and b.nullspace_gains is None
    rng = np.random.default_rng(3)
    R0, p0 = robot.camera_pose(Q6)
    for k in range(50):
        q, dq = Q6 + rng.uniform(-0.05, 0.05, 6), rng.uniform(-0.05, 0.05, 6)
        p_hat = p0 + rng.uniform(-0.01, 0.01, 3)
        ta, tb = (c.step(k * 1e-3, q, dq, R0, p_hat, 1e-3).tau for c in (a, b))
        assert a.holding is False and np.array_equal(ta, tb)


# --------------------------------------------------------------------------- locked joints
FINGERS = """
  <joint name="finger_left" type="prismatic">
    <parent link="tool0"/><child link="finger_left_link"/>
    <origin xyz="0 0.04 0.05" rpy="0 0 0"/><axis xyz="0 1 0"/>
    <limit lower="0" upper="0.04" effort="50" velocity="0.1"/>
  </joint>
  <link name="finger_left_link"/>
  <joint name="finger_right" type="prismatic">
    <parent link="tool0"/><child link="finger_right_link"/>
    <origin xyz="0 -0.04 0.05" rpy="0 0 0"/><axis xyz="0 1 0"/>
    <limit lower="-0.04" upper="-0.01" effort="50" velocity="0.1"/>
  </joint>
  <link name="finger_right_link"/>
</robot>"""
LOCK = 'locked_joints=[finger_left, finger_right]'


@pytest.fixture
def gripper_urdf(tmp_path) -> Path:
    """long_arm.urdf with two massless prismatic fingers after tool0: 8 joints in the file."""
    path = tmp_path / 'long_arm_gripper.urdf'
    path.write_text(LONG_ARM.read_text().replace('</robot>', FINGERS))
    return path


def test_locked_fingers_reduce_to_the_plain_arm(gripper_urdf):
    robot = build_robot(load_scenario('paper.yaml', [f'robot_file={gripper_urdf}', LOCK]))
    plain = build_robot(load_scenario('paper.yaml'))
    assert robot.nv == 6 and robot.joint_names == plain.joint_names
    # default positions: 0 where it is inside the limits, else the middle of them
    assert robot.locked == {'finger_left': 0.0, 'finger_right': -0.025}
    for name in ('tau_max', 'v_max', 'q_lower', 'q_upper'):
        assert np.array_equal(getattr(robot, name), getattr(plain, name))
    R, p = robot.camera_pose(Q6)
    R0, p0 = plain.camera_pose(Q6)
    assert np.abs(R - R0).max() < 1e-12 and np.abs(p - p0).max() < 1e-12


def test_locked_fingers_run_equals_the_plain_arm(gripper_urdf, six):
    """The closed loop with the fingers locked gives the camera poses of the plain arm (first 2 s compared)."""
    res, _, _, _ = run('paper.yaml', f'robot_file={gripper_urdf}', LOCK, 'simulator.duration_s=2')
    plain = six[0].log
    n = len(res.log.t)
    assert n == 2000
    assert np.abs(res.log.p_true - plain.p_true[:n]).max() < 1e-9
    assert np.abs(res.log.R_true - plain.R_true[:n]).max() < 1e-9
    assert np.abs(res.log.tau - plain.tau[:n]).max() < 1e-6 * np.abs(plain.tau[:n]).max()


def test_locked_joints_with_mass_are_merged(tmp_path):
    """A locked finger with mass becomes part of the body before it: the total mass is kept."""
    heavy = FINGERS.replace('<link name="finger_left_link"/>', '<link name="finger_left_link"><inertial>'
                            '<mass value="0.5"/><inertia ixx="1e-4" ixy="0" ixz="0" iyy="1e-4" iyz="0" izz="1e-4"/>'
                            '</inertial></link>')
    path = tmp_path / 'heavy.urdf'
    path.write_text(LONG_ARM.read_text().replace('</robot>', heavy))
    robot = RobotModel(path, 'tool0', locked_joints=['finger_left', 'finger_right'], locked_positions=[0.02, -0.02])
    plain = RobotModel(LONG_ARM, 'tool0')
    mass = sum(i.mass for i in robot.model.inertias)
    assert mass == pytest.approx(sum(i.mass for i in plain.model.inertias) + 0.5, abs=1e-12)
    assert robot.locked == {'finger_left': 0.02, 'finger_right': -0.02}


@pytest.mark.parametrize('overrides,param,needles', [
    (['locked_joints=[finger_left, fingre_right]'], '/**.locked_joints', ["unknown joint 'fingre_right'",
                                                                           'finger_right']),
    ([LOCK, 'locked_positions=[0.01]'], '/**.locked_positions', ['one value per locked joint']),
    ([LOCK, 'locked_positions=[0.01, 0.0]'], '/**.locked_positions', ["joint 'finger_right'", 'outside']),
    (['locked_positions=[0.01]'], '/**.locked_positions', ['locked_joints is empty']),
])
def test_locked_joint_errors_name_the_parameter(gripper_urdf, overrides, param, needles):
    with pytest.raises(ConfigError) as err:
        build_robot(load_scenario('paper.yaml', [f'robot_file={gripper_urdf}'] + overrides))
    assert err.value.param == param
    for needle in needles:
        assert needle in str(err.value), str(err.value)


def test_q0_length_counts_only_the_joints_left(gripper_urdf):
    """q0 has the reduced model's length; the error says which joints are locked."""
    with pytest.raises(ConfigError) as err:
        ClosedLoop(load_scenario('paper.yaml', [f'robot_file={gripper_urdf}', LOCK,
                                                'simulator.q0=[0, -0.9, 1.2, 0, -0.3, 0, 0.01, -0.02]']))
    assert err.value.param == 'simulator_node.q0'
    assert 'needs 6 values' in str(err.value) and 'finger_left' in str(err.value)
    assert 'locked' in str(err.value)


def test_without_locking_the_fingers_are_joints(gripper_urdf):
    """Unlocked, the massless fingers are moving joints that move no mass: a load-time error, not a NaN later."""
    with pytest.raises(ConfigError) as err:
        RobotModel(gripper_urdf, 'tool0')
    assert "joint 'finger_left' moves no mass" in str(err.value)
