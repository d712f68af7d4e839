"""The simulated world's truth where it differs from what the nodes are told (issue 27, the calibration rehearsal):
the true camera mount, the true anchors and the camera's true clock offset, offline and in a lockstep run; and the
calibration motion (CalibrationTrajectory)."""

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from vslam_control.errors import ConfigError
from vslam_control.method.lie import exp_so3, log_so3, rotation_angle
from vslam_control.method.trajectory import CalibrationTrajectory
from vslam_control.recording.metrics import compute_metrics, error_series
from vslam_control.scenario.components import camera_offset_steps, mount_error
from vslam_control.scenario.schema import load_scenario
from vslam_control.world.offline_loop import ClosedLoop, run_closed_loop

ROOT = Path(__file__).resolve().parents[1]
TOLD_RPY = [0.0, 0.0, -math.pi / 2]             # paper.yaml's and camera.yaml's camera_rpy
MOUNT = ['simulator_node.true_camera_xyz=[0.003,-0.004,0.0]',                 # 5 mm
         f'simulator_node.true_camera_rpy=[{math.radians(1.0)!r},0.0,{TOLD_RPY[2]!r}]']   # 1 deg about camera x


def anchors_with_error(cfg='paper.yaml'):
    a = list(load_scenario(cfg).value('/**', 'anchor_positions'))
    a[4] += 0.006
    a[5] += 0.008                                                     # anchor 101: 10 mm
    return [f'landmark_node.true_anchor_positions={json.dumps(a)}']


def test_the_truth_told_explicitly_is_bit_identical_to_none():
    short = ['simulator_node.duration_s=2.0']
    told = load_scenario('paper.yaml')
    same = [f"simulator_node.true_camera_xyz={told.value('/**', 'camera_xyz')}",
            f"simulator_node.true_camera_rpy={told.value('/**', 'camera_rpy')!r}",
            f"landmark_node.true_anchor_positions={told.value('/**', 'anchor_positions')}",
            '/**.camera_clock_offset_s=0.0']
    a = run_closed_loop(load_scenario('paper.yaml', short)).log
    b = run_closed_loop(load_scenario('paper.yaml', short + same)).log
    for f in ('p_true', 'R_true', 'p_hat', 'R_hat', 'p_des', 'tau'):
        assert np.array_equal(getattr(a, f), getattr(b, f)), f


@pytest.mark.parametrize('override, param', [
    ('simulator_node.true_camera_xyz=[0.0,0.0]', 'simulator_node.true_camera_xyz'),
    ('simulator_node.true_camera_rpy=[0.0]', 'simulator_node.true_camera_rpy'),
    ('landmark_node.true_anchor_positions=[5.0,-1.0,0.5]', 'landmark_node.true_anchor_positions'),
    ('controller_node.calibration_poses=27', 'controller_node.calibration_poses'),
    ('controller_node.trajectory=circle', 'controller_node.trajectory'),
])
def test_bad_truth_and_motion_keys_are_one_line_errors(override, param):
    with pytest.raises(ConfigError) as exc:
        load_scenario('paper.yaml', [override])
    assert exc.value.param == param and '\n' not in str(exc.value)


@pytest.mark.parametrize('offset', ['0.0405', '-0.04'])
def test_an_offset_off_the_step_grid_or_negative_is_refused_offline(offset):
    scn = load_scenario('paper.yaml', [f'/**.camera_clock_offset_s={offset}'])      # realtime takes any value
    with pytest.raises(ConfigError) as exc:
        ClosedLoop(scn)
    assert exc.value.param == '/**.camera_clock_offset_s' and '\n' not in str(exc.value)


def test_a_mount_error_offsets_the_true_camera_from_the_told_one_by_the_mount():
    """Held at q0 (before the start-up hold is released) the true camera is off the reference, the told camera's
    start pose, by exactly the mount error: 5 mm and 1 deg. The observer estimates the camera that sees the
    landmarks, the true one, and the controller drives that estimate: once released, the true camera tracks the
    square (the told model's Jacobian and twist, 1 deg off, cost little)."""
    scn = load_scenario('paper.yaml', MOUNT)
    loop = ClosedLoop(scn)
    assert loop.world_robot is not loop.robot
    r_t, p_t = loop.robot.camera_pose(loop.sim.q)
    r_w, p_w = loop.world_robot.camera_pose(loop.sim.q)
    assert np.linalg.norm(r_t.T @ (p_w - p_t)) == pytest.approx(0.005, abs=1e-12)
    assert math.degrees(rotation_angle(r_t.T @ r_w)) == pytest.approx(1.0, abs=1e-6)
    log = loop.run().log
    err = error_series(log)
    assert err['position_tracking_m'][0] == pytest.approx(0.005, abs=1e-9)
    assert err['orientation_tracking_deg'][0] == pytest.approx(1.0, abs=1e-6)
    m = compute_metrics(log)['tracking']
    assert m['rms_position_error_m'] < 2e-3 and m['rms_orientation_error_deg'] < 0.05, m
    told = compute_metrics(run_closed_loop(load_scenario('paper.yaml')).log)['tracking']
    assert m['rms_position_error_m'] > 3 * told['rms_position_error_m'], (m, told)


