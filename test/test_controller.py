"""TaskSpaceController on its own (controller.py): the damped least-squares solve, the non-finite fallback and its
counter, the start-up hold / re-hold / hold timeout, and safe mode on a stale estimate.

Each test builds the controller the way the nodes do (simulation.build_controller on paper.yaml) and checks the
torque against an independent computation made here: robot.rnea with the q̈* the rule in question prescribes.
"""

import math
from types import SimpleNamespace

import numpy as np
import pytest

from vslam_control.method.control_laws import LawOutput
from vslam_control.method.controller import damped_pinv_solve
from vslam_control.scenario.components import build_controller, build_robot
from vslam_control.scenario.schema import load_scenario

Q0 = np.array([0.0, -0.9, 1.2, 0.0, -0.3, 0.0])              # paper.yaml simulator.q0
DQ = np.array([0.02, -0.01, 0.015, 0.03, -0.02, 0.01])
Q_NEAR_SINGULAR = np.array([0.0, -0.9, 0.004, 0.0, -0.3, 0.0])   # tilt ≈ 0: the boom straight, σ_min(J) ≈ 0
DT = 1.0 / 1024.0                                             # exact in binary: t = t0 + k·DT has no rounding


@pytest.fixture
def rng():
    return np.random.default_rng(20240611)


@pytest.fixture(scope='module')
def robot():
    return build_robot(load_scenario('paper.yaml'))


def make_controller(robot, *overrides, q=Q0):
    return build_controller(load_scenario('paper.yaml', list(overrides)), robot, q)


def clip(robot, tau):
    return np.minimum(np.maximum(tau, -robot.tau_max), robot.tau_max)


def numpy_dls(J, b, threshold, lambda_max):
    """Independent damped least squares: x = Jᵀ(JJᵀ + λ²I)⁻¹b, λ² = λ_max²(1 − (σ_min/threshold)²) below it."""
    s_min = np.linalg.svd(J, compute_uv=False)[-1]
    lam2 = lambda_max**2 * (1.0 - (s_min / threshold) ** 2) if s_min < threshold else 0.0
    return J.T @ np.linalg.solve(J @ J.T + lam2 * np.eye(J.shape[0]), b), s_min, lam2


def synthetic_jacobian(singular_values, rng, cols=None):
    m = len(singular_values)
    n = cols or m
    u, _ = np.linalg.qr(rng.normal(size=(m, m)))
    v, _ = np.linalg.qr(rng.normal(size=(n, n)))
    return u @ np.diag(singular_values) @ v[:m, :] if n == m else u @ np.hstack(
        (np.diag(singular_values), np.zeros((m, n - m)))) @ v.T


@pytest.fixture
def eig_calls(monkeypatch):
    """Counts the σ_min computations (np.linalg.eigvalsh): the fast path of damped_pinv_solve makes none."""
    calls = []
    real = np.linalg.eigvalsh

    def spy(a, *args, **kw):
        calls.append(a.shape)
        return real(a, *args, **kw)

    monkeypatch.setattr(np.linalg, 'eigvalsh', spy)
    return calls


# --------------------------------------------------------------------------- (a) damped least squares
def test_fast_path_is_the_exact_inverse_where_it_applies(robot, rng, eig_calls):
    """On the arm's Jacobians away from singularities the one-inverse fast path is taken and equals the damped
    solve (λ = 0 there) to 1e-10; the bound it returns is a true lower bound of σ_min."""
    thr, lam = 0.05, 0.05
    configs = [Q0] + [rng.uniform(robot.q_lower, robot.q_upper) for _ in range(40)]
    checked = 0
    for q in configs:
        J = robot.kinematics(q, np.zeros(6)).J
        if 1.0 / np.linalg.norm(np.linalg.inv(J)) < thr:
            continue                                   # the fast path does not apply here
        b = rng.normal(size=6)
        n_before = len(eig_calls)
        x, bound = damped_pinv_solve(J, b, thr, lam)
        assert len(eig_calls) == n_before, 'fast path expected: no eigenvalue computation'
        ref, s_min, lam2 = numpy_dls(J, b, thr, lam)
        assert lam2 == 0.0
        assert np.linalg.norm(x - ref) <= 1e-10 * max(1.0, np.linalg.norm(ref))
        assert np.linalg.norm(J @ x - b) <= 1e-10 * np.linalg.norm(b)
        assert bound <= s_min * (1 + 1e-12)
        checked += 1
    assert checked >= 20


