"""The composed realtime loop at 1 kHz with and without the realtime scheduling of issue 25 (item 6): SCHED_FIFO
priority 50 (the process's DDS threads 49, the recorder 48), memory locked, the garbage collector out of the cycle
(``/**.realtime_priority``, ``realtime_lock_memory``, ``realtime_gc``); optionally with busy processes
(``while true`` loops) beside it. A run whose recorder lost messages says so (vslam_run's error line).

    python bench/realtime_scheduling.py [--pairs 3] [--duration 20] [--busy 0]

Runs alternate (plain, scheduled, plain, ...) so that a change of the machine's load hits both alike. Prints one line
per run, then the medians, and as its last line one JSON object of them.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from run_all import SCHEDULED, _realtime  # noqa: E402  (the bench folder is not a package)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--pairs', type=int, default=3)
    ap.add_argument('--duration', type=float, default=20.0)
    ap.add_argument('--busy', type=int, default=0, help='busy processes (while true) beside the loop')
    args = ap.parse_args(argv)
    busy = [subprocess.Popen(['sh', '-c', 'while true; do :; done']) for _ in range(args.busy)]
    runs: dict[str, list[dict]] = {'plain': [], 'scheduled': []}
    try:
        for _ in range(args.pairs):
            for label, sets in (('plain', ()), ('scheduled', SCHEDULED)):
                r = _realtime(args.duration, sets=sets, tracking=True)
                runs[label].append(r)
                print(f"{label}: miss fraction {r['deadline_miss_fraction']:.4f}, tick lateness p99 "
                      f"{r['tick_late_p99_ms']:.2f} ms, tracking RMS {r.get('tracking_rms_m', float('nan')):.3g} m "
                      f"{r['error']}", flush=True)
    finally:
        for p in busy:
            p.kill()
    out = {'busy_processes': args.busy, 'duration_s': args.duration, 'pairs': args.pairs,
           'load_average_1min_at_end': os.getloadavg()[0]}
    for label, rs in runs.items():
        out[f'{label}_miss_fractions'] = [round(r['deadline_miss_fraction'], 4) for r in rs]
        out[f'{label}_runs_with_lost_messages'] = sum(1 for r in rs if 'missing' in r['error'])
        out[f'{label}_miss_fraction'] = statistics.median(r['deadline_miss_fraction'] for r in rs)
        out[f'{label}_tick_late_p99_ms'] = statistics.median(r['tick_late_p99_ms'] for r in rs)
        out[f'{label}_tracking_rms_m'] = statistics.median(r.get('tracking_rms_m', float('nan')) for r in rs)
    print(json.dumps(out))
    return 0


if __name__ == '__main__':
    sys.exit(main())
