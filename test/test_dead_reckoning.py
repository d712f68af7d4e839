"""Dead reckoning: with no landmark in view the observer propagates on the measured twist alone and says so.

The mode is read where observer_node publishes it: its ``_correct`` builds the /vslam/status values ('mode':
'corrected' or 'dead_reckoning'); here it runs on a stand-in node (no ROS graph) that records the status messages.
"""

from types import SimpleNamespace

import numpy as np
import pytest

from vslam_control.contract import messages as m
from vslam_control.contract.topics import OBSERVER_STATUS
from vslam_control.method.dense_observer import expm_dense
from vslam_control.method.lie import rpy_matrix
from vslam_control.method.observer import VslamObserver
from vslam_control.ros.observer_node import ObserverNode
from vslam_control.ros.step_clock import StepClock
from vslam_control.scenario.components import (
    build_delayed_correction,
    build_landmark_sensor,
    build_robot,
    observer_config,
)
from vslam_control.scenario.schema import load_scenario
from vslam_control.world.offline_loop import ClosedLoop

Q0 = np.array([0.0, -0.9, 1.2, 0.0, -0.3, 0.0])


def pose_matrix(R, p):
    x = np.eye(4)
    x[:3, :3], x[:3, 3] = R, p
    return x


def twist_hat(z):
    w, v = z[:3], z[3:]
    return np.array([[0.0, -w[2], w[1], v[0]], [w[2], 0.0, -w[0], v[1]], [-w[1], w[0], 0.0, v[2]],
                     [0.0, 0.0, 0.0, 0.0]])


def error_matrix(x_true, x_hat):
    """X̃ = X X̂⁻¹ (the observer error of spec §3, pose part)."""
    return x_true @ np.linalg.inv(x_hat)


class StatusNode:
    """observer_node's ``_correct`` on a stand-in node: the fusion, observer and step clock are the real ones."""

    def __init__(self, scn, fusion):
        self.published = []
        steps = StepClock(scn)
        self.node = SimpleNamespace(
            fusion=fusion, observer=fusion.estimator, steps=steps, t_last_measured=None, frames_done=0,
            realtime=False, _seconds=lambda k: k * steps.dt, _stamp_ns=steps.ns,
            gate=SimpleNamespace(drop=lambda *a: True, total=0, summary=lambda: ''),
            input_status=lambda: {'dropped_messages': 0, 'drops': '', 'intrusions': 0},
            pub_status=SimpleNamespace(publish=self.published.append), report_health=lambda ns, values: None,
            later=lambda fn: fn())

    def correct(self, k, frames):
        ObserverNode._correct(self.node, k, frames)
        return m.status_values(self.published[-1], OBSERVER_STATUS)


class _RecordingFusion:
    """Forwards to the loop's DelayedCorrection and keeps the last delivery (the loop needs it back)."""

    def __init__(self, fusion, correct_frames):
        self._fusion, self._correct_frames, self.last = fusion, correct_frames, None

    def correct_frames(self, frames, dt):
        self.last = self._correct_frames(frames, dt)
        return self.last

    def __getattr__(self, name):
        return getattr(self._fusion, name)


