"""The /diagnostics heartbeats (vslam_control/recording/health.py): level rules, when a node reports, what it never carries."""

import math

import pytest

from vslam_control.recording import health as h
from vslam_control.recording.health import ERROR, OK, WARN, Heartbeat, Window, assess

FIRST = Window(None)           # the first report of a node: every counter counts from its start


def controller(**kw):
    """The values controller_node publishes on /controller/status (plus the timeout it adds for its heartbeat)."""
    vals = {'potential': 0.01, 'mode': 1, 'jumped': False, 'jumps': 0, 'holding': False,
            'hold_release_time_s': 2.5, 'saturated': False, 'saturated_steps': 0, 'nonfinite_torques': 0,
            'raw_nonfinite_torques': 0, 'window_start_s': 3.0, 'window_end_s': 13.0, 'effort_limits': [1.0] * 6,
            'joint_names': 'a,b,c,d,e,f', 'safe_mode': False, 'estimate_age_s': 0.0, 'intrusion': '',
            'dropped_messages': 0, 'drops': '', 'intrusions': 0, 'estimate_timeout_s': 0.05}
    return {**vals, **kw}


def observer(**kw):
    vals = {'potential': 0.2, 'potential_before_jump': 0.2, 'jumped': False, 'jumps': 0, 'visible_map': 14,
            'visible_anchors': 4, 'measurements': 18, 'landmarks_in_map': 20, 'jump_enabled': True,
            'gain_scale': 1.0, 'substeps': 1, 'staleness_s': 0.0, 'frame_stamp_s': 1.0, 'latency_s': 0.0,
            'late_frames_compensated': 0, 'late_frames_uncompensated': 0, 'mode': 'corrected',
            'dropped_messages': 0, 'drops': '', 'intrusions': 0}
    return {**vals, **kw}


def simulator(**kw):
    vals = {'mode': 'lockstep', 'step': 1000, 'done': False, 'deadline_misses': 0, 'wall_lag_s': 0.0,
            'command_age_max_steps': 0, 'stale_command_steps': 0, 'dropped_messages': 0, 'drops': '',
            'intrusions': 0, 'safe_hold_steps': 0, 'intrusion': '', 'velocity_clamps': 0, 'joint_limit_hits': 0,
            'torque_clamps': 0}
    return {**vals, **kw}


def detector(**kw):
    vals = {'images_received': 10, 'camera_info_received': 10, 'frames': 10, 'markers': 18, 'candidates': 20,
            'markers_per_frame_mean': 18.0, 'frame_ms': 9.0, 'frame_ms_mean': 9.0, 'edge_fit_fallbacks': 0,
            'calibrated': True, 'dropped_messages': 0, 'drops': '', 'intrusions': 0, 'dropped_markers': 0,
            'marker_drops': ''}
    return {**vals, **kw}


def landmarks(n=18, **kw):
    return {'landmarks': n, 'dropped_messages': 0, 'drops': '', 'intrusions': 0, **kw}


def rep(node, now, window=FIRST):
    return assess(h.RULES[node], now, window)


# --------------------------------------------------------------------------- controller_node
def test_controller_levels():
    r = rep('controller_node', controller())
    assert (r.level, r.message) == (OK, 'tracking the reference')
    r = rep('controller_node', controller(holding=True, hold_release_time_s=math.nan))
    assert r.level == WARN and r.message.startswith('start-up hold'), r
    r = rep('controller_node', controller(holding=True, hold_release_time_s=2.5))
    assert r.level == WARN and r.message.startswith('re-hold'), r
    r = rep('controller_node', controller(safe_mode=True, estimate_age_s=0.061))
    assert r.level == ERROR and r.message == ('safe mode (gravity compensation and damping): estimate 0.061 s old '
                                              '(timeout 0.05 s)'), r
    assert r.values['safe_mode'] is True and r.values['estimate_age_s'] == 0.061
    # an intrusion: safe mode for the rest of the run, the reason named; the latched count is an ERROR too
    r = rep('controller_node', controller(safe_mode=True, intrusion='unexpected_publisher on /vslam/pose',
                                          intrusions=1))
    assert r.level == ERROR and r.message == ('safe mode (gravity compensation and damping): intrusion: '
                                              'unexpected_publisher on /vslam/pose; 1 intrusions reported'), r
    # safe mode wins over a hold (the controller sends the safe torque, not the hold)
    assert rep('controller_node', controller(safe_mode=True, holding=True)).message.startswith('safe mode')


