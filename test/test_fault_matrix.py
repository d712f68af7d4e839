"""The fault matrix (vslam_control.rehearsal.faults): every row proves its fault happened, and meets its README columns.

Each row asserts, from the run itself, that its fault was injected (``faults.fault_evidence``: kill/restart events of
the run report, the observer's dead-reckoning frames, the plant's torque clamps, the dropout rates, the late-frame
counts) and that nothing else was; then bounds on the README columns (recovery, estimate within, max error during)
derived from the fault's size and duration where the physics allows, measured with margin where it does not: each
bound says which. The same checks fail on the run without the fault (``test_fault_removed_is_detected``), on a
``--kill`` that fires after the end of the run, and on a fault window shifted by half a second.

Runs are shared through module-scoped caches: each fault runs once, each scenario's no-fault run once.
"""

import dataclasses
import math

import numpy as np
import pytest

from vslam_control.recording.metrics import error_series, recovery_metrics, relative_rotation_angles
from vslam_control.rehearsal.fault_checks import KILL_TOLERANCE_S, dead_reckoning_runs, torque_clamps_between
from vslam_control.rehearsal.faults import FAULTS, fault_evidence, injection, run_fault, without_fault
from vslam_control.scenario.schema import load_scenario

# Runs while no other test of any suite on this machine runs (conftest.py): these runs judge a recorder that
# must keep up with a lockstep loop, kill times taken from it, or wall-clock behaviour.
pytestmark = pytest.mark.alone

FAULT = {f.name: f for f in FAULTS}


@pytest.fixture(scope='module')
def runs(tmp_path_factory):
    """run_fault, once per fault (by name) for the whole module."""
    cache: dict[str, dict] = {}

    def get(fault):
        if fault.name not in cache:
            cache[fault.name] = run_fault(fault, tmp_path_factory.mktemp(fault.name))
        return cache[fault.name]
    return get


@pytest.fixture(scope='module')
def plain(runs):
    """The no-fault run of a fault's scenario (offline; lockstep runs of the nodes reproduce it to 4e-15 m)."""
    return lambda fault: runs(without_fault(fault))


# --------------------------------------------------------------------------- quantities the bounds derive from
def v_peak(fault) -> float:
    """Peak speed of the square: each side is a quintic (minimum-jerk) law, peak speed 15/8 of side/duration."""
    scn = load_scenario(fault.config)
    return 15 / 8 * scn.value('controller_node', 'square_side_m') / scn.value('controller_node', 'side_duration_s')


def whole_run(base, thr):
    """The no-fault run's columns from its start (its initial convergence), at threshold thr."""
    return recovery_metrics(base['log'], 0.0, math.inf, thr)


def window(log, t0, t1):
    t = np.asarray(log.t)
    return (t >= t0) & (t <= t1)


def at(log, t):
    return int(np.searchsorted(np.asarray(log.t), t - 1e-9))


def settled_after(x, t, t0, thr):
    """First time from which x stays below thr, searching from t0 (None if it never does)."""
    bad = np.flatnonzero((t >= t0) & (x >= thr))
    if bad.size and bad[-1] == len(t) - 1:
        return None
    return float(t[bad[-1] + 1]) if bad.size else float(t0)


