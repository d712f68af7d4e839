"""Accuracy and cost of the camera path's front end: rendered AprilTag markers → measured landmark points.

    python bench/perception_accuracy.py [--quick] [--trials 20] [--json bench/perception_accuracy.json]
                                        [--doc docs/perception_accuracy.md]

1. Detection accuracy. One marker (``SIZE_M`` side, ``FAMILY``) is rendered by vslam_control.perception.render at
   distance d along the optical axis and viewing angle a (its normal turned by a about the vertical axis, away
   from the line of sight), and measured by vslam_control.perception.detector. Each cell repeats ``--trials``
   times with a random lateral offset (sub-pixel position), a random rotation of the marker about its own normal
   and a new noise seed. Truth is the marker's centre and corners in the camera frame, known exactly from the pose
   the image was rendered at. Reported per cell: median and 95th percentile of |measured − true| for the centre
   (``landmarks_per_marker = centre``) and the corners (``corners``), the mean error along the line of sight
   (depth bias), the detection rate.
2. Cost. Render and detect milliseconds per frame of config/camera.yaml's scene (every marker in view) at the
   robot's start pose, at 640x480 and at 1280x960 with the same field of view; the pose moves a little every
   frame.

A benchmark, not a test: it prints every number it reports and writes them to a JSON file (and, with --doc, the
markdown page with its two figures).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
SCENARIO = 'config/camera.yaml'

FAMILY = 'apriltag_36h11'
SIZE_M = 0.30
MARKER_ID = 7
DISTANCES_M = (0.5, 0.75, 1.0, 1.5, 2.0, 2.5, 3.0, 3.5, 4.0)
ANGLES_DEG = (0, 15, 30, 45, 60)
ANGLE_SWEEP_DISTANCE_M = 2.5
FIGURE_ANGLES_DEG = (0, 45)
# camera.yaml's landmarks lie 1.6-3.2 m from the camera: the headline cells, at a = 0, with more trials
HEADLINE_DISTANCES_M = (1.6, 2.5, 3.2)
LATERAL_FRACTION = 0.04          # lateral offset of the marker centre: uniform in ±this × d, in x and y
EDGE_MARGIN_PX = 4.0             # the printed marker (with its quiet zone) stays this far inside the image
NOISE_LEVELS = (0.0, 2.0)
RESOLUTIONS = ((640, 480, 300.0), (1280, 960, 600.0))       # same field of view
COST_TARGET_MS = 10.0            # detection per 640x480 frame with the scene's markers in view


def resolution_overrides(width: int, height: int, f: float) -> tuple[str, ...]:
    """Scenario overrides for a camera of this size and focal length, principal point at the centre."""
    return (f'camera_node.image_width={width}', f'camera_node.image_height={height}', f'camera_node.fx={f:g}',
            f'camera_node.fy={f:g}', f'camera_node.cx={(width - 1) / 2:g}', f'camera_node.cy={(height - 1) / 2:g}')


#: base ← camera of a camera at the origin looking along base +x (optical frame: x right, y down, z forward)
R_LOOK_X = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


# --------------------------------------------------------------------------- set-up
def scenario_camera() -> dict:
    """The camera the scenario file configures (for the record: the tables override its size)."""
    from vslam_control.scenario.schema import load_scenario

    c = load_scenario(str(ROOT / SCENARIO)).sections['camera_node']
    return {'width': c['image_width'], 'height': c['image_height'], 'fx': c['fx'], 'fy': c['fy'],
            'distortion': [float(v) for v in c['distortion']], 'pixel_noise_std': c['pixel_noise_std']}


def scenario_distortion() -> tuple[float, ...]:
    return tuple(scenario_camera()['distortion'])


def row_sets() -> list[dict]:
    """Camera configurations of the accuracy tables: each resolution × noise, undistorted, plus each resolution
    with the scenario's distortion and the higher pixel noise."""
    out = []
    for w, h, f in RESOLUTIONS:
        for noise in NOISE_LEVELS:
            out.append({'key': f'{w}x{h}_noise{noise:g}', 'label': f'{w}x{h} σ={noise:g}', 'width': w, 'height': h,
                        'f': f, 'noise': noise, 'distortion': (0.0,) * 5})
    noise = NOISE_LEVELS[-1]
    for w, h, f in RESOLUTIONS:
        out.append({'key': f'{w}x{h}_noise{noise:g}_distorted', 'label': f'{w}x{h} σ={noise:g} distorted',
                    'width': w, 'height': h, 'f': f, 'noise': noise, 'distortion': scenario_distortion()})
    return out


def intrinsics(rs: dict):
    from vslam_control.perception.camera_model import CameraIntrinsics

    w, h = rs['width'], rs['height']
    return CameraIntrinsics(w, h, rs['f'], rs['f'], (w - 1) / 2.0, (h - 1) / 2.0, tuple(rs['distortion']))


def _axis_angle(axis: np.ndarray, angle: float) -> np.ndarray:
    axis = axis / np.linalg.norm(axis)
    k = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    return np.eye(3) + math.sin(angle) * k + (1.0 - math.cos(angle)) * (k @ k)