def test_near_a_singularity_the_general_path_damps(robot, rng, eig_calls):
    """σ_min < threshold: the general path is used with λ > 0, and its value is the damped least squares."""
    thr, lam = 0.05, 0.05
    for tilt in (0.004, 0.001, 0.0):                   # 0.0: exactly singular (the inverse may fail or explode)
        q = Q_NEAR_SINGULAR.copy()
        q[2] = tilt
        J = robot.kinematics(q, np.zeros(6)).J
        b = rng.normal(size=6)
        ref, s_min, lam2 = numpy_dls(J, b, thr, lam)
        assert s_min < thr and lam2 > 0.0
        n_before = len(eig_calls)
        x, s_ret = damped_pinv_solve(J, b, thr, lam)
        assert len(eig_calls) == n_before + 1, 'general path expected'
        assert s_ret == pytest.approx(s_min, abs=1e-7)    # σ_min is exact when λ > 0
        assert np.linalg.norm(x - ref) <= 1e-9 * max(1.0, np.linalg.norm(ref))
        assert np.linalg.norm(x) < 1e3 * np.linalg.norm(b)   # bounded, unlike J⁻¹b


@pytest.mark.parametrize('case', ['fast', 'exact_general', 'damped', 'damped_redundant'])
def test_every_branch_matches_the_numpy_damped_least_squares(rng, eig_calls, case):
    """Synthetic J with chosen singular values reach each branch: fast (1/‖J⁻¹‖_F ≥ thr), general with σ_min ≥ thr
    (λ = 0, exact), damped (σ_min < thr), and a 6×7 (non-square) Jacobian."""
    thr, lam = 0.05, 0.05
    sv = {'fast': [3.0, 2.0, 1.5, 1.0, 0.8, 0.06], 'exact_general': [0.06] * 6,
          'damped': [3.0, 2.0, 1.5, 1.0, 0.8, 0.03], 'damped_redundant': [3.0, 2.0, 1.5, 1.0, 0.8, 0.02]}[case]
    J = synthetic_jacobian(sv, rng, cols=7 if case == 'damped_redundant' else None)
    b = rng.normal(size=6)
    ref, s_min, lam2 = numpy_dls(J, b, thr, lam)
    x, s_ret = damped_pinv_solve(J, b, thr, lam)
    assert len(eig_calls) == (0 if case == 'fast' else 1)
    assert (lam2 > 0) == case.startswith('damped')
    assert np.linalg.norm(x - ref) <= 1e-10 * max(1.0, np.linalg.norm(ref))
    if case != 'fast':
        assert s_ret == pytest.approx(s_min, rel=1e-9)
    if case == 'damped':
        # continuity of λ at the threshold: just above it the solve is undamped, just below barely damped
        J_hi = synthetic_jacobian([3.0, 2.0, 1.5, 1.0, 0.8, thr * (1 + 1e-9)], rng)
        assert numpy_dls(J_hi, b, thr, lam)[2] == 0.0
        assert np.linalg.norm(damped_pinv_solve(J_hi, b, thr, lam)[0] - np.linalg.solve(J_hi, b)) <= 1e-8


def test_the_controller_solves_with_the_damped_inverse_near_a_singularity(robot, monkeypatch):
    """τ = rnea(q, q̇, J⁺(a_cmd − J̇q̇)) + F(q̇) with the configured threshold and λ_max (J⁺ damped here)."""
    ctl = make_controller(robot, 'controller.startup_hold=false', q=Q_NEAR_SINGULAR)
    a_cmd = np.array([0.1, -0.2, 0.05, 0.3, 0.1, -0.2])
    monkeypatch.setattr(ctl.law, 'step', lambda *a, **k: LawOutput(a_cmd.copy(), 0.5, 0, False, np.eye(3),
                                                                    np.zeros(3)))
    q, dq = Q_NEAR_SINGULAR, 0.1 * DQ
    kin = robot.kinematics(q, dq)
    R, p = robot.camera_pose(q)
    out = ctl.step(0.0, q, dq, R, p, 1e-3)
    ddq, s_min, lam2 = numpy_dls(kin.J, a_cmd - kin.jdot_dq, ctl.cfg.dls_threshold, ctl.cfg.dls_lambda_max)
    assert lam2 > 0
    expected = clip(robot, robot.rnea(q, dq, ddq) + ctl.friction.torque(dq))
    np.testing.assert_allclose(out.tau, expected, rtol=1e-9, atol=1e-6)
    undamped = clip(robot, robot.rnea(q, dq, np.linalg.solve(kin.J, a_cmd - kin.jdot_dq)) + ctl.friction.torque(dq))
    assert np.max(np.abs(undamped - expected)) > 1.0      # the test can tell damped from undamped
    assert out.applied == 'law' and not out.nonfinite and ctl.raw_nonfinite_count == 0


