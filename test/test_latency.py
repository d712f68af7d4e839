"""Measurement latency: the delay schedule, the exact at-stamp correction (spec §12) and lockstep with latency."""

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from vslam_control.errors import ConfigError
from vslam_control.method.lie import se3_exp
from vslam_control.recording.bag_replay import read_run_log
from vslam_control.scenario.components import build_measurement_delay, build_observer
from vslam_control.scenario.schema import load_scenario
from vslam_control.world.latency import DelayedCorrection
from vslam_control.world.offline_loop import ClosedLoop, run_closed_loop
from vslam_control.world.sensors import MeasurementDelay

# Runs while no other test of any suite on this machine runs (conftest.py): these runs judge a recorder that
# must keep up with a lockstep loop, kill times taken from it, or wall-clock behaviour.
pytestmark = pytest.mark.alone

ROOT = Path(__file__).resolve().parents[1]
LATE = ['/**.latency_s=0.03', '/**.latency_jitter_s=0.025']


def test_delay_schedule_is_bounded_in_order_and_the_same_in_every_process():
    a = MeasurementDelay(0.03, 0.025, 7, 1e-3, 10)
    b = MeasurementDelay(0.03, 0.025, 7, 1e-3, 10)
    frames = range(0, 5000, 10)
    arr = [a.arrival(k) for k in frames]
    own = np.array([a.delay_steps(k) for k in frames])
    assert own.min() >= 30 and own.max() <= 55 and own.std() > 5          # latency + jitter, jitter really drawn
    assert all(x >= k + 30 for x, k in zip(arr, frames))
    assert all(x2 >= x1 for x1, x2 in zip(arr, arr[1:]))                  # never overtakes an earlier frame
    assert [b.arrival(k) for k in reversed(frames)][::-1] == arr          # a pure function of (seed, k)
    delivered = [j for k in range(0, 5100) for j in a.frames_arriving(k)]
    assert [j for j in delivered if j < 5000] == list(frames)             # each frame exactly once, in order
    assert MeasurementDelay(0.0, 0.0, 7, 1e-3, 10).frames_arriving(20) == [20]