def test_controller_events_are_counted_over_the_window():
    start = controller(saturated_steps=10, raw_nonfinite_torques=1)
    w = Window(start)
    assert rep('controller_node', controller(saturated_steps=10, raw_nonfinite_torques=1), w).level == OK
    r = rep('controller_node', controller(saturated_steps=13, raw_nonfinite_torques=1), w)
    assert r.level == WARN and r.message == 'torque saturated on 3 steps'
    assert r.values['saturated_steps_since_last_report'] == 3
    r = rep('controller_node', controller(saturated_steps=13, raw_nonfinite_torques=2), w)
    assert r.level == ERROR and r.message.startswith('non-finite torque on 1 steps: the fallback'), r
    assert r.message.endswith('; torque saturated on 3 steps')          # worst first, all reasons on one line


# --------------------------------------------------------------------------- observer_node
def test_observer_levels():
    r = rep('observer_node', observer())
    assert (r.level, r.message) == (OK, 'corrected: 18 landmarks in view (4 anchors)')
    # one frame without landmarks is not dead reckoning yet; DEAD_RECKONING_WARN_S without any is
    assert rep('observer_node', observer(mode='dead_reckoning', measurements=0, staleness_s=0.01)).level == OK
    stale = h.DEAD_RECKONING_WARN_S
    r = rep('observer_node', observer(mode='dead_reckoning', measurements=0, staleness_s=stale + 0.15))
    assert r.level == WARN and r.message == f'dead reckoning: no landmark for {stale + 0.15:.2f} s (velocity only)'
    assert rep('observer_node', observer(staleness_s=math.nan)).message.startswith('dead reckoning: no landmark '
                                                                                  'measured yet')
    assert rep('observer_node', observer(potential=math.nan)).level == ERROR
    assert rep('observer_node', observer(potential=math.inf)).message == 'estimate not finite'
    # a correction that came out non-finite (restored by the observer, counted as a drop): ERROR for the period
    r = rep('observer_node', observer(dropped_messages=1, drops='/landmarks:nonfinite_result=1'))
    assert r.level == ERROR and r.message.startswith('a correction gave a non-finite estimate 1 times'), r


def test_observer_counts_dead_reckoning_frames_in_the_window():
    beat = Heartbeat(h.RULES['observer_node'])
    beat.update(0, observer())
    for i in range(1, 100):
        dr = i % 5 == 0
        beat.update(i * 10_000_000, observer(mode='dead_reckoning' if dr else 'corrected', measurements=0 if dr else 18,
                                             staleness_s=0.01 if dr else 0.0))
    r = beat.update(1_000_000_000, observer())
    assert r is not None and r.level == OK
    assert r.values['frames'] == 100 and r.values['dead_reckoning_frames'] == 19


# --------------------------------------------------------------------------- simulator_node
def test_simulator_levels():
    assert rep('simulator_node', simulator()).message == 'lockstep, step 1000'
    r = rep('simulator_node', simulator(mode='realtime', intrusion='unexpected_publisher on /effort_command',
                                        intrusions=1, safe_hold_steps=40))
    assert r.level == ERROR and r.message.startswith('safe hold: the command topic cannot be trusted '
                                                     '(unexpected_publisher on /effort_command); 1 intrusions'), r
    assert 'held the arm with its safe torque on 40 steps' in r.message
    w = Window(simulator(mode='realtime', deadline_misses=5, stale_command_steps=2, torque_clamps=7))
    r = rep('simulator_node', simulator(mode='realtime', deadline_misses=9, stale_command_steps=2, torque_clamps=9,
                                        joint_limit_hits=1), w)
    assert r.level == WARN and r.message == '4 deadline misses; limits enforced: 1 joint-limit hits, 2 torque clamps'
    assert r.values['deadline_misses_since_last_report'] == 4 and r.values['stale_command_steps_since_last_report'] == 0
    # a safe hold while the command topic was only ambiguous (no intrusion latched): ERROR for the period
    r = rep('simulator_node', simulator(mode='realtime', safe_hold_steps=3), Window(simulator(mode='realtime')))
    assert r.level == ERROR and r.message.startswith('held the arm with its safe torque on 3 steps'), r


# --------------------------------------------------------------------------- sensors and the front end
def test_landmark_camera_and_detector_levels():
    beat = Heartbeat(h.RULES['landmark_node'])
    assert beat.update(0, landmarks()).level == OK
    for i in range(1, 10):
        beat.update(i * 10_000_000, landmarks(0 if i in (3, 4) else 18))
    r = beat.update(1_000_000_000, landmarks(17))
    assert r.level == WARN and r.message == '2 of 10 frames without landmarks' and r.values['landmarks'] == 17
    assert rep('camera_node', landmarks()).message == 'rendering frames'
    assert rep('marker_detector_node', detector()).message == '18 markers in the last frame'
    assert rep('marker_detector_node', detector(frames=0, markers=0)).message == 'calibrated, no image yet'
    r = rep('marker_detector_node', detector(calibrated=False, frames=0, markers=0))
    assert r.level == WARN and r.message.startswith('no valid camera_info yet'), r
    beat = Heartbeat(h.RULES['marker_detector_node'])
    beat.update(0, detector(frames=1))
    beat.update(5, detector(frames=1, markers=0))          # a camera_info status: no new frame, not counted
    beat.update(10, detector(frames=2, markers=0))         # a frame without markers
    r = beat.update(1_000_000_000, detector(frames=3, markers=0, marker_drops='cut_by_border=2'))
    assert r.level == WARN and r.message == '2 of 2 frames without markers', r
    assert r.values['marker_drops_since_last_report'] == 'cut_by_border=2'