def test_an_anchor_error_biases_the_estimate():
    short = ['simulator_node.duration_s=7.0']
    told = run_closed_loop(load_scenario('paper.yaml', short)).log
    wrong = run_closed_loop(load_scenario('paper.yaml', short + anchors_with_error())).log
    e_told = error_series(told)['position_estimation_m']
    e_wrong = error_series(wrong)['position_estimation_m']
    assert e_told[-1] < 1e-6
    # one of four anchors 10 mm off: a steady bias of a millimetre or more (1.5 mm measured), not a slow convergence
    assert 1e-3 < e_wrong[-1] < 10e-3, e_wrong[-1]
    assert e_wrong[5000] == pytest.approx(e_wrong[-1], rel=0.05)


def test_a_time_offset_shows_the_pose_of_40_ms_earlier_in_every_frame():
    """The ideal sensor's frame stamped k measures the true points from the true pose of step k − 40."""
    scn = load_scenario('paper.yaml', ['simulator_node.duration_s=10.0', '/**.camera_clock_offset_s=0.04',
                                       'controller_node.square_start_s=8.5'])
    loop = ClosedLoop(scn)
    seen = []
    measure = loop.camera.measure

    def record(R, p, t):
        ids, pts = measure(R, p, t)
        seen.append((int(round(t / scn.control_dt)), ids, pts))
        return ids, pts
    loop.camera.measure = record
    log = loop.run().log
    moving = 0
    index = {int(i): j for j, i in enumerate(loop.camera.ids)}
    for k, ids, pts in seen:
        j = max(k - 40, 0)
        expect = (loop.camera.positions[[index[int(i)] for i in ids]] - log.p_true[j]) @ log.R_true[j]
        np.testing.assert_allclose(pts, expect, rtol=0, atol=1e-12)
        now = (loop.camera.positions[[index[int(i)] for i in ids]] - log.p_true[k]) @ log.R_true[k]
        moving += bool(np.max(np.abs(now - pts)) > 1e-3)
    assert len(seen) == 1000 and moving > 10      # the square's first side: frames 40 ms old differ by > 1 mm


def test_a_time_offset_lags_the_tracking_by_the_velocity_times_the_offset():
    m = compute_metrics(run_closed_loop(load_scenario('paper.yaml', ['/**.camera_clock_offset_s=0.04'])).log)
    # peak speed on a side: 1.875 · 0.5 m / 2.5 s = 0.375 m/s; 40 ms of it: 15 mm
    assert 0.012 < m['tracking']['max_position_error_m'] < 0.018, m['tracking']


def test_the_told_offset_takes_the_lag_out_offline():
    """observer_node.camera_time_offset_s (what vslam_calibrate mount writes) applies offline too: told the true
    40 ms, the frames are applied at their exposure and the lag is gone; a calibrated 40.4 ms rounds to the same
    40 steps; a negative offset is one line."""
    true = ['/**.camera_clock_offset_s=0.04']
    told = compute_metrics(run_closed_loop(load_scenario('paper.yaml', true + [
        'observer_node.camera_time_offset_s=0.04'])).log)['tracking']
    assert told['max_position_error_m'] < 1e-3, told            # untold: 12-18 mm (the test above)
    rounded = compute_metrics(run_closed_loop(load_scenario('paper.yaml', true + [
        'observer_node.camera_time_offset_s=0.0404'])).log)['tracking']
    assert rounded['max_position_error_m'] == told['max_position_error_m']
    with pytest.raises(ConfigError) as info:
        ClosedLoop(load_scenario('paper.yaml', ['observer_node.camera_time_offset_s=-0.01']))
    assert info.value.param == 'observer_node.camera_time_offset_s'


