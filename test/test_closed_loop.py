"""Closed-loop thresholds of issue 2, measured on the two shipped scenarios with the offline loop."""

import math

import numpy as np
import pytest

from vslam_control.method.lie import rotation_angle
from vslam_control.recording.metrics import compute_metrics, error_series
from vslam_control.scenario.schema import load_scenario
from vslam_control.world.offline_loop import ClosedLoop, run_closed_loop


@pytest.fixture(scope='module')
def paper():
    loop = ClosedLoop(load_scenario('paper.yaml'))
    res = loop.run()
    return res, compute_metrics(res.log, res.wall_time_s), loop.controller


def test_paper_tracking_and_estimation_thresholds(paper):
    res, m, ctl = paper
    side = 0.5
    assert m['tracking']['rms_position_error_m'] <= min(1e-3, 0.002 * side)
    assert m['tracking']['final_orientation_error_deg'] <= 0.05
    assert m['estimation']['position_error_at_window_start_m'] <= 1e-3
    assert m['estimation']['rotation_error_at_window_start_fro'] <= 1e-3
    assert m['jumps']['observer'] >= 1          # the 120° start is beyond the reach of the flow alone
    # counted on the law's output and the computed torque, before the fallback/clip (the log is sanitised)
    assert ctl.raw_nonfinite_count == 0 and res.extra['nonfinite_torques'] == 0


def test_paper_run_draws_the_square(paper):
    res, _, _ = paper
    log = res.log
    lo, hi = log.window
    mask = (log.t >= lo) & (log.t <= hi)
    span = log.p_true[mask].max(0) - log.p_true[mask].min(0)
    assert span[1] == pytest.approx(0.5, abs=2e-3) and span[2] == pytest.approx(0.5, abs=2e-3)
    assert span[0] < 2e-3


def test_startup_hold_keeps_the_arm_still_until_the_observer_converged(paper):
    res, m, _ = paper
    hold = m['startup_hold']
    assert hold['release_time_s'] is not None and hold['release_time_s'] < res.log.window[0]
    assert hold['max_position_error_before_window_m'] < 1e-3
    # without the hold the controller acts on the unconverged estimate: the arm swings and saturates
    res2 = run_closed_loop(load_scenario('paper.yaml', ['controller.startup_hold=false', 'simulator.duration_s=6']))
    e = error_series(res2.log)
    assert e['position_tracking_m'].max() > 0.1


def test_realistic_tracking_threshold():
    loop = ClosedLoop(load_scenario('realistic.yaml'))
    res = loop.run()
    m = compute_metrics(res.log, res.wall_time_s)
    assert m['tracking']['rms_position_error_m'] <= 5e-3
    assert loop.controller.raw_nonfinite_count == 0 and res.extra['nonfinite_torques'] == 0


def test_raw_nonfinite_counter_counts_a_nan_estimate_in_the_loop():
    """The counter of the checks above can be non-zero: a NaN estimate reaches the controller on 10 steps (4.000 to
    4.009 s, after the start-up hold). Each is counted, the fallback is sent (the log stays finite, so the log alone
    could never show it) and the arm tracks again afterwards."""
    loop = ClosedLoop(load_scenario('paper.yaml', ['simulator.duration_s=5.5']))
    ctl = loop.controller
    real_step = ctl.step
    applied = {}

    def step(t, q, dq, R_hat, p_hat, *args, **kw):
        k = int(round(t * 1000))
        if 4000 <= k < 4010:
            R_hat = np.full((3, 3), np.nan)
        out = real_step(t, q, dq, R_hat, p_hat, *args, **kw)
        applied[k] = out.applied
        return out

    ctl.step = step
    res = loop.run()
    assert res.log.hold_release_time < 4.0
    assert ctl.raw_nonfinite_count == 10 and res.extra['nonfinite_torques'] == 10
    assert [applied[k] for k in range(3998, 4012)] == ['law'] * 2 + ['fallback'] * 10 + ['law'] * 2
    assert np.all(np.isfinite(res.log.tau))
    e = error_series(res.log)['position_tracking_m']
    assert e[-1] < 1e-4


def test_landmark_only_observer_makes_the_arm_track_the_gauge_transformed_reference():
    """C10: with the paper's observer the estimate converges only up to the gauge, so the true pose does not."""
    res = run_closed_loop(load_scenario('paper.yaml', ['observer.variant=paper', 'simulator.duration_s=6',
                                                       'controller.hold_release_potential=1e-4']))
    log = res.log
    r_err = log.R_true[-1] @ log.R_hat[-1].T
    assert math.degrees(rotation_angle(r_err)) > 90.0       # R̃ stays at its initial 120°
    assert np.linalg.norm(log.p_true[-1] - log.p_des[-1]) > 0.5


def test_ur5_by_parameters_only():
    """Another URDF works by changing parameters only: robot file, end-effector frame, camera mount, start pose."""
    import sysconfig
    from pathlib import Path

    urdf = (Path(sysconfig.get_paths()['purelib']) / 'cmeel.prefix' / 'share' / 'example-robot-data' / 'robots'
            / 'ur_description' / 'urdf' / 'ur5_robot.urdf')
    if not urdf.is_file():
        pytest.skip('example-robot-data is not installed')
    scn = load_scenario('paper.yaml', [f'robot_file={urdf}', 'ee_frame=tool0', 'camera_rpy=[0, 0, -1.5707963]',
                                       'simulator.q0=[0, -1.2, 1.6, -0.4, 1.5708, 0]', 'simulator.duration_s=12',
                                       'controller.square_side_m=0.2', 'controller.square_start_s=5',
                                       'controller.side_duration_s=1.5'])
    res = run_closed_loop(scn)
    m = compute_metrics(res.log, res.wall_time_s)
    assert res.log.joint_names[0] == 'shoulder_pan_joint'
    assert m['tracking']['rms_position_error_m'] < 1e-4
    assert m['tracking']['final_orientation_error_deg'] < 1e-3


def test_two_anchors_and_gravity_fix_the_frame():
    """Spec §5.3 F1: 2 anchors + 1 known direction not parallel to a₁ − a₂ suffice."""
    scn = load_scenario('paper.yaml', ['anchor_ids=[100, 101]', 'anchor_positions=[5.0, -1.0, 0.5, 5.5, 1.0, 0.7]',
                                       'directions=[0, 0, -1]', 'simulator.duration_s=8',
                                       'controller.square_start_s=6', 'controller.side_duration_s=0.5'])
    res = run_closed_loop(scn)
    m = compute_metrics(res.log, res.wall_time_s)
    assert m['estimation']['position_error_at_window_start_m'] < 1e-3
    assert m['estimation']['rotation_error_at_window_start_fro'] < 1e-3
