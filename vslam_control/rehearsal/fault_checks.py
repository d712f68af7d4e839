"""Whether a fault's evidence shows exactly what the fault injects: the injection (:class:`Injection`, read from a
fault's definition by ``faults.injection``), the evidence per camera frame, and one check per kind of fault with its
tolerances. ``faults.fault_evidence`` runs them all.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

#: How late (simulated time) a kill or restart may come after its --kill time. vslam_run compares the kill times
#: with the simulated time of its recorder once per 20 ms of wall time; a recorder starved of CPU catches up in
#: bursts of a few tens of ms of simulated time. Measured on two loaded cores: 1-8 ms late (events and the killed
#: instance's last message alike).
KILL_TOLERANCE_S = 0.1
#: The topic whose message count tells when a killed node died (it publishes it from step 0, once per control
#: step or once per camera frame).
LIFE_TOPIC = {'observer_node': ('/vslam/pose', 'step'), 'landmark_node': ('/landmarks', 'frame'),
              'controller_node': ('/effort_command', 'step')}
#: How far the dead-reckoning interval may be off an occlusion window ("within a frame or two").
WINDOW_TOLERANCE_FRAMES = 2
#: Binomial tolerance of the dropout rates (standard deviations): the rates are drawn with fixed seeds, so the
#: measured values do not change from run to run; 4 sigma keeps the checks valid for other seeds too.
DROPOUT_SIGMAS = 4.0
#: Landmarks per frame of the dropout run compared with the no-fault run at the same frames: besides the
#: binomial spread, the visible set differs a little because the arm moves differently (later hold release).
DROPOUT_GEOMETRY_SLACK = 0.02


@dataclass(frozen=True)
class Injection:
    """What a fault's definition injects: its scenario with the overrides applied, and its vslam_run arguments."""

    duration: float
    dt: float
    camera_dt: float
    kills: tuple[tuple[str, float], ...]
    restarts: frozenset[str]
    restart_overrides: frozenset[str]        # nodes restarted with --restart-set parameters
    occlusion_windows: tuple[tuple[float, float], ...]
    torque_limit_scale: float
    torque_fault_window: tuple[float, float]  # (0, duration) when the scale applies all the time
    dropout_probability: float
    frame_dropout_probability: float
    latency_s: float
    latency_jitter_s: float
    latency_compensation: bool
    delayed_frames: int                      # frames delivered after their stamp, within the run
    rejoin_history_s: float                  # how far back a restarted observer can join (/ee_twist history)


def per_frame(evidence: dict) -> dict[str, np.ndarray]:
    """One entry per camera frame, by stamp (a frame a restarted observer applied again: its last status)."""
    o = evidence['observer']
    last = {float(s): i for i, s in enumerate(o['frame_s'])}
    idx = np.array([last[s] for s in sorted(last)], dtype=np.int64)
    return {k: v[idx] if len(idx) else v[:0] for k, v in o.items()}


def torque_clamps_between(result_or_evidence: dict, t0: float, t1: float) -> int:
    """Steps in [t0, t1) on which the plant clamped the torque (from its cumulative counter)."""
    ev = result_or_evidence.get('evidence', result_or_evidence)
    t, n = ev['torque_clamps']

    def at(x: float) -> int:
        i = int(np.searchsorted(t, x + 1e-9, side='right')) - 1
        return int(n[i]) if i >= 0 else 0
    return at(t1) - at(t0)


def dead_reckoning_runs(result_or_evidence: dict) -> list[tuple[float, float]]:
    """Maximal runs of consecutive dead-reckoning frames: (first frame stamp, last frame stamp)."""
    ev = result_or_evidence.get('evidence', result_or_evidence)
    f = per_frame(ev)
    runs: list[tuple[float, float]] = []
    start = prev = None
    for s, dr in zip(f['frame_s'], f['dead_reckoning']):
        if dr and start is None:
            start = s
        elif not dr and start is not None:
            runs.append((float(start), float(prev)))
            start = None
        prev = s
    if start is not None:
        runs.append((float(start), float(prev)))
    return runs


