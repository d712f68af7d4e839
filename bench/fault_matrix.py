"""Print the fault matrix of the README: every fault of vslam_control.faults.FAULTS, injected and measured.

    python bench/fault_matrix.py [--only NAME ...]

The table goes to stdout. For every row the evidence that its fault happened (vslam_control.faults.fault_evidence:
kill/restart events, dead-reckoning interval, torque clamps, dropout rates, late-frame counts) goes to stderr; the
exit status is 1 if any row lacks it (a number measured without its fault is no number for the table).
"""

from __future__ import annotations

import argparse
import sys

from vslam_control.faults import FAULTS, fault_evidence, format_matrix, injection, run_fault, without_fault


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument('--only', nargs='*', default=None, help='fault names to run (default: all)')
    args = ap.parse_args()
    faults = [f for f in FAULTS if args.only is None or f.name in args.only]
    rows = [(f, run_fault(f)) for f in faults]
    print(format_matrix(rows))
    baselines: dict[str, dict] = {}
    missing = 0
    for f, r in rows:
        plain = without_fault(f)
        base = None
        if injection(f).dropout_probability != injection(plain).dropout_probability:
            # landmarks per frame are judged against the same scenario without the fault
            base = baselines.get(plain.name) or baselines.setdefault(plain.name, run_fault(plain))
        problems = fault_evidence(f, r, base)
        missing += bool(problems)
        summary = (f"kills {r['kill_events']}, restarts {r['restart_events']}, dead-reckoning frames "
                   f"{r['dead_reckoning_frames']}/{r['frames']}, {r['mean_measurements_per_frame']:.1f} measurements "
                   f"per frame, torque clamps {r['torque_clamps']}, late frames {r['late_frames_compensated']} "
                   f"compensated / {r['late_frames_uncompensated']} not, raw non-finite torques "
                   f"{r['raw_nonfinite_torques']}")
        print(f"{f.name}: {'FAULT EVIDENCE MISSING: ' + '; '.join(problems) if problems else 'fault evidenced'} "
              f"({summary})", file=sys.stderr)
    return 1 if missing else 0


if __name__ == '__main__':
    sys.exit(main())
