"""What ``vslam_run --isolate`` costs: the paper scenario isolated and not, interleaved.

    python bench/isolation_cost.py [--duration 10] [--repeats 3] [--composed] [--out bench/isolation_cost.json]

Runs ``vslam_run --isolate`` and ``vslam_run --no-isolate`` (lockstep, separate processes unless ``--composed``)
``--repeats`` times each, alternating which goes first in each round, and measures per run the wall time of the
whole command (start-up, discovery, recording, shutdown), the lockstep rate once stepping (from the bag's receive
times of /clock, as bench/lockstep_throughput.py) and from it the simulated real-time factor. Prints every run, the
medians and the ratios isolated / plain, and the time to set up the namespaces alone (``isolate.probe()``, which
takes every step in a forked child). A benchmark, not a test: the numbers depend on the load of the machine.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from lockstep_throughput import clock_rate  # noqa: E402  (bench/ is not a package)

ROOT = Path(__file__).resolve().parents[1]
TAG = 'isolated (private network namespace'


def one_run(isolated: bool, duration: float, composed: bool, dt: float, workdir: Path, i: int) -> dict:
    bag = workdir / f"{'isolated' if isolated else 'plain'}_{i}"
    cmd = [sys.executable, '-m', 'vslam_control.cli.run', '--isolate' if isolated else '--no-isolate',
           '--duration', str(duration), '--bag', str(bag), '--no-metrics', *(['--composed'] if composed else [])]
    t0 = time.monotonic()
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
    wall = time.monotonic() - t0
    if proc.returncode != 0:
        raise RuntimeError(f'vslam_run failed: {proc.stderr.strip().splitlines()[-3:]}')
    if (TAG in proc.stderr) != isolated:
        raise RuntimeError(f'expected an {"isolated" if isolated else "plain"} run:\n{proc.stderr[:500]}')
    rate, steps = clock_rate(bag)
    shutil.rmtree(bag, ignore_errors=True)
    return {'isolated': isolated, 'wall_s': wall, 'steps': steps, 'steps_per_s': rate, 'real_time_factor': rate * dt,
            'load_average_1min': os.getloadavg()[0]}


def setup_cost_ms(n: int = 20) -> float | None:
    """Median milliseconds of ``isolate.probe()`` (fork, unshare, private /dev/shm, lo up, exit), None if the
    machine cannot isolate."""
    from vslam_control.cli.isolate import probe

    times = []
    for _ in range(n):
        t0 = time.perf_counter()
        how, _why = probe()
        times.append(1e3 * (time.perf_counter() - t0))
        if how is None:
            return None
    return statistics.median(times)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument('--duration', type=float, default=10.0, help='simulated seconds per run (default 10)')
    ap.add_argument('--repeats', type=int, default=3, help='runs of each kind (default 3)')
    ap.add_argument('--composed', action='store_true', help='composed runs instead of separate processes')
    ap.add_argument('--out', default=str(Path(__file__).resolve().parent / 'isolation_cost.json'))
    args = ap.parse_args()

    from vslam_control.cli.isolate import probe
    from vslam_control.scenario.schema import load_scenario

    how, why = probe()
    if how is None:
        print(f'isolation_cost: this machine cannot isolate a run: {why}', file=sys.stderr)
        return 1
    dt = load_scenario('paper.yaml').control_dt
    runs = []
    with tempfile.TemporaryDirectory(prefix='isolation_cost_') as tmp:
        for i in range(args.repeats):
            for isolated in ((True, False) if i % 2 == 0 else (False, True)):       # interleaved, order alternating
                runs.append(one_run(isolated, args.duration, args.composed, dt, Path(tmp), i))
                r = runs[-1]
                print(f"run {len(runs):2d}  {'isolated' if isolated else 'plain   '}  wall {r['wall_s']:6.2f} s  "
                      f"{r['steps_per_s']:6.0f} steps/s  real-time factor {r['real_time_factor']:.3f}  "
                      f"(load {r['load_average_1min']:.1f})", flush=True)

    def med(isolated: bool, key: str) -> float:
        return statistics.median(r[key] for r in runs if r['isolated'] == isolated)

    summary = {kind: {key: med(kind == 'isolated', key) for key in ('wall_s', 'steps_per_s', 'real_time_factor')}
               for kind in ('isolated', 'plain')}
    ratios = {key: summary['isolated'][key] / summary['plain'][key] for key in summary['plain']}
    setup_ms = setup_cost_ms()
    print(f"\n{'median of ' + str(args.repeats):<16} {'wall s':>8} {'steps/s':>9} {'real-time factor':>17}")
    for kind in ('isolated', 'plain'):
        s = summary[kind]
        print(f"{kind:<16} {s['wall_s']:>8.2f} {s['steps_per_s']:>9.0f} {s['real_time_factor']:>17.3f}")
    print(f"{'isolated/plain':<16} {ratios['wall_s']:>8.3f} {ratios['steps_per_s']:>9.3f} "
          f"{ratios['real_time_factor']:>17.3f}")
    print(f'namespace set-up (probe: fork, unshare, tmpfs, lo up): {setup_ms:.1f} ms median')
    result = {'scenario': 'paper.yaml', 'duration_s': args.duration, 'repeats': args.repeats,
              'mode': 'lockstep', 'composed': args.composed, 'isolation': how,
              'runs': runs, 'median': summary, 'ratio_isolated_over_plain': ratios, 'namespace_setup_ms': setup_ms,
              'machine': {'cpus': os.cpu_count(), 'python': platform.python_version(), 'kernel': platform.release()},
              'date': time.strftime('%Y-%m-%d %H:%M:%S')}
    Path(args.out).write_text(json.dumps(result, indent=2) + '\n')
    print(f'wrote {args.out}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
