"""The calibration rehearsed in simulation, end to end (issue 27), measured.

1. Intrinsics: bench/calibration_intrinsics.py's views of the board at 1280x960 through the package's renderer and
   MuJoCo's; the errors of fx, fy, cx, cy against the simulated camera.
2. The calibration motion (config/calibration.yaml: the simulated world's mount 5 mm and 1° off what the nodes are
   told, anchor 101 10 mm off, the camera's clock 40 ms ahead) recorded by ``vslam_run`` (lockstep, composed), then
   ``vslam_calibrate mount BAG --anchors --time-offset``; the estimates against the simulated truth.
3. The paper's square through the camera (config/camera.yaml with the same truth errors), offline (what lockstep
   reproduces): with the told (wrong) values, with the calibration's overlay, and with the truth told.

Prints every number; the last line is one JSON object with fx_err_px, cx_err_px, mount_err_mm, mount_err_deg,
anchor_err_mm, time_offset_err_ms, rms_wrong_mm, rms_calibrated_mm, rms_truth_mm (and the rest). ``--quick``: 10
views, a calibration motion of 6 poses.

    python bench/calibration.py [--quick] [--json bench/calibration.json]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import yaml

from vslam_control.method.lie import rpy_matrix
from vslam_control.recording.metrics import compute_metrics
from vslam_control.scenario.components import true_mount, world_anchors
from vslam_control.scenario.schema import SHARED, load_scenario
from vslam_control.world.offline_loop import run_closed_loop

ROOT = Path(__file__).resolve().parent.parent
CALIBRATION = ROOT / 'config' / 'calibration.yaml'
CAMERA = ROOT / 'config' / 'camera.yaml'
#: the simulated world's errors of the rehearsal, as config/calibration.yaml sets them (read from it)
TRUTH_KEYS = ('simulator_node.true_camera_xyz', 'simulator_node.true_camera_rpy',
              'landmark_node.true_anchor_positions', '/**.camera_clock_offset_s')


def truth_overrides(scn) -> list[str]:
    """config/calibration.yaml's world errors as --set overrides for another scenario."""
    out = []
    for key in TRUTH_KEYS:
        section, name = key.rsplit('.', 1)
        out.append(f'{key}={json.dumps(scn.sections[section][name])}')
    return out


def told_is_truth(scn) -> list[str]:
    """Overrides that tell the nodes the simulated world's true mount, anchors and clock offset."""
    xyz, rpy = true_mount(scn)
    anchors = np.asarray(world_anchors(scn), dtype=float).reshape(-1)
    return [f'/**.camera_xyz={json.dumps(list(map(float, xyz)))}',
            f'/**.camera_rpy={json.dumps(list(map(float, rpy)))}',
            f'/**.anchor_positions={json.dumps(list(map(float, anchors)))}',
            f"observer_node.camera_time_offset_s={scn.sections[SHARED]['camera_clock_offset_s']}"]


def record_motion(bag: Path, quick: bool) -> tuple[float, list[str]]:
    """vslam_run of the calibration motion; returns its wall time and the overrides it ran with."""
    overrides = []
    if quick:
        overrides = ['controller_node.calibration_poses=6', 'simulator_node.duration_s=22.0']
    cmd = [sys.executable, '-m', 'vslam_control.cli.run', '--config', str(CALIBRATION), '--composed', '--bag',
           str(bag), '--no-metrics', *[a for o in overrides for a in ('--set', o)]]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=3600)
    if proc.returncode != 0:
        raise SystemExit(f"vslam_run failed: {(proc.stderr.strip().splitlines() or ['?'])[-1]}")
    return time.perf_counter() - t0, overrides


def calibrate(bag: Path, out: Path) -> tuple[dict, float, str]:
    cmd = [sys.executable, '-m', 'vslam_control.cli.calibrate', 'mount', str(bag), '--anchors', '--time-offset',
           '--out', str(out)]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=3600)
    if proc.returncode != 0:
        raise SystemExit(f"vslam_calibrate mount failed: {(proc.stderr.strip().splitlines() or ['?'])[-1]}")
    return yaml.safe_load((out / 'calibration_overlay.yaml').read_text()), time.perf_counter() - t0, proc.stdout


def estimate_errors(overlay: dict, scn) -> dict:
    """The calibration's estimates against the simulated truth of ``scn``."""
    shared = overlay['/**']['ros__parameters']
    xyz, rpy = true_mount(scn)
    d_mm = 1e3 * float(np.linalg.norm(np.asarray(shared['camera_xyz']) - np.asarray(xyz)))
    dR = rpy_matrix(np.asarray(shared['camera_rpy'])).T @ rpy_matrix(np.asarray(rpy, dtype=float))
    d_deg = float(np.degrees(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1.0, 1.0))))
    est = np.asarray(shared.get('anchor_positions', scn.sections[SHARED]['anchor_positions'])).reshape(-1, 3)
    true = np.asarray(world_anchors(scn), dtype=float).reshape(-1, 3)
    told = np.asarray(scn.sections[SHARED]['anchor_positions']).reshape(-1, 3)
    offset = overlay.get('observer_node', {}).get('ros__parameters', {}).get('camera_time_offset_s', 0.0)
    return {'mount_err_mm': d_mm, 'mount_err_deg': d_deg,
            'anchor_err_mm': 1e3 * float(np.max(np.linalg.norm(est - true, axis=1))),
            'anchor_err_told_mm': 1e3 * float(np.max(np.linalg.norm(told - true, axis=1))),
            'time_offset_err_ms': 1e3 * abs(float(offset) - scn.sections[SHARED]['camera_clock_offset_s']),
            'time_offset_s': float(offset)}