def test_every_node_warns_on_drops_by_reason_since_the_last_report_and_errs_on_an_intrusion():
    start = landmarks(dropped_messages=3, drops='/ground_truth/ee_pose:stale=3')
    for node in h.RULES:
        now = {**{'controller_node': controller, 'observer_node': observer, 'simulator_node': simulator,
                  'marker_detector_node': detector}.get(node, landmarks)(),
               'dropped_messages': 7, 'drops': '/ground_truth/ee_pose:stale=5;/x:future=2'}
        r = rep(node, now, Window({**start}))
        assert r.level == WARN and 'dropped 4 input messages (/ground_truth/ee_pose:stale=2;/x:future=2)' \
            in r.message, (node, r)
        assert r.values['drops_since_last_report'] == '/ground_truth/ee_pose:stale=2;/x:future=2'
        assert rep(node, now, Window(now)).level == OK, node        # nothing new since the last report
        r = rep(node, {**now, 'intrusions': 2}, Window(now))
        assert r.level == ERROR and '2 intrusions reported' in r.message, (node, r)


def test_no_report_carries_the_intrusion_key():
    """Heartbeats are never read as intrusion reports (the controller's safe mode, vslam_run's stop)."""
    worst = {'controller_node': controller(safe_mode=True, intrusion='x', intrusions=1, raw_nonfinite_torques=1),
             'observer_node': observer(potential=math.nan, intrusions=1),
             'simulator_node': simulator(mode='realtime', intrusion='x', intrusions=1, safe_hold_steps=1),
             'marker_detector_node': detector(calibrated=False, intrusions=1)}
    for node, rule in h.RULES.items():
        for now in (worst.get(node, landmarks(0, intrusions=1)), {}):
            r = assess(rule, now, FIRST)
            assert h.INTRUSION_KEY not in r.values, node
            assert r.message and '\n' not in r.message, node


# --------------------------------------------------------------------------- when a node reports
MS = 1_000_000


def test_once_per_simulated_second_at_the_first_status_at_or_after_it():
    beat = Heartbeat(h.RULES['controller_node'])
    sent = [k for k in range(0, 3501, 10) if beat.update(k * MS, controller()) is not None]
    assert sent == [0, 1000, 2000, 3000]
    # statuses that do not fall on whole seconds (realtime skips steps): the first one at or after each second
    beat = Heartbeat(h.RULES['controller_node'])
    stamps = [0, 370, 990, 1003, 1500, 2990, 3020, 3990, 4010]
    sent = [k for k in stamps if beat.update(k * MS, controller()) is not None]
    assert sent == [0, 1003, 2990, 3020, 4010]          # none in [2, 2.99): the 2 s report comes late


