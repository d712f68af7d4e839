"""The closed loop through images, measured: tracking, estimation, convergence and cost, camera vs ideal sensor.

Runs the paper's experiment seen through a camera (config/camera.yaml) offline at its resolution (1280x960) and at
640x480 with the same lens, measures the landmark measurement error the camera path actually makes (range and
bearing, against the true camera-frame points), and runs the ideal sensor with that same noise level for
comparison. Then the real-time factor of the camera loop offline, in lockstep composed and in lockstep with
separate processes (vslam_run, from the bag's receive times of /clock). Prints every number; ``--json`` and
``--doc`` write them out (docs/camera.md with a figure).

    python bench/camera_loop.py [--quick] [--json bench/camera_loop.json] [--doc docs/camera.md]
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

from vslam_control.recording.metrics import compute_metrics
from vslam_control.scenario.schema import load_scenario
from vslam_control.world.offline_loop import ClosedLoop

ROOT = Path(__file__).resolve().parents[1]
CAMERA = str(ROOT / 'config' / 'camera.yaml')
VGA = ['camera.image_width=640', 'camera.image_height=480', 'camera.fx=300', 'camera.fy=300', 'camera.cx=319.5',
       'camera.cy=239.5']
CONVERGED_M = 0.02          # the estimate has converged once its position error stays below this


class RecordingSensor:
    """Wraps a landmark sensor: keeps (true camera-frame point, measured point) pairs of every frame."""

    def __init__(self, sensor):
        self.sensor = sensor
        self.true: list[np.ndarray] = []
        self.measured: list[np.ndarray] = []
        self.counts: list[int] = []

    def __getattr__(self, name):
        return getattr(self.sensor, name)

    def measure(self, R, p, t):
        ids, pts = self.sensor.measure(R, p, t)
        index = {int(i): j for j, i in enumerate(self.sensor.ids)}
        truth = (self.sensor.positions[[index[int(i)] for i in ids]] - p) @ R if len(ids) else np.zeros((0, 3))
        self.true.append(truth)
        self.measured.append(np.asarray(pts))
        self.counts.append(len(ids))
        return ids, pts

    def error_model(self) -> dict:
        """Measured error as the ideal sensor's parameters: relative range noise and bearing noise (std)."""
        y = np.vstack(self.true)
        z = np.vstack(self.measured)
        r_true, r_meas = np.linalg.norm(y, axis=1), np.linalg.norm(z, axis=1)
        cos = np.clip(np.einsum('ij,ij->i', y, z) / (r_true * r_meas), -1.0, 1.0)
        rel = (r_meas - r_true) / r_true
        err = np.linalg.norm(z - y, axis=1)
        return {'points': int(len(y)), 'markers_per_frame': float(np.mean(self.counts)),
                'range_rel_bias': float(np.mean(rel)), 'range_rel_std': float(np.std(rel)),
                'bearing_rms_rad': float(np.sqrt(np.mean(np.arccos(cos) ** 2))),
                'point_error_median_m': float(np.median(err)), 'point_error_p95_m': float(np.percentile(err, 95))}


def run_offline(overrides: list[str], record: bool) -> tuple[dict, object, dict | None]:
    loop = ClosedLoop(load_scenario(CAMERA, overrides))
    rec = None
    if record:
        rec = RecordingSensor(loop.camera)
        loop.camera = rec
    t0 = time.perf_counter()
    result = loop.run()
    wall = time.perf_counter() - t0
    m = compute_metrics(result.log, result.wall_time_s)
    log = result.log
    err = np.linalg.norm(log.p_hat - log.p_true, axis=1)
    above = np.flatnonzero(err >= CONVERGED_M)
    converged = float(log.t[above[-1] + 1]) if len(above) and above[-1] + 1 < len(log.t) else \
        (0.0 if not len(above) else float('nan'))
    window = (log.t >= m['tracking']['window_s'][0]) & (log.t <= m['tracking']['window_s'][1])
    out = {'tracking_rms_mm': 1e3 * m['tracking']['rms_position_error_m'],
           'tracking_max_mm': 1e3 * m['tracking']['max_position_error_m'],
           'tracking_rms_deg': m['tracking']['rms_orientation_error_deg'],
           'estimation_rms_in_window_mm': 1e3 * float(np.sqrt(np.mean(err[window] ** 2))),
           'estimation_final_mm': 1e3 * m['estimation']['final_position_error_m'],
           'converged_s': converged, 'observer_jumps': m['jumps']['observer'],
           'hold_release_s': log.hold_release_time, 'wall_s': wall,
           'real_time_factor': float(log.t[-1] + log.t[1] - log.t[0]) / wall,
           'camera': result.extra.get('camera')}
    return out, log, rec.error_model() if rec is not None else None


