"""``vslam_calibrate``: calibration from the package's own markers.

    vslam_markers --board 6x8 --size-mm 40 --gap-mm 10 --out board.pdf            # print the board
    vslam_calibrate intrinsics views/ --board 6x8 --size-mm 40 --gap-mm 10 --out calib/
    vslam_calibrate intrinsics bags/calib --topic /my_cam/image_raw --board 6x8 --size-mm 40 --gap-mm 10 --out calib/

``intrinsics SOURCE``: K and the distortion from views of the board (a directory of images, or a rosbag2 bag with
sensor_msgs/Image on ``--topic``). Writes ``OUT/camera_info.yaml`` (ROS camera_calibration_parsers format: a
camera driver's ``camera_info_url``) and, for plumb_bob, ``OUT/camera_overlay.yaml`` (the ``camera_node`` section
of a scenario); prints the reprojection RMS, the views used and rejected (with the reason), the coverage of the
image and K with its standard deviations. Measure the printed board (the black square and the pitch) and give
those sizes: K and D do not depend on the board's scale, but the board's poses (and a hand-eye calibration) do.

Subcommands are registered in ``SUBCOMMANDS``: each a module with ``add_arguments(parser)`` and ``run(args) ->
int`` (run inside the tool's error convention: a ConfigError is one line and exit code 2).
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
from pathlib import Path

from vslam_control.cli.common import prepare_out_dir, run_tool
from vslam_control.errors import ConfigError

PROG = 'vslam_calibrate'

#: subcommand → (module with add_arguments and run, one-line help)
SUBCOMMANDS: dict[str, tuple[str, str]] = {
    'intrinsics': (__name__, 'K and distortion from views of a marker board'),
    'mount': ('vslam_control.cli.calibrate_mount', 'the camera mount on the flange (and the anchors, the time offset) '
              'from a recorded calibration motion'),
}


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog=PROG, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest='command', required=True, metavar='COMMAND')
    for name, (module, help_text) in SUBCOMMANDS.items():
        mod = sys.modules[__name__] if module == __name__ else importlib.import_module(module)
        p = sub.add_parser(name, help=help_text, description=help_text)
        mod.add_arguments(p)
        p.set_defaults(run=mod.run)
    return ap


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return run_tool(PROG, lambda: args.run(args))


# ---------------------------------------------------------------------------------------------- intrinsics

def add_board_arguments(p: argparse.ArgumentParser) -> None:
    """The board options (shared with vslam_markers --board and other subcommands)."""
    from vslam_control.calibration.board import DEFAULT_FAMILY, DEFAULT_FIRST_ID

    p.add_argument('--board', required=True, metavar='ROWSxCOLS', help='markers on the board, e.g. 6x8')
    p.add_argument('--size-mm', required=True, metavar='MM', help='side of each black square, as printed [mm]')
    p.add_argument('--gap-mm', required=True, metavar='MM', help='gap between neighbouring black squares [mm]')
    p.add_argument('--first-id', default=str(DEFAULT_FIRST_ID), metavar='N',
                   help='id of the top-left marker; ids run row by row (default: %(default)s)')
    p.add_argument('--family', default=DEFAULT_FAMILY, help='marker family (default: %(default)s)')


def board_from_args(args: argparse.Namespace):
    from vslam_control.calibration.board import MarkerBoard, parse_grid
    from vslam_control.cli.markers import parse_float, parse_int

    rows, cols = parse_grid(args.board)
    return MarkerBoard(rows, cols, parse_float('--size-mm', args.size_mm) * 1e-3,
                       parse_float('--gap-mm', args.gap_mm) * 1e-3, parse_int('--first-id', args.first_id),
                       args.family)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument('source', metavar='SOURCE', help='a directory of images (png, jpg, ...) or a rosbag2 bag')
    add_board_arguments(p)
    p.add_argument('--model', default='plumb_bob', choices=('plumb_bob', 'rational'),
                   help='distortion model: plumb_bob (k1 k2 p1 p2 k3) or rational (8 coefficients, ROS '
                        'rational_polynomial) (default: %(default)s)')
    p.add_argument('--topic', default='/camera/image_raw', help='image topic of a bag (default: %(default)s)')
    p.add_argument('--every', default='1', metavar='N', help='use one view in N (default: %(default)s)')
    p.add_argument('--camera-name', default='camera', help='camera_name in camera_info.yaml (default: %(default)s)')
    p.add_argument('--out', required=True, metavar='DIR', help='writes DIR/camera_info.yaml and '
                   'DIR/camera_overlay.yaml')


def run(args: argparse.Namespace) -> int:
    from vslam_control.calibration import intrinsics as ci
    from vslam_control.calibration.sources import open_views
    from vslam_control.cli.markers import parse_int

    board = board_from_args(args)
    every = parse_int('--every', args.every)
    if every < 1:
        raise ConfigError('--every', f'must be at least 1 (got {every})')
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise ConfigError('--out', f'{out} exists and is not a directory')
    views = open_views(args.source, args.topic, every)
    try:
        result = ci.calibrate_intrinsics(views, board, args.model)
    except ConfigError as exc:
        if exc.param == 'SOURCE':
            raise ConfigError('SOURCE', f'{args.source}: {exc.message}') from None
        raise
    if not ci.finite(result):
        raise ConfigError('SOURCE', f'{args.source}: the calibration did not converge (K or D not finite)')
    files = {'camera_info.yaml': ci.camera_info_yaml(result, args.camera_name)}
    if result.model == 'plumb_bob':
        files['camera_overlay.yaml'] = ci.overlay_yaml(result)
    prepare_out_dir(PROG, str(out))
    _write_all(out, files)
    print(f'board: {board.describe()}')
    print(result.report())
    for name in files:
        print(f'wrote {out / name}')
    if 'camera_overlay.yaml' in files:
        print(f"use it: vslam_run --config config/camera.yaml --overlay {out / 'camera_overlay.yaml'} "
              '(a node: a second --params-file)')
    else:
        print('note: the camera_node section of a scenario holds plumb_bob distortion only; camera_overlay.yaml '
              'not written (camera_info.yaml holds the rational_polynomial calibration)')
    return 0


def _write_all(out: Path, files: dict[str, str]) -> None:
    """Every file through a temporary beside it, renamed only once all are written: no partial output."""
    tmps = {name: out / f'.{name}.{os.getpid()}.tmp' for name in files}
    try:
        for name, text in files.items():
            tmps[name].write_text(text)
        for name in files:
            tmps[name].replace(out / name)
    except OSError as exc:
        raise ConfigError('--out', f'cannot write {exc.filename or out}: {exc.strerror or exc}') from None
    finally:
        for tmp in tmps.values():
            tmp.unlink(missing_ok=True)


if __name__ == '__main__':
    sys.exit(main())
