"""``vslam_calibrate mount``: the camera mount on the flange (and the anchors, and the time offset) from one bag.

    vslam_calibrate mount bags/calib --anchors --time-offset --out out/calib
    python -m vslam_control.cli.calibrate_mount bags/calib --out out/calib        # the same, on its own

Reads the joint states, the images and the camera info of a ``vslam_run`` bag of a calibration motion (the camera
turned about at least two axes in front of the anchors), finds the markers, fits the mount (with ``--anchors`` the
anchors' centres, with ``--time-offset`` the camera's time offset against the joint states) to the anchor corners,
prints each estimate ± 1σ, the reprojection RMS, the images used and the conditioning, and writes
``OUT/calibration_overlay.yaml``, a parameter file to load after the scenario (``vslam_run --overlay``). A motion
that does not make the unknowns observable is refused with one line and exit code 2, and nothing is written.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from vslam_control.cli.common import prepare_out_dir, run_tool
from vslam_control.errors import ConfigError

PROG = 'vslam_calibrate'


def add_arguments(ap: argparse.ArgumentParser) -> None:
    ap.add_argument('bag', help='rosbag2 directory recorded by vslam_run during a calibration motion')
    ap.add_argument('--out', required=True, help='output directory (calibration_overlay.yaml)')
    ap.add_argument('--anchors', action='store_true',
                    help="also estimate the anchor markers' centres (needs rotations about two axes or more)")
    ap.add_argument('--time-offset', action='store_true',
                    help="also estimate the camera's time offset against the joint states (needs motion)")
    ap.add_argument('--config', default=None, metavar='SCENARIO',
                    help="the scenario of the run (default: the bag's params.yaml)")
    ap.add_argument('--max-images', type=int, default=300, metavar='N',
                    help='read at most N images, evenly spread over the bag (default: %(default)s)')


def run(args: argparse.Namespace) -> int:
    return run_tool(PROG, lambda: _run(args))


def _run(args: argparse.Namespace) -> int:
    from vslam_control.calibration import hand_eye as he
    from vslam_control.calibration import mount_bag as mb
    from vslam_control.scenario.schema import SHARED, load_scenario

    if args.max_images < MIN_MAX_IMAGES:
        raise ConfigError('--max-images', f'must be at least {MIN_MAX_IMAGES} (got {args.max_images})')
    bag = Path(args.bag)
    if not bag.exists():
        raise ConfigError('bag', f'{args.bag} does not exist')
    if not (bag / 'metadata.yaml').is_file():
        raise ConfigError('bag', f'{args.bag} is not a rosbag2 directory (no metadata.yaml)')
    out_path = Path(args.out)
    if out_path.exists() and not out_path.is_dir():
        raise ConfigError('--out', f'{out_path} exists and is not a directory')
    scn = load_scenario(args.config) if args.config else mb.scenario_of_bag(bag, args.bag)
    data, facts = mb.read_mount_bag(bag, scn, args.bag, args.max_images)
    s = scn.sections[SHARED]
    est = he.estimate_mount(data, he.anchor_model(scn), he.flange_fk(scn), s['camera_xyz'], s['camera_rpy'],
                            estimate_anchors=args.anchors, estimate_time_offset=args.time_offset,
                            told_time_offset_s=scn.value('observer_node', 'camera_time_offset_s'))
    out = prepare_out_dir(PROG, args.out)
    path = mb.write_overlay(out, est, args.bag)
    print(f'{args.bag}: {facts["images_read"]} of {facts["images_in_bag"]} images read, {est.images_used} used '
          f'(with anchors), {est.corners_used} corners, {facts["joint_states"]} joint states, intrinsics from '
          f'{facts["intrinsics_from"]}')
    for line in mb.summary_lines(est):
        print(f'  {line}')
    print(f'  reprojection RMS {est.rms_px:.3f} px; condition number {est.condition:.3g}; rotation spread '
          f'{", ".join(f"{v:.1f}" for v in est.spread_deg)} deg'
          + (f'; corner speed {est.corner_speed_px_s:.0f} px/s' if est.time_offset_estimated else '')
          + f'; seed {est.seed}, {est.iterations} iterations')
    kept = [int(i) for i, e in zip(est.anchor_ids, est.anchors_estimated) if not e]
    if args.anchors and kept:
        print(f'warning: anchors {kept} seen in fewer than {he.MIN_ANCHOR_IMAGES} images: kept as told',
              file=sys.stderr)
    print(f'wrote {path}')
    return 0


MIN_MAX_IMAGES = 10


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog=f'{PROG} mount', description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    add_arguments(ap)
    return run(ap.parse_args(argv))


if __name__ == '__main__':
    sys.exit(main())