# --------------------------------------------------------------------------- row bounds
def check_observer_restart(f, r, base):
    inj, log, e = injection(f), r['log'], error_series(r['log'])
    t_join = r['evidence']['observer_rejoins_s'][0]
    # The --restart-set estimate (README: 1.9 m, 130 deg off) reaches the estimate. The new observer joins at the
    # oldest step of its topics' history (1 s before the kill) and recomputes the steps up to the kill; the replay
    # keeps, per stamp, the first pose recorded (the one the controller used: the old observer's), so from the kill
    # the estimate is the new observer's, 1 s into its re-convergence: still far off (the no-fault run: 5 um).
    # Measured 0.15 m.
    e_restart = float(np.max(e['position_estimation_m'][window(log, f.t_fault, f.t_fault + 1.0)]))
    assert e_restart > 0.05, e_restart
    assert np.max(e['position_estimation_m'][window(log, t_join, f.t_fault - 0.01)]) < 1e-3   # the old observer's
    # Estimate within: the restarted observer re-converges from its join like the paper start-up from its own wrong
    # start (1.9 m at the join). The no-fault run converges from 1.40 m / 120 deg in 2.84 s; exponential convergence
    # scales the time with ln(e0 / threshold), 30 % margin for the larger attitude error: 3.8 s after the join.
    # Measured 3.03 s after the join (2.04 s after the kill).
    e_join = 1.9
    converge = 1.3 * whole_run(base, f.threshold_m)['time_to_estimate_within_s'] * math.log(
        e_join / f.threshold_m) / math.log(float(error_series(base['log'])['position_estimation_m'][0]) / f.threshold_m)
    bound = t_join + converge - f.t_fault
    assert r['time_to_estimate_within_s'] is not None and r['time_to_estimate_within_s'] <= bound, (r, bound)
    # Recovery: the controller holds the arm while the observer re-converges and releases it after; the arm is
    # back under 1 mm at most 1.5 s after the estimate bound (measured: 0.6-1.1 s after the kill, before the estimate
    # settles; the README's run 1.14 s after it, when the square had started meanwhile). Measured bound.
    assert r['time_to_recover_s'] is not None and r['time_to_recover_s'] <= bound + 1.5, (r, bound)
    # "The controller holds while the new observer re-converges": it re-holds at the first observer status after
    # the kill (within a camera frame) and releases once more, after the estimate is back within the threshold.
    holds = r['evidence']['controller_holds']
    t_kill = r['kill_events'][0][1]
    assert len(holds) == 2 and t_kill <= holds[1][0] <= t_kill + KILL_TOLERANCE_S + inj.camera_dt, holds
    assert f.t_fault + r['time_to_estimate_within_s'] <= holds[1][1] < log.t[-1], (holds, r)
    # During: until that status the controller steers by the new observer's poses (0.5 m off at 5 s), for 0-9
    # steps depending on where in the camera period the kill lands: measured 0.008-9.0 mm over six runs (0.008 mm:
    # the first new pose came with its status). At most the README's 24 mm + 25 %. Measured bound.
    assert r['max_position_error_during_m'] <= 30e-3, r
    assert inj.restart_overrides == {'observer_node'}


def check_landmark_restart(f, r, base):
    # "The estimate is unaffected": in lockstep the loop waits for the restarted camera, so the run is the
    # no-fault run sample for sample (measured 4e-15 m), estimate and true pose alike.
    log, ref = r['log'], base['log']
    assert np.max(np.abs(log.p_hat - ref.p_hat)) < 1e-9
    assert np.max(np.abs(log.p_true - ref.p_true)) < 1e-9
    # So are its columns: recovery and estimate 0.00 s, the error at the kill 8 um (the no-fault run's there).
    ref_cols = recovery_metrics(ref, f.t_fault, f.t_fault_end, f.threshold_m)
    assert r['time_to_recover_s'] == ref_cols['time_to_recover_s'] == 0.0, r
    assert r['time_to_estimate_within_s'] == ref_cols['time_to_estimate_within_s'] == 0.0, r
    assert abs(r['max_position_error_during_m'] - ref_cols['max_position_error_during_m']) < 1e-9, (r, ref_cols)


