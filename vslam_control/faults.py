"""The fault matrix: each fault, how it is injected, what is expected, and its measured outcome.

Shared by the test suite (``test/test_fault_matrix.py``, which asserts the expectations) and
``bench/fault_matrix.py`` (which prints the README table). Pipeline faults run the real nodes through
``vslam_run``; sensing faults use the offline loop, which lockstep runs reproduce sample for sample.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

from .metrics import compute_metrics, recovery_metrics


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


def run_fault(fault: Fault, workdir: Path | None = None) -> dict:
    """Inject one fault and measure: time to re-converge, max error during the fault, lost messages, NaN torques."""
    if fault.kind == 'offline':
        from .config import load_scenario
        from .simulation import run_closed_loop

        res = run_closed_loop(load_scenario(fault.config, [*fault.overrides,
                                                           f'simulator.duration_s={fault.duration}']))
        log, lost = res.log, 0
    else:
        from .bag import read_run_log

        tmp = tempfile.TemporaryDirectory() if workdir is None else None
        base = Path(tmp.name) if tmp else workdir
        bag = base / fault.name
        cmd = [sys.executable, '-m', 'vslam_control.cli.run', '--duration', str(fault.duration), '--bag', str(bag),
               '--no-metrics', *fault.run_args, *[a for o in fault.overrides for a in ('--set', o)]]
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=900)
        if proc.returncode != 0:
            raise RuntimeError(f'{fault.name}: vslam_run failed: {proc.stderr.strip().splitlines()[-1:]}')
        log, _ = read_run_log(bag)
        report = json.loads((bag / 'vslam_run_report.json').read_text())
        lost = sum(report['lost'].values())
        if tmp:
            tmp.cleanup()
    rec = recovery_metrics(log, fault.t_fault, fault.t_fault_end, fault.threshold_m)
    m = compute_metrics(log)
    return {'fault': fault.name, **rec, 'messages_lost': lost,
            'rms_position_error_over_square_m': m['tracking']['rms_position_error_m'],
            'final_position_error_m': m['tracking']['final_position_error_m']}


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
