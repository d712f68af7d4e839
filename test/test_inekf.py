"""The right-invariant EKF baseline: Jacobians, process noise, convergence, and its use as a drop-in estimator."""

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from vslam_control.errors import ConfigError
from vslam_control.method.inekf import InekfConfig, InvariantEKF
from vslam_control.method.lie import exp_so3, hat, left_jacobian_so3, random_rotation, se3_exp
from vslam_control.recording.bag_replay import read_run_log
from vslam_control.scenario.components import build_observer, inekf_config
from vslam_control.scenario.schema import load_scenario
from vslam_control.world.offline_loop import ClosedLoop, run_closed_loop

ROOT = Path(__file__).resolve().parents[1]
SMALL_START = ['observer_node.variant=inekf', 'observer_node.initial_relative_to_truth=true',
               'observer_node.initial_position=[0.3, -0.2, 0.1]', 'observer_node.initial_rpy=[0.3, -0.2, 0.25]']


def _left_exp(xi, R, p, eta):
    """exp(ξ) X on SE_{1+n}(3)."""
    rc, jl = exp_so3(xi[:3]), left_jacobian_so3(xi[:3])
    return rc @ R, rc @ p + jl @ xi[3:6], rc @ eta + jl @ xi[6:].reshape(-1, 3).T


def test_innovation_jacobians_match_finite_differences(rng):
    """z(X̂ = exp(ξ)X) = Hξ + O(‖ξ‖²) for landmark, anchor and direction rows."""
    a = rng.normal(size=(3, 3)) * 2
    d = np.array([[0.0, 0.0, 1.0]])
    cfg = InekfConfig(anchor_ids=(100, 101, 102), anchor_positions=a, directions=d)
    R, p = random_rotation(rng), rng.normal(size=3)
    eta = rng.normal(size=(3, 4)) * 2
    ids = np.array([0, 1, 2, 3])
    ekf = InvariantEKF(cfg, R, p)
    ekf.correct(0.0, ids, (eta.T - p) @ R)                    # first sighting: the map is initialised exactly
    np.testing.assert_allclose(ekf.state.eta, eta, atol=1e-12)
    y, b, bd = (eta.T - p) @ R, (a - p) @ R, d @ R
    for scale in (1e-4, 1e-5):
        xi = rng.normal(size=6 + 12) * scale
        Rh, ph, eh = _left_exp(xi, R, p, eta)
        z_map = (y @ Rh.T - (eh.T - ph)).reshape(-1)
        z_anc = (b @ Rh.T - (a - ph)).reshape(-1)
        z_dir = (bd @ Rh.T - d).reshape(-1)
        h_map = np.zeros((12, 18))
        for i in range(4):
            h_map[3 * i:3 * i + 3, 3:6] = np.eye(3)
            h_map[3 * i:3 * i + 3, 6 + 3 * i:9 + 3 * i] = -np.eye(3)
        h_anc = np.vstack([np.hstack((-hat(aj), np.eye(3), np.zeros((3, 12)))) for aj in a])
        h_dir = np.hstack((-hat(d[0]), np.zeros((3, 15))))
        for z, h in ((z_map, h_map), (z_anc, h_anc), (z_dir, h_dir)):
            assert np.max(np.abs(z - h @ xi)) < 50 * scale ** 2


def _dense_process_noise(ekf: InvariantEKF, twists, dt):
    """Oracle: P += dt² G Q Gᵀ each step, G the (6+3n)×6 block of Ad_X̂ acting on the body-twist noise."""
    cfg = ekf.cfg
    P = ekf.P.copy()
    R, p, eta = ekf.state.R.copy(), ekf.state.p.copy(), ekf.state.eta.copy()
    n = eta.shape[1]
    q = np.diag([cfg.twist_noise_angular ** 2] * 3 + [cfg.twist_noise_linear ** 2] * 3)
    for z in twists:
        g = np.zeros((6 + 3 * n, 6))
        g[0:3, 0:3] = R
        g[3:6, 0:3] = hat(p) @ R
        g[3:6, 3:6] = R
        for i in range(n):
            g[6 + 3 * i:9 + 3 * i, 0:3] = hat(eta[:, i]) @ R
        P = P + dt * dt * g @ q @ g.T
        dr, dp = se3_exp(dt * z)
        p, R = p + R @ dp, R @ dr
    return P