# --------------------------------------------------------------------------- the observer alone, exact twist
@pytest.fixture(scope='module')
def occluded_run():
    """A camera moving with a constant body twist (so the observer's zero-order-hold propagation is exact), the
    observer started 4° / 5 cm off, frames every 10 ms, none with a landmark in [1, 2) s."""
    scn = load_scenario('paper.yaml')
    robot = build_robot(scn)
    r0, p0 = robot.camera_pose(Q0)
    dt, every, n = scn.control_dt, scn.camera_every, 3000
    z = np.array([0.03, -0.02, 0.015, 0.05, 0.08, -0.04])
    step = expm_dense(dt * twist_hat(z))

    def run(window):
        sensor = build_landmark_sensor(scn)
        obs = VslamObserver(observer_config(scn), rpy_matrix([0.04, -0.05, 0.03]) @ r0, p0 + [0.03, -0.04, 0.0])
        fusion = build_delayed_correction(scn, obs)
        fusion.start(0)
        node = StatusNode(scn, fusion)
        x = pose_matrix(r0, p0)
        rec = {'status': {}, 'err': [], 'unchanged': {}}
        for k in range(n):
            t = k * dt
            if k % every == 0:
                ids, pts = sensor.measure(x[:3, :3], x[:3, 3], t)
                if window[0] <= k < window[1]:
                    ids, pts = ids[:0], pts[:0]            # nothing in view
                before = obs.snapshot()
                rec['status'][k] = node.correct(k, [(k, ids, pts)])
                after = obs.snapshot()
                rec['unchanged'][k] = all(np.array_equal(a, b) for a, b in
                                          ((before[0].R, after[0].R), (before[0].p, after[0].p),
                                           (before[0].eta, after[0].eta)))
            rec['err'].append(error_matrix(x, pose_matrix(*obs.pose)))     # X̃ at step k, after the correction
            fusion.propagate(z, dt, k + 1)
            x = x @ step
        rec['err'].append(error_matrix(x, pose_matrix(*obs.pose)))
        return rec

    return run((1000, 2000)), run((n, n)), every


def test_dead_reckoning_is_reported_for_exactly_the_frames_without_landmarks(occluded_run):
    rec, _, every = occluded_run
    modes = {k: s['mode'] for k, s in rec['status'].items()}
    assert {k for k, v in modes.items() if v == 'dead_reckoning'} == set(range(1000, 2000, every))
    assert {k for k, v in modes.items() if v == 'corrected'} == set(range(0, 1000, every)) | set(range(2000, 3000, every))
    for k in range(1000, 2000, every):
        s = rec['status'][k]
        assert s['measurements'] == '0' and s['visible_map'] == '0' and s['visible_anchors'] == '0'
        assert s['jumped'] == 'false' and rec['unchanged'][k]        # an empty frame leaves X̂ (and the map) alone
        assert float(s['staleness_s']) == pytest.approx((k - 990) * 1e-3, abs=1e-9)
    assert float(rec['status'][2000]['staleness_s']) == 0.0


def test_dead_reckoning_keeps_the_error_it_started_with(occluded_run):
    """An exact twist: X̃ = X X̂⁻¹ stays what it was after the last correction (k = 990) to round-off, then the
    corrections resume and pull it down, as in the run without the occlusion."""
    rec, free, _ = occluded_run
    err = np.array(rec['err'])
    e0 = err[990]
    start = np.linalg.norm(e0 - np.eye(4))
    assert start > 1e-4                                      # still converging: a constant error is not trivial
    drift = max(np.linalg.norm(err[k] - e0) for k in range(990, 2000))    # err[2000]: after the next correction
    assert drift < 5e-12                                     # measured: 4e-13 (round-off, ~4e-16 per step)
    # without the occlusion the same second of corrections reduces the error a lot
    assert np.linalg.norm(free['err'][2000] - np.eye(4)) < 0.2 * start
    # the frames come back: hybrid correction again, with the same frame period as before the gap
    back = rec['status'][2000]
    assert back['mode'] == 'corrected' and back['visible_anchors'] == '4' and back['jump_enabled'] == 'true'
    assert float(back['potential']) > 0
    assert back['substeps'] == rec['status'][990]['substeps']   # integrated over one camera period, not the gap
    # The error dynamics are autonomous (spec §4): after the window the run continues exactly as the run without
    # it did from the window start, i.e. the occlusion only cut one second out of the convergence.
    for j in range(0, 1000):
        assert np.linalg.norm(err[2000 + j] - free['err'][1000 + j]) < 1e-11          # measured: 4e-13
    for j in range(0, 1000, 10):
        assert float(rec['status'][2000 + j]['potential']) == pytest.approx(
            float(free['status'][1000 + j]['potential']), rel=1e-9)
    assert np.linalg.norm(err[3000] - np.eye(4)) < 0.2 * start


