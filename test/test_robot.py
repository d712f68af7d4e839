"""RobotModel (spec §8): long-arm URDF sanity, body Jacobian / J̇q̇ against finite differences, dynamics round trip,
a second robot (UR5) loaded by parameters only, and the ConfigError paths."""

import sysconfig
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from vslam_control.errors import ConfigError
from vslam_control.method import lie
from vslam_control.method.robot import RobotModel

LONG_ARM = Path(__file__).resolve().parents[1] / 'config' / 'robots' / 'long_arm.urdf'
LONG_ARM_JOINTS = ['slew', 'lift', 'tilt', 'wrist_yaw', 'wrist_pitch', 'wrist_roll']
Q0 = np.array([0.0, -0.9, 1.2, 0.0, -0.3, 0.0])  # nominal start documented at the top of long_arm.urdf
UR5_REL = Path('cmeel.prefix/share/example-robot-data/robots/ur_description/urdf/ur5_robot.urdf')


def ur5_path() -> Path | None:
    for key in ('purelib', 'platlib'):
        cand = Path(sysconfig.get_paths()[key]) / UR5_REL
        if cand.is_file():
            return cand
    try:
        import cmeel  # the example-robot-data wheel depends on it

        for base in cmeel.__path__:
            cand = Path(base).parent / UR5_REL
            if cand.is_file():
                return cand
    except ImportError:
        pass
    return None


@pytest.fixture(scope='module')
def arm() -> RobotModel:
    # A non-trivial hand-eye mount so the camera frame differs from tool0 (exercises the added frame).
    return RobotModel(LONG_ARM, 'tool0', camera_xyz=(0.03, -0.02, 0.05), camera_rpy=(0.1, -0.2, -np.pi / 2))


@pytest.fixture(scope='module')
def ur5() -> RobotModel:
    path = ur5_path()
    if path is None:
        pytest.skip(f'example-robot-data UR5 not found (looked for site-packages/{UR5_REL})')
    return RobotModel(path, 'tool0', camera_xyz=(0.0, 0.0, 0.05), camera_rpy=(0.0, 0.0, 0.3))


def pose(robot: RobotModel, q: np.ndarray) -> pin.SE3:
    r, p = robot.camera_pose(q)
    return pin.SE3(r, p)


def twist_fd(robot: RobotModel, q: np.ndarray, dq: np.ndarray, h: float = 1e-5) -> np.ndarray:
    """Central difference of X⁻¹Ẋ: [log(X(q)⁻¹X(q+h dq)) − log(X(q)⁻¹X(q−h dq))]/(2h), in [ω; v]."""
    x0inv = pose(robot, q).inverse()
    plus = pin.log6(x0inv * pose(robot, q + h * dq)).vector
    minus = pin.log6(x0inv * pose(robot, q - h * dq)).vector
    return lie.swap_twist((plus - minus) / (2 * h))


def jdot_dq_fd(robot: RobotModel, q: np.ndarray, dq: np.ndarray, h: float = 1e-5) -> np.ndarray:
    """d/dt (J(q(t)) q̇) at t = 0 along q(t) = q + t q̇, by central difference."""
    jp = robot.kinematics(q + h * dq, dq).J
    jm = robot.kinematics(q - h * dq, dq).J
    return (jp - jm) @ dq / (2 * h)


def random_states(robot: RobotModel, rng: np.random.Generator, count: int):
    """(q, q̇) pairs inside the joint limits (kept 10 % away from them) with moderate speeds."""
    lo, hi = robot.q_lower, robot.q_upper
    span = hi - lo
    for _ in range(count):
        q = lo + span * rng.uniform(0.1, 0.9, size=robot.nv)
        dq = robot.v_max * rng.uniform(-0.8, 0.8, size=robot.nv)
        yield q, dq


