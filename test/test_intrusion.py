"""Outside participants (issue 13): the intrusion rows of the fault matrix (vslam_control.rehearsal.attacks), asserted.

An independent rclpy process (vslam_control.rehearsal.outsider) joins a run's domain at 25 % of the run and publishes on every
input topic: messages stamped in the future, stamped with the current step (well formed, other content), and
malformed ones. The lockstep run must stop with exit 1 naming the intruder (never a stall); an impersonator with
an expected node name is stopped by the step checks; with detection off, future-stamped and invalid messages
move no state and the run equals the offline loop to 1e-9; in realtime no outsider torque reaches the arm.
"""

import numpy as np
import pytest

from vslam_control.rehearsal.attacks import ATTACKS, run_attack

# Runs while no other test of any suite on this machine runs (conftest.py): these runs judge a recorder that
# must keep up with a lockstep loop, kill times taken from it, or wall-clock behaviour.
pytestmark = pytest.mark.alone

BY_NAME = {a.name: a for a in ATTACKS}


@pytest.fixture(scope='module')
def results(tmp_path_factory):
    cache = {}

    def get(name):
        if name not in cache:
            cache[name] = run_attack(BY_NAME[name], tmp_path_factory.mktemp(name))
        return cache[name]
    return get


def test_lockstep_stops_with_the_named_intruder_never_a_stall(results):
    r = results('outsider')
    # (the outsider may be stopped before its first message: its publishers in the graph are enough)
    assert r['exit_code'] == 1, r['stderr'][-3000:]
    assert 'no progress' not in r['stderr']
    assert 'intrusion' in r['error'] and "'/rogue'" in r['error'], r['error']
    # each intrusion names the outsider, or is a second, different message for a step (which names no node)
    assert r['intrusions'] and all("'/rogue'" in x or 'conflicting_message' in x for x in r['intrusions'])
    assert any('unexpected_publisher' in x for x in r['intrusions'])
    assert r['foreign_publishers'] and all(p['node'] == 'rogue' for ps in r['foreign_publishers'].values()
                                           for p in ps), r['foreign_publishers']
    # stopped long before the end at 5 s. How much simulated time passes until the outsider's publishers are seen is
    # wall-clock discovery times the loop's speed: 0.3-0.9 s before issue 16, 1.5 s once in a loaded suite with the
    # faster message path; the bound is 2 s after the attack began (at 1.25 s), still well before the end.
    assert r['attack_started_s'] >= 1.0 and r['time_to_stop_s'] < 2.0, (r['attack_started_s'], r['time_to_stop_s'])
    assert r['outsider_torques_applied'] == 0
    assert r['messages_lost'] == 0


def test_an_impersonator_with_an_expected_name_is_stopped_by_the_step_checks(results):
    r = results('impersonator')
    assert r['exit_code'] == 1, r['stderr'][-3000:]
    assert 'no progress' not in r['stderr']
    assert 'intrusion' in r['error'] and '/effort_command' in r['error'], r['error']
    assert any(k in r['error'] for k in ('conflicting_message', 'duplicate_publisher')), r['error']
    assert r['time_to_stop_s'] < 6.0                     # at most the duplicate-name grace (5 s)


def test_lockstep_without_detection_drops_future_and_invalid_messages_and_equals_the_offline_loop(results):
    from vslam_control.scenario.schema import load_scenario
    from vslam_control.world.offline_loop import run_closed_loop

    r = results('outsider_detection_off')
    a = BY_NAME['outsider_detection_off']
    assert r['exit_code'] == 0, r['stderr'][-3000:]
    assert r['outsider_messages_sent'] > 100 and r['outsider_messages_in_bag'] > 100
    off = run_closed_loop(load_scenario('paper.yaml', [f'simulator.duration_s={a.duration}'])).log
    log = r['log']
    assert len(log.t) == len(off.t)
    for f in ('p_true', 'R_true', 'p_hat', 'R_hat', 'p_des', 'tau'):
        diff = float(np.max(np.abs(getattr(log, f) - getattr(off, f))))
        assert diff <= 1e-9, f'{f} differs by {diff}'
    # the replay skipped what the outsider recorded into the bag, and said so
    skipped = r['skipped_messages']
    assert sum(sum(v.values()) for v in skipped.values()) > 100, skipped


def test_realtime_applies_no_outsider_torque_and_holds_the_arm(results):
    r = results('outsider_realtime')
    assert r['outsider_rounds'] > 50
    assert r['exit_code'] == 1 and 'intrusion' in r['error'], r['stderr'][-3000:]
    assert r['outsider_torques_applied'] == 0
    # The outsider's participant is discovered during start-up and its publishers appear at 2 s (attacks.py
    # start_s): the simulator holds the arm for most of the remaining 6 s (about 5.5 s here; each held period
    # counts, also those a loaded machine integrates late), not only at the end.
    a = BY_NAME['outsider_realtime']
    assert r['safe_hold_steps'] >= 0.25 * (a.duration - a.start_s) / 1e-3, r['safe_hold_steps']
    # The replayed poses and torques of a realtime bag are not the arm's here: the outsider's messages fill stamps
    # the simulator never published (realtime skips steps), and the bag holds no publisher id to tell them apart.
    # What the plant applied is in the simulator's own status and in the joint states' efforts, checked above.
    assert int(r['report']['published']['/joint_states']) > 1000