def test_a_condition_change_is_reported_at_once_and_events_wait_for_the_period():
    beat = Heartbeat(h.RULES['controller_node'])
    out = {}
    for k in range(0, 3001, 10):
        now = controller(holding=k < 1230, hold_release_time_s=math.nan if k < 1230 else 1.23,
                         safe_mode=k >= 2345, estimate_age_s=0.06 if k >= 2345 else 0.0,
                         saturated_steps=k // 500)               # saturation: an event, at most once a period
        r = beat.update(k * MS, now)
        if r is not None:
            out[k] = r
    assert sorted(out) == [0, 1000, 1230, 2000, 2350, 3000], sorted(out)
    assert [out[k].level for k in sorted(out)] == [WARN, WARN, OK, WARN, ERROR, ERROR]
    # the release at once; the saturation (2 steps since 1 s) in the periodic reports only
    assert out[1000].message == 'start-up hold: waiting for the observer to converge; torque saturated on 2 steps'
    assert out[1230].forced and out[1230].message == 'tracking the reference'
    assert not out[2000].forced and out[2000].message == 'torque saturated on 2 steps'
    # the safe-mode entry at the first status in it (2.350 s: statuses every 10 ms), not at the next second
    assert out[2350].forced and out[2350].message.startswith('safe mode'), out[2350]
    assert out[3000].message.startswith('safe mode') and out[3000].values['saturated_steps_since_last_report'] == 2


def test_a_restarted_node_starts_its_own_grid_and_an_old_stamp_reports_only_a_change():
    beat = Heartbeat(h.RULES['simulator_node'])
    assert beat.update(4_050 * MS, simulator()) is not None          # a node started (or restarted) at 4.05 s
    assert beat.update(4_900 * MS, simulator()) is None
    assert beat.update(10 * MS, simulator()) is None                 # an old stamp is never due
    r = beat.update(20 * MS, simulator(intrusion='x', intrusions=1))  # ... but a change at it is reported, with it
    assert r is not None and r.forced and beat.stamp_ns == 20 * MS
    assert beat.update(5_000 * MS, simulator(intrusion='x', intrusions=1)) is not None


def test_a_silent_node_reports_idle_once_per_period_while_the_clock_runs():
    beat = Heartbeat(h.RULES['controller_node'])
    for k in range(0, 2101, 10):
        beat.update(k * MS, controller(safe_mode=k >= 2000, estimate_age_s=0.06))
    assert beat.idle(2_400 * MS) is None                     # the 3 s report is not due yet
    assert beat.idle(3_499 * MS) is None                     # due, but not IDLE_AFTER_S past it
    r = beat.idle(3_500 * MS, {'intrusions': 2})             # the counts now (an intrusion found meanwhile)
    assert r is not None and r.level == ERROR and beat.stamp_ns == 3_500 * MS
    assert r.message == ('safe mode (gravity compensation and damping): estimate 0.060 s old (timeout 0.05 s); '
                         '2 intrusions reported; no status since 2.100 s (inputs stopped or not used)'), r.message
    assert beat.idle(4_400 * MS) is None and beat.idle(4_500 * MS) is not None      # once per period
    # a status again: reported at once (its condition differs from the silence), then periodic
    back = beat.update(4_600 * MS, controller())
    assert back is not None and back.forced and back.level == OK
    assert beat.idle(5_400 * MS) is None                     # a status came since: not idle
    assert beat.update(4_610 * MS, controller()) is None and beat.update(5_000 * MS, controller()) is not None


# --------------------------------------------------------------------------- on the wire
def test_heartbeats_round_trip_and_are_told_from_intrusion_reports():
    pytest.importorskip('diagnostic_msgs')
    from vslam_control.contract import messages as m

    r = rep('controller_node', controller(safe_mode=True, estimate_age_s=0.07))
    beat = m.make_status(2_345 * MS, 'controller_node: task-space control', r.values, level=r.level,
                         message=r.message)
    beat.status[0].hardware_id = 'long_arm'
    intrusion = m.make_status(2_345 * MS, 'controller_node', {'intrusion_kind': 'unexpected_publisher'}, level=2,
                              message='intrusion: ...')
    beat.status.append(intrusion.status[0])
    (got,) = h.heartbeats_of(beat)
    assert (got.t_s, got.node, got.what, got.level, got.hardware_id) == (2.345, 'controller_node',
                                                                           'task-space control', ERROR, 'long_arm')
    assert got.message.startswith('safe mode') and got.values['safe_mode'] == 'true'


def _heartbeat_and_intrusion():
    from vslam_control.contract import messages as m

    r = rep('controller_node', controller(safe_mode=True, estimate_age_s=0.07))
    beat = m.make_status(0, 'controller_node: task-space control', r.values, level=r.level, message=r.message)
    intrusion = m.make_status(0, 'observer_node', {'intrusion_kind': 'unexpected_publisher', 'topic': '/ee_twist'},
                              level=2, message="intrusion: unexpected_publisher on /ee_twist by node '/rogue'")
    return beat, intrusion


def test_the_controller_and_vslam_run_act_on_intrusion_reports_only():
    """Their own /diagnostics handlers (ControllerNode._on_diagnostics, IntrusionMonitor.on_diagnostics) on a
    safe-mode heartbeat at ERROR and on an intrusion report."""
    pytest.importorskip('rclpy')
    from rclpy.serialization import serialize_message

    from vslam_control.cli.intrusion_monitor import IntrusionMonitor
    from vslam_control.ros.controller_node import ControllerNode

    beat, intrusion = _heartbeat_and_intrusion()

    class Controller:
        def __init__(self):
            self.entered = []

        def source_ok(self, topic):
            return True

        def _enter_intrusion_safe_mode(self, why):
            self.entered.append(why)

    ctl = Controller()
    ControllerNode._on_diagnostics(ctl, beat)
    assert ctl.entered == []
    ControllerNode._on_diagnostics(ctl, intrusion)
    assert ctl.entered == ["observer_node reports intrusion: unexpected_publisher on /ee_twist by node '/rogue'"]

    class Monitor:
        def __init__(self):
            self.found = []

        def _add(self, line):
            self.found.append(line)

    mon = Monitor()
    IntrusionMonitor.on_diagnostics(mon, serialize_message(beat))
    assert mon.found == []
    IntrusionMonitor.on_diagnostics(mon, serialize_message(intrusion))
    assert len(mon.found) == 1 and mon.found[0].startswith('observer_node reports intrusion')
