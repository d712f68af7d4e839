"""``vslam_replay``: metrics and figures of a recorded rosbag2 run, the same outputs as ``vslam_sim``."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from vslam_control.cli.common import prepare_out_dir, run_tool, write_run_outputs
from vslam_control.errors import ConfigError
from vslam_control.recording.metrics import RunLog, compute_metrics, error_series

#: Keys of the metrics.json ``run`` block taken from the read_run_log info (JSON-safe, short).
_RUN_KEYS = ('bag', 'storage', 'version', 'scenario_from', 'samples', 'dropped_leading_samples', 'held_samples',
             'observer_jumps_reported', 'controller_jumps_reported', 'message_counts', 'skipped_messages',
             'conflicting_stamps', 'foreign_publishers', 'checks', 'warnings')


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog='vslam_replay', description=__doc__)
    ap.add_argument('bag', help='rosbag2 directory recorded from the pipeline (mcap or sqlite3)')
    ap.add_argument('--out', default=None, help='output folder for metrics.json, log.npz and figures')
    ap.add_argument('--repair', action='store_true',
                    help='rewrite a damaged bag (no metadata.yaml after a SIGKILL, or a truncated .mcap) as a '
                         'complete one; the original file is kept as <name>.mcap.orig')
    ap.add_argument('--csv', action='store_true', help='also write timeseries.csv (one row per control step)')
    ap.add_argument('--no-figures', action='store_true', help='skip the figures')
    return ap


def timeseries_columns(log: RunLog) -> tuple[list[str], np.ndarray]:
    """Column names and (N, k) values of timeseries.csv; the errors come from metrics.error_series."""
    err = error_series(log)
    names = ['t']
    cols = [np.asarray(log.t, dtype=float)[:, None]]
    for label in ('p_true', 'p_des', 'p_hat'):
        names += [f'{label}_{axis}' for axis in 'xyz']
        cols.append(np.asarray(getattr(log, label), dtype=float))
    for key, values in err.items():
        names.append(key)
        cols.append(np.asarray(values, dtype=float)[:, None])
    names += [f'tau_{joint}' for joint in log.joint_names]
    cols.append(np.asarray(log.tau, dtype=float).reshape(log.n_samples, -1))
    return names, np.hstack(cols)


def write_timeseries_csv(log: RunLog, path: Path) -> Path:
    """timeseries.csv with full float precision, through a temporary file like metrics.json."""
    names, data = timeseries_columns(log)
    tmp = path.with_suffix(path.suffix + '.tmp')
    with tmp.open('w') as fh:
        np.savetxt(fh, data, delimiter=',', header=','.join(names), comments='', fmt='%.17g')
    tmp.replace(path)
    return path


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)

    def body() -> int:
        from vslam_control.recording.bag_repair import repair_bag
        from vslam_control.recording.bag_replay import read_run_log

        if args.repair:
            result = repair_bag(args.bag)
            if result['repaired']:
                print(f"repaired {args.bag}: {result['messages']} messages on {result['topics']} topics"
                      f"{'' if result['complete_file'] else ' (the file was truncated: its readable prefix)'}; "
                      f"original kept as {result['kept_original_as']}")
            else:
                print(f"{args.bag}: {result['reason']}")
            if args.out is None:
                return 0
        if args.out is None:
            raise ConfigError('--out', 'an output folder is needed (or --repair alone)')

        log, info = read_run_log(args.bag)
        try:
            metrics = compute_metrics(log)          # wall time of a recording is unknown
        except ValueError as exc:
            raise ConfigError('bag', f'{args.bag}: {exc}') from None
        metrics['run'] = {key: info[key] for key in _RUN_KEYS if key in info}
        metrics['run']['message_counts'] = {k: v for k, v in info['message_counts'].items() if v}
        out = prepare_out_dir('vslam_replay', args.out)     # only after the bag was read
        if args.csv:
            write_timeseries_csv(log, out / 'timeseries.csv')
        write_run_outputs(out, log, metrics, not args.no_figures, info.get('warnings', []))
        return 0

    return run_tool('vslam_replay', body)


if __name__ == '__main__':
    sys.exit(main())