def check_occlusion(f, r, base):
    inj, log, e = injection(f), r['log'], error_series(r['log'])
    (a, b), = inj.occlusion_windows
    w = window(log, a, b)
    # The twist is exact in paper.yaml: dead reckoning errs only by integrating it once per step (the estimate
    # is propagated with the twist at the start of each step). That error sums to dt/2 * |dv| over the window,
    # |dv| <= 2 v_peak: drift <= dt * v_peak = 0.375 mm. Measured 0.189 mm (= dt/2 * |v(11) - v(9)|).
    drift_bound = inj.dt * v_peak(f)
    d_est = log.p_hat - log.p_true
    drift = np.linalg.norm(d_est[w] - d_est[at(log, a)], axis=1).max()
    assert drift <= drift_bound, (drift, drift_bound)
    # During: the arm follows the estimate, so at most the error before the fault plus the drift. Measured
    # 0.176 mm, bound 0.384 mm.
    before = e['position_tracking_m'][window(log, a - 1.0, a - inj.dt)].max()
    assert r['max_position_error_during_m'] <= before + drift_bound, (r, before + drift_bound)
    # drift + the error at the window start < 1 mm: neither error ever leaves the threshold.
    assert before + drift_bound < f.threshold_m
    assert r['time_to_recover_s'] == 0.0 and r['time_to_estimate_within_s'] == 0.0, r


def check_occlusion_noisy(f, r, base):
    inj, log, e = injection(f), r['log'], error_series(r['log'])
    scn = load_scenario(f.config)
    (a, b), = inj.occlusion_windows
    T, w = b - a, window(log, a, b)
    # Dead reckoning drifts with the velocity bias: |b_v| T (3.0 mm), plus the attitude error (at the start,
    # theta0, and grown by |b_w| T) turning a path of at most v_peak T, plus the Euler term dt v_peak and 4 sigma
    # of the integrated white twist noise on 3 axes. Bound 7.4 mm, measured 4.9 mm; at least half the bias term
    # (the no-occlusion part of the paper row drifts 0.19 mm).
    b_v = np.linalg.norm(scn.value('simulator_node', 'twist_bias_linear'))
    b_w = np.linalg.norm(scn.value('simulator_node', 'twist_bias_angular'))
    sigma = scn.value('simulator_node', 'twist_noise_linear')
    i0 = at(log, a)
    theta0 = float(relative_rotation_angles(log.R_hat[i0:i0 + 1], log.R_true[i0:i0 + 1])[0])
    drift_bound = (b_v * T + (theta0 + b_w * T) * v_peak(f) * T + inj.dt * v_peak(f)
                   + 4 * sigma * inj.dt * math.sqrt(3 * T / inj.dt))
    d_est = log.p_hat - log.p_true
    drift = np.linalg.norm(d_est[w] - d_est[i0], axis=1).max()
    assert 0.5 * b_v * T <= drift <= drift_bound, (drift, drift_bound)
    # During: the error before the fault (the noise floor, 1.7 mm) plus the drift bound. Measured 3.6 mm.
    before = e['position_tracking_m'][window(log, a - 1.0, a - inj.dt)].max()
    assert r['max_position_error_during_m'] <= before + drift_bound, (r, before + drift_bound)
    assert r['time_to_recover_s'] == 0.0, r          # measured: the error never reaches 5 mm (max 3.6 mm)
    # "Then the anchors pull it back": the estimate returns to within 1 mm of the no-occlusion run's estimate
    # (same noise draws) within 3 time constants of the anchor gain, 3 / k_anchor = 0.6 s. Measured 0.22 s.
    diff = np.linalg.norm(log.p_hat - base['log'].p_hat, axis=1)
    back = settled_after(diff, np.asarray(log.t), b, 1e-3)
    k_anchor = scn.value('observer_node', 'k_anchor')
    assert back is not None and back - b <= 3.0 / k_anchor, back
    # The README's "estimate within 5 mm" is the scenario's noise floor, not the occlusion: the no-fault run
    # settles at the same moment (13.85 s in both). Asserted as such, to one camera frame.
    t_base = settled_after(error_series(base['log'])['position_estimation_m'], np.asarray(log.t), b, f.threshold_m)
    assert r['time_to_estimate_within_s'] is not None and t_base is not None
    assert abs(b + r['time_to_estimate_within_s'] - t_base) <= inj.camera_dt, (r, t_base)


