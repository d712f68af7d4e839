"""The rehearsal of a real arm (issue 25): config/rehearsal.yaml run in realtime, and the numbers the issue asks for.

    python bench/rehearsal.py [--duration 20] [--quick]

Runs (each a ``vslam_run --mode realtime`` of the paper's square on the rehearsed ros2_control arm: epoch stamps with
jitter and late updates, forward_command, shuffled joints and a gripper, no /clock, no /ee_twist, a camera at its own
rate stamping on its own clock 40 ms after the exposure):

- ``separate_500hz``: the rehearsal as configured, separate processes;
- ``lockstep_500hz``: the same scenario in lockstep (camera at 31.25 Hz, the nearest rate on the 500 Hz grid), the
  reference for the "within 2×" target;
- ``composed_1khz``: one process, 1 kHz updates;
- ``camera_640x480_15hz``: the rendered camera and the marker detector instead of ideal landmarks;
- ``offset_ignored``: the camera's 40 ms stamp offset not configured (``camera_time_offset_s: 0``);
- ``busy3``: the rehearsal with three ``while true`` loops beside it.

For each: tracking RMS and max over the square, the estimate's final error, the drops of the observer and the
controller after a 1 s warm-up (by reason), safe-mode entries, the estimate age p99 (controller statuses), the arm's
update lateness p99 and late updates. The last line is one JSON object of every number.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / 'config' / 'rehearsal.yaml'
WARMUP_S = 1.0
BEGIN, END = '<!-- rehearsal: begin -->', '<!-- rehearsal: end -->'
DOC = ROOT / 'docs' / 'benchmarks.md'
LABELS = {'separate_500hz': 'rehearsal, 500 Hz, separate processes', 'lockstep_500hz': 'the same in lockstep '
          '(camera 31.25 Hz)', 'composed_1khz': 'rehearsal, 1 kHz, composed', 'camera_640x480_15hz': 'rendered '
          'camera 640×480 at 15 Hz, detector', 'offset_ignored': 'camera offset ignored (camera_time_offset_s 0)',
          'busy3': 'rehearsal with 3 busy processes'}
#: drop reasons that would mean the time base failed (the issue's "no off_grid, future or stale")
TIME_DROPS = ('off_grid', 'future', 'stale')


def _statuses(bag: Path) -> dict[str, list[tuple[int, dict]]]:
    from rosbags.highlevel import AnyReader

    from vslam_control.contract.messages import status_values

    names = {'/vslam/status': 'vslam_observer', '/controller/status': 'vslam_controller',
             '/simulator/status': 'vslam_simulator'}
    out: dict[str, list] = {t: [] for t in names}
    with AnyReader([bag]) as reader:
        conns = [c for c in reader.connections if c.topic in names]
        for c, _, raw in reader.messages(connections=conns):
            msg = reader.deserialize(raw, c.msgtype)
            vals = status_values(msg, names[c.topic])
            if vals is not None:
                out[c.topic].append((msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec, vals))
    return out


def _drops_after(statuses: list[tuple[int, dict]], t0_ns: int) -> dict[str, int]:
    """Drops by 'topic:reason' between the first status at or after ``t0_ns`` and the last one."""
    from vslam_control.contract.messages import parse_drops

    later = [v for ns, v in statuses if ns >= t0_ns]
    if not later:
        return {}
    first, last = parse_drops(later[0].get('drops', '')), parse_drops(later[-1].get('drops', ''))
    return {k: n - first.get(k, 0) for k, n in sorted(last.items()) if n > first.get(k, 0)}


def run(name: str, duration: float, mode: str = 'realtime', sets: tuple[str, ...] = (), composed: bool = False,
        busy: int = 0, config: Path = CONFIG) -> dict:
    """One vslam_run of the rehearsal; its numbers (a run whose recorder lost messages still gives them)."""
    from vslam_control.errors import ConfigError
    from vslam_control.recording.bag_replay import read_run_log
    from vslam_control.recording.metrics import compute_metrics

    bag = Path(tempfile.mkdtemp(prefix=f'rehearsal_{name}_')) / 'bag'
    loops = [subprocess.Popen(['bash', '-c', 'while :; do :; done']) for _ in range(busy)]
    try:
        cmd = [sys.executable, '-m', 'vslam_control.cli.run', '--config', str(config), '--mode', mode,
               '--duration', str(duration), '--bag', str(bag), '--no-metrics', *(['--composed'] if composed else [])]
        for s in sets:
            cmd += ['--set', s]
        proc = subprocess.run(cmd, capture_output=True, text=True)
    finally:
        for p in loops:
            p.kill()
            p.wait()
    out: dict = {'name': name, 'mode': mode, 'composed': composed, 'busy_processes': busy, 'sets': list(sets),
                 'error': proc.stderr.strip().splitlines()[-1] if proc.returncode else ''}
    if not (bag / 'metadata.yaml').is_file():
        out['error'] = out['error'] or 'no bag'
        return out
    try:
        log, info = read_run_log(bag)
    except ConfigError as exc:
        out['error'] = out['error'] or str(exc)
        return out
    met = compute_metrics(log)
    st = _statuses(bag)
    origin = info['time_origin_ns']
    ctl = st['/controller/status']
    safe = [v.get('safe_mode') == 'true' for _, v in ctl]
    ages = np.array([float(v['estimate_age_s']) for _, v in ctl if 'estimate_age_s' in v])
    sim = st['/simulator/status'][-1][1] if st['/simulator/status'] else {}
    drops = {**_drops_after(st['/vslam/status'], origin + int(WARMUP_S * 1e9)),
             **_drops_after(ctl, origin + int(WARMUP_S * 1e9))}
    obs_last = st['/vslam/status'][-1][1] if st['/vslam/status'] else {}
    out.update(
        tracking_rms_m=met['tracking']['rms_position_error_m'], tracking_max_m=met['tracking']['max_position_error_m'],
        estimate_final_error_m=met['estimation']['final_position_error_m'],
        converged=bool(met['estimation']['final_position_error_m'] < 0.01),
        drops_after_warmup=drops, time_drops_after_warmup=sum(n for k, n in drops.items()
                                                              if k.rsplit(':', 1)[-1] in TIME_DROPS),
        safe_mode_entries=int(sum(1 for a, b in zip(safe, safe[1:]) if b and not a) + (safe[0] if safe else 0)),
        estimate_age_p99_s=float(np.percentile(ages, 99)) if len(ages) else float('nan'),
        late_frames_compensated=int(obs_last.get('late_frames_compensated', 0) or 0),
        late_frames_uncompensated=int(obs_last.get('late_frames_uncompensated', 0) or 0),
        update_late_p99_ms=1e3 * float(sim.get('tick_late_p99_s', 'nan')),
        deadline_misses=int(float(sim.get('deadline_misses', 0) or 0)), updates=int(float(sim.get('step', 0) or 0)),
        time_origin_ns=origin, lost=info.get('skipped_messages', {}))
    return out


def lockstep_sets() -> tuple[str, ...]:
    """The rehearsal scenario on the 500 Hz grid: the camera at 31.25 Hz (16 steps), the rest unchanged."""
    return ('/**.camera_rate_hz=31.25',)


def camera_sets() -> tuple[str, ...]:
    """The rendered camera at 640×480 and 15 Hz with the marker detector, on the rehearsed arm (the markers and the
    lens of config/camera.yaml, its focal length halved with the image)."""
    return ('/**.sensor=camera', '/**.camera_rate_hz=15', '/**.marker_facing_point=[3.0, 0.0, 1.3]',
            'camera_node.image_width=640', 'camera_node.image_height=480', 'camera_node.fx=300.0',
            'camera_node.fy=300.0', 'camera_node.cx=319.5', 'camera_node.cy=239.5',
            'camera_node.distortion=[-0.12, 0.03, 0.0, 0.0, 0.0]', 'camera_node.pixel_noise_std=2.0',
            'controller_node.hold_release_potential=1.0e-3')


def page_section(res: dict, duration: float) -> str:
    """The docs/benchmarks.md section of one run of this script."""
    lines = [BEGIN, '## The rehearsal of a real arm (issue 25)', '',
             f'`python bench/rehearsal.py` ({duration:g} s per run, the paper square from 8 to 18 s) on this machine: '
             '`vslam_run --config config/rehearsal.yaml --mode realtime` (a ros2_control arm on the system clock, '
             '500 Hz updates with 100 µs jitter and 1 % 2 ms late, forward_command, its own joint list, no /clock, no '
             '/ee_twist; a 30 Hz camera stamping 40 ms after the exposure on its own clock) and its variants. '
             'Time drops: off_grid, future and stale drops of the observer and the controller after a 1 s warm-up. '
             'Estimate age: p99 over the controller statuses. Update lateness: p99 of how late the simulated arm '
             'ran its updates.', '',
             '| run | tracking RMS / max [mm] | estimate error at the end [mm] | time drops | safe-mode entries | '
             'estimate age p99 [ms] | update lateness p99 [ms] | frames compensated / not |',
             '|---|---|---|---|---|---|---|---|']
    for name, r in res['runs'].items():
        if 'tracking_rms_m' not in r:
            lines.append(f"| {LABELS.get(name, name)} | failed: {r.get('error', '')} | | | | | | |")
            continue
        lines.append(
            f"| {LABELS.get(name, name)} | {1e3 * r['tracking_rms_m']:.3f} / {1e3 * r['tracking_max_m']:.2f} | "
            f"{1e3 * r['estimate_final_error_m']:.4f} | {r['time_drops_after_warmup']} | {r['safe_mode_entries']} | "
            f"{1e3 * r['estimate_age_p99_s']:.1f} | {r['update_late_p99_ms']:.2f} | "
            f"{r['late_frames_compensated']} / {r['late_frames_uncompensated']} |")
        if r.get('error'):
            lines.append(f"|  | vslam_run: {r['error']} | | | | | | |")
    if 'realtime_over_lockstep_rms' in res:
        lines += ['', f"Realtime over lockstep tracking RMS: {res['realtime_over_lockstep_rms']:.2f} (target ≤ 2)."]
    lines += ['', f"Load average before the runs: {res.get('load_before', '?')}.", END]
    return '\n'.join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    ap.add_argument('--duration', type=float, default=20.0, help='simulated seconds per run (the square: 8-18 s)')
    ap.add_argument('--quick', action='store_true', help='only the separate 500 Hz rehearsal and its lockstep twin')
    ap.add_argument('--only', nargs='*', default=None, help='run only these (names above)')
    ap.add_argument('--doc', action='store_true', help='rewrite the rehearsal section of docs/benchmarks.md')
    args = ap.parse_args()
    plans = {
        'separate_500hz': {},
        'lockstep_500hz': {'mode': 'lockstep', 'sets': lockstep_sets()},
        'composed_1khz': {'composed': True, 'sets': ('/**.control_rate_hz=1000',)},
        'camera_640x480_15hz': {'sets': camera_sets()},
        'offset_ignored': {'sets': ('observer_node.camera_time_offset_s=0.0',)},
        'busy3': {'busy': 3},
    }
    names = list(plans) if not args.quick else ['separate_500hz', 'lockstep_500hz']
    if args.only:
        names = [n for n in names if n in args.only]
    import os
    load_before = ', '.join(f'{x:.2f}' for x in os.getloadavg())
    results = {}
    for name in names:
        r = results[name] = run(name, args.duration, **plans[name])
        nan = float('nan')
        print(f"{name:22s} rms {1e3 * r.get('tracking_rms_m', nan):8.3f} mm  max "
              f"{1e3 * r.get('tracking_max_m', nan):8.2f} mm  estimate "
              f"{1e3 * r.get('estimate_final_error_m', nan):7.3f} mm  time drops "
              f"{r.get('time_drops_after_warmup', '-')}  safe-mode entries {r.get('safe_mode_entries', '-')}  age p99 "
              f"{1e3 * r.get('estimate_age_p99_s', nan):6.1f} ms  update late p99 "
              f"{r.get('update_late_p99_ms', nan):6.2f} ms  {r.get('error', '')}", flush=True)
    summary = {}
    if 'separate_500hz' in results and 'lockstep_500hz' in results:
        a, b = results['separate_500hz'], results['lockstep_500hz']
        if 'tracking_rms_m' in a and 'tracking_rms_m' in b:
            summary['realtime_over_lockstep_rms'] = a['tracking_rms_m'] / max(b['tracking_rms_m'], 1e-12)
    out = {'runs': results, **summary, 'load_before': load_before}
    if args.doc:
        sys.path.insert(0, str(ROOT / 'bench'))
        from study_scaling import write_doc
        write_doc(DOC, page_section(out, args.duration), BEGIN, END)
        (ROOT / 'bench' / 'rehearsal.json').write_text(json.dumps(out, indent=2, default=str) + '\n')
    print(json.dumps(out, default=str))
    return 0


if __name__ == '__main__':
    sys.exit(main())