# --------------------------------------------------------------------------- the calibration motion
def test_the_calibration_motion_is_smooth_and_its_twist_is_the_derivative_of_its_pose():
    r0 = exp_so3(np.array([0.3, -0.2, 1.0]))
    traj = CalibrationTrajectory(r0, np.array([3.0, 0.2, 1.3]), 12, math.radians(20.0), 0.03, 2.0, 1.5, 1.0)
    assert traj.window == (2.0, 2.0 + 13 * 2.5)
    h = 1e-6
    for t in np.linspace(1.9, traj.window[1] + 0.1, 400):
        a, b, c = traj.sample(t - h), traj.sample(t), traj.sample(t + h)
        w = log_so3(a.R.T @ c.R) / (2 * h)
        v = b.R.T @ (c.p - a.p) / (2 * h)
        np.testing.assert_allclose(b.z, np.r_[w, v], atol=1e-6)
        np.testing.assert_allclose(b.z_dot, (c.z - a.z) / (2 * h), atol=1e-4)
    # the poses: 20 deg from the start about 12 distinct axes, at most 3 cm away; each held for the dwell
    angles = [math.degrees(rotation_angle(r0.T @ r)) for r in traj.rotations[1:-1]]
    np.testing.assert_allclose(angles, 20.0, atol=1e-9)
    axes = np.array([log_so3(r0.T @ r) for r in traj.rotations[1:-1]])
    assert len({tuple(np.round(x / np.linalg.norm(x), 6)) for x in axes}) == 12
    assert np.max(np.linalg.norm(traj.positions - traj.positions[0], axis=1)) <= 0.03 + 1e-12
    for (t0, t1), r, p in zip(traj.pose_times(), traj.rotations[1:], traj.positions[1:]):
        for t in (t0, 0.5 * (t0 + t1), t1 - 1e-9):
            ref = traj.sample(t)
            assert np.array_equal(ref.R, r) and np.array_equal(ref.p, p) and not np.any(ref.z)


def test_the_calibration_motion_stays_within_the_arms_limits_offline():
    """paper.yaml's arm doing the motion of config/calibration.yaml (ideal sensor): tracked to a fraction of a
    millimetre, no torque saturates, joints stay within their position and velocity limits."""
    scn = load_scenario('paper.yaml', ['controller_node.trajectory=calibration', 'controller_node.calibration_poses=12',
                                       'controller_node.calibration_rotation_deg=20', 'controller_node.calibration_start_s=4',
                                       'controller_node.calibration_move_s=1.5', 'simulator_node.duration_s=37'])
    loop = ClosedLoop(scn)
    q, dq = [], []
    step = loop.sim.step

    def record(tau):
        q.append(loop.sim.q.copy())
        dq.append(loop.sim.dq.copy())
        step(tau)
    loop.sim.step = record
    m = compute_metrics(loop.run().log)
    q, dq, robot = np.array(q), np.array(dq), loop.robot
    assert m['tracking']['window_s'] == [4.0, 36.5]
    assert m['tracking']['rms_position_error_m'] < 1e-3 and m['torque']['saturated_fraction'] == 0.0, m
    assert np.all(q.min(0) > robot.q_lower + 0.1) and np.all(q.max(0) < robot.q_upper - 0.1)
    assert np.all(np.abs(dq).max(0) < 0.8 * robot.model.velocityLimit), np.abs(dq).max(0)
    # it turns the camera by 20 deg: the wrist moves by about that much
    assert np.max(np.ptp(q[:, 3:], axis=0)) > math.radians(20.0)


# --------------------------------------------------------------------------- lockstep
@pytest.mark.alone
@pytest.mark.parametrize('told_offset', [0.0, 0.04], ids=['untold', 'told'])
def test_lockstep_with_every_truth_error_reproduces_the_offline_loop(tmp_path, told_offset):
    """config/calibration.yaml (the camera path, the mount, anchor and clock errors on), composed lockstep, without
    the start-up hold so that the arm moves at once (the clock offset shows): the offline loop to 1e-9, with the
    observer told the clock offset or not (observer_node applies it at the exposure as the offline loop does)."""
    from vslam_control.recording.bag_replay import read_run_log

    sets = ['simulator_node.duration_s=1.0', 'controller_node.startup_hold=false',
            f'observer_node.camera_time_offset_s={told_offset}']
    bag = tmp_path / 'truth'
    proc = subprocess.run([sys.executable, '-m', 'vslam_control.cli.run', '--config', 'config/calibration.yaml',
                           '--composed', '--bag', str(bag), '--no-metrics', *[a for s in sets for a in ('--set', s)]],
                          capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr
    scn = load_scenario(ROOT / 'config' / 'calibration.yaml', sets)
    assert mount_error(scn) and camera_offset_steps(scn) == 40
    off = run_closed_loop(scn).log
    log, _ = read_run_log(bag)
    assert len(log.t) == len(off.t) == 1000
    for f in ('p_true', 'R_true', 'p_hat', 'R_hat', 'p_des', 'R_des', 'tau'):
        diff = float(np.max(np.abs(getattr(log, f) - getattr(off, f))))
        assert diff <= 1e-9, f'{f} differs by {diff}'
    # the arm moved: 40 ms of it is far more than 1e-9
    assert np.max(np.linalg.norm(np.diff(off.p_true[::40], axis=0), axis=1)) > 1e-4