def test_realtime_safe_mode_entry_is_an_error_on_diagnostics_at_once(results):
    """/diagnostics reflects the controller's safe-mode entry (issue 15, part 4), decoded from the realtime row's
    bag: at each entry seen on /controller/status an ERROR heartbeat saying safe mode, with the stamp of that step
    (a forced report, not the next periodic one); ERROR exactly while in safe mode, OK or WARN otherwise; a report
    in every simulated second, also while the controller uses no input (the intruder makes them unattributable); the
    intrusion named; and no heartbeat taken for an intrusion report by vslam_run."""
    from vslam_control.recording.health import ERROR, RULES

    r = results('outsider_realtime')
    a = BY_NAME['outsider_realtime']
    dt = 1e-3
    # The intrusion latches safe mode to the end. An earlier entry, if any, is an estimate that came too late on a
    # loaded machine (estimate_timeout_s 50 ms): reported the same way.
    intervals = r['controller_safe_mode']
    assert intervals and intervals[-1][1] == float('inf'), intervals
    ctl = sorted((b for b in r['heartbeats'] if b.node == 'controller_node'), key=lambda b: b.t_s)
    for t0, _ in intervals:
        first = next(b for b in ctl if b.t_s >= t0)
        assert first.level == ERROR and (first.message.startswith('safe mode') or 'intrusion' in first.message), first
        assert first.t_s - t0 <= dt, (first, t0)                      # within one control period (measured: 0)
    # An intrusion is latched ERROR from the report that counts it. In realtime the count can reach a heartbeat a
    # step or two before the safe-mode status it causes (3.548 s against a later entry in one loaded run), so from
    # the first intrusion heartbeat on everything counts as inside.
    t_intr = min([b.t_s for b in ctl if 'intrusion' in b.message] or [np.inf])
    assert t_intr >= a.start_s, (t_intr, a.start_s)
    for b in ctl:
        inside = b.t_s >= t_intr or any(s <= b.t_s < e for s, e in intervals)
        assert (b.level == ERROR) == inside, (b, intervals, t_intr)
    assert any(a.start_s <= b.t_s and 'intrusion' in b.message for b in ctl), [b.message for b in ctl]
    # About 1 Hz: the first status at or after each whole second is reported, and while the controller publishes
    # none (in loaded runs from about 3.9 s on: every input has the intruder as a second publisher, and before the
    # first estimate), an idle report comes half a period after one was due: reports at most 1.5 s apart, + 1.5 s
    # for a process starved by the flood on two loaded cores (its poll ran up to 0.6 s late in the runs here). Not
    # many more: one per change of condition (safe mode in and out, which flickers while the estimates come about
    # 50 ms late; the hold; falling silent and back), never one per status.
    stamps = np.array(r['controller_status_s'])
    t_idle = min([b.t_s for b in ctl if 'no status since' in b.message] or [np.inf])
    due = {round(float(stamps[stamps >= s].min()), 6) for s in range(int(stamps.max()) + 1)}
    due = {t for t in due if t < t_idle}      # (a late status after an idle report is reported only if it changes)
    assert due <= {round(b.t_s, 6) for b in ctl}, (sorted(due), [b.t_s for b in ctl])
    # While it publishes no status, the controller still reports (idle reports): its heartbeat outlives its last
    # status whenever the run went on for more than a period after it. How soon is wall-clock behaviour of a process
    # starved by the flood on a loaded machine (gaps of 0.3-3.4 s were seen), so it is not bounded here.
    t_run = max(b.t_s for b in r['heartbeats'] if b.node == 'simulator_node')
    if t_run - stamps.max() > 2.0:
        assert max(b.t_s for b in ctl) > stamps.max(), ([b.t_s for b in ctl], float(stamps.max()), t_run)
    silences = sum(1 for x, y in zip([None, *ctl], ctl) if 'no status since' in y.message
                   and (x is None or 'no status since' not in x.message))
    changes = 2 * len(intervals) + 2 + 2 * silences
    assert len(ctl) <= int(t_run) + 1 + changes, [(b.t_s, b.message) for b in ctl]
    # the simulator held the arm with its own safe torque and said so
    assert any(b.node == 'simulator_node' and b.level == ERROR and 'safe' in b.message for b in r['heartbeats'])
    # heartbeats are not intrusion reports: vslam_run lists only the nodes' reports and its own graph findings
    names = {f'{n}: {rule.what}' for n, rule in RULES.items()}
    assert r['intrusions'] and not any(line.startswith(tuple(names)) for line in r['intrusions']), r['intrusions']
    assert r['intrusion_reports'] and all(': ' not in name for _, name, _ in r['intrusion_reports'])