def marker_in_camera(rng: np.random.Generator, d: float, a_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """(R_cm, c): camera ← marker rotation and the centre in the camera frame, for one trial.

    The centre is at depth d with a random lateral offset. The normal is the reversed line of sight turned by
    a about the "vertical" axis (the camera's up, -y, made perpendicular to the line of sight), so the viewing
    angle is exactly a; the marker is then turned by a random angle about its own normal (in-plane rotation)."""
    off = rng.uniform(-1.0, 1.0, 2) * LATERAL_FRACTION * d
    c = np.array([off[0], off[1], d])
    los = c / np.linalg.norm(c)
    up = np.array([0.0, -1.0, 0.0])
    v = up - (up @ los) * los
    v /= np.linalg.norm(v)
    n = _axis_angle(v, math.radians(a_deg)) @ (-los)
    x = np.cross(v, n)
    psi = rng.uniform(0.0, 2.0 * math.pi)
    in_plane = np.array([[math.cos(psi), -math.sin(psi), 0.0], [math.sin(psi), math.cos(psi), 0.0],
                         [0.0, 0.0, 1.0]])
    return np.column_stack((x, v, n)) @ in_plane, c


class Bench:
    """One marker fixed in the base frame (centre at the origin, facing -x), one renderer per camera
    configuration; each trial places the camera so that the marker has the trial's pose in the camera frame."""

    def __init__(self, rs: dict):
        from vslam_control.perception.detector import DetectorConfig, MarkerDetector
        from vslam_control.perception.markers import MarkerLayout, cells
        from vslam_control.perception.render import MarkerRenderer

        self.cam = intrinsics(rs)
        self.layout = MarkerLayout.facing(FAMILY, [MARKER_ID], [[0.0, 0.0, 0.0]], SIZE_M, normals=[[-1.0, 0.0, 0.0]])
        self.R_bm = self.layout.rotations[0]
        self.renderer = MarkerRenderer(self.layout, self.cam, pixel_noise_std=rs['noise'], seed=11)
        sizes = {MARKER_ID: SIZE_M}
        self.det_centre = MarkerDetector(DetectorConfig(family=FAMILY, marker_sizes=sizes,
                                                        landmarks_per_marker='centre'))
        self.det_corners = MarkerDetector(DetectorConfig(family=FAMILY, marker_sizes=sizes,
                                                         landmarks_per_marker='corners'))
        n = cells(FAMILY)
        from vslam_control.perception.markers import UNIT_CORNERS

        self.local_corners = UNIT_CORNERS * SIZE_M
        self.local_outer = UNIT_CORNERS * SIZE_M * (n + 2) / n          # black square + quiet zone

    def fits(self, R_cm: np.ndarray, c: np.ndarray) -> bool:
        """Whether the printed marker with its quiet zone lies inside the image (by EDGE_MARGIN_PX)."""
        px = self.cam.project(c + self.local_outer @ R_cm.T)
        w, h = self.cam.width, self.cam.height
        return bool(px[:, 0].min() >= EDGE_MARGIN_PX and px[:, 1].min() >= EDGE_MARGIN_PX
                    and px[:, 0].max() <= w - 1 - EDGE_MARGIN_PX and px[:, 1].max() <= h - 1 - EDGE_MARGIN_PX)

    def trial(self, R_cm: np.ndarray, c: np.ndarray, k: int) -> dict:
        R = self.R_bm @ R_cm.T                  # base ← camera
        p = -R @ c                              # the marker's centre is at the base origin
        img = self.renderer.render([(R, p)], k)
        fb0 = self.det_centre.edge_fallbacks
        dc = self.det_centre.detect(img, self.cam)
        dk = self.det_corners.detect(img, self.cam)
        out = {'drops': dict(dc.drops), 'fallback': self.det_centre.edge_fallbacks > fb0, 'centre': None,
               'corners': None}
        hit = np.flatnonzero(dc.ids == MARKER_ID)
        if len(hit):
            out['centre'] = dc.points[hit[0]] - c
        true_corners = c + self.local_corners @ R_cm.T
        sel = [np.flatnonzero(dk.ids == 4 * MARKER_ID + j) for j in range(4)]
        if all(len(s) for s in sel):
            measured = np.array([dk.points[s[0]] for s in sel])
            out['corners'] = measured - true_corners
            # Radial corner offsets in pixels (positive: outwards, the square seen too large, i.e. too near): of
            # cv2.aruco's corners (distorted pixels) and of the final pose's corners (ideal pixels).
            m = int(np.flatnonzero(dk.marker_ids == MARKER_ID)[0])
            out['aruco_radial_px'] = _radial(dk.corners_px[m], self.cam.project(true_corners))
            out['final_radial_px'] = _radial(_pinhole(self.cam, measured), _pinhole(self.cam, true_corners))
        return out


def _pinhole(cam, pts: np.ndarray) -> np.ndarray:
    return np.column_stack((cam.fx * pts[:, 0] / pts[:, 2] + cam.cx, cam.fy * pts[:, 1] / pts[:, 2] + cam.cy))


def _radial(px: np.ndarray, true_px: np.ndarray) -> float:
    """Mean outward offset of four corners from their true pixels, along the directions from the centre."""
    u = true_px - true_px.mean(axis=0)
    u /= np.linalg.norm(u, axis=1)[:, None]
    return float(np.mean(np.einsum('ij,ij->i', px - true_px, u)))


def run_cell(bench: Bench, d: float, a_deg: float, trials: int, seed_key: tuple) -> dict:
    """``trials`` trials of one (distance, angle) cell; the geometry and noise seed of trial t are the same for
    every camera configuration (paired comparisons)."""
    cen, cor, depth, rad_a, rad_f = [], [], [], [], []
    drops: dict[str, int] = {}
    fallbacks = resampled = 0
    for t in range(trials):
        rng = np.random.default_rng((*seed_key, t))
        for _ in range(100):
            R_cm, c = marker_in_camera(rng, d, a_deg)
            if bench.fits(R_cm, c):
                break
            resampled += 1
        else:
            raise RuntimeError(f'marker at {d} m, {a_deg} deg does not fit in the image')
        r = bench.trial(R_cm, c, k=int(np.random.default_rng((*seed_key, t, 1)).integers(1, 2**31)))
        for key, v in r['drops'].items():
            drops[key] = drops.get(key, 0) + v
        fallbacks += int(r['fallback'])
        if r['centre'] is not None:
            cen.append(float(np.linalg.norm(r['centre'])))
            depth.append(float(r['centre'] @ (c / np.linalg.norm(c))))
        if r['corners'] is not None:
            cor.extend(np.linalg.norm(r['corners'], axis=1).tolist())
            rad_a.append(r['aruco_radial_px'])
            rad_f.append(r['final_radial_px'])
    mm = 1e3

    def stat(v, q):
        return float(mm * np.percentile(v, q)) if v else None

    return {'distance_m': d, 'angle_deg': a_deg, 'trials': trials, 'detected': len(cen),
            'detection_rate': len(cen) / trials,
            'centre_median_mm': stat(cen, 50), 'centre_p95_mm': stat(cen, 95),
            'depth_bias_mm': float(mm * np.mean(depth)) if depth else None,
            'depth_std_mm': float(mm * np.std(depth)) if depth else None,
            'corner_median_mm': stat(cor, 50), 'corner_p95_mm': stat(cor, 95),
            'corners_detected': len(cor) // 4,
            'aruco_corner_radial_px': float(np.mean(rad_a)) if rad_a else None,
            'final_corner_radial_px': float(np.mean(rad_f)) if rad_f else None, 'drops': drops,
            'edge_fallbacks': fallbacks,
            'resampled_positions': resampled}


def accuracy(trials: int, headline_trials: int, log=print) -> dict:
    out = {}
    for rs in row_sets():
        bench = Bench(rs)
        t0 = time.perf_counter()
        cells_ = [run_cell(bench, d, a, trials, (i, j))
                  for i, d in enumerate(DISTANCES_M) for j, a in enumerate(ANGLES_DEG)]
        head = []
        if rs['noise'] == NOISE_LEVELS[-1]:
            head = [run_cell(bench, d, 0, headline_trials, (100 + i, 0)) for i, d in enumerate(HEADLINE_DISTANCES_M)]
        out[rs['key']] = {**{k: v for k, v in rs.items() if k != 'key'}, 'cells': cells_, 'headline': head,
                          'wall_s': time.perf_counter() - t0}
        log(f"  {rs['label']}: {len(cells_)} cells × {trials} trials in {out[rs['key']]['wall_s']:.1f} s")
    return out


# --------------------------------------------------------------------------- cost
def unoccluded(layout, cam, R: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Ids of the markers whose black square is in the image, in front of the camera and not overlapped by a
    nearer printed marker (black square + quiet zone): those a detector can find at all."""
    import cv2

    from vslam_control.perception.markers import cells

    n = cells(layout.family)
    corners = layout.corners()                                                     # (m,4,3) base frame
    outer = layout.centres[:, None, :] + (corners - layout.centres[:, None, :]) * (n + 2) / n
    cen_c = (layout.centres - p) @ R
    out = []
    order = np.argsort(np.linalg.norm(cen_c, axis=1))
    for rank, i in enumerate(order):
        sq = (corners[i] - p) @ R
        if np.any(sq[:, 2] <= 0.05):
            continue
        px = cam.project(sq)
        if px[:, 0].min() < 0 or px[:, 1].min() < 0 or px[:, 0].max() > cam.width - 1 \
                or px[:, 1].max() > cam.height - 1:
            continue
        mine = np.zeros((cam.height, cam.width), np.uint8)
        cv2.fillConvexPoly(mine, np.rint(px).astype(np.int32), 1)
        covered = False
        for j in order[:rank]:
            q = (outer[j] - p) @ R
            if np.any(q[:, 2] <= 0.05):
                continue
            other = np.zeros_like(mine)
            cv2.fillConvexPoly(other, np.rint(cam.project(q)).astype(np.int32), 1)
            if np.any(mine & other):
                covered = True
                break
        if not covered:
            out.append(int(layout.ids[i]))
    return np.array(sorted(out), dtype=np.int64)


def cost(frames: int, warmup: int, width: int, height: int, f: float, seed: int = 0) -> dict:
    """Render and detect time per frame of the scenario's scene at the start pose, at this resolution."""
    from vslam_control.method.lie import rot
    from vslam_control.scenario.components import build_camera_sensor, build_robot
    from vslam_control.scenario.schema import load_scenario

    scn = load_scenario(str(ROOT / SCENARIO), list(resolution_overrides(width, height, f)))
    R0, p0 = build_robot(scn).camera_pose(np.array(scn.value('simulator_node', 'q0')))
    sensor = build_camera_sensor(scn)
    cam = sensor.intrinsics
    layout = sensor.camera.renderer.layout
    centres = (layout.centres - p0) @ R0
    px = cam.project(centres)
    in_view = int(np.sum((centres[:, 2] > 0) & (px[:, 0] >= 0) & (px[:, 0] <= cam.width - 1)
                         & (px[:, 1] >= 0) & (px[:, 1] <= cam.height - 1)))
    visible = unoccluded(layout, cam, R0, p0)
    rng = np.random.default_rng(seed)
    render_s, detect_s, detect_cpu_s, detected, candidates = [], [], [], [], []
    seen: set[int] = set()
    drops: dict[str, int] = {}
    load_before = os.getloadavg()

    def frame_pose():
        axis = rng.normal(size=3)
        R = rot(float(rng.uniform(0.0, 0.003)), axis / np.linalg.norm(axis)) @ R0       # ≤ 0.17 deg
        return R, p0 + rng.uniform(-0.002, 0.002, 3)                                     # ≤ 2 mm per axis

    for i in range(warmup + frames):
        k = i + 1
        sensor.observe(k, *frame_pose())
        t0 = time.perf_counter()
        img = sensor.camera.image(k)
        t1 = time.perf_counter()
        c1 = time.process_time()
        det = sensor.detector.detect(img, sensor.intrinsics)
        t2 = time.perf_counter()
        c2 = time.process_time()
        if i < warmup:
            continue
        render_s.append(t1 - t0)
        detect_s.append(t2 - t1)
        detect_cpu_s.append(c2 - c1)
        detected.append(len(det.marker_ids))
        candidates.append(det.candidates)
        seen.update(int(m) for m in det.marker_ids)
        for key, v in det.drops.items():
            drops[key] = drops.get(key, 0) + v
    load_after = os.getloadavg()
    breakdown = detect_breakdown(sensor, frame_pose, warmup + frames + 1, max(frames // 2, 10))
    ms = 1e3
    return {'width': cam.width, 'height': cam.height, 'fx': cam.fx, 'distortion': list(cam.distortion),
            'pixel_noise_std': float(scn.value('camera_node', 'pixel_noise_std')),
            'markers_in_layout': len(layout), 'markers_in_view': in_view, 'markers_unoccluded': len(visible),
            'occluded_ids': sorted(set(layout.ids.tolist()) - set(visible.tolist())),
            'never_detected_ids': sorted(set(layout.ids.tolist()) - seen), 'frames': frames, 'warmup': warmup,
            'render_ms_median': ms * float(np.median(render_s)),
            'render_ms_p95': ms * float(np.percentile(render_s, 95)),
            'detect_ms_median': ms * float(np.median(detect_s)),
            'detect_ms_p95': ms * float(np.percentile(detect_s, 95)),
            'detect_cpu_ms_median': ms * float(np.median(detect_cpu_s)),
            'detected_median': float(np.median(detected)), 'detected_min': int(min(detected)),
            'detected_max': int(max(detected)), 'candidates_median': float(np.median(candidates)), 'drops': drops,
            'loadavg_1min_before': load_before[0], 'loadavg_1min_after': load_after[0],
            'detect_breakdown_ms_median': breakdown}


class _Timed:
    """Wraps a callable and adds its wall time to ``acc[key]``."""

    def __init__(self, fn, acc: dict, key: str):
        self.fn, self.acc, self.key = fn, acc, key

    def __call__(self, *args, **kwargs):
        t0 = time.perf_counter()
        try:
            return self.fn(*args, **kwargs)
        finally:
            self.acc[self.key] += time.perf_counter() - t0


class _TimedAruco:
    def __init__(self, aruco, acc: dict):
        self.detectMarkers = _Timed(aruco.detectMarkers, acc, 'aruco')


def detect_breakdown(sensor, frame_pose, k0: int, frames: int) -> dict:
    """Where detection time goes (separate frames, wrappers in place): cv2.aruco's detectMarkers, the edge fits
    (``refine_corners_batch``, or ``refine_corners`` per marker in older detectors), the poses
    (``MarkerDetector._pose``: IPPE + LM + checks), the rest (Python glue)."""
    from vslam_control.perception import detector as det_mod

    detector = sensor.detector
    refine = 'refine_corners_batch' if hasattr(det_mod, 'refine_corners_batch') else 'refine_corners'
    parts: dict[str, list[float]] = {'aruco': [], 'edge_fits': [], 'pose': [], 'other': [], 'total': []}
    acc = dict.fromkeys(('aruco', 'edge_fits', 'pose'), 0.0)
    saved = getattr(det_mod, refine), detector._aruco
    setattr(det_mod, refine, _Timed(saved[0], acc, 'edge_fits'))
    detector._aruco = _TimedAruco(saved[1], acc)
    detector._pose = _Timed(type(detector)._pose.__get__(detector), acc, 'pose')
    try:
        for i in range(frames):
            sensor.observe(k0 + i, *frame_pose())
            img = sensor.camera.image(k0 + i)
            for key in acc:
                acc[key] = 0.0
            t0 = time.perf_counter()
            detector.detect(img, sensor.intrinsics)
            total = time.perf_counter() - t0
            for key, v in acc.items():
                parts[key].append(v)
            parts['other'].append(total - sum(acc.values()))
            parts['total'].append(total)
    finally:
        setattr(det_mod, refine, saved[0])
        detector._aruco = saved[1]
        del detector._pose
    return {key: 1e3 * float(np.median(v)) for key, v in parts.items()}


# --------------------------------------------------------------------------- output
def _f(v, digits: int = 3) -> str:
    if v is None:
        return '–'
    if v == 0:
        return '0'
    mag = math.floor(math.log10(abs(v)))
    return f'{v:.{max(digits - 1 - mag, 0)}f}'


def _signed(v) -> str:
    return '–' if v is None else ('+' if v >= 0 else '−') + _f(abs(v))


def _cell(rows: dict, key: str, d: float, a: float) -> dict:
    return next(c for c in rows[key]['cells'] if c['distance_m'] == d and c['angle_deg'] == a)


def _err(c: dict, which: str = 'centre') -> str:
    s = f"{_f(c[f'{which}_median_mm'])} / {_f(c[f'{which}_p95_mm'])}"
    if c['detection_rate'] < 1.0:
        s += f" ({100 * c['detection_rate']:.0f} %)"
    return s


def print_tables(res: dict) -> None:
    acc = res['accuracy']
    for rs in acc.values():
        print(f"\n== {rs['label']}: {rs['width']}x{rs['height']}, f = {rs['f']:g} px, pixel noise {rs['noise']:g}, "
              f"distortion {list(rs['distortion'])}  ({rs['wall_s']:.1f} s)")
        print(f"{'d m':>5} {'a°':>3} {'rate':>5} {'centre med mm':>13} {'p95 mm':>8} {'bias mm':>8} {'std mm':>7} "
              f"{'corner med mm':>13} {'p95 mm':>8} {'aruco rad px':>12} {'final rad px':>12} {'fallbk':>6}  drops")
        for c in rs['cells'] + rs['headline']:
            tag = f"  (headline, {c['trials']} trials)" if c in rs['headline'] else ''
            print(f"{c['distance_m']:>5g} {c['angle_deg']:>3g} {c['detection_rate']:>5.2f} "
                  f"{_f(c['centre_median_mm']):>13} {_f(c['centre_p95_mm']):>8} {_signed(c['depth_bias_mm']):>8} "
                  f"{_f(c['depth_std_mm']):>7} {_f(c['corner_median_mm']):>13} {_f(c['corner_p95_mm']):>8} "
                  f"{_signed(c['aruco_corner_radial_px']):>12} {_signed(c['final_corner_radial_px']):>12} "
                  f"{c['edge_fallbacks']:>6}  {c['drops'] or ''}{tag}")
    print(f"\n== cost per frame ({res['config']['scenario']} scene at the start pose, {res['cost_frames']} frames "
          f"after {res['cost_warmup']} warm-up)")
    print(f"{'image':>9} {'in view':>7} {'unoccl.':>7} {'detected':>8} {'render ms med':>13} {'p95':>6} "
          f"{'detect ms med':>13} {'p95':>6}")
    for c in res['cost'].values():
        print(f"{c['width']:>4}x{c['height']:<4} {c['markers_in_view']:>7} {c['markers_unoccluded']:>7} "
              f"{c['detected_median']:>8g} {c['render_ms_median']:>13.2f} {c['render_ms_p95']:>6.2f} "
              f"{c['detect_ms_median']:>13.2f} {c['detect_ms_p95']:>6.2f}   occluded {c['occluded_ids']}, never "
              f"detected {c['never_detected_ids']}, drops {c['drops'] or '{}'}")
        b = c['detect_breakdown_ms_median']
        print(f"{'':>9} detect CPU ms median {c['detect_cpu_ms_median']:.2f}; breakdown (median ms): "
              + ', '.join(f'{k} {v:.2f}' for k, v in b.items())
              + f"; load average {c['loadavg_1min_before']:.2f} → {c['loadavg_1min_after']:.2f}")
    t = res['cost_target']
    print(f"target: detection ≤ {t['detect_ms_target']:g} ms per {t['image']} frame with {t['markers_in_view']} "
          f"markers in view: median {t['detect_ms_median']:.2f} ms (p95 {t['detect_ms_p95']:.2f}) → "
          f"{'met' if t['met'] else 'NOT met'}")


def figures(res: dict, out_dir: Path) -> list[Path]:
    import matplotlib

    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    acc = res['accuracy']
    styles = {}
    for key, rs in acc.items():
        color = 'tab:blue' if rs['width'] == RESOLUTIONS[0][0] else 'tab:orange'
        ls, marker = ('-' if rs['noise'] > 0 else ':'), 'o'
        if any(rs['distortion']):
            ls, marker = '--', 's'
        styles[key] = {'color': color, 'linestyle': ls, 'marker': marker, 'markersize': 3, 'capsize': 2}

    def plot(ax, xs, cells_, label, style, dx):
        x, med, up = [], [], []
        for xv, c in zip(xs, cells_):
            if c['centre_median_mm'] is not None:
                x.append(xv + dx)
                med.append(c['centre_median_mm'])
                up.append(c['centre_p95_mm'] - c['centre_median_mm'])
        ax.errorbar(x, med, yerr=[np.zeros(len(up)), up], label=label, **style)

    paths = []
    fig, axes = plt.subplots(1, len(FIGURE_ANGLES_DEG), figsize=(5.2 * len(FIGURE_ANGLES_DEG), 4.2), sharey=True)
    for ax, a in zip(np.atleast_1d(axes), FIGURE_ANGLES_DEG):
        for n, (key, rs) in enumerate(acc.items()):
            cells_ = [_cell(acc, key, d, a) for d in DISTANCES_M]
            plot(ax, DISTANCES_M, cells_, rs['label'], styles[key], 0.02 * (n - 2))
        ax.set_yscale('log')
        ax.set_xlabel('distance d [m]')
        ax.set_title(f'viewing angle {a:g}°')
        ax.grid(True, which='both', alpha=0.3)
    np.atleast_1d(axes)[0].set_ylabel('centre error [mm] (median, bar to p95)')
    np.atleast_1d(axes)[0].legend(fontsize=8)
    fig.tight_layout()
    paths.append(out_dir / 'centre_error_vs_distance.png')
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(5.6, 4.2))
    for n, (key, rs) in enumerate(acc.items()):
        cells_ = [_cell(acc, key, ANGLE_SWEEP_DISTANCE_M, a) for a in ANGLES_DEG]
        plot(ax, ANGLES_DEG, cells_, rs['label'], styles[key], 0.6 * (n - 2))
    ax.set_yscale('log')
    ax.set_xlabel('viewing angle a [deg]')
    ax.set_ylabel('centre error [mm] (median, bar to p95)')
    ax.set_title(f'd = {ANGLE_SWEEP_DISTANCE_M:g} m')
    ax.grid(True, which='both', alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    paths.append(out_dir / 'centre_error_vs_angle.png')
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)
    return paths


def page(res: dict, figs: list[Path], doc: Path) -> str:
    cfg, acc = res['config'], res['accuracy']
    keys = list(acc)
    labels = [acc[k]['label'] for k in keys]
    sep = '|---|' + '---|' * len(keys)
    rel = [os.path.relpath(p, doc.parent) for p in figs]
    sc = cfg['scenario_camera']
    L = ['# Perception accuracy and cost', '',
         '<!-- written by bench/perception_accuracy.py; do not edit by hand -->', '',
         f"Produced by `{res['command']}` ({res['wall_s']:.0f} s) on {res['machine']['cpus']} CPUs, Python "
         f"{res['machine']['python']}, OpenCV {res['machine']['opencv']} ({res['machine']['opencv_threads']} "
         f"threads), {res['machine']['platform']}. Every number below comes from that run "
         '(`bench/perception_accuracy.json` holds them all, per cell).', '',
         '## Set-up', '',
         f"One {cfg['family']} marker with a {1e3 * cfg['size_m']:.0f} mm black square is rendered by "
         '`vslam_control.perception.render.MarkerRenderer` (perspective warp of the printed pattern, quiet zone '
         'included, bilinear, distortion by remap, Gaussian pixel noise, mono8, grey background) and measured by '
         '`vslam_control.perception.detector.MarkerDetector` (cv2.aruco, edge-line corner refinement, IPPE-square '
         'pose + LM refinement), exactly as on the camera path. The marker centre is at depth d on the optical '
         f"axis plus a random lateral offset of up to ±{100 * cfg['lateral_fraction']:g} % of d in x and y (a random "
         'sub-pixel position); its normal is the reversed line of sight turned by the viewing angle a about the '
         'vertical axis; the marker is also turned by a random angle about its own normal, and every trial has its '
         'own noise seed. Positions that would put the printed marker (with its quiet zone) within '
         f"{cfg['edge_margin_px']:g} px of the image border are redrawn. Trials per cell: {cfg['trials']} "
         f"(headline cells: {cfg['headline_trials']}); trial t has the same geometry and seed in every camera "
         'configuration, so the columns are paired.', '',
         '**Truth** is the pose the image was rendered at: the marker centre and its four corners in the camera '
         'optical frame (x right, y down, z forward). *Centre error* is |measured − true| of the centre '
         '(`landmarks_per_marker: centre`, the pose translation); *corner error* the same for the four corner '
         'points (`landmarks_per_marker: corners`), pooled; *bias* is the mean error along the line of sight '
         '(positive: measured too far). Percentages in brackets are detection rates, shown when below 100 %; '
         'a cell without detections is "–". All errors in mm unless marked px.', '',
         'Camera configurations (principal point at the image centre, the same field of view): '
         + '; '.join(f"**{rs['label']}**: {rs['width']}x{rs['height']}, f = {rs['f']:g} px, pixel noise "
                     f"{rs['noise']:g} grey levels, distortion {list(rs['distortion'])}" for rs in acc.values())
         + f". {cfg['scenario']} currently configures {sc['width']}x{sc['height']}, f = {sc['fx']:g} px, "
           f"distortion {sc['distortion']}, pixel noise {sc['pixel_noise_std']:g}.", '']
    hk = [k for k in keys if acc[k]['headline']]
    L += ["## Headline: the scenario's landmark distances (a = 0)", '',
          '| configuration | d [m] | detection rate | centre median | centre p95 | bias | corner median | '
          'corner p95 |', '|---|---|---|---|---|---|---|---|']
    for k in hk:
        for c in acc[k]['headline']:
            L.append(f"| {acc[k]['label']} | {c['distance_m']:g} | {100 * c['detection_rate']:.0f} % | "
                     f"{_f(c['centre_median_mm'])} | {_f(c['centre_p95_mm'])} | {_signed(c['depth_bias_mm'])} | "
                     f"{_f(c['corner_median_mm'])} | {_f(c['corner_p95_mm'])} |")

    def table(title, first, rows, fmt):
        L.extend(['', title, '', f'| {first} | ' + ' | '.join(labels) + ' |', sep])
        for r in rows:
            L.append(f'| {r:g} | ' + ' | '.join(fmt(k, r) for k in keys) + ' |')

    table('## Centre error vs distance, a = 0 (median / p95)', 'd [m]', DISTANCES_M,
          lambda k, d: _err(_cell(acc, k, d, 0)))
    table('## Depth bias vs distance, a = 0 (mean error along the line of sight)', 'd [m]', DISTANCES_M,
          lambda k, d: _signed(_cell(acc, k, d, 0)['depth_bias_mm']))
    table('## Corner error vs distance, a = 0 (median / p95)', 'd [m]', DISTANCES_M,
          lambda k, d: _err(_cell(acc, k, d, 0), 'corner'))
    table(f'## Viewing angle at d = {ANGLE_SWEEP_DISTANCE_M:g} m: centre error (median / p95), bias', 'a [deg]',
          ANGLES_DEG, lambda k, a: f"{_err(_cell(acc, k, ANGLE_SWEEP_DISTANCE_M, a))}, "
                                   f"{_signed(_cell(acc, k, ANGLE_SWEEP_DISTANCE_M, a)['depth_bias_mm'])}")
    table('## Where the bias comes from: radial corner offset in px, a = 0 (cv2.aruco corners → final corners)',
          'd [m]', DISTANCES_M,
          lambda k, d: f"{_signed(_cell(acc, k, d, 0)['aruco_corner_radial_px'])} → "
                       f"{_signed(_cell(acc, k, d, 0)['final_corner_radial_px'])}")
    L += ['', 'Mean offset of the four corners from their true pixels along the direction away from the marker '
          "centre (negative: inwards, the square looks smaller, the marker too far). cv2.aruco's corners (distorted "
          "pixels) are what `refine_corners` starts from; the final ones are the measured pose's corners projected "
          'with the ideal pinhole. A radial offset δ scales the range by about −δ / (half-diagonal in px).']
    miss = [(acc[k]['label'], c) for k in keys for c in acc[k]['cells'] if c['detection_rate'] < 1.0]
    L += ['', '## Detection rate', '']
    if miss:
        L += ['Cells below 100 % (all others: every trial detected). *Not found*: cv2.aruco returned no candidate; '
              'the other reasons are the detector\'s drop counters.', '',
              '| configuration | d [m] | a [deg] | detection rate | not found | dropped |', '|---|---|---|---|---|---|']
        for lab, c in miss:
            lost = max(c['trials'] - c['detected'] - sum(c['drops'].values()), 0)
            L.append(f"| {lab} | {c['distance_m']:g} | {c['angle_deg']:g} | {100 * c['detection_rate']:.0f} % | "
                     f"{lost} | {', '.join(f'{k} {v}' for k, v in c['drops'].items()) or '–'} |")
    else:
        L.append('Every trial of every cell detected the marker.')
    n_det = sum(c['detected'] for k in keys for c in acc[k]['cells'])
    n_tri = sum(c['trials'] for k in keys for c in acc[k]['cells'])
    fb = sum(c['edge_fallbacks'] for k in keys for c in acc[k]['cells'])
    L += ['', f"{n_det} of {n_tri} markers detected over all cells of the grid; {fb} of them measured from "
          "cv2.aruco's own corners because the edge fit failed.", '']
    L += ['## Figures', '', f'![centre error vs distance]({rel[0]})', '',
          f'Centre error vs distance at a = {" and ".join(f"{a:g}°" for a in FIGURE_ANGLES_DEG)}: median, bar up '
          'to the 95th percentile (log scale; points offset slightly in d to keep the bars apart).', '',
          f'![centre error vs viewing angle]({rel[1]})', '',
          f'Centre error vs viewing angle at d = {ANGLE_SWEEP_DISTANCE_M:g} m.', '']
    t = res['cost_target']
    L += ['## Cost per frame', '',
          f"{res['cost_frames']} frames after {res['cost_warmup']} of warm-up, {cfg['scenario']}'s scene (its pixel "
          'noise and distortion; only the resolution and focal length overridden) at the robot\'s start pose '
          '`q0`, the pose moved by up to a few mm and a fraction of a degree every frame; *render* is '
          '`SimulatedCamera.image`, *detect* is `MarkerDetector.detect` (everything after the image: aruco, edge '
          'fits, poses, checks). *Unoccluded*: markers whose black square is inside the image and not overlapped '
          'by a nearer printed marker. *Detect CPU ms* is the CPU time of this process during `detect`, summed '
          f"over its threads (OpenCV runs {res['machine']['opencv_threads']}), so it can exceed the wall time.", '',
          '| image | f [px] | markers in view | unoccluded | detected (median, min–max) | render ms median / p95 | '
          'detect ms median / p95 | detect CPU ms median |', '|---|---|---|---|---|---|---|---|']
    for c in res['cost'].values():
        L.append(f"| {c['width']}x{c['height']} | {c['fx']:g} | {c['markers_in_view']} | {c['markers_unoccluded']} "
                 f"| {c['detected_median']:g} ({c['detected_min']}–{c['detected_max']}) | "
                 f"{c['render_ms_median']:.2f} / {c['render_ms_p95']:.2f} | "
                 f"{c['detect_ms_median']:.2f} / {c['detect_ms_p95']:.2f} | {c['detect_cpu_ms_median']:.2f} |")
    parts = list(next(iter(res['cost'].values()))['detect_breakdown_ms_median'])
    L += ['', 'Where detection time goes (median ms per frame, separate frames with timing wrappers in place): '
          '*aruco* is `cv2.aruco.ArucoDetector.detectMarkers`, *edge_fits* the edge-line corner refinement, *pose* '
          'IPPE + LM + the checks, *other* the rest of `detect` (Python glue).', '',
          '| image | ' + ' | '.join(parts) + ' |', '|---|' + '---|' * len(parts)]
    for c in res['cost'].values():
        b = c['detect_breakdown_ms_median']
        L.append(f"| {c['width']}x{c['height']} | " + ' | '.join(f'{b[k]:.2f}' for k in parts) + ' |')
    L += ['', 'One-minute load average before → after the timed frames: ' + '; '.join(
        f"{c['width']}x{c['height']} {c['loadavg_1min_before']:.2f} → {c['loadavg_1min_after']:.2f}"
        for c in res['cost'].values()) + f" on {res['machine']['cpus']} CPUs (this benchmark alone adds about 1; "
        'more means other processes shared the machine and inflated the wall times; the CPU time of this process '
        'is less affected).']
    for c in res['cost'].values():
        L.append('')
        L.append(f"{c['width']}x{c['height']}: overlapped by a nearer marker: ids {c['occluded_ids'] or 'none'}; "
                 f"never detected: ids {c['never_detected_ids'] or 'none'}; drops {c['drops'] or 'none'}.")
    L += ['', f"Target: detection ≤ {t['detect_ms_target']:g} ms per {t['image']} frame with "
          f"{t['markers_in_view']} markers in view: median {t['detect_ms_median']:.2f} ms, p95 "
          f"{t['detect_ms_p95']:.2f} ms: **{'met' if t['met'] else 'not met'}** (on the median).", '']
    return '\n'.join(L)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument('--quick', action='store_true', help='fewer trials and frames (same keys)')
    ap.add_argument('--trials', type=int, default=None, help='trials per cell (default 20, --quick 5)')
    ap.add_argument('--frames', type=int, default=None, help='timed frames per resolution (default 60, --quick 20)')
    ap.add_argument('--json', default=str(ROOT / 'bench' / 'perception_accuracy.json'))
    ap.add_argument('--doc', default=None, help='also write the markdown page here (docs/perception_accuracy.md); '
                                                 'its figures go to docs/perception/ next to it')
    args = ap.parse_args()
    import cv2

    trials = args.trials or (5 if args.quick else 20)
    headline_trials = max(trials, 10 if args.quick else 50)
    frames = args.frames or (20 if args.quick else 60)
    warmup = 5
    cmd = 'python bench/perception_accuracy.py' + ' '.join([''] + sys.argv[1:])
    t_start = time.monotonic()
    res: dict = {
        'command': cmd, 'quick': args.quick,
        'machine': {'python': platform.python_version(), 'platform': platform.platform(), 'cpus': os.cpu_count(),
                    'opencv': cv2.__version__, 'opencv_threads': cv2.getNumThreads()},
        'config': {'family': FAMILY, 'size_m': SIZE_M, 'marker_id': MARKER_ID, 'distances_m': DISTANCES_M,
                   'angles_deg': ANGLES_DEG, 'headline_distances_m': HEADLINE_DISTANCES_M, 'trials': trials,
                   'headline_trials': headline_trials, 'lateral_fraction': LATERAL_FRACTION,
                   'edge_margin_px': EDGE_MARGIN_PX, 'scenario': SCENARIO, 'scenario_camera': scenario_camera()}}
    print(f'accuracy: {len(DISTANCES_M)} distances × {len(ANGLES_DEG)} angles × {trials} trials per camera')
    res['accuracy'] = accuracy(trials, headline_trials)
    print(f'cost: {frames} frames after {warmup} warm-up per resolution')
    res['cost'] = {f'{w}x{h}': cost(frames, warmup, w, h, f) for w, h, f in RESOLUTIONS}
    res['cost_frames'], res['cost_warmup'] = frames, warmup
    w, h, _ = RESOLUTIONS[0]
    low = res['cost'][f'{w}x{h}']
    res['cost_target'] = {'image': f'{w}x{h}', 'markers_in_view': low['markers_in_view'],
                          'detect_ms_target': COST_TARGET_MS, 'detect_ms_median': low['detect_ms_median'],
                          'detect_ms_p95': low['detect_ms_p95'], 'met': low['detect_ms_median'] <= COST_TARGET_MS}
    res['wall_s'] = time.monotonic() - t_start
    print_tables(res)
    Path(args.json).write_text(json.dumps(res, indent=2) + '\n')
    print(f'\nwrote {args.json}')
    if args.doc:
        doc = Path(args.doc)
        figs = figures(res, doc.parent / 'perception')
        doc.write_text(page(res, figs, doc))
        print(f"wrote {doc} and {', '.join(str(p) for p in figs)}")
    print(f"wall {res['wall_s']:.0f} s")
    return 0


if __name__ == '__main__':
    sys.exit(main())
