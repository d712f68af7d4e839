"""The fault matrix: each fault, how it is injected, what is expected, and its measured outcome.

Shared by the test suite (``test/test_fault_matrix.py``, which asserts the expectations) and
``bench/fault_matrix.py`` (which prints the README table). Pipeline faults run the real nodes through
``vslam_run``; sensing faults use the offline loop, which lockstep runs reproduce sample for sample.

Every run also collects the *evidence* that its fault happened (:func:`run_fault` ``result['evidence']``,
``rehearsal/evidence.py``): the kill/restart events of the run report, the observer's per-frame status (measurements,
dead reckoning, latency, late-frame counts), the plant's torque-clamp counter over time, the controller's hold
intervals and the non-finite torque commands. Pipeline runs read it from the bag (``/vslam/status``,
``/simulator/status``, ``/controller/status``, ``/effort_command``) and the run report; offline runs record the same
quantities from the loop's objects (the ones the nodes publish).
:func:`fault_evidence` compares it with what the fault's definition injects (:func:`injection`; the checks and their
tolerances are ``rehearsal/fault_checks.py``) and lists what does not fit, e.g. a ``--kill`` that never fired or an
occlusion window that produced no dead reckoning.
"""

from __future__ import annotations

import dataclasses
import json
import math
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vslam_control.recording.metrics import compute_metrics, recovery_metrics
from vslam_control.rehearsal.evidence import read_fault_evidence, run_offline
from vslam_control.rehearsal.fault_checks import (
    Injection,
    check_dropouts,
    check_kills,
    check_latency,
    check_occlusion,
    check_torque,
    per_frame,
)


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
        log, evidence, lost = run_offline(fault)
    else:
        from vslam_control.recording.bag_replay import read_run_log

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
    frames = per_frame(evidence)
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
    return [*foreign, *check_kills(inj, ev), *check_occlusion(inj, ev), *check_torque(inj, ev),
            *check_dropouts(inj, injection(without_fault(fault)), ev, base), *check_latency(inj, ev)]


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