def check_jacobian_and_bias(robot: RobotModel, rng: np.random.Generator) -> None:
    for q, dq in random_states(robot, rng, 5):
        k = robot.kinematics(q, dq)
        assert k.J.shape == (6, robot.nv) and k.z.shape == (6,) and k.jdot_dq.shape == (6,)
        np.testing.assert_allclose(k.z, k.J @ dq, atol=1e-14)
        # pose matches camera_pose
        r, p = robot.camera_pose(q)
        np.testing.assert_allclose(k.R, r, atol=1e-14)
        np.testing.assert_allclose(k.p, p, atol=1e-14)
        # body twist [ω; v] (spec §1, §8)
        np.testing.assert_allclose(k.z, twist_fd(robot, q, dq), atol=1e-6)
        # J̇q̇ is the spatial acceleration at q̈ = 0 (spec §8)
        np.testing.assert_allclose(k.jdot_dq, jdot_dq_fd(robot, q, dq), atol=1e-5)
        # ... and the classical one differs by ω×v in the linear part only
        pin.forwardKinematics(robot.model, robot.data, q, dq, np.zeros(robot.nv))
        classical = lie.swap_twist(
            pin.getFrameClassicalAcceleration(robot.model, robot.data, robot.camera_fid, pin.LOCAL).vector
        )
        w, v = k.z[:3], k.z[3:]
        np.testing.assert_allclose(classical[:3], k.jdot_dq[:3], atol=1e-12)
        np.testing.assert_allclose(classical[3:] - k.jdot_dq[3:], np.cross(w, v), atol=1e-10)
        assert np.linalg.norm(np.cross(w, v)) > 1e-3  # the check above is not vacuous


def check_dynamics(robot: RobotModel, rng: np.random.Generator) -> None:
    for q, dq in random_states(robot, rng, 5):
        tau = 0.3 * robot.tau_max * rng.uniform(-1, 1, size=robot.nv)
        ddq = robot.aba(q, dq, tau)
        np.testing.assert_allclose(robot.rnea(q, dq, ddq), tau, rtol=0, atol=1e-8 * max(1.0, np.abs(tau).max()))
        m = robot.mass_matrix(q)
        np.testing.assert_allclose(m, m.T, atol=0)
        assert np.all(np.linalg.eigvalsh(m) > 0)
        np.testing.assert_allclose(robot.rnea(q, np.zeros(robot.nv), np.zeros(robot.nv)), robot.gravity(q), atol=1e-9)
        np.testing.assert_allclose(robot.rnea(q, dq, ddq) - robot.rnea(q, dq, np.zeros(robot.nv)), m @ ddq, atol=1e-6)


# --------------------------------------------------------------------------- long arm
def test_long_arm_structure_and_limits(arm: RobotModel):
    assert arm.nq == arm.nv == 6
    assert arm.joint_names == LONG_ARM_JOINTS
    assert np.all(arm.q_upper > arm.q_lower)
    for lim in (arm.v_max, arm.tau_max, arm.friction.viscous, arm.friction.coulomb):
        assert lim.shape == (6,) and np.all(lim > 0)
    assert np.all(arm.friction.coulomb[3:] <= 2.0)
    assert np.all((arm.friction.coulomb[:3] >= 50.0) & (arm.friction.coulomb[:3] <= 300.0))
    assert np.all(arm.tau_max[:3] >= 1e4) and np.all(arm.tau_max[3:] <= 1e3)
    # q0 well inside the limits
    assert np.all(Q0 - arm.q_lower > 0.25) and np.all(arm.q_upper - Q0 > 0.25)


def test_long_arm_reach(arm: RobotModel, rng):
    tool = arm.model.getFrameId('tool0')

    def radial(q):
        pin.framesForwardKinematics(arm.model, arm.data, q)
        return float(np.linalg.norm(arm.data.oMf[tool].translation[:2]))

    outstretched = radial(np.zeros(6))
    assert 3.2 <= outstretched <= 3.8
    assert all(radial(q) <= outstretched + 1e-9 for q, _ in random_states(arm, rng, 20))


def test_long_arm_q0_pose_looks_forward(arm: RobotModel):
    """At q0 tool0 is 2.5-3.2 m forward, 1.0-1.8 m up, with its +z along base +x (camera facing the wall)."""
    tool = arm.model.getFrameId('tool0')
    pin.framesForwardKinematics(arm.model, arm.data, Q0)
    x = arm.data.oMf[tool]
    assert 2.5 <= x.translation[0] <= 3.2 and abs(x.translation[1]) < 1e-9 and 1.0 <= x.translation[2] <= 1.8
    np.testing.assert_allclose(x.rotation[:, 2], [1.0, 0.0, 0.0], atol=1e-12)
    sv = np.linalg.svd(arm.kinematics(Q0, np.zeros(6)).J, compute_uv=False)
    assert sv.min() > 0.3  # away from singularities