def test_accumulated_process_noise_equals_the_dense_per_step_sum(rng):
    cfg = InekfConfig(twist_noise_angular=0.03, twist_noise_linear=0.02)
    ekf = InvariantEKF(cfg, random_rotation(rng), rng.normal(size=3))
    ekf.correct(0.0, np.arange(5), rng.normal(size=(5, 3)) * 2)
    twists = rng.normal(size=(50, 6))
    expected = _dense_process_noise(ekf, twists, 1e-3)
    for z in twists:
        ekf.propagate(z, 1e-3)
    ekf._add_process_noise()
    np.testing.assert_allclose(ekf.P, expected, rtol=1e-10, atol=1e-16)


def test_converges_from_a_moderate_error_without_noise():
    scn = load_scenario('paper.yaml', SMALL_START)
    loop = ClosedLoop(scn)
    R, p = loop.robot.camera_pose(loop.sim.q)
    ekf = build_observer(scn, (R, p))
    assert isinstance(ekf, InvariantEKF)
    z = np.array([0.05, -0.1, 0.02, 0.03, 0.01, -0.02])
    for k in range(5000):
        if k % 10 == 0:
            ids, pts = loop.camera.measure(R, p, k * 1e-3)
            ekf.correct(k * 1e-3, ids, pts)
        ekf.propagate(z, 1e-3)
        dr, dp = se3_exp(1e-3 * z)
        p, R = p + R @ dp, R @ dr
    # From 0.37 m / 0.45 rad. A Kalman filter averages: with a static map the error falls like 1/t, not
    # exponentially as the observer's does (0.36 mm here after 5 s).
    assert np.linalg.norm(ekf.pose[1] - p) < 1e-3 and np.linalg.norm(ekf.pose[0] - R) < 1e-3
    assert np.all(np.linalg.eigvalsh(ekf.P) > 0)                 # Joseph form keeps P SPD


def test_closes_the_loop_offline_as_a_drop_in_estimator():
    res = run_closed_loop(load_scenario('paper.yaml', [*SMALL_START, 'simulator.duration_s=12']))
    err = np.linalg.norm(res.log.p_true - res.log.p_des, axis=1)[res.log.t >= 8.0]
    assert float(np.sqrt(np.mean(err ** 2))) < 1e-3
    assert res.extra['nonfinite_torques'] == 0


def test_observer_node_runs_the_inekf_in_lockstep(tmp_path):
    bag = tmp_path / 'inekf'
    args = ['--set', 'observer_node.variant=inekf']         # the node has no true start pose: the paper's start
    proc = subprocess.run([sys.executable, '-m', 'vslam_control.cli.run', '--composed', '--duration', '1.0',
                           '--bag', str(bag), '--no-metrics', *args], capture_output=True, text=True, timeout=300,
                          cwd=ROOT)
    assert proc.returncode == 0, proc.stderr
    log, _ = read_run_log(bag)
    off = run_closed_loop(load_scenario('paper.yaml', ['observer_node.variant=inekf', 'simulator.duration_s=1.0'])).log
    for f in ('p_hat', 'R_hat', 'tau'):
        assert float(np.max(np.abs(getattr(log, f) - getattr(off, f)))) <= 1e-9, f


def test_invalid_noise_is_a_config_error():
    with pytest.raises(ConfigError) as exc:
        InvariantEKF(InekfConfig(landmark_noise_m=0.0), np.eye(3), np.zeros(3))
    assert exc.value.param == 'observer_node.inekf_landmark_noise_m'
    with pytest.raises(ConfigError):
        load_scenario('paper.yaml', ['observer_node.inekf_initial_position_std_m=-1'])
    assert inekf_config(load_scenario('paper.yaml')).landmark_noise_m > 0