# --------------------------------------------------------------------------- (b) non-finite values and the fallback
def _fallback_torque(robot, ctl, q, dq):
    dq0 = np.where(np.isfinite(dq), dq, 0.0)
    return clip(robot, robot.rnea(q, dq0, -ctl.cfg.hold_bandwidth * dq0))


def test_nan_from_the_law_sends_gravity_compensation_plus_damping_and_is_counted(robot, monkeypatch):
    ctl = make_controller(robot, 'controller.startup_hold=false')
    R, p = robot.camera_pose(Q0)
    healthy = ctl.step(0.0, Q0, DQ, R, p, 1e-3)
    assert healthy.applied == 'law' and not healthy.nonfinite and ctl.raw_nonfinite_count == 0
    real_step = ctl.law.step

    def nan_law(*args, **kw):
        out = real_step(*args, **kw)
        a = out.a_cmd.copy()
        a[3] = np.nan
        return LawOutput(a, out.potential, out.mode, True, out.error_R, out.error_p)   # claims a jump, too

    monkeypatch.setattr(ctl.law, 'step', nan_law)
    out = ctl.step(1e-3, Q0, DQ, R, p, 1e-3)
    expected = _fallback_torque(robot, ctl, Q0, DQ)
    np.testing.assert_array_equal(out.tau, expected)
    assert np.all(np.isfinite(out.tau)) and abs(out.tau[1]) > 1000        # still holds the boom up: not zeros
    assert out.nonfinite and out.applied == 'fallback' and math.isnan(out.potential) and not out.jumped
    assert ctl.raw_nonfinite_count == 1 and ctl.nonfinite_count == 1 and ctl.zero_torque_count == 0
    assert ctl.jumps == 0                                                   # the unusable step's jump is not kept
    monkeypatch.setattr(ctl.law, 'step', real_step)
    again = ctl.step(2e-3, Q0, DQ, R, p, 1e-3)
    assert again.applied == 'law' and ctl.raw_nonfinite_count == 1


@pytest.mark.parametrize('variant', ['warped', 'auxiliary'])
def test_a_nan_estimate_uses_the_fallback_and_does_not_poison_the_law(robot, variant):
    """A non-finite estimate: fallback, counted; the next finite step gives exactly what a controller that never saw
    the NaN gives (the auxiliary θ would otherwise stay NaN for good)."""
    over = ('controller.startup_hold=false', f'controller.variant={variant}')
    ctl, twin = make_controller(robot, *over), make_controller(robot, *over)
    R, p = robot.camera_pose(Q0)
    p_off = p + np.array([0.02, -0.03, 0.01])           # some error, so that the law (and θ) is active
    for c in (ctl, twin):
        c.step(0.0, Q0, DQ, R, p_off, 1e-3)
    out = ctl.step(1e-3, Q0, DQ, R * np.nan, p_off, 1e-3)
    np.testing.assert_array_equal(out.tau, _fallback_torque(robot, ctl, Q0, DQ))
    assert out.applied == 'fallback' and ctl.raw_nonfinite_count == 1
    assert math.isfinite(ctl.law.theta) and ctl.law.mode == twin.law.mode
    a, b = ctl.step(2e-3, Q0, DQ, R, p_off, 1e-3), twin.step(2e-3, Q0, DQ, R, p_off, 1e-3)
    assert a.applied == 'law'
    np.testing.assert_array_equal(a.tau, b.tau)
    assert ctl.raw_nonfinite_count == 1 and twin.raw_nonfinite_count == 0


def test_a_nan_joint_position_sends_zeros_instead_of_raising(robot):
    ctl = make_controller(robot, 'controller.startup_hold=false')
    R, p = robot.camera_pose(Q0)
    q = Q0.copy()
    q[2] = np.nan
    out = ctl.step(0.0, q, DQ, R, p, 1e-3)
    np.testing.assert_array_equal(out.tau, np.zeros(6))
    assert out.applied == 'zeros' and ctl.raw_nonfinite_count == 1 and ctl.zero_torque_count == 1