def run_lockstep(duration: float, composed: bool) -> dict:
    """Real-time factor of a lockstep vslam_run: simulated span over the wall span of /clock in the bag."""
    from rosbags.highlevel import AnyReader

    with tempfile.TemporaryDirectory() as tmp:
        bag = Path(tmp) / 'bag'
        cmd = [sys.executable, '-m', 'vslam_control.cli.run', '--config', CAMERA, '--duration', str(duration),
               '--bag', str(bag), '--no-metrics'] + (['--composed'] if composed else [])
        proc = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=1800)
        if proc.returncode != 0:
            raise SystemExit(f'vslam_run failed: {proc.stderr.strip().splitlines()[-1]}')
        with AnyReader([bag]) as reader:
            conns = [c for c in reader.connections if c.topic == '/clock']
            times = [ts for _, ts, _ in reader.messages(connections=conns)]
        report = json.loads((bag / 'vslam_run_report.json').read_text())
        wall = (times[-1] - times[0]) * 1e-9
        sim = (len(times) - 1) * 1e-3
        return {'sim_s': sim, 'wall_s': wall, 'real_time_factor': sim / wall,
                'bag_mb': report['bag_bytes'] / 1e6, 'images': report['recorded'].get('/camera/image_raw', 0),
                'mb_per_image': report['bag_bytes'] / 1e6 / max(report['recorded'].get('/camera/image_raw', 1), 1)}


