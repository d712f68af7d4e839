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


def _realtime(duration: float, composed: bool = True) -> dict:
    """Deadline misses, command age and tick lateness percentiles of a realtime run at 1 kHz (from the final
    /simulator/status), and CPU use per process (from vslam_run_report.json)."""
    import json

    from rosbags.highlevel import AnyReader

    from vslam_control.ros.messages import status_values

    _rate, _n, _wall, bag = lockstep_throughput.pipeline_rate(duration, composed, ('--mode', 'realtime'))
    last = None
    with AnyReader([bag]) as reader:
        conns = [c for c in reader.connections if c.topic == '/simulator/status']
        for c, _, raw in reader.messages(connections=conns):
            last = status_values(reader.deserialize(raw, c.msgtype), 'vslam_simulator')
    report = json.loads((bag / 'vslam_run_report.json').read_text())
    ticks, steps = int(last['ticks']), int(last['step'])
    cpu = {'+'.join(p['nodes']): p['cpu_fraction'] for p in report['cpu_per_process']}
    cpu['recorder (vslam_run)'] = report['recorder_cpu']['cpu_fraction']
    return {'steps': steps, 'ticks': ticks, 'deadline_misses': int(last['deadline_misses']),
            'deadline_miss_fraction': int(last['deadline_misses']) / max(steps, 1),
            'command_age_p50_steps': float(last['command_age_p50_steps']),
            'command_age_p99_steps': float(last['command_age_p99_steps']),
            'command_age_max_steps': int(last['command_age_max_steps']),
            'tick_late_p50_ms': 1e3 * float(last['tick_late_p50_s']),
            'tick_late_p99_ms': 1e3 * float(last['tick_late_p99_s']),
            'cpu_fraction_per_process': cpu}


TARGETS = {   # issue 6's "done when", for the page
    'observer_speedup_vs_dense_n100': ('≥ 20', lambda v: v >= 20),
    'observer_cost_ratio_n1000_over_n100': ('≤ 12', lambda v: v <= 12),
    'observer_us_per_update_n1000': ('≤ 1000 µs', lambda v: v <= 1000),
    'offline_real_time_factor': ('≥ 10', lambda v: v >= 10),
    'lockstep_processes_ratio_vs_ring': ('≥ 0.7', lambda v: v >= 0.7),
    'composed_real_time_factor': ('≥ 3', lambda v: v >= 3),
    'realtime_deadline_miss_fraction': ('< 0.01', lambda v: v < 0.01),
}