def check_kills(inj: Injection, ev: dict) -> list[str]:
    problems = []
    killed = {n for n, _ in inj.kills}
    for node, t_kill in inj.kills:
        hits = [t for n, t in ev['kills'] if n == node]
        if not hits:
            problems.append(f'fault not injected: no SIGKILL event for {node} in the run report (--kill '
                            f'{node}@{t_kill:g}, the run lasted {inj.duration:g} s)')
            continue
        if len(hits) > 1 or not t_kill <= hits[0] <= t_kill + KILL_TOLERANCE_S:
            problems.append(f'{node} SIGKILLed at {hits} s, expected once at {t_kill:g} s')
        if node not in inj.restarts:
            continue
        starts = [(code, t) for n, code, t in ev['restarts'] if n == node]
        if not starts:
            problems.append(f'{node} was killed but never restarted')
            continue
        code, t_restart = starts[0]
        if code != -9:
            problems.append(f'{node} exited with code {code}, not by SIGKILL (-9)')
        if not hits[0] <= t_restart <= hits[0] + KILL_TOLERANCE_S:
            problems.append(f'{node} restarted at {t_restart:g} s, {t_restart - hits[0]:.3f} s after its kill')
        msgs = ev['killed_instance_messages'].get(node, {})
        if not msgs or min(msgs.values()) <= 0:
            problems.append(f'the bag holds no messages of the killed {node} instance beyond what the restarted '
                            f'one reports ({msgs}): no second instance ran')
        elif node in LIFE_TOPIC and LIFE_TOPIC[node][0] in msgs:
            # The killed instance published its life topic from step 0 until it died: when did it die?
            topic, per = LIFE_TOPIC[node]
            period = inj.dt if per == 'step' else inj.camera_dt
            t_died = msgs[topic] * period
            if not t_kill - period <= t_died <= t_kill + KILL_TOLERANCE_S + period:
                problems.append(f'the killed {node} published {msgs[topic]} {topic} messages: it died at '
                                f'{t_died:.3f} s, not at its --kill time {t_kill:g} s')
        if node == 'observer_node':
            joins = ev['observer_rejoins_s']
            lo = hits[0] - inj.rejoin_history_s - KILL_TOLERANCE_S
            if len(joins) != 1 or not lo <= joins[0] <= hits[0] + KILL_TOLERANCE_S:
                problems.append(f'restarted observer joined at {joins} s, expected once in [{lo:.3f}, '
                                f'{hits[0] + KILL_TOLERANCE_S:.3f}] s')
    extra = sorted({n for n, _ in ev['kills']} - killed)
    if extra:
        problems.append(f'unexpected SIGKILL of {extra}')
    crashed = sorted({n for n, _, _ in ev['restarts']} - killed)
    if crashed:
        problems.append(f'{crashed} exited without being killed (restarted by the supervisor)')
    if 'observer_node' not in killed and ev['observer_rejoins_s']:
        problems.append(f"the observer's frame stamps go back at {ev['observer_rejoins_s']} s without a kill")
    return problems


