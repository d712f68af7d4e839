"""Every benchmark of bench/ in one run: prints the tables and writes bench/results.json.

    python bench/run_all.py [--quick] [--out bench/results.json]

``--quick`` (under 3 minutes) uses shorter runs, one of each, and gives the same keys. Otherwise the loops run three
times (pipeline and bare ring interleaved) and the medians are compared. Benchmarks print numbers; none of them is
a test.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import controller_cost  # noqa: E402  (bench/ is not a package)
import dds_ring  # noqa: E402
import lockstep_throughput  # noqa: E402
import observer_cost  # noqa: E402
import offline_floor  # noqa: E402
import study_scaling  # noqa: E402

#: the realtime scheduling of issue 25 (item 6) as ros2_control's controller_manager runs its loop: SCHED_FIFO 50
#: (the process's DDS threads 49, the recorder 48), memory locked, the collector frozen and run only when idle
SCHEDULED = ('realtime_priority=50', 'realtime_lock_memory=true', 'realtime_gc=idle')


def _realtime(duration: float, composed: bool = True, rate_hz: float = 1000.0, tracking: bool = True,
              sets: tuple[str, ...] = ()) -> dict:
    """One ``vslam_run --mode realtime`` at ``rate_hz`` (camera at a tenth of it, as the default 1000/100 Hz): deadline
    misses, command age and tick lateness percentiles (the final /simulator/status), CPU per process
    (vslam_run_report.json) and, with ``tracking``, the replay's tracking metrics of the bag. A run whose recorder lost
    messages (an overloaded machine) still gives its numbers, with vslam_run's error line. ``sets``: more
    ``--set`` overrides (e.g. the realtime scheduling of bench/realtime_scheduling.py)."""
    import json
    import subprocess
    import tempfile

    from rosbags.highlevel import AnyReader

    from vslam_control.contract.messages import status_values
    from vslam_control.errors import ConfigError
    from vslam_control.recording.bag_replay import read_run_log
    from vslam_control.recording.metrics import compute_metrics

    bag = Path(tempfile.mkdtemp(prefix='realtime_')) / ('composed' if composed else 'separate')
    rate = [] if rate_hz == 1000.0 else ['--set', f'/**.control_rate_hz={rate_hz:g}',
                                         '--set', f'/**.camera_rate_hz={rate_hz / 10:g}']
    proc = subprocess.run([sys.executable, '-m', 'vslam_control.cli.run', '--mode', 'realtime', '--duration',
                           str(duration), '--bag', str(bag), '--no-metrics', *(['--composed'] if composed else []),
                           *rate, *[a for s in sets for a in ('--set', s)]], capture_output=True, text=True)
    if not (bag / 'vslam_run_report.json').is_file():
        raise RuntimeError(f'vslam_run failed: {proc.stderr.strip().splitlines()[-1:]}')
    last = None
    with AnyReader([bag]) as reader:
        conns = [c for c in reader.connections if c.topic == '/simulator/status']
        for c, _, raw in reader.messages(connections=conns):
            last = status_values(reader.deserialize(raw, c.msgtype), 'vslam_simulator')
    report = json.loads((bag / 'vslam_run_report.json').read_text())
    ticks, steps = int(last['ticks']), int(last['step'])
    cpu = {'+'.join(p['nodes']): p['cpu_fraction'] for p in report['cpu_per_process']}
    cpu['recorder (vslam_run)'] = report['recorder_cpu']['cpu_fraction']
    out = {'rate_hz': rate_hz, 'duration_s': duration, 'steps': steps, 'ticks': ticks,
           'deadline_misses': int(last['deadline_misses']),
           'deadline_miss_fraction': int(last['deadline_misses']) / max(steps, 1),
           'early_ticks': int(last.get('early_ticks', 0)),
           'command_age_p50_steps': float(last['command_age_p50_steps']),
           'command_age_p99_steps': float(last['command_age_p99_steps']),
           'command_age_max_steps': int(last['command_age_max_steps']),
           'stale_command_steps': int(last['stale_command_steps']),
           'tick_late_p50_ms': 1e3 * float(last['tick_late_p50_s']),
           'tick_late_p99_ms': 1e3 * float(last['tick_late_p99_s']),
           'cpu_fraction_per_process': cpu,
           'error': proc.stderr.strip().splitlines()[-1] if proc.returncode else ''}
    if tracking:
        try:
            log, _ = read_run_log(bag)
        except ConfigError as exc:
            out['error'] = out['error'] or str(exc)
        else:
            t = compute_metrics(log)['tracking']
            out.update(tracking_rms_m=t['rms_position_error_m'], tracking_max_m=t['max_position_error_m'],
                       tracking_window_s=t['window_s'])
    return out


TARGETS = {   # issue 6's and issue 16's "done when", for the page
    'observer_speedup_vs_dense_n100': ('≥ 20', lambda v: v >= 20),
    'observer_cost_ratio_n1000_over_n100': ('≤ 12', lambda v: v <= 12),
    'observer_us_per_update_n1000': ('≤ 1000 µs', lambda v: v <= 1000),
    'offline_real_time_factor': ('≥ 20', lambda v: v >= 20),
    'lockstep_composed_ratio_vs_ring': ('≥ 0.5', lambda v: v >= 0.5),
    'lockstep_processes_ratio_vs_ring': ('≥ 0.7', lambda v: v >= 0.7),
    'realtime_deadline_miss_fraction': ('< 0.01', lambda v: v < 0.01),
    'realtime_scheduled_deadline_miss_fraction': ('< 0.01', lambda v: v < 0.01),
    'realtime_max_rate_hz': ('1000', lambda v: v >= 1000),
    'realtime_command_age_p99_steps': ('≤ 1', lambda v: v <= 1),
    'realtime_tracking_rms_m': ('≤ 0.001', lambda v: v <= 0.001),
    'realtime_composed_tracking_rms_m': ('≤ 0.0001', lambda v: v <= 0.0001),
}


def floors_section(res: dict) -> list[str]:
    """What stops the targets that are not met: the measured floors beside them, from the same run."""
    fl, lk = res['offline_floor'], res['lockstep']
    comp, sep = lk['composed'], lk['separate']
    step_c, ring_c = 1e6 / comp['steps_per_s'], 1e6 / comp['ring_steps_per_s']
    step_s, ring_s = 1e6 / sep['steps_per_s'], 1e6 / sep['ring_steps_per_s']
    return ['', '## The floors', '',
            '| loop | µs per step | of it: bare DDS ring | of it: Pinocchio calls | left: our Python and numba |',
            '|---|---|---|---|---|',
            f"| offline (`vslam_sim`) | {fl['loop_us_per_step']:.1f} | - | {fl['pinocchio_us_per_step']:.1f} | "
            f"{fl['python_us_per_step']:.1f} |",
            f"| lockstep, composed (one core) | {step_c:.0f} | {ring_c:.0f} | {fl['pinocchio_us_per_step']:.0f} | "
            f"{step_c - ring_c - fl['pinocchio_us_per_step']:.0f} |",
            f"| lockstep, separate processes (wall time; the nodes overlap on two cores) | {step_s:.0f} | {ring_s:.0f} "
            f"| {fl['pinocchio_us_per_step']:.0f} | - |", '',
            f"- Offline ≥ 20× real time needs ≤ 50 µs per step; Pinocchio's calls alone take "
            f"{fl['pinocchio_us_per_step']:.1f} µs ({fl['floor_real_time_factor']:.0f}×), the numba kernels and the "
            f"Python around them the other {fl['python_us_per_step']:.1f} µs.",
            f"- Composed, the bare ring (prebuilt messages, no work: the DDS publishes to the recorder and the "
            f"executor) costs {ring_c:.0f} µs per step; a ratio of 0.5 allows {ring_c:.0f} µs of work per step, "
            f"the pipeline spends {step_c - ring_c:.0f} µs (message conversion, input checks, statuses and the "
            f"computation). At 1 kHz in real time the composed process has 1000 µs per period for {step_c:.0f} µs "
            'of work plus its share of its DDS threads: where that is above about 900 µs, periods are missed.',
            f"- Separate processes: even the bare ring makes only {sep['ring_steps_per_s']:.0f} steps per second "
            f"here (every step is several DDS hops between processes, each a wake-up of a Python executor); the "
            f"pipeline makes {sep['steps_per_s']:.0f}. At 1 kHz the five processes ask for more CPU than two cores "
            'have (the CPU column below), so the realtime loop is starved: its commands and estimates come late.']


def benchmarks_page(res: dict, args) -> str:
    import os

    us = res['observer']['us_per_update']
    cmd = 'python bench/run_all.py' + (' --quick' if res['quick'] else '') + ' --doc docs/benchmarks.md'
    lines = ['# Benchmarks', '', '<!-- written by bench/run_all.py; do not edit by hand -->', '',
             f'Produced by `{cmd}` ({res["wall_s"]:.0f} s) on {os.cpu_count()} CPUs, Python '
             f'{res["machine"]["python"]}, {res["machine"]["platform"]}. Each comparison is measured in that one run.',
             '', '## Against the targets of issues 6 and 16', '', '| key | measured | target | met |',
             '|---|---|---|---|']
    for key, (target, ok) in TARGETS.items():
        v = res[key]
        lines.append(f'| `{key}` | {v:.3g} | {target} | {"yes" if ok(v) else "**no**"} |')
    lines += ['', '## Observer update cost (one camera frame, all landmarks and 4 anchors visible)', '',
              '| landmarks | exact sub-steps | structured µs | dense (n+4)² µs | InEKF µs |', '|---|---|---|---|---|']
    for n in sorted(us['structured'], key=int):
        d = us['dense'].get(n)
        lines.append(f"| {n} | {res['observer']['substeps'][n]} | {us['structured'][n]:.0f} | "
                     f"{'-' if d is None else f'{d:.0f}'} | {us['inekf'][n]:.0f} |")
    c = res['controller']
    lines += ['', '## Controller step', '',
              f"{c['controller_step_us']:.1f} µs per step with the camera kinematics passed in "
              f"({c['kinematics_us']:.1f} µs); of kinematics + step, the Pinocchio calls take "
              f"{c['pinocchio_calls_us']:.1f} µs and Python with the compiled kernels "
              f"{c['python_overhead_us']:.1f} µs.",
              '', '## Loops', '', '| loop | steps per wall second | bare DDS ring | ratio |', '|---|---|---|---|',
              f"| offline closed loop (`vslam_sim`), real-time factor {res['offline']['real_time_factor']:.2f} | "
              f"{1000 * res['offline']['real_time_factor']:.0f} | - | - |"]
    for label in ('separate', 'composed'):
        p = res['lockstep'][label]
        lines.append(f"| lockstep, {label} | {p['steps_per_s']:.0f} | {p['ring_steps_per_s']:.0f} | "
                     f"{p['ratio_vs_ring']:.2f} |")
    lines += ['', 'Medians of the runs; each run: ' + '; '.join(
        f"{label} {', '.join(f'{v:.0f}' for v in res['lockstep'][label]['runs_steps_per_s'])} "
        f"(ring {', '.join(f'{v:.0f}' for v in res['lockstep'][label]['runs_ring_steps_per_s'])})"
        for label in ('separate', 'composed')) + '. Offline real-time factors: '
        + ', '.join(f"{res['offline']['duration_s'] / w:.2f}" for w in res['offline']['wall_s']) + '.']
    fl = res['offline_floor']
    lines += ['', '## Offline loop: where a step goes', '',
              f"{fl['loop_us_per_step']:.1f} µs per 1 kHz step (paper.yaml, {res['offline']['duration_s']:g} s). Its "
              f"floor while Pinocchio stays the robot model, the Pinocchio calls alone on the same states (camera "
              f"kinematics: 5 calls, RNEA, 4 ABA): {fl['pinocchio_us_per_step']:.1f} µs, "
              f"{fl['floor_real_time_factor']:.0f}× real time; the rest, {fl['python_us_per_step']:.1f} µs, is "
              'Python (the compiled kernels and their dispatch included). Per part, inclusive (one run, each part '
              'wrapped by a timer):', '', '| part | µs per step |', '|---|---|']
    lines += [f'| {name.replace("  ", "&nbsp;&nbsp;")} | {us:.1f} |' for name, us in fl['sections_us_per_step'].items()]
    lines += floors_section(res)
    rt, sp = res['realtime'], res['realtime_separate']
    lines += ['', f"## Realtime, 1 kHz, {rt['duration_s']:g} s, the paper square", '',
              'A deadline miss is a period that passed without its own tick (the loop overran; the arm was integrated '
              'through it at the next tick). Command age: the steps between the joint state a torque answers and the '
              'tick that first applies it (0: in before the next tick, as in lockstep). Tracking: the replay of the '
              'bag, RMS and max of the camera position error in the square window.', '',
              '| layout | misses | command age p50 / p99 / max | stale-command steps | tracking RMS / max [mm] | '
              'CPU per process |', '|---|---|---|---|---|---|']
    for label, r in (('composed', rt), ('separate processes', sp)):
        track = (f"{1e3 * r['tracking_rms_m']:.3f} / {1e3 * r['tracking_max_m']:.3f}" if 'tracking_rms_m' in r
                 else 'n/a')
        lines.append(f"| {label} | {r['deadline_misses']} of {r['steps']} ({100 * r['deadline_miss_fraction']:.1f} %) "
                     f"| {r['command_age_p50_steps']:g} / {r['command_age_p99_steps']:g} / "
                     f"{r['command_age_max_steps']} | {r['stale_command_steps']} | {track} | "
                     + ', '.join(f'{n} {100 * v:.0f} %' for n, v in r['cpu_fraction_per_process'].items()) + ' |')
    errors = [f"{label}: `{r['error']}`" for label, r in (('composed', rt), ('separate', sp)) if r['error']]
    if errors:
        lines += ['', 'vslam_run reported: ' + '; '.join(errors) + ' (the numbers above are from the bag it left).']
    sweep = res['realtime_rate_sweep']
    lines += ['', '### Composed realtime at lower rates (camera at a tenth of the rate)', '',
              '| rate [Hz] | simulated s | deadline misses | fraction | command age p99 |', '|---|---|---|---|---|']
    lines += [f"| {hz} | {r['duration_s']:g} | {r['deadline_misses']} of {r['steps']} | "
              f"{r['deadline_miss_fraction']:.4f} | {r['command_age_p99_steps']:g} |"
              for hz, r in sorted(sweep.items(), key=lambda kv: int(kv[0]))]
    lines.append('')
    if 'study_scaling' in res:
        lines += [study_scaling.page_section(res['study_scaling']), '']
    return '\n'.join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument('--quick', action='store_true')
    ap.add_argument('--out', default=str(Path(__file__).resolve().parent / 'results.json'))
    ap.add_argument('--doc', default=None, help='also write the tables as markdown here (docs/benchmarks.md)')
    args = ap.parse_args()
    q = args.quick
    t_start = time.monotonic()
    res: dict = {'quick': q, 'machine': {'python': platform.python_version(), 'platform': platform.platform()}}

    obs = observer_cost.measure((10, 100, 1000), repeats=5 if q else 20, dense_max=100)
    us = obs['us_per_update']
    res['observer'] = obs
    print('observer µs per update:', {k: {n: round(v) for n, v in d.items()} for k, d in us.items()})

    ctl = controller_cost.measure(500 if q else 3000)
    res['controller'] = ctl
    print('controller:', {k: round(v, 1) for k, v in ctl.items()})

    from vslam_control.scenario.schema import load_scenario
    from vslam_control.world.offline_loop import run_closed_loop

    # This machine's speed drifts by tens of percent over minutes (a shared VM): every loop is measured several
    # times, pipeline and ring interleaved, and the medians are compared.
    repeats = 1 if q else 3
    dur = 5.0 if q else 20.0
    walls = [run_closed_loop(load_scenario('paper.yaml', [f'simulator.duration_s={dur}'])).wall_time_s
             for _ in range(repeats)]
    res['offline'] = {'duration_s': dur, 'wall_s': walls, 'real_time_factor': dur / statistics.median(walls)}
    print(f"offline loop: real-time factor {res['offline']['real_time_factor']:.2f} (runs: "
          f"{', '.join(f'{dur / w:.2f}' for w in walls)})")
    res['offline_floor'] = offline_floor.measure(dur, repeats)
    print(f"offline loop per step: Pinocchio calls {res['offline_floor']['pinocchio_us_per_step']:.1f} µs, Python "
          f"{res['offline_floor']['python_us_per_step']:.1f} µs")

    pipe = {}
    for label, composed in (('separate', False), ('composed', True)):
        rates, rings = [], []
        for _ in range(repeats):
            rates.append(lockstep_throughput.pipeline_rate(3.0 if q else 8.0, composed)[0])
            rings.append(dds_ring.measure(2000 if q else 5000, composed))
        rate, ring = statistics.median(rates), statistics.median(rings)
        pipe[label] = {'steps_per_s': rate, 'ring_steps_per_s': ring, 'ratio_vs_ring': rate / ring,
                       'runs_steps_per_s': rates, 'runs_ring_steps_per_s': rings}
        print(f'lockstep {label}: {rate:.0f} steps/s, bare ring {ring:.0f} steps/s, ratio {rate / ring:.2f}')
    res['lockstep'] = pipe
    rt_dur = 5.0 if q else 20.0
    rt = _realtime(rt_dur)
    res['realtime'] = rt
    res['realtime_separate'] = _realtime(rt_dur, composed=False)
    res['realtime_scheduled'] = rs = _realtime(rt_dur, sets=SCHEDULED)
    print(f"realtime composed, scheduled (FIFO 50, memory locked, gc idle): miss fraction "
          f"{rs['deadline_miss_fraction']:.4f} (unscheduled {rt['deadline_miss_fraction']:.4f}) {rs['error']}")
    print(f"realtime composed: {rt['deadline_misses']} deadline misses in {rt['steps']} periods, command age p50/p99 "
          f"{rt['command_age_p50_steps']:g}/{rt['command_age_p99_steps']:g} steps, tracking RMS "
          f"{rt.get('tracking_rms_m', float('nan')):.3g} m, CPU {rt['cpu_fraction_per_process']}")
    sp = res['realtime_separate']
    print(f"realtime separate: {sp['deadline_misses']} deadline misses, command age p50/p99 "
          f"{sp['command_age_p50_steps']:g}/{sp['command_age_p99_steps']:g}, tracking RMS "
          f"{sp.get('tracking_rms_m', float('nan')):.3g} m {sp['error']}")
    # The highest rate composed realtime holds: the 1 kHz run above and shorter runs at lower rates.
    sweep = {1000: rt}
    for hz in (750, 500, 250):
        sweep[hz] = _realtime(3.0 if q else 10.0, rate_hz=float(hz), tracking=False)
        print(f"realtime composed at {hz} Hz: miss fraction {sweep[hz]['deadline_miss_fraction']:.4f}")
    res['realtime_rate_sweep'] = {hz: {k: r[k] for k in ('duration_s', 'steps', 'deadline_misses',
                                                          'deadline_miss_fraction', 'command_age_p99_steps')}
                                  for hz, r in sweep.items()}

    # Studies on a Dask cluster (issue 17): 1 and 2 workers on localhost, the per-task cost, the 100-worker estimate.
    res['study_scaling'] = (study_scaling.measure(runs=2, duration=3.0, noop=400, local=False) if q
                            else study_scaling.measure())
    print(f"study on Dask: {res['study_scaling']['dask_1_workers']['runs_per_min']:.1f} / "
          f"{res['study_scaling']['dask_2_workers']['runs_per_min']:.1f} runs/min with 1 / 2 workers")

    res.update({
        'observer_speedup_vs_dense_n100': us['dense'][100] / us['structured'][100],
        'observer_cost_ratio_n1000_over_n100': us['structured'][1000] / us['structured'][100],
        'observer_us_per_update_n1000': us['structured'][1000],
        'offline_real_time_factor': res['offline']['real_time_factor'],
        'lockstep_composed_ratio_vs_ring': pipe['composed']['ratio_vs_ring'],
        'lockstep_processes_ratio_vs_ring': pipe['separate']['ratio_vs_ring'],
        'realtime_deadline_miss_fraction': rt['deadline_miss_fraction'],
        'realtime_scheduled_deadline_miss_fraction': rs['deadline_miss_fraction'],
        'realtime_max_rate_hz': max([hz for hz, r in sweep.items() if r['deadline_miss_fraction'] < 0.01], default=0),
        'realtime_command_age_p99_steps': rt['command_age_p99_steps'],
        'realtime_tracking_rms_m': sp.get('tracking_rms_m', float('nan')),
        'realtime_composed_tracking_rms_m': rt.get('tracking_rms_m', float('nan')),
        'wall_s': time.monotonic() - t_start,
    })
    Path(args.out).write_text(json.dumps(res, indent=2, default=str) + '\n')
    if args.doc:
        Path(args.doc).write_text(benchmarks_page(res, args))
    print(json.dumps({k: v for k, v in res.items() if not isinstance(v, dict)}, indent=2, default=str))
    return 0


if __name__ == '__main__':
    sys.exit(main())