def figure(logs: dict, path: Path) -> None:
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    for name, log in logs.items():
        axes[0].plot(log.t, 1e3 * np.linalg.norm(log.p_true - log.p_des, axis=1), label=name, lw=0.8)
        axes[1].semilogy(log.t, 1e3 * np.linalg.norm(log.p_hat - log.p_true, axis=1), label=name, lw=0.8)
    axes[0].set_ylabel('tracking error |p - p_d| [mm]')
    axes[1].set_ylabel('estimation error |p̂ - p| [mm]')
    axes[1].set_xlabel('t [s]')
    for ax in axes:
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8)
    axes[0].set_ylim(0, 25)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def write_doc(res: dict, path: Path, fig_path: Path) -> None:
    rows = []
    for name, r in res['offline'].items():
        rows.append(f"| {name} | {r['tracking_rms_mm']:.2f} | {r['tracking_max_mm']:.2f} | "
                    f"{r['tracking_rms_deg']:.3f} | {r['estimation_rms_in_window_mm']:.2f} | "
                    f"{r['converged_s']:.2f} | {r['observer_jumps']} | {r['real_time_factor']:.2f} |")
    noise = []
    for name, e in res['measurement_error'].items():
        noise.append(f"| {name} | {e['markers_per_frame']:.1f} | {1e3 * e['point_error_median_m']:.1f} | "
                     f"{1e3 * e['point_error_p95_m']:.1f} | {100 * e['range_rel_bias']:+.3f} | "
                     f"{100 * e['range_rel_std']:.3f} | {1e3 * e['bearing_rms_rad']:.3f} |")
    lock = [f"| {name} | {r['real_time_factor']:.2f} | {r['sim_s']:.1f} | {r['bag_mb']:.1f} | "
            f"{r['mb_per_image']:.3f} |" for name, r in res['lockstep'].items()]
    target = res['offline']['camera 1280x960']['tracking_rms_mm']
    text = f"""# The closed loop through images

Generated by `python bench/camera_loop.py --doc docs/camera.md` ({res['date']}, {res['duration_s']:g} s runs of
`config/camera.yaml`: the paper's experiment, the observer started 120 deg and 2.7 m off). Detection accuracy of
single markers against distance and viewing angle is on [perception_accuracy.md](perception_accuracy.md).

## Tracking and estimation

Tracking is the true camera position against the desired one over the square (window of the metrics table);
estimation error RMS over the same window; convergence is the time after which the position estimate stays within
{100 * CONVERGED_M:g} cm. "ideal, measured noise" is the ideal landmark sensor (no image) given the range and
bearing noise the 1280x960 camera path measured below.

| run | tracking RMS [mm] | tracking max [mm] | orientation RMS [deg] | estimation RMS [mm] | converged [s] |\
 observer jumps | offline real-time factor |
|---|---|---|---|---|---|---|---|
{chr(10).join(rows)}

Target: tracking RMS <= 5 mm through the camera: **{'met' if target <= 5.0 else 'not met'}** at 1280x960
({target:.2f} mm).

![tracking and estimation error](camera/camera_loop.png)

## What the camera path measures

Error of every landmark point the detector published, against the true camera-frame point, over the whole run:

| camera | markers per frame | point error median [mm] | p95 [mm] | range bias [%] | range std [%] |\
 bearing RMS [mrad] |
|---|---|---|---|---|---|---|
{chr(10).join(noise)}

## Lockstep through ROS 2

Real-time factor of `vslam_run --config config/camera.yaml` (simulated time over the wall time between the first
and last /clock message in the bag), and the bag size (images in zstd-compressed MCAP chunks):

| layout | real-time factor | simulated [s] | bag [MB] | MB per image |
|---|---|---|---|---|
{chr(10).join(lock)}
"""
    path.write_text(text)
    print(f'wrote {path} and {fig_path}')


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument('--quick', action='store_true', help='8 s runs and a 2 s lockstep (same keys)')
    ap.add_argument('--json', default=str(ROOT / 'bench' / 'camera_loop.json'))
    ap.add_argument('--doc', default=None, help='write the markdown page here (and its figure beside it)')
    args = ap.parse_args(argv)
    duration = 8.0 if args.quick else 20.0
    d = [f'simulator.duration_s={duration}']
    if args.quick:
        d.append('controller.square_start_s=4.0')
    res: dict = {'date': time.strftime('%Y-%m-%d'), 'duration_s': duration, 'offline': {},
                 'measurement_error': {}, 'lockstep': {}}
    logs = {}
    for name, extra in (('camera 1280x960', []), ('camera 640x480', VGA)):
        out, log, err = run_offline(d + extra, record=True)
        res['offline'][name], res['measurement_error'][name] = out, err
        logs[name] = log
        print(f"{name}: tracking RMS {out['tracking_rms_mm']:.2f} mm (max {out['tracking_max_mm']:.2f}), "
              f"estimation RMS {out['estimation_rms_in_window_mm']:.2f} mm, converged at {out['converged_s']:.2f} s, "
              f"offline x{out['real_time_factor']:.2f} real time; measured points: median error "
              f"{1e3 * err['point_error_median_m']:.1f} mm, range std {100 * err['range_rel_std']:.3f} %, "
              f"bearing {1e3 * err['bearing_rms_rad']:.3f} mrad", flush=True)
    e = res['measurement_error']['camera 1280x960']
    ideal = d + ['/**.sensor=ideal', f"landmarks.range_noise_rel={e['range_rel_std']}",
                 f"landmarks.bearing_noise_rad={e['bearing_rms_rad']}"]
    out, log, _ = run_offline(ideal, record=False)
    res['offline']['ideal, measured noise'] = out
    logs['ideal, measured noise'] = log
    print(f"ideal sensor with the measured noise: tracking RMS {out['tracking_rms_mm']:.2f} mm, estimation RMS "
          f"{out['estimation_rms_in_window_mm']:.2f} mm, converged at {out['converged_s']:.2f} s", flush=True)
    lock_s = 2.0 if args.quick else 6.0
    for name, composed in (('composed', True), ('separate processes', False)):
        r = run_lockstep(lock_s, composed)
        res['lockstep'][name] = r
        print(f"lockstep {name}: x{r['real_time_factor']:.2f} real time, bag {r['bag_mb']:.1f} MB for "
              f"{r['images']} images", flush=True)
    Path(args.json).write_text(json.dumps(res, indent=2, default=float) + '\n')
    print(f'wrote {args.json}')
    if args.doc:
        doc = Path(args.doc)
        fig_path = doc.parent / 'camera' / 'camera_loop.png'
        fig_path.parent.mkdir(parents=True, exist_ok=True)
        figure(logs, fig_path)
        write_doc(res, doc, fig_path)
    return 0


if __name__ == '__main__':
    sys.exit(main())