@pytest.mark.filterwarnings('ignore:invalid value encountered:RuntimeWarning')
@pytest.mark.parametrize('holding', [False, True])
def test_a_nan_joint_velocity_keeps_gravity_compensation(robot, holding):
    """Non-finite q̇ (law or hold branch): τ = rnea(q, q̇₀, −ωq̇₀) with q̇₀ = q̇ where finite, 0 elsewhere."""
    ctl = make_controller(robot, f'controller.startup_hold={str(holding).lower()}')
    R, p = robot.camera_pose(Q0)
    dq = DQ.copy()
    dq[4] = np.inf
    out = ctl.step(0.0, Q0, dq, R, p, 1e-3)
    assert out.holding == holding
    np.testing.assert_array_equal(out.tau, _fallback_torque(robot, ctl, Q0, dq))
    assert abs(out.tau[1]) > 1000 and out.applied == 'fallback' and ctl.raw_nonfinite_count == 1


# --------------------------------------------------------------------------- (c) re-hold
def _hold_torque(robot, ctl, q_hold, q, dq):
    w = ctl.cfg.hold_bandwidth
    return clip(robot, robot.rnea(q, dq, w * w * (q_hold - q) - 2.0 * w * dq) + ctl.friction.torque(dq))


def test_rehold_when_the_observer_potential_rises_and_release_when_it_falls(robot):
    ctl = make_controller(robot)
    cfg = ctl.cfg
    assert cfg.hold_release_potential < 0.05 < cfg.rehold_potential < 0.5
    R, p = robot.camera_pose(Q0)
    out = ctl.step(0.0, Q0, DQ, R, p, DT)
    assert out.holding and out.applied == 'hold'                      # start-up hold, no report yet
    ctl.note_observer_report(1e-9, 24)                               # converged: released
    out = ctl.step(DT, Q0, DQ, R, p, DT)
    assert not out.holding and out.applied == 'law' and ctl.hold_release_time == DT and ctl.reholds == 0
    ctl.note_observer_report(0.05, 24)                               # between release and re-hold: keeps going
    assert ctl.step(2 * DT, Q0, DQ, R, p, DT).applied == 'law'

    q1, dq1 = Q0 + 0.01, 2 * DQ                                       # the arm has moved
    ctl.note_observer_report(0.5, 24)                                # diverged (e.g. a restarted observer)
    out = ctl.step(3 * DT, q1, dq1, R, p, DT)
    assert out.holding and out.applied == 'hold' and ctl.reholds == 1 and math.isnan(out.potential)
    np.testing.assert_array_equal(ctl.q_hold, q1)                    # holds where the arm is now
    np.testing.assert_array_equal(out.tau, _hold_torque(robot, ctl, q1, q1, dq1))

    q2, dq2 = q1 + 0.003, -DQ
    ctl.note_observer_report(0.05, 24)                               # hysteresis: not yet converged
    out = ctl.step(4 * DT, q2, dq2, R, p, DT)
    assert out.holding and ctl.reholds == 1
    np.testing.assert_array_equal(ctl.q_hold, q1)                    # latched once, not re-latched every step
    np.testing.assert_array_equal(out.tau, _hold_torque(robot, ctl, q1, q2, dq2))
    ctl.note_observer_report(0.0, 0)                                 # a frame without measurements says nothing
    assert ctl.step(5 * DT, q2, dq2, R, p, DT).holding

    ctl.note_observer_report(1e-7, 24)                               # re-converged: released again
    out = ctl.step(6 * DT, q2, dq2, R, p, DT)
    assert not out.holding and out.applied == 'law' and math.isfinite(out.potential) and ctl.reholds == 1
    assert ctl.hold_release_time == DT                               # the start-up release time is kept


def test_no_rehold_before_the_first_convergence_or_when_disabled(robot):
    ctl = make_controller(robot, 'controller.startup_hold=false')
    R, p = robot.camera_pose(Q0)
    ctl.note_observer_report(5.0, 24)                                # never converged: nothing to fall back from
    assert ctl.step(0.0, Q0, DQ, R, p, DT).applied == 'law' and ctl.reholds == 0
    off = make_controller(robot, 'controller.rehold_potential=0.0')
    off.note_observer_report(1e-9, 24)
    assert not off.step(0.0, Q0, DQ, R, p, DT).holding
    off.note_observer_report(5.0, 24)
    assert not off.step(DT, Q0, DQ, R, p, DT).holding and off.reholds == 0


# --------------------------------------------------------------------------- (d) hold timeout
@pytest.mark.parametrize('t0', [0.0, 100.0])
def test_hold_released_at_hold_max_s_exactly(robot, t0):
    """U never falls below hold_release_potential: the hold ends on the first step with t − t_start ≥ hold_max_s,
    counted from the controller's first step (t0 = 100: a controller node (re)started mid-run)."""
    hold_max = 0.0625                                              # 64 steps of DT, exact in binary
    ctl = make_controller(robot, f'controller.hold_max_s={hold_max}')
    R, p = robot.camera_pose(Q0)
    released = None
    for k in range(80):
        t = t0 + k * DT
        ctl.note_observer_report(1.0, 24)                          # far from converged
        out = ctl.step(t, Q0, np.zeros(6), R, p, DT)
        if not out.holding and released is None:
            released = k
        if released is not None:
            assert not out.holding
    assert released == 64
    assert ctl.hold_release_time == t0 + hold_max and ctl.reholds == 0