def _open_loop(delay: int, compensate: bool, steps: int = 3000):
    """The same twists and frames into an undelayed observer and one whose frames arrive ``delay`` steps late."""
    scn = load_scenario('paper.yaml')              # starts 120° and 1.9 m off: the first frames jump
    loop = ClosedLoop(scn)
    r, p = loop.robot.camera_pose(loop.sim.q)
    now = DelayedCorrection(build_observer(scn), 10)
    late = DelayedCorrection(build_observer(scn), 100, enabled=compensate)
    now.start(0)
    late.start(0)
    z = np.array([0.1, -0.2, 0.05, 0.05, 0.02, -0.03])
    dt, worst, in_flight, after = 1e-3, 0.0, [], {}
    for k in range(steps):
        if k % 10 == 0:
            ids, pts = loop.camera.measure(r, p, k * dt)
            now.correct(k, k * dt, ids, pts)
            in_flight.append((k, ids, pts))
        after[k] = [a.copy() for a in now.pose]
        while in_flight and in_flight[0][0] + delay <= k:
            j, ids, pts = in_flight.pop(0)
            late.correct(j, j * dt, ids, pts)
            if j == k - delay and (k // 10) * 10 == j:     # no later frame applied to `now` since j
                worst = max(worst, float(np.max(np.abs(late.pose[1] - after[k][1]))),
                            float(np.max(np.abs(late.pose[0] - after[k][0]))))
        now.propagate(z, dt, k + 1)
        late.propagate(z, dt, k + 1)
        dr, dp = se3_exp(dt * z)
        p, r = p + r @ dp, r @ dr
    return worst, now, late


def test_a_late_frame_applied_at_its_stamp_equals_applying_it_on_time():
    worst, now, late = _open_loop(delay=7, compensate=True)
    assert now.estimator.jumps >= 1 and late.estimator.jumps == now.estimator.jumps
    assert worst < 1e-12                           # 300 frames: rounding does not build up
    assert late.compensated == 300 and late.uncompensated == 0
    np.testing.assert_allclose(late.estimator.map_positions(), now.estimator.map_positions(), atol=1e-12)


def test_without_compensation_the_latency_error_stays():
    worst, _, late = _open_loop(delay=7, compensate=False)
    assert worst > 1e-4 and late.uncompensated == 300


def test_a_frame_older_than_the_history_is_applied_now_and_counted():
    scn = load_scenario('paper.yaml')
    fusion = DelayedCorrection(build_observer(scn), horizon_steps=5)
    fusion.start(0)
    for k in range(20):
        fusion.propagate(np.zeros(6), 1e-3, k + 1)
    assert fusion.correct(0, 0.0, np.array([], dtype=np.int64), np.zeros((0, 3))) is not None
    assert fusion.uncompensated == 1 and fusion.compensated == 0


def test_a_non_finite_result_is_rejected_and_the_history_kept():
    scn = load_scenario('paper.yaml')
    fusion = DelayedCorrection(build_observer(scn), horizon_steps=50)
    fusion.start(0)
    for k in range(10):
        fusion.propagate(np.r_[0.0, 0.0, 0.1, 0.1, 0.0, 0.0], 1e-3, k + 1)
    before = [a.copy() for a in fusion.pose], fusion._R.copy()
    anchor = scn.sections['/**']['anchor_ids'][0]
    assert fusion.correct(3, 3e-3, np.array([anchor]), np.array([[1e308, 1e308, 1e308]])) is None
    assert fusion.rejected == 1
    assert np.array_equal(fusion.pose[1], before[0][1]) and np.array_equal(fusion._R, before[1])


def test_offline_loop_with_latency_tracks_as_without():
    scn = load_scenario('paper.yaml', [*LATE, 'simulator.duration_s=10'])
    res = run_closed_loop(scn)
    err = np.linalg.norm(res.log.p_true - res.log.p_des, axis=1)[res.log.t >= 8.0]
    delay = build_measurement_delay(scn)
    delivered = sum(1 for j in range(0, 10000, 10) if delay.arrival(j) <= 9999)
    assert res.extra['late_frames_compensated'] == delivered and res.extra['late_frames_uncompensated'] == 0
    assert float(np.sqrt(np.mean(err ** 2))) < 1e-4


def test_lockstep_pipeline_with_latency_reproduces_the_offline_loop(tmp_path):
    bag = tmp_path / 'late'
    args = [a for o in LATE for a in ('--set', o)]
    proc = subprocess.run([sys.executable, '-m', 'vslam_control.cli.run', '--composed', '--duration', '1.5',
                           '--bag', str(bag), '--no-metrics', *args], capture_output=True, text=True, timeout=300,
                          cwd=ROOT)
    assert proc.returncode == 0, proc.stderr
    log, info = read_run_log(bag)
    off = run_closed_loop(load_scenario('paper.yaml', [*LATE, 'simulator.duration_s=1.5'])).log
    assert len(log.t) == len(off.t) == 1500
    for f in ('p_hat', 'R_hat', 'p_true', 'tau'):
        assert float(np.max(np.abs(getattr(log, f) - getattr(off, f)))) <= 1e-9, f
    assert np.array_equal(log.observer_jump_times, off.observer_jump_times)
    delay = build_measurement_delay(load_scenario('paper.yaml', LATE))
    delivered = sum(1 for j in range(0, 1500, 10) if delay.arrival(j) <= 1499)   # the last are still in flight
    assert info['message_counts']['/landmarks'] == delivered < 150


@pytest.mark.parametrize('override, param', [
    (['/**.latency_s=0.3'], 'observer_node.latency_horizon_s'),
    (['/**.latency_s=-0.1'], '/**.latency_s'),
])
def test_latency_configuration_errors_name_the_parameter(override, param):
    with pytest.raises(ConfigError) as exc:
        load_scenario('paper.yaml', override)
    assert exc.value.param == param