def test_long_arm_camera_mount(arm: RobotModel):
    tool = arm.model.getFrameId('tool0')
    pin.framesForwardKinematics(arm.model, arm.data, Q0)
    mount = pin.SE3(lie.rpy_matrix(np.array([0.1, -0.2, -np.pi / 2])), np.array([0.03, -0.02, 0.05]))
    expected = arm.data.oMf[tool] * mount
    r, p = arm.camera_pose(Q0)
    np.testing.assert_allclose(r, expected.rotation, atol=1e-12)
    np.testing.assert_allclose(p, expected.translation, atol=1e-12)


def test_long_arm_jacobian_and_bias(arm: RobotModel, rng):
    check_jacobian_and_bias(arm, rng)


def test_camera_state_equals_the_full_kinematics(arm: RobotModel, rng):
    # The simulator's cheaper pass (no Jacobian) must publish the same pose and body twist z = J q̇.
    for _ in range(20):
        q = rng.uniform(arm.q_lower, arm.q_upper)
        dq = rng.normal(size=arm.nv)
        kin = arm.kinematics(q, dq)
        R, p, z = arm.camera_state(q, dq)
        np.testing.assert_allclose(R, kin.R, atol=1e-14)
        np.testing.assert_allclose(p, kin.p, atol=1e-14)
        np.testing.assert_allclose(z, kin.J @ dq, atol=1e-11)


def test_long_arm_dynamics(arm: RobotModel, rng):
    check_dynamics(arm, rng)


def test_long_arm_effort_margin(arm: RobotModel):
    """Gravity at q0 is well below τ_max, and even outstretched there is room for 2 m/s² at the tip plus friction."""
    g0 = arm.gravity(Q0)
    assert np.all(np.abs(g0) < 0.5 * arm.tau_max)
    friction = arm.friction.coulomb + arm.friction.viscous * arm.v_max
    for q in (Q0, np.zeros(6)):
        j = arm.kinematics(q, np.zeros(6)).J
        r, _ = arm.camera_pose(q)
        for direction in np.eye(3):
            a = np.r_[np.zeros(3), 2.0 * r.T @ direction]  # 2 m/s² along a base axis, expressed in the body frame
            ddq = np.linalg.lstsq(j, a, rcond=None)[0]
            tau = arm.rnea(q, np.zeros(6), ddq)
            assert np.all(np.abs(tau) + friction < arm.tau_max), (q, direction, tau)


def test_friction_torque(arm: RobotModel):
    dq = np.array([1.0, -1.0, 0.0, 1e-4, -10.0, 0.02])
    f = arm.friction
    np.testing.assert_allclose(f.torque(dq), f.viscous * dq + f.coulomb * np.tanh(dq / f.velocity_scale))
    assert f.torque(np.zeros(6)).tolist() == [0.0] * 6


# --------------------------------------------------------------------------- UR5 by parameters only
def test_ur5_loads_by_parameters(ur5: RobotModel):
    assert ur5.nv == 6 and ur5.joint_names[0] == 'shoulder_pan_joint'
    assert np.all(ur5.tau_max > 0) and np.all(ur5.v_max > 0)


def test_ur5_jacobian_and_bias(ur5: RobotModel, rng):
    check_jacobian_and_bias(ur5, rng)


def test_ur5_dynamics(ur5: RobotModel, rng):
    check_dynamics(ur5, rng)


# --------------------------------------------------------------------------- errors
def test_missing_file_is_a_config_error(tmp_path):
    with pytest.raises(ConfigError, match='robot_file') as err:
        RobotModel(tmp_path / 'nope.urdf', 'tool0')
    assert err.value.param == 'robot_file' and 'no such file' in str(err.value)


def test_unknown_frame_is_a_config_error():
    with pytest.raises(ConfigError, match='ee_frame') as err:
        RobotModel(LONG_ARM, 'flange_typo')
    assert err.value.param == 'ee_frame' and "'flange_typo'" in str(err.value) and 'tool0' in str(err.value)


def test_continuous_joint_is_rejected(tmp_path):
    revolute = '<joint name="wrist_roll" type="revolute">'
    text = LONG_ARM.read_text().replace(revolute, revolute.replace('revolute', 'continuous'))
    path = tmp_path / 'continuous.urdf'
    path.write_text(text)
    with pytest.raises(ConfigError, match='robot_file') as err:
        RobotModel(path, 'tool0')
    assert 'nq=7' in str(err.value)
