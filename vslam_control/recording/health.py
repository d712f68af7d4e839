"""Node health on ``/diagnostics`` (issue 15, part 4): each pipeline node's level from what it already reports.

No rclpy here. Each node hands the values of its own status (the dict it publishes on its status topic, or the few
counts of a node that has none) to a :class:`Heartbeat`, which decides when the node reports on /diagnostics and
what, as ``diagnostic_updater`` does for a C++ node:

* once per :data:`PERIOD_S` of *simulated* time: at the first status stamped at or after each whole period (the
  stamps are the node's steps, so a lockstep run sends the same heartbeats on every run and replay), and
* at once when the level of a *condition* changes (diagnostic_updater's ``force_update``): safe mode, a hold, dead
  reckoning, an intrusion, a safe hold of the arm. So the controller's safe-mode entry is on /diagnostics with the
  stamp of the very step it appears on /controller/status;
* and, while the simulated clock (/clock) runs on but the node publishes no status (its inputs stopped, or it uses
  none of them: a realtime node whose input topic has an intruder), once per period from :data:`IDLE_AFTER_S` after
  a report was due (:meth:`Heartbeat.idle`), with its last values and a WARN saying since when. Realtime only: a
  lockstep loop waits for every node, so nothing runs on while one is silent.

A report's level is the worst of the node's conditions now and of its *events* since the last periodic report:
input drops (by reason), saturated steps, non-finite torques, deadline misses, stale commands, clamps, frames
without landmarks or markers. Events only raise the level of the reports until the next periodic one, so a single
drop cannot make the reports flap between two levels at the status rate.

Levels are those of diagnostic_msgs/DiagnosticStatus: OK 0, WARN 1, ERROR 2 (STALE 3 is the aggregator's verdict on
a silent source; a node never sends it). Each report is one DiagnosticStatus named ``'<node>: <what>'`` (e.g.
``'controller_node: task-space control'``) with a one-line message saying why and the KeyValues that justify it.
A report never carries the key ``intrusion_kind``: that key marks the intrusion reports of ros/intrusion.py, which
the controller (safe mode) and vslam_run (stop) act on.

Every threshold and every message text is in this module.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field

OK, WARN, ERROR, STALE = 0, 1, 2, 3
LEVEL_NAMES = {OK: 'OK', WARN: 'WARN', ERROR: 'ERROR', STALE: 'STALE'}

#: simulated seconds between two periodic reports of a node (diagnostic_updater's default period is 1 s)
PERIOD_S = 1.0
#: observer: dead reckoning is a condition (WARN) once no landmark has been measured for this long; single frames
#: without landmarks (random frame dropouts) are only counted. 10 frames at the 100 Hz camera rate of paper.yaml.
DEAD_RECKONING_WARN_S = 0.1
#: how far past a due report the simulated clock must be, with no status meanwhile, for an idle report
IDLE_AFTER_S = 0.5
#: the key of the intrusion reports (pipeline_inputs.PipelineInputs._on_intrusion); never in a heartbeat
INTRUSION_KEY = 'intrusion_kind'


@dataclass(frozen=True)
class Finding:
    """One reason for a level above OK."""

    level: int
    text: str


def _count(v) -> int:
    try:
        x = float(v or 0)
    except (TypeError, ValueError):
        return 0
    return int(x) if math.isfinite(x) else 0


@dataclass(frozen=True)
class Window:
    """What happened since the last periodic report: the status values at that report (None: none yet, every
    counter counts from 0, the node's start), how many statuses since showed each mark, and how many statuses."""

    start: Mapping[str, object] | None
    marks: Mapping[str, int] = field(default_factory=dict)
    reports: int = 0

    def delta(self, now: Mapping[str, object], key: str) -> int:
        """Increase of the cumulative counter ``key`` over the window (a counter a node cannot measure is NaN:
        the realtime simulator's stale commands with forward_command, whose commands carry no stamp; it counts 0)."""
        before = 0 if self.start is None else _count(self.start.get(key, 0))
        return max(_count(now.get(key, 0)) - before, 0)

    def drops(self, now: Mapping[str, object], key: str = 'drops') -> dict[str, int]:
        """Drops by 'topic:reason' over the window, from a status's drop summary (InputGate.summary)."""
        a = parse_counts(str(now.get(key, '')))
        b = parse_counts(str(self.start.get(key, ''))) if self.start is not None else {}
        return {k: n - b.get(k, 0) for k, n in sorted(a.items()) if n > b.get(k, 0)}


@dataclass(frozen=True)
class Report:
    """What a node sends on /diagnostics: one DiagnosticStatus."""

    level: int
    message: str
    values: dict[str, object]
    forced: bool = False        # sent because a condition changed level, not by the period


@dataclass(frozen=True)
class Rule:
    """How one node's status values map to its health.

    ``conditions(now)``: what holds now (a change of their level forces a report); ``events(now, window)``: what
    happened since the last periodic report; ``values(now, window)``: the KeyValues that justify the level;
    ``ok(now)``: the message when nothing is wrong; ``marks(prev, now)``: names counted per status over the window
    (for events no counter of the node's status has, e.g. a frame without landmarks).
    """

    what: str
    conditions: Callable[[Mapping], list[Finding]]
    events: Callable[[Mapping, Window], list[Finding]]
    values: Callable[[Mapping, Window], dict]
    ok: Callable[[Mapping], str]
    marks: Callable[[Mapping | None, Mapping], Iterable[str]] = lambda prev, now: ()


def parse_counts(text: str) -> dict[str, int]:
    """'a=1;b=2' (InputGate.summary, the detector's marker drops) as a dict; unparsable items are skipped."""
    out: dict[str, int] = {}
    for item in filter(None, (text or '').split(';')):
        key, _, n = item.rpartition('=')
        try:
            out[key] = int(n)
        except ValueError:
            continue
    return out


def _summary(counts: Mapping[str, int]) -> str:
    return ';'.join(f'{k}={v}' for k, v in counts.items())


def _float(now: Mapping, key: str) -> float:
    try:
        return float(now.get(key, math.nan))
    except (TypeError, ValueError):
        return math.nan


# --------------------------------------------------------------------------- shared by every node
def common_conditions(now: Mapping) -> list[Finding]:
    """An intrusion is latched (ros/intrusion.py): ERROR for the rest of the run."""
    n = int(now.get('intrusions', 0) or 0)
    return [Finding(ERROR, f'{n} intrusions reported')] if n else []


def common_events(now: Mapping, w: Window) -> list[Finding]:
    """Input messages the node's InputGate dropped since the last report, by reason."""
    drops = w.drops(now)
    if not drops:
        return []
    return [Finding(WARN, f'dropped {sum(drops.values())} input messages ({_summary(drops)})')]


def common_values(now: Mapping, w: Window) -> dict:
    return {'dropped_messages': int(now.get('dropped_messages', 0) or 0),
            'drops_since_last_report': _summary(w.drops(now)), 'intrusions': int(now.get('intrusions', 0) or 0)}


# --------------------------------------------------------------------------- controller_node
def controller_conditions(now: Mapping) -> list[Finding]:
    out = []
    if now.get('safe_mode'):
        intrusion = str(now.get('intrusion', '') or '')
        if intrusion:
            why = f'intrusion: {intrusion}'
        elif now.get('deactivated') in (True, 'true'):
            why = 'deactivated (lifecycle): it answers with the safe torque until activated'
        else:
            timeout = _float(now, 'estimate_timeout_s')
            why = f"estimate {_float(now, 'estimate_age_s'):.3f} s old" + (
                f' (timeout {timeout:g} s)' if math.isfinite(timeout) else '')
        out.append(Finding(ERROR, f'safe mode (gravity compensation and damping): {why}'))
    elif now.get('holding'):
        if math.isfinite(_float(now, 'hold_release_time_s')):
            out.append(Finding(WARN, 're-hold: the observer potential rose (a restarted or diverged observer)'))
        else:
            out.append(Finding(WARN, 'start-up hold: waiting for the observer to converge'))
    return out


def _counted(now: Mapping, w: Window, rows) -> list[Finding]:
    """A finding per (counter, level, text with {n}) row whose counter rose over the window."""
    return [Finding(level, text.format(n=n)) for key, level, text in rows if (n := w.delta(now, key))]


CONTROLLER_COUNTERS = (
    ('raw_nonfinite_torques', ERROR, 'non-finite torque on {n} steps: the fallback (gravity compensation and '
                                     'damping) was sent'),
    ('saturated_steps', WARN, 'torque saturated on {n} steps'))


def controller_events(now: Mapping, w: Window) -> list[Finding]:
    return _counted(now, w, CONTROLLER_COUNTERS)


def controller_values(now: Mapping, w: Window) -> dict:
    return {'safe_mode': bool(now.get('safe_mode')), 'estimate_age_s': _float(now, 'estimate_age_s'),
            'estimate_timeout_s': _float(now, 'estimate_timeout_s'), 'holding': bool(now.get('holding')),
            'hold_release_time_s': _float(now, 'hold_release_time_s'), 'potential': _float(now, 'potential'),
            'mode': now.get('mode', ''), 'saturated_steps_since_last_report': w.delta(now, 'saturated_steps'),
            'nonfinite_torques_since_last_report': w.delta(now, 'raw_nonfinite_torques'),
            'intrusion': str(now.get('intrusion', '') or '')}


# --------------------------------------------------------------------------- observer_node
def observer_conditions(now: Mapping) -> list[Finding]:
    if not math.isfinite(_float(now, 'potential')):
        return [Finding(ERROR, 'estimate not finite')]
    stale = _float(now, 'staleness_s')
    if math.isnan(stale):
        return [Finding(WARN, 'dead reckoning: no landmark measured yet (velocity only)')]
    if stale >= DEAD_RECKONING_WARN_S:
        return [Finding(WARN, f'dead reckoning: no landmark for {stale:.2f} s (velocity only)')]
    return []


def observer_events(now: Mapping, w: Window) -> list[Finding]:
    n = w.drops(now).get('/landmarks:nonfinite_result', 0)
    return [Finding(ERROR, f'a correction gave a non-finite estimate {n} times (the estimate was restored)')] \
        if n else []


def observer_values(now: Mapping, w: Window) -> dict:
    return {'mode': now.get('mode', ''), 'measurements': int(now.get('measurements', 0) or 0),
            'visible_map': int(now.get('visible_map', 0) or 0),
            'visible_anchors': int(now.get('visible_anchors', 0) or 0), 'staleness_s': _float(now, 'staleness_s'),
            'potential': _float(now, 'potential'), 'jumps': int(now.get('jumps', 0) or 0), 'frames': w.reports,
            'dead_reckoning_frames': w.marks.get('dead_reckoning', 0)}


def observer_marks(prev: Mapping | None, now: Mapping) -> Iterable[str]:
    return ('dead_reckoning',) if now.get('mode') == 'dead_reckoning' else ()


# --------------------------------------------------------------------------- simulator_node
def simulator_conditions(now: Mapping) -> list[Finding]:
    intrusion = str(now.get('intrusion', '') or '')
    if not intrusion:
        return []
    if now.get('mode') == 'realtime':
        return [Finding(ERROR, f'safe hold: the command topic cannot be trusted ({intrusion})')]
    return [Finding(ERROR, f'run stopped: intrusion on the command topic ({intrusion})')]


SIMULATOR_LIMITS = (('joint_limit_hits', 'joint-limit hits'), ('velocity_clamps', 'velocity clamps'),
                    ('torque_clamps', 'torque clamps'))


SIMULATOR_COUNTERS = (
    ('safe_hold_steps', ERROR, 'held the arm with its safe torque on {n} steps (command topic intruded or '
                               'ambiguous)'),
    ('deadline_misses', WARN, '{n} deadline misses'),
    ('stale_command_steps', WARN, '{n} steps on a stale command'))


def simulator_events(now: Mapping, w: Window) -> list[Finding]:
    out = _counted(now, w, SIMULATOR_COUNTERS)
    limits = [f'{d} {text}' for key, text in SIMULATOR_LIMITS if (d := w.delta(now, key))]
    if limits:
        out.append(Finding(WARN, 'limits enforced: ' + ', '.join(limits)))
    return out


def simulator_values(now: Mapping, w: Window) -> dict:
    out = {'mode': now.get('mode', ''), 'step': int(now.get('step', 0) or 0)}
    for key in ('safe_hold_steps', 'deadline_misses', 'stale_command_steps', *(k for k, _ in SIMULATOR_LIMITS)):
        out[f'{key}_since_last_report'] = w.delta(now, key)
    out['intrusion'] = str(now.get('intrusion', '') or '')
    return out


# --------------------------------------------------------------------------- landmark_node, camera_node
def landmark_events(now: Mapping, w: Window) -> list[Finding]:
    n = w.marks.get('empty_frame', 0)
    return [Finding(WARN, f'{n} of {w.reports} frames without landmarks')] if n else []


def landmark_values(now: Mapping, w: Window) -> dict:
    return {'landmarks': int(now.get('landmarks', 0) or 0), 'frames': w.reports,
            'frames_without_landmarks': w.marks.get('empty_frame', 0)}


def landmark_marks(prev: Mapping | None, now: Mapping) -> Iterable[str]:
    return ('empty_frame',) if not now.get('landmarks') else ()


# --------------------------------------------------------------------------- marker_detector_node
def detector_conditions(now: Mapping) -> list[Finding]:
    if not now.get('calibrated') and int(now.get('images_received', 0) or 0) > 0:
        return [Finding(WARN, 'no valid camera_info yet: images held or dropped')]
    return []


def detector_events(now: Mapping, w: Window) -> list[Finding]:
    n = w.marks.get('empty_frame', 0)
    return [Finding(WARN, f"{n} of {w.delta(now, 'frames')} frames without markers")] if n else []


def detector_values(now: Mapping, w: Window) -> dict:
    return {'markers': int(now.get('markers', 0) or 0), 'frames': w.delta(now, 'frames'),
            'frames_without_markers': w.marks.get('empty_frame', 0), 'calibrated': bool(now.get('calibrated')),
            'marker_drops_since_last_report': _summary(w.drops(now, 'marker_drops'))}


def detector_marks(prev: Mapping | None, now: Mapping) -> Iterable[str]:
    """A frame processed (the frame counter moved) that found no marker."""
    before = int(prev.get('frames', 0) or 0) if prev is not None else 0
    return ('empty_frame',) if int(now.get('frames', 0) or 0) > before and not now.get('markers') else ()


# --------------------------------------------------------------------------- command_watchdog_node
def watchdog_conditions(now: Mapping) -> list[Finding]:
    """ERROR while it holds the arm; WARN for the rest of the run once it has (latched: the controller stopped
    commanding at least once, which someone must look at)."""
    fires = _count(now.get('fires', 0))
    if now.get('state') == 'holding':
        return [Finding(ERROR, f"holding the arm with the safe torque: no command for {_float(now, 'silence_s'):.3f} s "
                               f"(timeout {_float(now, 'command_timeout_s'):g} s)")]
    if fires:
        return [Finding(WARN, f"the controller stopped commanding {fires} times (the longest silence "
                              f"{_float(now, 'longest_silence_s'):.3f} s): the arm was held each time, commands "
                              'resumed')]
    return []


def watchdog_values(now: Mapping, w: Window) -> dict:
    return {'state': now.get('state', ''), 'command_timeout_s': _float(now, 'command_timeout_s'),
            'silence_s': _float(now, 'silence_s'), 'commands': _count(now.get('commands', 0)),
            'fires': _count(now.get('fires', 0)), 'hold_commands': _count(now.get('hold_commands', 0)),
            'resumes': _count(now.get('resumes', 0)), 'longest_silence_s': _float(now, 'longest_silence_s')}


def _watchdog_ok(now: Mapping) -> str:
    if now.get('state') == 'waiting':
        return 'waiting for the first command'
    return f"watching the commands (timeout {_float(now, 'command_timeout_s'):g} s)"


def _none(now: Mapping, w: Window | None = None) -> list[Finding]:
    return []


#: table node name (PipelineNode.NODE_NAME) → its rule
RULES: dict[str, Rule] = {
    'controller_node': Rule('task-space control', controller_conditions, controller_events, controller_values,
                            lambda now: 'tracking the reference'),
    'observer_node': Rule('VSLAM estimate', observer_conditions, observer_events, observer_values,
                          lambda now: f"corrected: {now.get('measurements', 0)} landmarks in view "
                                      f"({now.get('visible_anchors', 0)} anchors)", observer_marks),
    'simulator_node': Rule('arm simulation', simulator_conditions, simulator_events, simulator_values,
                           lambda now: f"{now.get('mode', '')}, step {now.get('step', '')}"),
    'landmark_node': Rule('landmark sensor', _none, landmark_events, landmark_values,
                          lambda now: f"{now.get('landmarks', 0)} landmarks in the last frame", landmark_marks),
    'camera_node': Rule('camera', _none, _none, lambda now, w: {'frames': w.reports},
                        lambda now: 'rendering frames'),
    'marker_detector_node': Rule('marker detection', detector_conditions, detector_events, detector_values,
                                 lambda now: f"{now.get('markers', 0)} markers in the last frame" if now.get('frames')
                                 else 'calibrated, no image yet', detector_marks),
    'command_watchdog_node': Rule('command watchdog', watchdog_conditions, _none, watchdog_values, _watchdog_ok),
}


def assess(rule: Rule, now: Mapping, window: Window, forced: bool = False, extra: tuple[Finding, ...] = ()) -> Report:
    """The report of a node whose status is ``now``: the worst finding's level, the findings worst first (the
    node's own conditions, then the shared ones, then the events) as the message or else the rule's OK text, and the
    rule's values plus the drop and intrusion counts."""
    findings = [*rule.conditions(now), *common_conditions(now), *extra, *rule.events(now, window),
                *common_events(now, window)]
    findings.sort(key=lambda f: -f.level)                       # stable: worst first, then in rule order
    level = findings[0].level if findings else OK
    message = '; '.join(f.text for f in findings) if findings else rule.ok(now)
    return Report(level, message, {**rule.values(now, window), **common_values(now, window)}, forced)


def condition_level(rule: Rule, now: Mapping) -> int:
    """The level of what holds now (not of the events): a change of it forces a report."""
    return max((f.level for f in (*common_conditions(now), *rule.conditions(now))), default=OK)


class Heartbeat:
    """When and what one node reports on /diagnostics (see the module docstring)."""

    def __init__(self, rule: Rule, period_s: float = PERIOD_S):
        self.rule = rule
        self.period_ns = int(round(period_s * 1e9))
        self.stamp_ns = 0                   # of the last report (its header stamp)
        self._next_ns: int | None = None    # the next periodic report is due at the first status at or after it
        self._condition: int | None = None
        self._start: Mapping | None = None
        self._marks: dict[str, int] = {}
        self._reports = 0
        self._prev: Mapping | None = None
        self._fresh = False                 # a status came since the last idle check
        self._last_status_ns = 0

    def update(self, ns: int, now: Mapping) -> Report | None:
        """A status of the node, stamped ``ns`` (its step), with values ``now``: the report to send (stamped ``ns``,
        :attr:`stamp_ns`), or None. A status stamped before the next due time (also one that arrives late, after
        an idle report) is reported only if it changes the condition's level."""
        self._last_status_ns = ns = int(ns)
        for mark in self.rule.marks(self._prev, now):
            self._marks[mark] = self._marks.get(mark, 0) + 1
        self._reports += 1
        self._prev = now
        self._fresh = True
        level = condition_level(self.rule, now)
        due = self._next_ns is None or ns >= self._next_ns
        if not due and level == self._condition:
            return None
        self._condition = level
        self.stamp_ns = ns
        report = assess(self.rule, now, Window(self._start, dict(self._marks), self._reports), forced=not due)
        if due:
            self._start, self._marks, self._reports = now, {}, 0
            self._next_ns = (ns // self.period_ns + 1) * self.period_ns
        return report

    def idle(self, ns: int, current: Mapping | None = None) -> Report | None:
        """Called periodically (a timer on the simulated clock, which reads ``ns``): if no status came since the
        last call and a report has been due for :data:`IDLE_AFTER_S`, the report to send (the last status's values
        updated with ``current``, e.g. the node's drop and intrusion counts now, and a WARN saying since when the
        node has been silent), else None. A node that keeps publishing statuses, even late ones, is not idle."""
        if self._fresh:
            self._fresh = False
            return None
        if self._prev is None or self._next_ns is None or ns < self._next_ns + int(round(IDLE_AFTER_S * 1e9)):
            return None
        silent = Finding(WARN, f'no status since {self._last_status_ns * 1e-9:.3f} s (inputs stopped or not used)')
        now = {**self._prev, **(current or {})}
        report = assess(self.rule, now, Window(self._start, dict(self._marks), self._reports), extra=(silent,))
        self._condition = None                  # the first status after the silence is reported at once
        self.stamp_ns = ns
        self._start, self._marks, self._reports = now, {}, 0
        self._next_ns = (ns // self.period_ns + 1) * self.period_ns
        return report


# --------------------------------------------------------------------------- inputs taken at all (issue 25)
#: wall-clock seconds between two judgements of whether a realtime node takes any of its inputs
INPUT_WATCH_PERIOD_S = 1.0
#: what the input reports are called: '<node>: inputs' on /diagnostics, '<status name> inputs' on a status topic
INPUTS_WHAT = 'inputs'


def inputs_status_name(status_name: str) -> str:
    """The name of a node's input report on its own status topic (beside its status ``status_name``)."""
    return f'{status_name} {INPUTS_WHAT}'


class InputWatch:
    """Whether a realtime node takes any of its inputs, judged every :data:`INPUT_WATCH_PERIOD_S` of wall clock
    from its activation on, whatever its inputs' stamps say (a node that drops every message publishes nothing
    else, so its statuses and heartbeats would stay silent and nothing would tell the user why).

    :meth:`tick` gets the cumulative counts of messages taken and dropped (by 'topic:reason'): ERROR when nothing
    was taken since the last tick and messages were dropped (naming the reasons and counts since then), WARN when
    nothing at all has come yet, OK once when inputs are taken again after either. None: nothing to say (taking
    inputs, as before)."""

    def __init__(self) -> None:
        self._taken = 0
        self._drops: dict[str, int] = {}
        self._level = OK
        self.ticks = 0

    def tick(self, taken: int, drops: Mapping[str, int]) -> Report | None:
        self.ticks += 1
        new_drops = {k: n - self._drops.get(k, 0) for k, n in sorted(drops.items()) if n > self._drops.get(k, 0)}
        took = taken - self._taken
        self._taken, self._drops = taken, dict(drops)
        values = {'taken': took, 'taken_total': taken, 'dropped': sum(new_drops.values()),
                  'drops': _summary(new_drops), 'period_s': INPUT_WATCH_PERIOD_S}
        if took > 0:
            level, message = OK, f'{took} input messages taken in the last {INPUT_WATCH_PERIOD_S:g} s'
        elif new_drops:
            level = ERROR
            message = (f'no input taken in the last {INPUT_WATCH_PERIOD_S:g} s; dropped '
                       + ', '.join(f'{k} ×{n}' for k, n in new_drops.items()))
        elif taken == 0:
            level, message = WARN, 'no input message has come yet'
        else:
            level, message = WARN, f'no input message in the last {INPUT_WATCH_PERIOD_S:g} s'
        if level == OK and self._level == OK:
            return None
        self._level = level
        return Report(level, message, values)


# --------------------------------------------------------------------------- reading them back (bags, tests)
@dataclass(frozen=True)
class HeartbeatRecord:
    """A heartbeat as read back from /diagnostics."""

    t_s: float
    node: str
    what: str
    level: int
    message: str
    hardware_id: str
    values: dict[str, str]


WHATS = frozenset(r.what for r in RULES.values())


def heartbeats_of(msg) -> list[HeartbeatRecord]:
    """The heartbeats in a DiagnosticArray (an rclpy or a rosbags message): the statuses named '<node>: <what>' of
    a known rule that carry no intrusion_kind (intrusion reports are named after the node alone)."""
    t = (int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec)) * 1e-9
    out = []
    for st in msg.status:
        node, sep, what = st.name.partition(': ')
        values = {kv.key: kv.value for kv in st.values}
        if not sep or what not in WHATS or INTRUSION_KEY in values:
            continue
        level = st.level[0] if isinstance(st.level, (bytes, bytearray)) else int(st.level)
        out.append(HeartbeatRecord(t, node, what, level, st.message, st.hardware_id, values))
    return out
