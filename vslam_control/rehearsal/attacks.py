"""The intrusion rows of the fault matrix: an outside participant publishes into a run (issue 13).

Each attack starts ``vslam_run --no-isolate`` (the default isolation would keep the outsider out: that is its own
row, measured by ``test_isolate.py`` and ``bench/isolation_cost.py``), waits for the run's first progress line
(25 % of the simulated time), then starts the outsider (``python -m vslam_control.rehearsal.outsider``, an independent
rclpy process in the run's domain), and measures from the bag and the run report what it did: how the run ended
and who was named, how fast, how many outsider messages reached the bag, whether any outsider torque reached the
arm, the arm's tracking error, and non-finite torques. Shared by ``test/test_intrusion.py`` (which asserts the
expectations) and ``bench/fault_matrix.py`` (which prints the README rows). No rclpy here: the runs are processes.
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

INPUTS = ('/effort_command', '/joint_states', '/ee_twist', '/ground_truth/ee_pose', '/landmarks', '/vslam/pose',
          '/vslam/status')
# rehearsal/outsider.py's well-formed torque on every joint: clipped to +limit by the plant
OUTSIDER_EFFORT = 1e3


@dataclass(frozen=True)
class Attack:
    name: str
    description: str
    expected: str
    mode: str = 'lockstep'
    kinds: tuple[str, ...] = ('future', 'current', 'malformed')
    topics: tuple[str, ...] = INPUTS
    outsider: str = 'rogue'                 # the outsider's node name
    duration: float = 5.0
    rate_hz: float = 200.0                  # rounds per second, one message per topic each
    #: None: the outsider is started when the run shows its first progress line and attacks once it is up (lockstep
    #: waits for nobody's discovery). A time: it is started with the run and creates its publishers when the run's
    #: clock reaches it (realtime does not wait: a late discovery on a loaded machine would miss the run).
    start_s: float | None = None
    run_args: tuple[str, ...] = ()


ATTACKS: tuple[Attack, ...] = (
    Attack('outsider', 'an outside node publishes future-stamped, current-stamped well-formed and malformed messages '
           'on every input topic at 200 Hz from 1.25 s',
           'the run stops with exit 1 naming the intruder, never a stall'),
    Attack('impersonator', 'a second node named controller_node publishes current-stamped torques on '
           '/effort_command from 2 s', 'stopped by the step checks: two different commands for one step',
           kinds=('current',), topics=('/effort_command',), outsider='controller_node', duration=8.0),
    Attack('outsider_detection_off', 'the outsider with far-future-stamped and invalid messages only (20 s ahead, '
           'off the step grid, negative, NaN, wrong frame), intrusion detection off',
           'every message dropped, no state moved: the run completes and equals the no-fault run to 1e-9',
           kinds=('far_future', 'off_grid', 'negative', 'malformed', 'frame'), duration=3.0,
           run_args=('--set', '/**.intrusion_detection=false')),
    Attack('outsider_realtime', 'realtime: the outside node of the first row, from 2 s',
           'no outsider torque reaches the arm: the simulator holds it with its own safe torque; reported, exit 1',
           mode='realtime', duration=8.0, start_s=2.0),
)


def run_attack(attack: Attack, workdir: Path | None = None) -> dict:
    """Run one attack (see the module docstring); the result holds the numbers of the README row, the run's
    stderr, its report and the replayed log."""
    from vslam_control.recording.bag_replay import read_run_log
    from vslam_control.rehearsal.evidence import read_diagnostics
    from vslam_control.scenario.components import build_robot
    from vslam_control.scenario.schema import load_scenario

    tmp = tempfile.TemporaryDirectory() if workdir is None else None
    base = Path(tmp.name) if tmp else Path(workdir)
    bag = base / attack.name
    outsider_report = base / f'{attack.name}_outsider.json'
    cmd = [sys.executable, '-m', 'vslam_control.cli.run', '--no-isolate', '--mode', attack.mode, '--duration',
           str(attack.duration), '--bag', str(bag), '--no-metrics', '--stall-timeout', '40', *attack.run_args]
    try:
        run = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        outsider, started_s, domain, err = None, None, None, []
        t0 = time.monotonic()
        for line in run.stderr:                          # vslam_run prints progress lines, the attack follows
            err.append(line)
            if domain is None and (found := re.search(r'ROS_DOMAIN_ID=(\d+)', line)):
                domain = int(found[1])
            if outsider is None and domain is not None and (
                    attack.start_s is not None or (found := re.match(r'simulated ([0-9.]+) /', line))):
                started_s = float(found[1]) if attack.start_s is None else attack.start_s
                at = [] if attack.start_s is None else ['--from-s', str(attack.start_s)]
                outsider = subprocess.Popen(
                    [sys.executable, '-m', 'vslam_control.rehearsal.outsider', str(domain),
                     '--kinds', ','.join(attack.kinds),
                     '--topics', ','.join(attack.topics), '--name', attack.outsider, '--rate', str(attack.rate_hz),
                     *at, '--report', str(outsider_report)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        code = run.wait()
        wall_s = time.monotonic() - t0
        if outsider is not None:
            outsider.terminate()
            outsider.wait(timeout=30)
        stderr = ''.join(err)
        report = json.loads((bag / 'vslam_run_report.json').read_text())
        sent = json.loads(outsider_report.read_text()) if outsider_report.exists() else {'rounds': 0, 'sent': {}}
        log, info = read_run_log(bag)
        scn = load_scenario('paper.yaml', [f'simulator_node.duration_s={attack.duration}'])
        applied = _outsider_torques(bag, build_robot(scn).tau_max)
        status = _final_status(bag)
        health = read_diagnostics(bag)
    finally:
        if tmp:
            tmp.cleanup()
    error = next((x[len('vslam_run: error: '):] for x in stderr.splitlines() if x.startswith('vslam_run: error:')),
                 '')
    t = np.asarray(log.t, dtype=float)
    err_m = np.linalg.norm(np.asarray(log.p_true) - np.asarray(log.p_des), axis=1)
    after = t >= (started_s or 0.0)
    return {
        'attack': attack.name, 'exit_code': code, 'error': error, 'stderr': stderr, 'wall_s': wall_s,
        'attack_started_s': started_s, 'stopped_at_s': float(t[-1]) if len(t) else 0.0,
        'time_to_stop_s': (float(t[-1]) - started_s) if (started_s is not None and len(t) and code != 0) else None,
        'intrusions': report.get('intrusions', []), 'foreign_publishers': report.get('foreign_publishers', {}),
        'outsider_rounds': int(sent.get('rounds', 0)),
        'outsider_messages_sent': sum(n for kinds in sent.get('sent', {}).values() for n in kinds.values()),
        'outsider_messages_in_bag': sum(report['recorded'].values()) - sum(report['published'].values()),
        'messages_lost': sum(report['lost'].values()),
        'outsider_torques_applied': applied,
        'safe_hold_steps': int(status.get('safe_hold_steps', 0)),
        'max_tracking_error_after_attack_m': float(err_m[after].max()) if after.any() else 0.0,
        'skipped_messages': info.get('skipped_messages', {}),
        'report': report, 'log': log, 'info': info,
        **health,                # heartbeats, intrusion_reports, controller_safe_mode (evidence.read_diagnostics)
    }


def _final_status(bag: Path) -> dict:
    from vslam_control.contract.messages import status_values
    from vslam_control.contract.topics import SIMULATOR_STATUS
    from vslam_control.recording.bag_reader import open_reader

    reader = open_reader(bag)
    last: dict = {}
    try:
        conns = [c for c in reader.connections if c.topic == '/simulator/status']
        for conn, _, data in reader.messages(connections=conns):
            vals = status_values(reader.deserialize(data, conn.msgtype), SIMULATOR_STATUS)
            if vals is not None:
                last = vals
    finally:
        reader.close()
    return last


def _outsider_torques(bag: Path, tau_max: np.ndarray) -> int:
    """Steps whose applied torque (the effort of /joint_states: what the plant applied over the previous step) is
    the outsider's: +limit on every joint at once, which the controller never commands."""
    from vslam_control.recording.bag_reader import open_reader

    reader = open_reader(bag)
    n = 0
    target = np.minimum(OUTSIDER_EFFORT, tau_max)
    try:
        conns = [c for c in reader.connections if c.topic == '/joint_states']
        for conn, _, data in reader.messages(connections=conns):
            eff = np.asarray(reader.deserialize(data, conn.msgtype).effort, dtype=float)
            n += int(eff.shape == target.shape and np.allclose(eff, target, rtol=0, atol=1e-9))
    finally:
        reader.close()
    return n


