"""``vslam_sim``: the whole closed loop in one process, no ROS; prints the metrics table."""

from __future__ import annotations

import argparse
import sys

from vslam_control.cli.common import prepare_out_dir, run_tool, write_run_outputs
from vslam_control.recording.metrics import compute_metrics
from vslam_control.scenario.schema import load_scenario


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog='vslam_sim', description=__doc__)
    ap.add_argument('--config', default='paper.yaml',
                    help='scenario parameter file (default: the package config/paper.yaml)')
    ap.add_argument('--out', default='out/sim', help='output folder for metrics.json, log.npz and figures')
    ap.add_argument('--overlay', dest='overlays', action='append', default=[], metavar='FILE',
                    help='a parameter file applied over the scenario, key by key (repeatable, in order; '
                         'e.g. the calibration_overlay.yaml of vslam_calibrate mount)')
    ap.add_argument('--set', dest='overrides', action='append', default=[], metavar='SECTION.KEY=VALUE',
                    help='override a parameter, e.g. observer.k_o=3 or controller_node.variant=paper (repeatable)')
    ap.add_argument('--no-figures', action='store_true', help='skip the figures')
    ap.add_argument('--quiet', action='store_true', help='no progress output')
    return ap


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)

    def body() -> int:
        from vslam_control.world.offline_loop import ClosedLoop

        scn = load_scenario(args.config, args.overrides, args.overlays)
        loop = ClosedLoop(scn)            # validates everything before any output is written
        out = prepare_out_dir('vslam_sim', args.out)
        duration = scn.value('simulator_node', 'duration_s')

        def progress(t: float) -> None:
            if not args.quiet and sys.stderr.isatty():
                print(f'\rsimulated {t:6.1f} / {duration:.1f} s', end='', file=sys.stderr, flush=True)

        result = loop.run(progress)
        if not args.quiet and sys.stderr.isatty():
            print(file=sys.stderr)
        metrics = compute_metrics(result.log, result.wall_time_s)
        metrics['run'] = result.extra
        warnings = [result.extra['warning']] if 'warning' in result.extra else []
        write_run_outputs(out, result.log, metrics, not args.no_figures, warnings)
        return 0

    return run_tool('vslam_sim', body)


if __name__ == '__main__':
    sys.exit(main())