def check_torque_saturation(f, r, base):
    inj = injection(f)
    a, b = inj.torque_fault_window
    # Gravity alone needs 35 % of the lift's limit, the actuators deliver 34 %: the lift is clamped on (nearly)
    # every step of the window. Measured 2000 of 2000; at least 90 %.
    steps = round((b - a) / inj.dt)
    assert torque_clamps_between(r, a, b) >= 0.9 * steps, (torque_clamps_between(r, a, b), steps)
    # During: the arm sags and lags by half a metre (measured 507 mm; no-fault run: 0.01 mm). Measured bounds:
    # at least half, at most +30 %; not derived (the sag depends on the friction and the arm's pose).
    assert 0.25 <= r['max_position_error_during_m'] <= 0.66, r
    # Recovery when the torque returns: measured 1.23 s, +30 %. The estimate settles first (measured 0.78 s).
    assert r['time_to_recover_s'] is not None and r['time_to_recover_s'] <= 1.6, r
    assert r['time_to_estimate_within_s'] is not None
    assert r['time_to_estimate_within_s'] <= r['time_to_recover_s'], r


def check_latency(f, r, base):
    inj, log = injection(f), r['log']
    late = inj.latency_s + inj.latency_jitter_s
    # Uncompensated, the arm lags by v * latency (15-22.5 mm at the square's peak speed). Compensated frames are
    # applied at their stamp: the run stays within 1 % of that lag of the no-fault run (measured 0.024 mm).
    lag_1pc = 0.01 * v_peak(f) * inj.latency_s
    b0 = whole_run(base, f.threshold_m)
    assert np.max(np.linalg.norm(log.p_true - base['log'].p_true, axis=1)) <= lag_1pc
    assert r['max_position_error_during_m'] <= b0['max_position_error_during_m'] + lag_1pc, r
    # Estimate within: the no-fault run's convergence (2.84 s) delayed at most by the latest frame (60 ms) and
    # two frames of rounding. Measured 2.90 s. Never earlier than without latency.
    lo, hi = b0['time_to_estimate_within_s'], b0['time_to_estimate_within_s'] + late + 2 * inj.camera_dt
    assert r['time_to_estimate_within_s'] is not None and lo <= r['time_to_estimate_within_s'] <= hi, (r, hi)
    assert r['time_to_recover_s'] == 0.0, r      # max error <= 0.12 mm + lag_1pc < 1 mm: never above threshold


def check_latency_uncompensated(f, r, base):
    inj, log, e = injection(f), r['log'], error_series(r['log'])
    # The estimate lags the motion by v * latency, and the arm with it: the peak is v_peak times a latency in
    # [latency_s, latency_s + jitter] = [15, 22.5] mm, 20 % margin either side: [12, 27] mm. Measured 18.4 mm
    # (arm), 22.1 mm (estimate, over the square).
    lo = 0.8 * v_peak(f) * inj.latency_s
    hi = 1.2 * v_peak(f) * (inj.latency_s + inj.latency_jitter_s)
    assert lo <= r['max_position_error_during_m'] <= hi, (r, lo, hi)
    est = e['position_estimation_m'][window(log, *log.window)].max()
    assert lo <= est <= hi, (est, lo, hi)
    assert r['time_to_recover_s'] == 0.0, r      # measured: 18.4 mm never reaches the 25 mm threshold
    # Estimate within 25 mm: no later than the no-fault run within 1 mm (2.84 s) plus the latest frame. 1.59 s.
    hi_t = whole_run(base, 1e-3)['time_to_estimate_within_s'] + inj.latency_s + inj.latency_jitter_s
    assert r['time_to_estimate_within_s'] is not None and r['time_to_estimate_within_s'] <= hi_t, (r, hi_t)