def square_rms(overrides: list[str], overlays: list[Path]) -> dict:
    scn = load_scenario(str(CAMERA), overrides, overlays)
    t0 = time.perf_counter()
    result = run_closed_loop(scn)
    m = compute_metrics(result.log)
    return {'tracking_rms_mm': 1e3 * m['tracking']['rms_position_error_m'],
            'tracking_max_mm': 1e3 * m['tracking']['max_position_error_m'],
            'estimation_final_mm': 1e3 * m['estimation']['final_position_error_m'],
            'wall_s': time.perf_counter() - t0}


def measure(quick: bool) -> dict:
    sys.path.insert(0, str(ROOT / 'bench'))
    from calibration_intrinsics import measure_intrinsics

    t_start = time.perf_counter()
    res: dict = {'quick': quick, 'intrinsics': measure_intrinsics(quick)}
    for name in ('package', 'mujoco'):
        r = res['intrinsics'][name]
        if 'error' not in r:
            print(f"intrinsics ({name} renderer): fx {r['fx_err_px']:+.3f} fy {r['fy_err_px']:+.3f} "
                  f"cx {r['cx_err_px']:+.3f} cy {r['cy_err_px']:+.3f} px, RMS {r['rms_px']:.3f} px, views "
                  f"{r['views_used']}/{r['views']}")
        else:
            print(f"intrinsics ({name} renderer): {r['error']}")
    world = load_scenario(str(CALIBRATION))
    with tempfile.TemporaryDirectory() as tmp:
        bag, out = Path(tmp) / 'calibration_bag', Path(tmp) / 'calibration'
        res['record_s'], motion = record_motion(bag, quick)
        res['bag_mb'] = sum(f.stat().st_size for f in bag.rglob('*') if f.is_file()) / 1e6
        print(f"calibration motion recorded in {res['record_s']:.0f} s ({res['bag_mb']:.0f} MB)"
              + (f" with {' '.join(motion)}" if motion else ''))
        overlay, res['calibrate_s'], report = calibrate(bag, out)
        print(report.rstrip())
        res['overlay'] = overlay
        res['estimate'] = estimate_errors(overlay, world)
        e = res['estimate']
        print(f"against the simulated truth: mount {e['mount_err_mm']:.3f} mm, {e['mount_err_deg']:.4f} deg; anchors "
              f"{e['anchor_err_mm']:.3f} mm (told {e['anchor_err_told_mm']:.1f} mm); time offset "
              f"{e['time_offset_err_ms']:.3f} ms")
        wrong = truth_overrides(world)
        overlay_path = out / 'calibration_overlay.yaml'
        res['square'] = {'wrong': square_rms(wrong, []), 'calibrated': square_rms(wrong, [overlay_path]),
                         'truth': square_rms(wrong + told_is_truth(world), [])}
    for name, r in res['square'].items():
        print(f"square through the camera, told {name}: tracking RMS {r['tracking_rms_mm']:.3f} mm "
              f"(max {r['tracking_max_mm']:.3f}), estimate at the end {r['estimation_final_mm']:.3f} mm")
    pkg = res['intrinsics']['package']
    sq = res['square']
    res.update({'fx_err_px': pkg['fx_err_px'], 'cx_err_px': pkg['cx_err_px'],
                'fx_err_px_mujoco': res['intrinsics']['mujoco'].get('fx_err_px'),
                'cx_err_px_mujoco': res['intrinsics']['mujoco'].get('cx_err_px'),
                **{k: e[k] for k in ('mount_err_mm', 'mount_err_deg', 'anchor_err_mm', 'time_offset_err_ms')},
                'rms_wrong_mm': sq['wrong']['tracking_rms_mm'],
                'rms_calibrated_mm': sq['calibrated']['tracking_rms_mm'],
                'rms_truth_mm': sq['truth']['tracking_rms_mm'], 'total_s': time.perf_counter() - t_start})
    res['calibrated_within_10_percent_of_truth'] = bool(
        abs(res['rms_calibrated_mm'] - res['rms_truth_mm']) <= 0.1 * res['rms_truth_mm'])
    return res


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument('--quick', action='store_true', help='10 views, a 6-pose calibration motion')
    ap.add_argument('--json', default=None, help='write the numbers to this file')
    args = ap.parse_args(argv)
    np.seterr(all='ignore')
    res = measure(args.quick)
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=2) + '\n')
    print(json.dumps(res))
    return 0


if __name__ == '__main__':
    sys.exit(main())
