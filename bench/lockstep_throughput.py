"""Lockstep throughput of the ROS 2 pipeline: simulated steps per wall second, separate processes and composed.

    python bench/lockstep_throughput.py [--duration 5] [--repeats 1]

Runs ``vslam_run`` on the paper scenario and measures, from the bag's receive times of /clock, how many control
steps per wall second the loop made once it was stepping (start-up and discovery excluded). Prints a table; the
offline ``vslam_sim`` loop is measured the same way for reference. A benchmark, not a test: numbers depend on load.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def clock_rate(bag: Path) -> tuple[float, int]:
    from rosbags.highlevel import AnyReader

    with AnyReader([bag]) as reader:
        conns = [c for c in reader.connections if c.topic == '/clock']
        times = [t for _, t, _ in reader.messages(connections=conns)]
    span = (times[-1] - times[0]) * 1e-9
    return (len(times) - 1) / span, len(times)


def pipeline_rate(duration: float, composed: bool, extra: tuple[str, ...] = ()) -> tuple[float, int, float, Path]:
    """(steps per wall second once stepping, steps, wall s incl. start-up, bag) of one ``vslam_run``."""
    tmp = Path(tempfile.mkdtemp(prefix='lockstep_'))
    bag = tmp / ('composed' if composed else 'separate')
    t0 = time.monotonic()
    proc = subprocess.run([sys.executable, '-m', 'vslam_control.cli.run', '--duration', str(duration), '--bag',
                           str(bag), '--no-metrics', *(['--composed'] if composed else []), *extra],
                          capture_output=True, text=True)
    wall = time.monotonic() - t0
    if proc.returncode != 0:
        raise RuntimeError(f'vslam_run failed: {proc.stderr.strip().splitlines()[-1:]}')
    rate, n = clock_rate(bag)
    return rate, n, wall, bag


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument('--duration', type=float, default=5.0, help='simulated seconds per run')
    ap.add_argument('--repeats', type=int, default=1)
    args = ap.parse_args()
    rows = []
    for label, composed in (('separate processes', False), ('composed', True)):
        for _ in range(args.repeats):
            rate, n, wall, _bag = pipeline_rate(args.duration, composed)
            rows.append((label, n, rate, wall))
    from vslam_control.scenario.schema import load_scenario
    from vslam_control.world.offline_loop import run_closed_loop

    res = run_closed_loop(load_scenario('paper.yaml', [f'simulator.duration_s={args.duration}']))
    rows.append(('offline vslam_sim loop', len(res.log.t), len(res.log.t) / res.wall_time_s, res.wall_time_s))
    print(f'{"setup":<24} {"steps":>7} {"steps / wall s":>15} {"wall s (incl. start-up)":>24}')
    for label, n, rate, wall in rows:
        print(f'{label:<24} {n:>7d} {rate:>15.0f} {wall:>24.1f}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