def check_dropouts(f, r, base):
    inj = injection(f)
    kept = (1 - inj.dropout_probability) * (1 - inj.frame_dropout_probability)
    # "A little slower": the measurements arrive at 56 % of the no-fault rate; the convergence time scales at most
    # with the inverse rate (2.84 s / 0.56 = 5.1 s), 10 % margin; never faster than without dropouts. Measured 4.38 s.
    b0 = whole_run(base, f.threshold_m)
    lo, hi = b0['time_to_estimate_within_s'], 1.1 * b0['time_to_estimate_within_s'] / kept
    assert r['time_to_estimate_within_s'] is not None and lo <= r['time_to_estimate_within_s'] <= hi, (r, lo, hi)
    # "Convergence as without dropouts": the largest error (at the hold release) at most twice the no-fault run's
    # (0.12 mm). Measured 0.19 mm. Measured bound.
    assert r['max_position_error_during_m'] <= 2 * b0['max_position_error_during_m'], (r, b0)
    assert r['time_to_recover_s'] == 0.0, r


ROW_CHECKS = {'observer_restart': check_observer_restart, 'landmark_restart': check_landmark_restart,
              'occlusion': check_occlusion, 'occlusion_noisy': check_occlusion_noisy,
              'torque_saturation': check_torque_saturation, 'latency': check_latency,
              'latency_uncompensated': check_latency_uncompensated, 'dropouts': check_dropouts}


# --------------------------------------------------------------------------- tests
@pytest.mark.parametrize('fault', FAULTS, ids=[f.name for f in FAULTS])
def test_fault_row(fault, runs, plain):
    r, base = runs(fault), plain(fault)
    problems = fault_evidence(fault, r, base)
    assert not problems, problems
    assert r['messages_lost'] == 0
    # Torque commands sent to the arm (the recorded /effort_command; offline: what the plant received) are finite,
    # and the controller never needed to replace a non-finite value (its count before sanitising).
    assert r['nonfinite_torques'] == 0
    assert r['raw_nonfinite_torques'] == 0, f"raw non-finite torques {r['raw_nonfinite_torques']} (None: not reported)"
    assert r['final_position_error_m'] < fault.threshold_m
    if fault.name != 'observer_restart':
        # one hold, the start-up hold: the controller never saw a diverged estimate (re-hold)
        assert len(r['evidence']['controller_holds']) == 1, r['evidence']['controller_holds']
    ROW_CHECKS[fault.name](fault, r, base)


@pytest.mark.parametrize('fault', FAULTS, ids=[f.name for f in FAULTS])
def test_fault_removed_is_detected(fault, plain):
    """The row's evidence checks, applied to the same scenario without the fault, report it missing."""
    base = plain(fault)
    problems = fault_evidence(fault, base, base)
    assert any(p.startswith('fault not injected') for p in problems), problems


def test_kill_after_the_end_of_the_run_is_detected(runs):
    """A --kill that never fires (at 5 s of a 2 s run) finishes cleanly, but is reported as not injected."""
    fault = dataclasses.replace(FAULT['observer_restart'], name='observer_restart_never_fires', duration=2.0)
    r = runs(fault)
    assert r['messages_lost'] == 0 and r['kill_events'] == []
    problems = fault_evidence(fault, r)
    assert any('no SIGKILL event for observer_node' in p for p in problems), problems


def test_kill_of_another_node_is_detected(runs):
    """The landmark_restart run does not pass as the observer_restart row, nor the other way round."""
    obs, lm = FAULT['observer_restart'], FAULT['landmark_restart']
    problems = fault_evidence(obs, runs(lm))
    assert any('no SIGKILL event for observer_node' in p for p in problems), problems
    assert any("unexpected SIGKILL of ['landmark_node']" in p for p in problems), problems
    problems = fault_evidence(lm, runs(obs))
    assert any('no SIGKILL event for landmark_node' in p for p in problems), problems


@pytest.mark.parametrize('name, override', [
    ('occlusion', 'landmarks.occlusion_windows=[9.5, 11.5]'),
    ('torque_saturation', 'simulator.torque_fault_window=[9.5, 11.5]'),
])
def test_shifted_window_is_detected(name, override, runs):
    """Half a second off: the run's dead reckoning / clamps do not match the window."""
    fault = FAULT[name]
    key = override.partition('=')[0]
    shifted = dataclasses.replace(fault, overrides=tuple(override if o.startswith(key) else o
                                                         for o in fault.overrides))
    assert fault_evidence(shifted, runs(fault), runs(without_fault(fault))) != []


