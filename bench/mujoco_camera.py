"""MuJoCo's camera, measured: the closed loop through images MuJoCo rendered against the package's renderer (issue 26).

Runs config/camera_mujoco.yaml (config/camera.yaml on the MuJoCo plant, implicitfast, 1280x960 at 50 Hz) offline,
the loop a lockstep run reproduces sample for sample, twice on the same plant: the images rendered by MuJoCo
(camera_node.renderer mujoco) and by the package (camera_node.renderer package). For each: tracking RMS and max
over the square, the estimate's final error and RMS over the square, the error of the points the detector measured
(against the true camera-frame points), and the wall time per frame of rendering and of detection. Needs
MUJOCO_GL=egl (the package's default on Linux) or osmesa. Prints every number; the last line is one JSON object.

    python bench/mujoco_camera.py [--quick] [--json bench/mujoco_camera.json]

--quick: 10 s runs with the square from 4 s (its first two and a half sides), same keys.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from vslam_control.recording.metrics import compute_metrics
from vslam_control.scenario.schema import load_scenario
from vslam_control.world.offline_loop import ClosedLoop

ROOT = Path(__file__).resolve().parents[1]
CONFIG = str(ROOT / 'config' / 'camera_mujoco.yaml')
TARGET_MM = 5.0


class Timed:
    """Wraps an object; the wall time of each call of ``method`` is added up."""

    def __init__(self, inner, method: str):
        self.inner, self.method = inner, method
        self.calls, self.seconds = 0, 0.0

    def __getattr__(self, name):
        attr = getattr(self.inner, name)
        if name != self.method:
            return attr

        def timed(*args, **kw):
            t0 = time.perf_counter()
            try:
                return attr(*args, **kw)
            finally:
                self.seconds += time.perf_counter() - t0
                self.calls += 1
        return timed

    def ms_per_call(self) -> float:
        return 1e3 * self.seconds / max(self.calls, 1)


def run(renderer: str, overrides: list[str]) -> dict:
    t_build = time.perf_counter()
    loop = ClosedLoop(load_scenario(CONFIG, overrides + [f'camera_node.renderer={renderer}']))
    build_s = time.perf_counter() - t_build
    sensor = loop.camera
    drawn_by = type(sensor.camera.renderer).__name__
    camera = sensor.camera = Timed(sensor.camera, 'image')
    detector = sensor.detector = Timed(sensor.detector, 'detect')
    true_pts, measured = [], []
    measure = sensor.measure

    def recording(R, p, t):
        ids, pts = measure(R, p, t)
        index = {int(i): j for j, i in enumerate(sensor.ids)}
        true_pts.append((sensor.positions[[index[int(i)] for i in ids]] - p) @ R if len(ids) else np.zeros((0, 3)))
        measured.append(np.asarray(pts, dtype=float).reshape(-1, 3))
        return ids, pts

    sensor.measure = recording
    result = loop.run()
    m = compute_metrics(result.log, result.wall_time_s)
    log = result.log
    err = np.linalg.norm(log.p_hat - log.p_true, axis=1)
    w0, w1 = m['tracking']['window_s']
    window = (log.t >= w0) & (log.t <= w1)
    point_err = np.linalg.norm(np.vstack(measured) - np.vstack(true_pts), axis=1)
    return {'renderer': renderer, 'drawn_by': drawn_by,
            'tracking_rms_mm': 1e3 * m['tracking']['rms_position_error_m'],
            'tracking_max_mm': 1e3 * m['tracking']['max_position_error_m'],
            'tracking_rms_deg': m['tracking']['rms_orientation_error_deg'],
            'estimation_final_mm': 1e3 * m['estimation']['final_position_error_m'],
            'estimation_rms_in_window_mm': 1e3 * float(np.sqrt(np.mean(err[window] ** 2))),
            'point_error_median_mm': 1e3 * float(np.median(point_err)),
            'point_error_p95_mm': 1e3 * float(np.percentile(point_err, 95)),
            'markers_per_frame': float(len(point_err) / max(len(measured), 1)),
            'frames': camera.calls, 'render_ms_per_frame': camera.ms_per_call(),
            'detect_ms_per_frame': detector.ms_per_call(), 'build_s': build_s, 'wall_s': result.wall_time_s,
            'detector_drops': result.extra['camera']['detector_drops'], 'observer_jumps': m['jumps']['observer']}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument('--quick', action='store_true', help='10 s runs, the square from 4 s (same keys)')
    ap.add_argument('--json', default=None, help='also write the result here')
    args = ap.parse_args(argv)
    overrides = ['simulator_node.duration_s=10.0', 'controller_node.square_start_s=4.0'] if args.quick else []
    scn = load_scenario(CONFIG, overrides)
    c = scn.sections['camera_node']
    res: dict = {'date': time.strftime('%Y-%m-%d'), 'config': 'config/camera_mujoco.yaml', 'quick': args.quick,
                 'duration_s': scn.value('simulator_node', 'duration_s'),
                 'image': f"{c['image_width']}x{c['image_height']}",
                 'camera_rate_hz': scn.value('/**', 'camera_rate_hz'),
                 'plant': scn.value('simulator_node', 'plant'), 'runs': {}}
    for renderer in ('mujoco', 'package'):
        r = run(renderer, overrides)
        res['runs'][renderer] = r
        print(f"{renderer} ({r['drawn_by']}): tracking RMS {r['tracking_rms_mm']:.2f} mm (max "
              f"{r['tracking_max_mm']:.2f}), estimation final {r['estimation_final_mm']:.2f} mm (RMS over the square "
              f"{r['estimation_rms_in_window_mm']:.2f}), measured points median {r['point_error_median_mm']:.1f} mm "
              f"(p95 {r['point_error_p95_mm']:.1f}), {r['markers_per_frame']:.1f} markers per frame; per frame: "
              f"render {r['render_ms_per_frame']:.1f} ms, detect {r['detect_ms_per_frame']:.1f} ms "
              f"({r['frames']} frames, loop {r['wall_s']:.0f} s)", flush=True)
    mj = res['runs']['mujoco']['tracking_rms_mm']
    res['target_tracking_rms_mm'] = TARGET_MM
    res['target_met'] = bool(mj <= TARGET_MM)
    print(f"through MuJoCo's images: tracking RMS {mj:.2f} mm, target <= {TARGET_MM:g} mm: "
          f"{'met' if res['target_met'] else 'not met'} (package's images: "
          f"{res['runs']['package']['tracking_rms_mm']:.2f} mm)")
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=2) + '\n')
    print(json.dumps(res))
    return 0


if __name__ == '__main__':
    sys.exit(main())
