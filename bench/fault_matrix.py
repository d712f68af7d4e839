"""Print the fault matrix of the README: every fault of vslam_control.rehearsal.faults.FAULTS, injected and
measured, then its intrusion rows: every attack of vslam_control.rehearsal.attacks.ATTACKS (an outside node
publishing into the run).

    python bench/fault_matrix.py [--only NAME ...] [--set KEY=VALUE ...]

``--set`` applies to every fault row and its no-fault baseline (not to the intrusion rows):
``--set simulator_node.plant=mujoco`` runs the fault matrix on the MuJoCo plant.

The table goes to stdout. For every row the evidence that its fault happened
(vslam_control.rehearsal.faults.fault_evidence: kill/restart events, dead-reckoning interval, torque clamps,
dropout rates, late-frame counts) goes to stderr; the exit status is 1 if any row lacks it (a number measured
without its fault is no number for the table).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys

from vslam_control.rehearsal.attacks import ATTACKS, format_attacks, run_attack
from vslam_control.rehearsal.faults import FAULTS, fault_evidence, format_matrix, injection, run_fault, without_fault


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument('--only', nargs='*', default=None, help='fault or attack names to run (default: all)')
    ap.add_argument('--set', action='append', default=[], metavar='KEY=VALUE',
                    help='a scenario override for every fault row and baseline (e.g. simulator_node.plant=mujoco)')
    args = ap.parse_args()
    extra = tuple(args.set)
    faults = [dataclasses.replace(f, overrides=(*f.overrides, *extra))
              for f in FAULTS if args.only is None or f.name in args.only]
    attacks = [a for a in ATTACKS if args.only is None or a.name in args.only]
    rows = [(f, run_fault(f)) for f in faults]
    if rows:
        print(format_matrix(rows))
    if attacks:
        hits = [(a, run_attack(a)) for a in attacks]
        print('\n' + format_attacks(hits))
        for a, r in hits:
            print(f"{a.name}: exit {r['exit_code']}, attack at {r['attack_started_s']} s, intrusions "
                  f"{len(r['intrusions'])}, outsider rounds {r['outsider_rounds']}, skipped by the replay "
                  f"{r['skipped_messages']}, wall {r['wall_s']:.0f} s", file=sys.stderr)
    baselines: dict[str, dict] = {}
    missing = 0
    for f, r in rows:
        plain = without_fault(f)
        plain = dataclasses.replace(plain, overrides=extra, name=plain.name + ''.join(f'_{o}' for o in extra))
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