def format_attacks(rows: list[tuple[Attack, dict]]) -> str:
    """The intrusion rows of the README's fault matrix (markdown)."""
    lines = ['| attack | expected | outcome | stopped / held after | outsider messages sent / in the bag | '
             'outsider torques applied | max tracking error after the attack | lost messages |',
             '|---|---|---|---|---|---|---|---|']
    for a, r in rows:
        if r['exit_code'] == 0:
            outcome = 'completed (exit 0)'
        else:
            outcome = f"exit {r['exit_code']}: {r['error'][:160]}"
        # realtime skips steps: the outsider's poses fill stamps the simulator never published, so the replayed
        # tracking error is not the arm's there
        error = f"{1e3 * r['max_tracking_error_after_attack_m']:.2f} mm" if a.mode == 'lockstep' else \
            'not attributable (realtime bag)'
        if a.mode == 'realtime':
            when = f"{r['safe_hold_steps']} steps held by the simulator"
        elif r['time_to_stop_s'] is not None:
            when = f"{1e3 * r['time_to_stop_s']:.0f} ms simulated"
        else:
            when = 'ran to the end'
        lines.append(f"| {a.description} | {a.expected} | {outcome} | {when} | {r['outsider_messages_sent']} / "
                     f"{r['outsider_messages_in_bag']} | {r['outsider_torques_applied']} | {error} | "
                     f"{r['messages_lost']} |")
    return '\n'.join(lines)