# --------------------------------------------------------------------------- the closed loop
def test_occlusion_in_the_closed_loop():
    """landmark_node.occlusion_windows during the square: exactly those frames are dead reckoning, the estimate is
    the start-of-window estimate propagated by the measured twists (each step X̂ ← X̂ exp(dt ẑ)), the true error
    stays within the zero-order-hold discretisation of the twist, and the correction resumes afterwards."""
    scn = load_scenario('paper.yaml', ['simulator.duration_s=5.8', 'controller.square_start_s=4.0',
                                       'controller.side_duration_s=1.5',
                                       'landmark_node.occlusion_windows=[4.505, 5.505]'])
    loop = ClosedLoop(scn)
    dt = scn.control_dt
    fusion = _RecordingFusion(loop.fusion, loop.fusion.correct_frames)
    node = StatusNode(scn, fusion)
    status, est, z_meas, truth = {}, {}, {}, {}

    def correct_frames(frames, _dt):
        k = frames[-1][0]                                   # no latency: delivered at its stamp
        status[k] = node.correct(k, frames)
        return fusion.last

    real_measure, real_propagate = loop.twist_sensor.measure, loop.fusion.propagate

    def measure(z):
        out = real_measure(z)
        k = loop.sim.step_index
        z_meas[k] = out.copy()
        truth[k] = pose_matrix(*loop.robot.camera_pose(loop.sim.q))
        return out

    def propagate(z, dt_, step):
        est[step - 1] = pose_matrix(*loop.observer.pose)    # the estimate the controller used at step - 1
        real_propagate(z, dt_, step)

    loop.fusion.correct_frames, loop.twist_sensor.measure, loop.fusion.propagate = correct_frames, measure, propagate
    res = loop.run()
    assert res.log.hold_release_time < 4.0

    dead = {k for k, s in status.items() if s['mode'] == 'dead_reckoning'}
    assert dead == set(range(4510, 5501, 10))
    assert all(s['mode'] == 'corrected' for k, s in status.items() if k not in dead)

    # Propagation only: X̂ at 5509 is X̂ at 4500 (after its correction) times the product of the measured twists.
    x = est[4500]
    for k in range(4500, 5510):
        x = x @ expm_dense(dt * twist_hat(z_meas[k]))
        if k + 1 < 5510:
            assert np.allclose(est[k + 1], x, rtol=0, atol=1e-10)
    # The true error over the window: the arm moves ~0.4 m, the observer holds each twist over its period (ZOH),
    # so X̃ drifts by O(dt·Δz). Measured: 2.5e-4 m and 1.7e-6 in R̃ (noise-free twist).
    e0 = error_matrix(truth[4500], est[4500])
    moved = np.linalg.norm(truth[5500][:3, 3] - truth[4500][:3, 3])
    assert moved > 0.3
    for k in range(4500, 5510):
        e = error_matrix(truth[k], est[k])
        assert np.linalg.norm(e[:3, :3] - e0[:3, :3]) < 5e-6 and np.linalg.norm(e[:3, 3] - e0[:3, 3]) < 5e-4
    # the frames come back: corrected, and within 0.2 s the error is back at its pre-window level (measured: 2.6e-4 m
    # at the end of the window, 1.1e-5 m at 5.7 s, 1.4e-5 m at the window start)
    assert status[5510]['visible_anchors'] == '4' and float(status[5510]['potential']) > 0
    end_error = np.linalg.norm(error_matrix(truth[5509], est[5509])[:3, 3])
    assert end_error > 1e-4
    assert np.linalg.norm(error_matrix(truth[5700], est[5700])[:3, 3]) < min(2e-5, 0.1 * end_error)
