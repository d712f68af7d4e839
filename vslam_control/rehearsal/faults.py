"""The fault matrix: each fault, how it is injected, what is expected, and its measured outcome.

Shared by the test suite (``test/test_fault_matrix.py``, which asserts the expectations) and
``bench/fault_matrix.py`` (which prints the README table). Pipeline faults run the real nodes through
``vslam_run``; sensing faults use the offline loop, which lockstep runs reproduce sample for sample.

Every run also collects the *evidence* that its fault happened (:func:`run_fault` ``result['evidence']``): the
kill/restart events of the run report, the observer's per-frame status (measurements, dead reckoning, latency,
late-frame counts), the plant's torque-clamp counter over time, the controller's hold intervals and the non-finite
torque commands. Pipeline runs read it from the bag (``/vslam/status``, ``/simulator/status``,
``/controller/status``, ``/effort_command``) and the run report; offline runs record the same quantities from the
loop's objects (the ones the nodes publish).
:func:`fault_evidence` compares it with what the fault's definition injects (:func:`injection`) and lists what
does not fit, e.g. a ``--kill`` that never fired or an occlusion window that produced no dead reckoning.
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vslam_control.recording.metrics import compute_metrics, recovery_metrics


@dataclass(frozen=True)
class Fault:
    name: str
    description: str
    expected: str
    kind: str                              # 'pipeline' (vslam_run) or 'offline' (vslam_sim loop)
    t_fault: float
    t_fault_end: float | None = None
    duration: float = 14.0
    run_args: tuple[str, ...] = ()         # extra vslam_run arguments
    overrides: tuple[str, ...] = ()        # --set overrides
    config: str = 'paper.yaml'
    threshold_m: float = 1e-3


WHOLE_RUN = math.inf                       # t_fault_end of a fault that lasts the whole run

WRONG_START = ("--restart-set", "observer_node.initial_position=[4.2, -1.0, 2.0]",
               "--restart-set", "observer_node.initial_rpy=[2.0, 0.5, -1.0]")

FAULTS: tuple[Fault, ...] = (
    Fault('observer_restart', 'observer_node SIGKILLed at 5 s, restarted with a wrong estimate (1.9 m, 130° off)',
          'the loop pauses (lockstep), the controller holds while the new observer re-converges, then tracks again',
          'pipeline', 5.0, run_args=('--kill', 'observer_node@5', '--restart', 'observer_node', *WRONG_START)),
    Fault('landmark_restart', 'landmark_node SIGKILLed at 5 s, restarted',
          'the loop pauses until the camera is back; the estimate is unaffected', 'pipeline', 5.0,
          run_args=('--kill', 'landmark_node@5', '--restart', 'landmark_node')),
    Fault('occlusion', 'every landmark hidden for 2 s during the square (9-11 s)',
          'the observer propagates on velocity alone and says so; tracking continues', 'offline', 9.0, 11.0,
          overrides=('landmarks.occlusion_windows=[9.0, 11.0]',)),
    Fault('occlusion_noisy', 'realistic.yaml (noise, bias): every landmark hidden for 2 s (9-11 s)',
          'velocity-only propagation drifts with the bias, then the anchors pull it back (5 mm threshold)',
          'offline', 9.0, 11.0, overrides=('landmarks.occlusion_windows=[9.0, 11.0]',), config='realistic.yaml',
          threshold_m=5e-3),
    Fault('torque_saturation', 'actuators deliver at most 34 % of the URDF effort limits during 9-11 s',
          'the lift saturates (gravity alone needs 35 %), the arm sags and lags; tracking recovers when the '
          'torque returns', 'offline', 9.0, 11.0,
          overrides=('simulator.torque_limit_scale=0.34', 'simulator.torque_fault_window=[9.0, 11.0]')),
    Fault('latency', 'every camera frame 40-60 ms late (40 ms latency + uniform 20 ms jitter), whole run, real '
          'nodes', 'frames applied at their stamp (exact compensation): tracking as without latency', 'pipeline',
          0.0, WHOLE_RUN, overrides=('/**.latency_s=0.04', '/**.latency_jitter_s=0.02')),
    Fault('latency_uncompensated', 'the same latency, compensation off (observer_node.latency_compensation=false)',
          'the estimate lags the motion by about v·latency: a centimetre-level error while the square is drawn '
          '(25 mm threshold)', 'offline', 0.0, WHOLE_RUN,
          overrides=('/**.latency_s=0.04', '/**.latency_jitter_s=0.02', 'observer_node.latency_compensation=false'),
          threshold_m=25e-3),
    Fault('dropouts', '30 % of landmarks and 20 % of camera frames lost at random, whole run',
          'convergence as without dropouts, a little slower', 'offline', 0.0, WHOLE_RUN,
          overrides=('landmarks.dropout_probability=0.3', 'landmarks.frame_dropout_probability=0.2')),
)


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


def injection(fault: Fault) -> Injection:
    """Read what ``fault`` injects from its own definition (the same parsers vslam_run and vslam_sim use)."""
    from vslam_control.cli.node_options import parse_faults
    from vslam_control.cli.run import build_parser
    from vslam_control.contract import topics as tp
    from vslam_control.scenario.components import build_measurement_delay
    from vslam_control.scenario.schema import SHARED, load_scenario

    scn = load_scenario(fault.config, [*fault.overrides, f'simulator_node.duration_s={fault.duration}'])
    args = build_parser().parse_args(list(fault.run_args))
    kills, restarts, extra = parse_faults(args, tp.pipeline_nodes(scn.value(SHARED, 'sensor')))
    dt, every = scn.control_dt, scn.camera_every
    n = int(round(fault.duration / dt))
    delay = build_measurement_delay(scn)
    delayed = sum(1 for k in range(0, n, every) if k < delay.arrival(k) < n) if delay.active else 0
    lm, sim = scn.sections['landmark_node'], scn.sections['simulator_node']
    w = np.asarray(lm['occlusion_windows'], dtype=float).reshape(-1, 2)
    window = tuple(float(x) for x in sim['torque_fault_window']) or (0.0, float(fault.duration))
    return Injection(
        duration=float(fault.duration), dt=dt, camera_dt=dt * every, kills=tuple(kills),
        restarts=frozenset(restarts), restart_overrides=frozenset(extra),
        occlusion_windows=tuple((float(a), float(b)) for a, b in w),
        torque_limit_scale=float(sim['torque_limit_scale']), torque_fault_window=window,
        dropout_probability=float(lm['dropout_probability']),
        frame_dropout_probability=float(lm['frame_dropout_probability']),
        latency_s=float(scn.value(SHARED, 'latency_s')), latency_jitter_s=float(scn.value(SHARED, 'latency_jitter_s')),
        latency_compensation=bool(scn.value('observer_node', 'latency_compensation')), delayed_frames=delayed,
        rejoin_history_s=tp.BY_NAME['/ee_twist'].qos.depth * dt)


def without_fault(fault: Fault) -> Fault:
    """The same scenario and duration with the fault removed: no overrides, no kills (the offline loop, which
    lockstep runs of the nodes reproduce sample for sample). Its columns are measured from the start of the run,
    as for a whole-run fault; its name depends only on the scenario and duration, so faults can share it."""
    name = f'{Path(fault.config).stem}_no_fault_{fault.duration:g}s'      # shared by the faults of one scenario
    return dataclasses.replace(fault, name=name, description=f'{fault.config}, no fault', kind='offline',
                               run_args=(), overrides=(), t_fault=0.0, t_fault_end=WHOLE_RUN)


def run_fault(fault: Fault, workdir: Path | None = None) -> dict:
    """Inject one fault and measure: time to re-converge, max error during the fault, lost messages, non-finite
    torques, and the evidence that the fault happened (see the module docstring; :func:`fault_evidence`).

    Besides the columns of the README table the result holds the flat counters ``kill_events``,
    ``restart_events``, ``frames``, ``dead_reckoning_frames``, ``mean_measurements_per_frame``,
    ``late_frames_compensated``/``uncompensated``, ``torque_clamps``, ``nonfinite_torques`` (non-finite values in
    the torque commands sent to the arm: the recorded /effort_command, or what the offline plant received),
    ``raw_nonfinite_torques`` (the controller's count before it sanitises, None if it does not report one), the
    arrays in ``evidence`` and the replayed ``log``.
    """
    if fault.kind == 'offline':
        log, evidence, lost = _run_offline(fault)
    else:
        from vslam_control.recording.bag import read_run_log

        tmp = tempfile.TemporaryDirectory() if workdir is None else None
        base = Path(tmp.name) if tmp else workdir
        bag = base / fault.name
        cmd = [sys.executable, '-m', 'vslam_control.cli.run', '--duration', str(fault.duration), '--bag', str(bag),
               '--no-metrics', *fault.run_args, *[a for o in fault.overrides for a in ('--set', o)]]
        try:
            proc = subprocess.run(cmd, capture_output=True, text=True, timeout=900)
            if proc.returncode != 0:
                raise RuntimeError(f'{fault.name}: vslam_run failed: {proc.stderr.strip().splitlines()[-1:]}')
            report = json.loads((bag / 'vslam_run_report.json').read_text())
            evidence = read_fault_evidence(bag, report)        # first: read_run_log refuses non-finite efforts
            log, _ = read_run_log(bag)
        finally:
            if tmp:
                tmp.cleanup()
        lost = sum(report['lost'].values())
    rec = recovery_metrics(log, fault.t_fault, fault.t_fault_end, fault.threshold_m)
    m = compute_metrics(log)
    frames = _frames(evidence)
    return {'fault': fault.name, **rec, 'messages_lost': lost,
            'rms_position_error_over_square_m': m['tracking']['rms_position_error_m'],
            'final_position_error_m': m['tracking']['final_position_error_m'],
            # replaces recovery_metrics' count over the replayed log, which the controller has already sanitised
            'nonfinite_torques': evidence['nonfinite_torque_values'],
            'raw_nonfinite_torques': evidence['raw_nonfinite_torques'],
            'kill_events': evidence['kills'], 'restart_events': evidence['restarts'],
            'frames': len(frames['frame_s']), 'dead_reckoning_frames': int(np.count_nonzero(frames['dead_reckoning'])),
            'mean_measurements_per_frame': float(np.mean(frames['measurements'])) if len(frames['frame_s']) else 0.0,
            'late_frames_compensated': evidence['late_frames_compensated'],
            'late_frames_uncompensated': evidence['late_frames_uncompensated'],
            'torque_clamps': int(evidence['torque_clamps'][1][-1]) if len(evidence['torque_clamps'][1]) else 0,
            'evidence': evidence, 'log': log}


# --------------------------------------------------------------------------- collecting the evidence
def _run_offline(fault: Fault):
    """The offline loop, with the observer deliveries and the plant's clamp counter recorded per step.

    The probes record what the nodes publish: one observer status per delivery with a report (stamped with the
    delivery step, carrying the frame stamp, its measurement count and the late-frame counters; dead reckoning when
    the frame had no measurement), and the plant's cumulative ``torque_clamps`` stamped with the step it has
    reached, as /simulator/status is.
    """
    from vslam_control.scenario.schema import load_scenario
    from vslam_control.world.offline_loop import ClosedLoop

    loop = ClosedLoop(load_scenario(fault.config, [*fault.overrides, f'simulator_node.duration_s={fault.duration}']))
    sim, fusion, dt = loop.sim, loop.fusion, loop.scn.control_dt
    n = int(round(fault.duration / dt))
    clamp_t, clamp_n = np.zeros(n), np.zeros(n, dtype=np.int64)
    deliveries: list[tuple[float, float, int, float]] = []
    nonfinite = [0]
    step, correct_frames = sim.step, fusion.correct_frames

    def probed_step(tau):
        nonfinite[0] += int(np.count_nonzero(~np.isfinite(np.asarray(tau, dtype=float))))
        i = sim.step_index
        step(tau)
        if i < n:
            clamp_t[i], clamp_n[i] = sim.t, sim.torque_clamps

    def probed_correct_frames(frames, dt_):
        k = fusion.step                    # the step the estimate refers to: the delivery step
        got = correct_frames(frames, dt_)
        if got is not None and got.report is not None:
            deliveries.append((k * dt, got.stamp_step * dt, got.measurements, (k - got.stamp_step) * dt))
        return got

    holding: list[tuple[float, bool]] = []
    control = loop.controller.step

    def probed_control(t, *args, **kwargs):
        out = control(t, *args, **kwargs)
        holding.append((t, bool(out.holding)))
        return out

    sim.step, fusion.correct_frames, loop.controller.step = probed_step, probed_correct_frames, probed_control
    res = loop.run()
    d = np.array(deliveries, dtype=float).reshape(-1, 4)
    evidence = {
        'kills': [], 'restarts': [], 'killed_instance_messages': {}, 'observer_rejoins_s': [], 'foreign_messages': {},
        'observer': {'delivered_s': d[:, 0], 'frame_s': d[:, 1], 'measurements': d[:, 2].astype(np.int64),
                     'dead_reckoning': d[:, 2] == 0, 'latency_s': d[:, 3]},
        'late_frames_compensated': int(fusion.compensated), 'late_frames_uncompensated': int(fusion.uncompensated),
        'torque_clamps': (clamp_t, clamp_n),
        'controller_holds': _intervals(holding),
        'nonfinite_torque_values': nonfinite[0],
        'raw_nonfinite_torques': res.extra.get('raw_nonfinite_torques'),
        'heartbeats': [], 'intrusion_reports': [], 'controller_safe_mode': [], 'controller_status_s': [],
    }
    return res.log, evidence, 0


_KILLED = re.compile(r'killed (\S+) \(SIGKILL\) at simulated t = ([-+0-9.eE]+) s')
_RESTARTED = re.compile(r'(\S+) exited with code (-?\d+); restarted at simulated t = ([-+0-9.eE]+) s')


def read_fault_evidence(bag: str | Path, report: dict | None = None) -> dict:
    """The evidence of a vslam_run bag: its run report's events and the status topics (see :func:`run_fault`)."""
    from vslam_control.contract import topics as tp
    from vslam_control.contract.messages import ns_from_stamp, parse_float, status_values
    from vslam_control.recording.bag import _open_reader

    bag = Path(bag)
    if report is None:
        report = json.loads((bag / 'vslam_run_report.json').read_text())
    events = report.get('events', [])
    kills = [(m[1], float(m[2])) for e in events if (m := _KILLED.search(e))]
    restarts = [(m[1], int(m[2]), float(m[3])) for e in events if (m := _RESTARTED.search(e))]
    # A SIGKILLed node cannot report what it published; its restarted instance reports its own messages only. The
    # difference on the node's topics is what the killed instance published before it died.
    pub, recd = report.get('published', {}), report.get('recorded', {})
    restarted = {n for n, _, _ in restarts}
    killed_msgs = {node: {t.name: recd.get(t.name, 0) - pub.get(t.name, 0) for t in tp.TOPICS
                          if t.publisher == node and t.name in pub}
                   for node in restarted}
    # A node that ran once published exactly what the bag holds; more in the bag came from outside the run. On a
    # topic every node writes (/diagnostics) a killed instance's messages are unreported too.
    foreign = {t.name: recd.get(t.name, 0) - pub[t.name] for t in tp.TOPICS
               if t.name in pub and t.publisher not in restarted and recd.get(t.name, 0) > pub[t.name]
               and not (t.publisher == tp.ANY_PIPELINE_NODE and restarted)}

    obs: list[tuple[float, float, int, bool, float, int, int]] = []
    clamps: list[tuple[float, int]] = []
    raw: list[str] = []
    holding: list[tuple[float, bool]] = []
    nonfinite = 0
    wanted = {'/vslam/status', '/simulator/status', '/controller/status', '/effort_command'}
    reader = _open_reader(bag)
    try:
        conns = [c for c in reader.connections if c.topic in wanted]
        for conn, _, data in reader.messages(connections=conns):
            msg = reader.deserialize(data, conn.msgtype)
            if conn.topic == '/effort_command':
                nonfinite += int(np.count_nonzero(~np.isfinite(np.asarray(msg.effort, dtype=float))))
                continue
            t = ns_from_stamp(msg.header.stamp) * 1e-9
            if conn.topic == '/vslam/status':
                v = status_values(msg, tp.OBSERVER_STATUS)
                if v is not None:
                    obs.append((t, parse_float(v.get('frame_stamp_s', '')), int(v.get('measurements', -1)),
                                v.get('mode') == 'dead_reckoning', parse_float(v.get('latency_s', '')),
                                int(v.get('late_frames_compensated', 0)), int(v.get('late_frames_uncompensated', 0))))
            elif conn.topic == '/simulator/status':
                v = status_values(msg, tp.SIMULATOR_STATUS)
                if v is not None and 'torque_clamps' in v:
                    clamps.append((t, int(v['torque_clamps'])))
            else:
                v = status_values(msg, tp.CONTROLLER_STATUS)
                if v is not None and 'holding' in v:
                    holding.append((t, v['holding'].strip().lower() == 'true'))
                if v is not None and 'raw_nonfinite_torques' in v:
                    raw.append(v['raw_nonfinite_torques'])
    finally:
        reader.close()
    frame_s = np.array([o[1] for o in obs])
    # In receive order a restarted observer shows up as frame stamps going back: it re-publishes from the oldest
    # step the topics' history still held when it joined.
    rejoins = [float(frame_s[i]) for i in range(1, len(frame_s)) if frame_s[i] < frame_s[i - 1]]
    clamps.sort()
    return {
        'kills': kills, 'restarts': restarts, 'killed_instance_messages': killed_msgs, 'observer_rejoins_s': rejoins,
        'foreign_messages': foreign,
        'observer': {'delivered_s': np.array([o[0] for o in obs]), 'frame_s': frame_s,
                     'measurements': np.array([o[2] for o in obs], dtype=np.int64),
                     'dead_reckoning': np.array([o[3] for o in obs], dtype=bool),
                     'latency_s': np.array([o[4] for o in obs])},
        'late_frames_compensated': obs[-1][5] if obs else 0, 'late_frames_uncompensated': obs[-1][6] if obs else 0,
        'torque_clamps': (np.array([c[0] for c in clamps]), np.array([c[1] for c in clamps], dtype=np.int64)),
        'controller_holds': _intervals(sorted(holding, key=lambda h: h[0])),
        'nonfinite_torque_values': nonfinite,
        'raw_nonfinite_torques': int(raw[-1]) if raw else None,
        **read_diagnostics(bag),
    }


def read_diagnostics(bag: str | Path) -> dict:
    """What a vslam_run bag says about the nodes' health: ``heartbeats`` (every node's reports on /diagnostics,
    health.HeartbeatRecord, in recorded order), ``intrusion_reports`` ((t, name, message) of the ERROR reports with
    an intrusion_kind), ``controller_safe_mode``, the intervals in which /controller/status said safe_mode, and
    ``controller_status_s``, the stamps of /controller/status (those the controller's heartbeats can have)."""
    from vslam_control.contract import topics as tp
    from vslam_control.contract.messages import ns_from_stamp, status_values
    from vslam_control.recording.bag import _open_reader
    from vslam_control.recording.health import INTRUSION_KEY, heartbeats_of

    beats, intrusions, safe = [], [], []
    reader = _open_reader(Path(bag))
    try:
        conns = [c for c in reader.connections if c.topic in ('/diagnostics', '/controller/status')]
        for conn, _, data in reader.messages(connections=conns):
            msg = reader.deserialize(data, conn.msgtype)
            t = ns_from_stamp(msg.header.stamp) * 1e-9
            if conn.topic == '/controller/status':
                v = status_values(msg, tp.CONTROLLER_STATUS)
                if v is not None and 'safe_mode' in v:
                    safe.append((t, v['safe_mode'].strip().lower() == 'true'))
                continue
            beats.extend(heartbeats_of(msg))
            intrusions.extend((t, st.name, st.message) for st in msg.status
                              if any(kv.key == INTRUSION_KEY for kv in st.values))
    finally:
        reader.close()
    safe.sort(key=lambda s: s[0])
    return {'heartbeats': beats, 'intrusion_reports': intrusions, 'controller_safe_mode': _intervals(safe),
            'controller_status_s': [t for t, _ in safe]}


def _intervals(samples: list[tuple[float, bool]]) -> list[tuple[float, float]]:
    """(start, end) of the runs of True in time-ordered (t, flag) samples; end is the first False (inf: never)."""
    out: list[tuple[float, float]] = []
    start = None
    for t, flag in samples:
        if flag and start is None:
            start = t
        elif not flag and start is not None:
            out.append((float(start), float(t)))
            start = None
    if start is not None:
        out.append((float(start), math.inf))
    return out


# --------------------------------------------------------------------------- checking it
def _frames(evidence: dict) -> dict[str, np.ndarray]:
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
    f = _frames(ev)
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


def fault_evidence(fault: Fault, result: dict, baseline: dict | None = None) -> list[str]:
    """What in ``result`` contradicts the injection of ``fault`` (empty: the fault demonstrably happened, and
    nothing the fault does not inject did).

    ``baseline`` is :func:`run_fault` of :func:`without_fault` (the same scenario, no fault): needed to judge
    landmark dropouts (landmarks per frame against the same frames of the plain run).
    """
    inj = injection(fault)
    ev = result['evidence']
    base = None if baseline is None else baseline['evidence']
    foreign = [f'the bag holds messages from outside the run (another pipeline on its ROS domain?): recorded minus '
               f"published {ev['foreign_messages']}"] if ev['foreign_messages'] else []
    return [*foreign, *_check_kills(inj, ev), *_check_occlusion(inj, ev), *_check_torque(inj, ev),
            *_check_dropouts(inj, injection(without_fault(fault)), ev, base), *_check_latency(inj, ev)]


def _check_kills(inj: Injection, ev: dict) -> list[str]:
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


def _check_occlusion(inj: Injection, ev: dict) -> list[str]:
    """Every occlusion window is one dead-reckoning interval, to within WINDOW_TOLERANCE_FRAMES at each end."""
    problems = []
    f = _frames(ev)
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


def _check_torque(inj: Injection, ev: dict) -> list[str]:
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


def _check_dropouts(inj: Injection, inj_base: Injection, ev: dict, base: dict | None) -> list[str]:
    """Lost frames (no landmark, outside occlusion windows) at frame_dropout_probability, and landmarks per frame
    at (1 - dropout_probability) / (1 - the no-fault run's) of the no-fault run's at the same frames."""
    problems = []
    f = _frames(ev)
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
    fb = _frames(base)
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


def _check_latency(inj: Injection, ev: dict) -> list[str]:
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


def format_matrix(rows: list[tuple[Fault, dict]]) -> str:
    head = ('| fault | expected | true tracking error below threshold after | estimate within threshold after | '
            'max tracking error during | lost messages | NaN torques |\n|---|---|---|---|---|---|---|')
    lines = [head]
    for f, r in rows:
        def sec(v):
            return 'never' if v is None else f'{v:.2f} s'
        thr = f"{r['threshold_m'] * 1e3:g} mm"
        lines.append(f"| {f.description} | {f.expected} | {sec(r['time_to_recover_s'])} ({thr}) | "
                     f"{sec(r['time_to_estimate_within_s'])} | {r['max_position_error_during_m'] * 1e3:.2f} mm | "
                     f"{r['messages_lost']} | {r['nonfinite_torques']} |")
    return '\n'.join(lines)