# --------------------------------------------------------------------------- (e) safe mode
def test_safe_mode_on_a_stale_estimate_and_back(robot):
    ctl = make_controller(robot, 'controller.startup_hold=false')
    twin = make_controller(robot, 'controller.startup_hold=false')
    timeout = ctl.cfg.estimate_timeout_s
    R, p = robot.camera_pose(Q0)
    p_off = p + np.array([0.0, 0.02, -0.01])
    a = ctl.step(0.0, Q0, DQ, R, p_off, DT)
    twin.step(0.0, Q0, DQ, R, p_off, DT)
    assert not a.safe_mode and a.applied == 'law'
    assert not ctl.step(DT, Q0, DQ, R, p_off, DT, estimate_age_s=timeout).safe_mode     # at the limit: still used
    for k in (2, 3):
        out = ctl.step(k * DT, Q0, DQ, R, p_off, DT, estimate_age_s=timeout + DT)
        assert out.safe_mode and out.applied == 'safe' and not out.nonfinite and math.isnan(out.potential)
        expected = clip(robot, robot.rnea(Q0, DQ, -ctl.cfg.hold_bandwidth * DQ) + ctl.friction.torque(DQ))
        np.testing.assert_array_equal(out.tau, expected)
    assert ctl.raw_nonfinite_count == 0
    back = ctl.step(4 * DT, Q0, DQ, R, p_off, DT, estimate_age_s=0.0)
    ref = twin.step(4 * DT, Q0, DQ, R, p_off, DT)
    assert not back.safe_mode and back.applied == 'law'
    np.testing.assert_array_equal(back.tau, ref.tau)                  # the law resumes as if never interrupted
    # safe mode wins over the hold too: a stale estimate is never acted on, not even through q_hold
    holding = make_controller(robot)
    out = holding.step(0.0, Q0, DQ, R, p, DT, estimate_age_s=1.0)
    assert out.safe_mode and out.applied == 'safe'


# --------------------------------------------------------------------------- the status topic
def test_controller_status_publishes_the_raw_counter(robot, monkeypatch):
    """controller_node's /controller/status carries raw_nonfinite_torques next to nonfinite_torques."""
    from vslam_control.contract import messages as m
    from vslam_control.contract.topics import CONTROLLER_STATUS
    from vslam_control.ros.controller_node import ControllerNode
    from vslam_control.ros.step_clock import StepClock

    scn = load_scenario('paper.yaml', ['controller.startup_hold=false'])
    ctl = build_controller(scn, robot, Q0)

    class Pub:
        def __init__(self):
            self.sent = []

        def publish(self, msg):
            self.sent.append(msg)

        def message(self):
            return None

    node = SimpleNamespace(controller=ctl, mode='lockstep', realtime=False, clock_jump=None, latest_pose_k=0,
                           steps=StepClock(scn), _last_safe=False, origin_ns=0,
                           _last_safe_published=False, _last_holding=None, names=list(robot.joint_names),
                           base_frame='base_link', pub_cmd=Pub(), pub_des=Pub(), pub_status=Pub(),
                           command_order=None, command_interface='joint_state',
                           command_joints=list(robot.joint_names),
                           gate=SimpleNamespace(total=0, summary=lambda: ''), intrusion=None, deactivated=False, report_health=lambda ns, values: None, later=lambda fn: fn(),
                           input_status=lambda: {'dropped_messages': 0, 'drops': '', 'intrusions': 0},
                           get_logger=lambda: SimpleNamespace(warning=print, info=print))
    pose = robot.camera_pose(Q0)
    ControllerNode._compute(node, 0, Q0, DQ, (pose[0] * np.nan, pose[1]))
    vals = m.status_values(node.pub_status.sent[-1], CONTROLLER_STATUS)
    assert vals['raw_nonfinite_torques'] == '1' and vals['nonfinite_torques'] == '1'
    effort = m.joint_vector(node.pub_cmd.sent[-1], 'effort', node.names)
    assert np.all(np.isfinite(effort))
    ControllerNode._compute(node, 10, Q0, DQ, pose)
    assert m.status_values(node.pub_status.sent[-1], CONTROLLER_STATUS)['raw_nonfinite_torques'] == '1'