def _gauge_free_run(monkeypatch, guard: bool, frames: int = 1000):
    """No anchors (the map's gauge is never measured) and the largest initial covariance scenario/schema.py allows."""
    if not guard:
        monkeypatch.setattr(InvariantEKF, '_keep_positive_definite', lambda self, floor: None)
    rng = np.random.default_rng(0)
    eta = rng.uniform([4.5, -1.5, 0.3], [6.2, 1.5, 2.7], size=(20, 3))
    R, p = np.eye(3), np.array([0.0, 0.0, 1.0])
    cfg = InekfConfig(initial_rotation_std_rad=10.0, initial_position_std_m=1e3, landmark_noise_m=0.003,
                      twist_noise_angular=0.05, twist_noise_linear=0.05)
    ekf = InvariantEKF(cfg, exp_so3(np.array([0.0, 0.0, 0.5])), p + [0.5, -0.3, 0.2])
    indefinite, min_eig, err = 0, 0.0, 0.0
    for k in range(frames):
        y_true = (eta - p) @ R
        ekf.correct(k * 0.01, np.arange(20), y_true + rng.normal(scale=0.002, size=eta.shape))
        for _ in range(10):
            ekf.propagate(np.zeros(6), 1e-3)
        try:
            np.linalg.cholesky(ekf.P)
        except np.linalg.LinAlgError:
            indefinite += 1
        if k % 4 == 0:
            min_eig = min(min_eig, float(np.min(np.linalg.eigvalsh(ekf.P))))
        if k >= frames - 100:
            # the gauge is free, the geometry relative to the camera is not: the landmarks as the filter predicts
            s = ekf.state
            err = max(err, float(np.max(np.abs((s.eta.T - s.p) @ s.R - y_true))))
    return ekf, indefinite, min_eig, err


def test_a_huge_initial_covariance_on_an_unmeasured_gauge_keeps_p_positive_definite(monkeypatch):
    """P keeps ~(1 km)² along the unmeasured gauge; the Joseph form's round-off, ε·dim·max|P| ≈ 3e-7, exceeds the
    smallest eigenvalues (the well-measured relative directions, ~1e-9). Unguarded, P turned indefinite (down to
    −1.6e-4, far beyond the landmark noise 9e-6) and the relative estimate then jumped by up to 0.2 m over the last
    second; the guard projects P back onto the SPD cone whenever that round-off is not negligible."""
    with monkeypatch.context() as m:
        _, indefinite, min_eig, err = _gauge_free_run(m, guard=False)
    assert indefinite > 100 and min_eig < -1e-5 and err > 0.05          # the failure the guard is for
    ekf, indefinite, min_eig, err = _gauge_free_run(monkeypatch, guard=True)
    assert indefinite == 0 and ekf.covariance_repairs > 0 and ekf.is_finite()
    assert min_eig > -1e-8 and err < 5e-3             # eigvalsh's own round-off is ~ε·max|P| ≈ 5e-9


def test_the_covariance_guard_is_never_reached_on_the_default_path(monkeypatch):
    """With the defaults (and with anchors even at the largest initial covariance) P is bit-identical to the
    unguarded update: the round-off check does not fire, or finds P positive definite."""
    def boom(self, floor):
        raise AssertionError('guard reached')
    scn = load_scenario('paper.yaml', SMALL_START)
    loop = ClosedLoop(scn)
    R, p = loop.robot.camera_pose(loop.sim.q)
    with monkeypatch.context() as m:
        m.setattr(InvariantEKF, '_keep_positive_definite', boom)
        ekf = build_observer(scn, (R, p))
        for k in range(100):
            ekf.correct(k * 1e-2, *loop.camera.measure(R, p, k * 1e-2))
            ekf.propagate(np.zeros(6), 1e-2)
    big = build_observer(load_scenario('paper.yaml', [*SMALL_START, 'observer_node.inekf_initial_rotation_std_rad=10',
                                                      'observer_node.inekf_initial_position_std_m=1000']), (R, p))
    for k in range(100):
        big.correct(k * 1e-2, *loop.camera.measure(R, p, k * 1e-2))
        big.propagate(np.zeros(6), 1e-2)
    assert big.covariance_repairs == 0 and np.all(np.linalg.eigvalsh(big.P) > 0)


def test_integer_initial_stds_give_a_float_covariance():
    ekf = InvariantEKF(InekfConfig(initial_rotation_std_rad=1, initial_position_std_m=2), np.eye(3), np.zeros(3))
    assert ekf.P.dtype == float
    ekf.correct(0.0, np.arange(3), np.eye(3))                     # the landmark block is added in place
    assert ekf.dimension == 15 and np.all(np.isfinite(ekf.P))
