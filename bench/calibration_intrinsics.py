"""Intrinsics from simulated views of the board (issue 27, item 1): the errors of fx, fy, cx, cy recovered by
vslam_calibrate's calibration (calibration/intrinsics.py) from views rendered at 1280x960 by the package's renderer
and by MuJoCo's, with config/camera.yaml's lens (f 600 px, plumb_bob k1 -0.12, k2 0.03; the principal point moved
off the centre) and 2 grey levels of pixel noise.

The board: 6x8 apriltag_36h11 markers, 40 mm black squares, 10 mm gaps, ids 200-247; 20 views (``--quick``: 10)
from calibration/simulated.board_poses (tilted 30-45 deg, the board's centre over a 3x3 grid of the image).

Prints every number; its last line is one JSON object of them.

    python bench/calibration_intrinsics.py [--quick]
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from vslam_control.calibration.board import MarkerBoard
from vslam_control.calibration.intrinsics import calibrate_intrinsics
from vslam_control.calibration.simulated import board_poses, render_views
from vslam_control.perception.camera_model import CameraIntrinsics
from vslam_control.perception.render import MarkerRenderer

CAM = CameraIntrinsics(1280, 960, 600.0, 604.0, 646.3, 472.8, (-0.12, 0.03, 0.0, 0.0, 0.0))
BOARD = MarkerBoard(6, 8, 0.04, 0.01)
NOISE = 2.0


def one(renderer_name: str, n_views: int, seed: int = 1) -> dict:
    if renderer_name == 'mujoco':
        from vslam_control.world.mujoco_camera import MujocoMarkerRenderer
        renderer = MujocoMarkerRenderer(BOARD.layout(), CAM, pixel_noise_std=NOISE, seed=7)
    else:
        renderer = MarkerRenderer(BOARD.layout(), CAM, pixel_noise_std=NOISE, seed=7)
    t0 = time.perf_counter()
    images = render_views(renderer, board_poses(BOARD, CAM, n_views, seed=seed))
    render_s = time.perf_counter() - t0
    if hasattr(renderer, 'close'):
        renderer.close()
    t0 = time.perf_counter()
    res = calibrate_intrinsics([(f'view{k:02d}', im, '') for k, im in enumerate(images)], BOARD)
    K = res.K
    return {'fx_err_px': float(K[0, 0] - CAM.fx), 'fy_err_px': float(K[1, 1] - CAM.fy),
            'cx_err_px': float(K[0, 2] - CAM.cx), 'cy_err_px': float(K[1, 2] - CAM.cy),
            'k1_err': float(res.D[0] - CAM.D[0]), 'k2_err': float(res.D[1] - CAM.D[1]),
            'std_fx_px': float(res.std_K[0]), 'rms_px': res.rms_px, 'views': n_views, 'views_used': len(res.used),
            'coverage': res.coverage, 'render_s': render_s, 'calibrate_s': time.perf_counter() - t0}


def measure_intrinsics(quick: bool) -> dict:
    """Both renderers at 1280x960: {'package': {...}, 'mujoco': {...}} (MuJoCo's: its error line if it cannot
    start)."""
    n = 10 if quick else 20
    out = {'image': f'{CAM.width}x{CAM.height}', 'package': one('package', n)}
    try:
        out['mujoco'] = one('mujoco', n)
    except Exception as exc:                  # its GL context: the ConfigError of mujoco_camera, one line
        out['mujoco'] = {'error': str(exc).splitlines()[0]}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument('--quick', action='store_true', help='10 views instead of 20')
    args = ap.parse_args()
    result = measure_intrinsics(args.quick)
    for name in ('package', 'mujoco'):
        r = result[name]
        if 'error' in r:
            print(f'{name}: {r["error"]}')
            continue
        print(f'{name:8s} fx {r["fx_err_px"]:+.3f} fy {r["fy_err_px"]:+.3f} cx {r["cx_err_px"]:+.3f} '
              f'cy {r["cy_err_px"]:+.3f} px (std fx {r["std_fx_px"]:.3f}), k1 {r["k1_err"]:+.5f} '
              f'k2 {r["k2_err"]:+.5f}, RMS {r["rms_px"]:.3f} px, views {r["views_used"]}/{r["views"]}, '
              f'coverage {100 * r["coverage"]:.0f} %, render {r["render_s"]:.1f} s, calibrate '
              f'{r["calibrate_s"]:.1f} s')
    print(json.dumps(result, allow_nan=False))


if __name__ == '__main__':
    np.seterr(all='ignore')
    main()