def benchmarks_page(res: dict, args) -> str:
    import os

    us = res['observer']['us_per_update']
    cmd = 'python bench/run_all.py' + (' --quick' if res['quick'] else '') + ' --doc docs/benchmarks.md'
    lines = ['# Benchmarks', '', '<!-- written by bench/run_all.py; do not edit by hand -->', '',
             f'Produced by `{cmd}` ({res["wall_s"]:.0f} s) on {os.cpu_count()} CPUs, Python '
             f'{res["machine"]["python"]}, {res["machine"]["platform"]}. Each comparison is measured in that one run.',
             '', '## Against the targets of issue 6', '', '| key | measured | target | met |', '|---|---|---|---|']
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
    runs = res['lockstep']['composed']
    lines += ['', 'Medians of the runs; each run: ' + '; '.join(
        f"{label} {', '.join(f'{v:.0f}' for v in res['lockstep'][label]['runs_steps_per_s'])} "
        f"(ring {', '.join(f'{v:.0f}' for v in res['lockstep'][label]['runs_ring_steps_per_s'])})"
        for label in ('separate', 'composed')) + '. Offline real-time factors: '
        + ', '.join(f"{res['offline']['duration_s'] / w:.2f}" for w in res['offline']['wall_s']) + '.', '',
        f"What 3× real time leaves: at 3000 steps/s a step has {1e6 / 3000:.0f} µs; the composed bare ring alone "
        f"(no computation, messages prebuilt) takes {1e6 / runs['ring_steps_per_s']:.0f} µs per step, so "
        f"{1e6 / 3000 - 1e6 / runs['ring_steps_per_s']:.0f} µs would be left for the simulator, observer and "
        f"controller; the offline loop alone needs {1e6 / (1000 * res['offline']['real_time_factor']):.0f} µs."]
    fl = res['offline_floor']
    lines += ['', '## Offline loop: where a step goes', '',
              f"{fl['loop_us_per_step']:.1f} µs per 1 kHz step (paper.yaml, {res['offline']['duration_s']:g} s). Its "
              f"floor while Pinocchio stays the robot model, the Pinocchio calls alone on the same states (camera "
              f"kinematics: 5 calls, RNEA, 4 ABA): {fl['pinocchio_us_per_step']:.1f} µs, "
              f"{fl['floor_real_time_factor']:.0f}× real time; the rest, {fl['python_us_per_step']:.1f} µs, is "
              'Python (the compiled kernels and their dispatch included). Per part, inclusive (one run, each part '
              'wrapped by a timer):', '', '| part | µs per step |', '|---|---|']
    lines += [f'| {name.replace("  ", "&nbsp;&nbsp;")} | {us:.1f} |' for name, us in fl['sections_us_per_step'].items()]
    rt = res['realtime']
    lines += ['', '## Realtime, composed, 1 kHz', '',
              f"{rt['deadline_misses']} deadline misses in {rt['steps']} periods (a period that passed without its own "
              f"tick: the loop overran and the arm was integrated through it at the next tick). "
              f"Command age p50 / p99 / max: {rt['command_age_p50_steps']:g} / {rt['command_age_p99_steps']:g} / "
              f"{rt['command_age_max_steps']} steps (0: the torque answering state k was in before tick k). "
              f"Tick lateness p50 / p99: {rt['tick_late_p50_ms']:.3f} / {rt['tick_late_p99_ms']:.3f} ms.", '',
              '| process | CPU (share of one core over its lifetime) |', '|---|---|']
    lines += [f'| {name} | {100 * v:.0f} % |' for name, v in rt['cpu_fraction_per_process'].items()]
    sp = res['realtime_separate']
    lines += ['', f"For comparison, separate processes (nodes in parallel on the two cores): {sp['deadline_misses']} "
              f"deadline misses in {sp['steps']} periods, command age p50 / p99 / max "
              f"{sp['command_age_p50_steps']:g} / {sp['command_age_p99_steps']:g} / {sp['command_age_max_steps']} "
              'steps, '
              'CPU ' + ', '.join(f'{n} {100 * v:.0f} %' for n, v in sp['cpu_fraction_per_process'].items()) + '.', '']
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

    from vslam_control.config import load_scenario
    from vslam_control.simulation import run_closed_loop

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
    rt = _realtime(5.0 if q else 20.0)
    res['realtime'] = rt
    res['realtime_separate'] = _realtime(5.0 if q else 20.0, composed=False)     # not a target: for comparison
    print(f"realtime composed: {rt['deadline_misses']} deadline misses in {rt['steps']} periods, command age p50/p99 "
          f"{rt['command_age_p50_steps']:g}/{rt['command_age_p99_steps']:g} steps, "
          f"CPU {rt['cpu_fraction_per_process']}")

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
        'lockstep_processes_ratio_vs_ring': pipe['separate']['ratio_vs_ring'],
        'composed_real_time_factor': pipe['composed']['steps_per_s'] / 1000.0,
        'realtime_deadline_miss_fraction': rt['deadline_miss_fraction'],
        'wall_s': time.monotonic() - t_start,
    })
    Path(args.out).write_text(json.dumps(res, indent=2, default=str) + '\n')
    if args.doc:
        Path(args.doc).write_text(benchmarks_page(res, args))
    print(json.dumps({k: v for k, v in res.items() if not isinstance(v, dict)}, indent=2, default=str))
    return 0


if __name__ == '__main__':
    sys.exit(main())