def check_occlusion(inj: Injection, ev: dict) -> list[str]:
    """Every occlusion window is one dead-reckoning interval, to within WINDOW_TOLERANCE_FRAMES at each end."""
    problems = []
    f = per_frame(ev)
    s, dr = f['frame_s'], f['dead_reckoning']
    tol = WINDOW_TOLERANCE_FRAMES * inj.camera_dt + 1e-9
    runs = dead_reckoning_runs(ev)
    for a, b in inj.occlusion_windows:
        b_run = min(b, inj.duration)
        if a >= b_run:
            continue
        inside = (s >= a + tol) & (s < b_run - tol)
        if not np.any(inside) or not np.all(dr[inside]):
            problems.append(f'fault not injected: {int(np.count_nonzero(dr[inside]))} of '
                            f'{int(np.count_nonzero(inside))} frames in the occlusion window [{a:g}, {b:g}] s '
                            'were dead reckoning')
            continue
        mid = s[inside][len(s[inside]) // 2]
        first, last = next((r for r in runs if r[0] <= mid <= r[1]), (math.nan, math.nan))
        end = last + inj.camera_dt
        if not (abs(first - a) <= tol and (abs(end - b) <= tol or b > inj.duration)):
            problems.append(f'dead reckoning [{first:g}, {end:g}) s does not match the occlusion window '
                            f'[{a:g}, {b:g}] s (tolerance {WINDOW_TOLERANCE_FRAMES} frames)')
    return problems


def check_torque(inj: Injection, ev: dict) -> list[str]:
    """Clamps inside the torque-fault window, none outside it (the controller itself never exceeds the limits)."""
    t, n = ev['torque_clamps']
    total = int(n[-1]) if len(n) else 0
    if inj.torque_limit_scale >= 1.0:
        return [] if total == 0 else [f'{total} torque clamps in a run without a torque fault']
    a, b = inj.torque_fault_window
    inside = torque_clamps_between(ev, a, b)
    problems = []
    if inside <= 0:
        problems.append(f'fault not injected: no torque clamp in the torque-fault window [{a:g}, {b:g}] s '
                        f'(torque_limit_scale {inj.torque_limit_scale:g})')
    if total - inside:
        problems.append(f'{total - inside} torque clamps outside the torque-fault window [{a:g}, {b:g}] s')
    return problems


def _binomial_ok(k: float, n: float, p: float) -> tuple[bool, float]:
    """Whether k of n events fits probability p (DROPOUT_SIGMAS standard deviations, one count of rounding)."""
    tol = DROPOUT_SIGMAS * math.sqrt(max(n * p * (1 - p), 0.0)) + (1.0 if p > 0 else 0.0)
    return abs(k - n * p) <= tol, tol / max(n, 1)


def check_dropouts(inj: Injection, inj_base: Injection, ev: dict, base: dict | None) -> list[str]:
    """Lost frames (no landmark, outside occlusion windows) at frame_dropout_probability, and landmarks per frame
    at (1 - dropout_probability) / (1 - the no-fault run's) of the no-fault run's at the same frames."""
    problems = []
    f = per_frame(ev)
    tol = WINDOW_TOLERANCE_FRAMES * inj.camera_dt + 1e-9
    s = f['frame_s']
    occluded = np.zeros(len(s), dtype=bool)
    for a, b in inj.occlusion_windows:
        occluded |= (s >= a - tol) & (s < b + tol)
    n, lost = int(np.count_nonzero(~occluded)), int(np.count_nonzero(f['dead_reckoning'] & ~occluded))
    p = inj.frame_dropout_probability
    ok, tol_frac = _binomial_ok(lost, n, p)
    if not ok:
        what = 'fault not injected: ' if p > 0 and lost < n * p else ''
        problems.append(f'{what}{lost} of {n} frames lost outside occlusion windows ({lost / max(n, 1):.3f}), '
                        f'expected {p:g} ± {tol_frac:.3f}')
    q = (1.0 - inj.dropout_probability) / (1.0 - inj_base.dropout_probability)
    if q == 1.0:
        return problems        # no dropouts beyond the scenario's own (and a fault that moves the arm elsewhere,
                               # e.g. the saturation sag, changes what is visible: no comparison then)
    if base is None:
        return [*problems, 'landmark dropouts need the no-fault run to compare with (baseline)']
    fb = per_frame(base)
    _, i, j = np.intersect1d(s, fb['frame_s'], return_indices=True)
    keep = (f['measurements'][i] > 0) & (fb['measurements'][j] > 0) & ~occluded[i]
    m, mb = float(np.sum(f['measurements'][i][keep])), float(np.sum(fb['measurements'][j][keep]))
    ratio = m / mb if mb else math.nan
    spread = DROPOUT_SIGMAS * math.sqrt(q * (1 - q) / max(mb, 1.0)) + DROPOUT_GEOMETRY_SLACK
    if not abs(ratio - q) <= spread:
        what = 'fault not injected: ' if not ratio < q else ''
        problems.append(f'{what}{ratio:.3f} of the no-fault run\'s landmarks per frame, expected {q:.3f} ± '
                        f'{spread:.3f} (dropout_probability {inj.dropout_probability:g})')
    return problems


def check_latency(inj: Injection, ev: dict) -> list[str]:
    """Every delayed frame counted, as compensated or not, and each status's latency within the configured one."""
    comp, uncomp = ev['late_frames_compensated'], ev['late_frames_uncompensated']
    lat = ev['observer']['latency_s']
    if inj.latency_s + inj.latency_jitter_s <= 0:
        if comp or uncomp or (len(lat) and np.nanmax(lat) > 0):
            return [f'late frames ({comp} compensated, {uncomp} not) in a run without latency']
        return []
    problems = []
    want = (inj.delayed_frames, 0) if inj.latency_compensation else (0, inj.delayed_frames)
    if inj.delayed_frames <= 0 or (comp, uncomp) != want:
        what = 'fault not injected: ' if comp + uncomp == 0 else ''
        problems.append(f'{what}{comp} late frames compensated, {uncomp} not; expected {want[0]} and {want[1]} '
                        f'(the {inj.delayed_frames} frames the latency schedule delivers late, compensation '
                        f'{"on" if inj.latency_compensation else "off"})')
    lo, hi = inj.latency_s - inj.dt / 2, inj.latency_s + inj.latency_jitter_s + inj.dt / 2
    if not len(lat) or np.nanmin(lat) < lo or np.nanmax(lat) > hi:
        problems.append(f'status latencies {np.nanmin(lat) if len(lat) else None}..'
                        f'{np.nanmax(lat) if len(lat) else None} s outside [{lo:.4f}, {hi:.4f}] s')
    return problems