def test_dead_reckoning_is_the_occlusion_window(runs):
    """The paper occlusion: exactly one dead-reckoning interval, the window's 200 frames (9.00-10.99 s)."""
    r = runs(FAULT['occlusion'])
    assert [(round(s, 3), round(e, 3)) for s, e in dead_reckoning_runs(r)] == [(9.0, 10.99)]
    assert r['dead_reckoning_frames'] == 200


# --------------------------------------------------------------------------- /diagnostics (issue 15, part 4)
PIPELINE_FAULTS = [f for f in FAULTS if f.kind == 'pipeline']


@pytest.mark.parametrize('fault', PIPELINE_FAULTS, ids=[f.name for f in PIPELINE_FAULTS])
def test_diagnostics_heartbeats_follow_the_run(fault, runs):
    """Every node's heartbeat on /diagnostics (vslam_control/recording/health.py), decoded from the row's bag: once per
    simulated second on the step grid, plus one at each change of a condition (the controller's holds), never
    ERROR: no lockstep row enters safe mode (a lockstep controller waits for a killed observer instead of timing its
    estimate out; the safe-mode entry is the realtime intrusion row's, test_intrusion.py)."""
    from vslam_control.contract.topics import pipeline_nodes
    from vslam_control.recording.health import ERROR, WARN

    r, inj = runs(fault), injection(fault)
    ev = r['evidence']
    beats = ev['heartbeats']
    assert ev['controller_safe_mode'] == [] and ev['intrusion_reports'] == []
    bad = [b for b in beats if b.level >= ERROR]
    assert not bad, bad
    by_node = {}
    for b in sorted(beats, key=lambda b: b.t_s):
        by_node.setdefault(b.node, []).append(b)
    assert set(by_node) == set(pipeline_nodes('ideal')), sorted(by_node)
    assert {b.hardware_id for b in beats} == {'long_arm'}
    # The periodic report is the first status at or after each whole second: on it exactly for the nodes whose
    # statuses are on camera steps, at most a frame's latency (+ a frame) after it for the observer.
    late = inj.latency_s + inj.latency_jitter_s + inj.camera_dt
    killed = {n for n, _ in ev['kills']}
    holds = ev['controller_holds']
    changes = {round(t, 6) for a, b in holds for t in (a, b) if 0 < t < math.inf}     # hold starts and releases
    for node, bs in by_node.items():
        t = np.array([b.t_s for b in bs])
        tol = late if node == 'observer_node' else 1e-9
        for s in range(int(inj.duration)):
            hits = np.flatnonzero((t >= s) & (t <= s + tol + (inj.camera_dt if s == 0 else 0.0)))
            assert len(hits) >= 1, (node, s, t)                      # at least 1 Hz (each instance its own grid)
        if node in killed:
            continue
        # ... and not more: every other report is a condition change, the controller's hold boundaries only
        periodic = {round(float(t[np.flatnonzero(t >= s)[0]]), 6) for s in range(int(inj.duration) + 1)
                    if np.any(t >= s)}
        extra = sorted({round(float(x), 6) for x in t} - periodic)
        assert len(t) == len(periodic) + len(extra), (node, t)       # one report per stamp
        assert extra == sorted(changes - periodic if node == 'controller_node' else set()), (node, extra, holds)
    # The controller's level says when it holds: WARN with the reason during each hold, released at once.
    for b in by_node['controller_node']:
        inside = any(a <= b.t_s < e for a, e in holds)
        assert ('hold' in b.message) == inside and (b.level == WARN or not inside), (b, holds)
    if fault.name == 'observer_restart':
        (a, _), (a2, _) = holds
        assert any(b.t_s == a2 and b.message.startswith('re-hold') for b in by_node['controller_node'])
    # Every other WARN is input drops (a restarted node's replayed history), reported with their reasons.
    for b in beats:
        if b.level == WARN and 'hold' not in b.message:
            assert b.message.startswith('dropped ') and b.values['drops_since_last_report'], b
