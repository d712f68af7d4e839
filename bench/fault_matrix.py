"""Print the fault matrix of the README: every fault of vslam_control.faults.FAULTS, injected and measured.

    python bench/fault_matrix.py [--only NAME ...]
"""

from __future__ import annotations

import argparse
import sys

from vslam_control.faults import FAULTS, format_matrix, run_fault


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument('--only', nargs='*', default=None, help='fault names to run (default: all)')
    args = ap.parse_args()
    rows = [(f, run_fault(f)) for f in FAULTS if args.only is None or f.name in args.only]
    print(format_matrix(rows))
    return 0


if __name__ == '__main__':
    sys.exit(main())
