"""The loop closed on MuJoCo, measured (issue 26): the load check, the paper's run on MuJoCo offline and in
lockstep, the real-time factor of both plants, the model-error table, and (``--camera``) MuJoCo's rendered camera.

- Model check: the largest relative difference of MuJoCo's M(q) and bias forces from Pinocchio's over 100 random
  states (world/mujoco_plant.check_against_pinocchio).
- config/paper_mujoco.yaml offline, and with vslam_run in lockstep (separate processes and composed): tracking RMS
  and max over the square, the estimate's final error and when it settled below 1 mm.
- Real-time factor offline of the MuJoCo plant next to the Pinocchio one (the whole loop, same scenario).
- Model error: the controller keeps its Pinocchio model; MuJoCo's plant gets a payload on the flange (+10, +25 % of
  the last link), dry friction (the URDF's friction as MuJoCo's frictionloss), joint armature (10 % of M_ii at
  q0), the integrator choice, and all of them together; then the payload is swept to find where the tracking RMS
  leaves the 1 mm goal.
- ``--camera``: bench/mujoco_camera.py (MuJoCo's rendered camera at 1280x960 against the package's renderer, about
  4 min), its last line folded in; without it, its last record (bench/mujoco_camera.json) if there is one, so named.

Prints every number; its last line is one JSON object of them. ``--json`` writes them, ``--doc`` rewrites the
section of docs/benchmarks.md and docs/mujoco.md's table.

    python bench/mujoco_plant.py [--quick] [--camera] [--json bench/mujoco_plant.json] [--doc]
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

from vslam_control.recording.bag_replay import read_run_log
from vslam_control.recording.metrics import compute_metrics
from vslam_control.scenario.schema import load_scenario
from vslam_control.studies.task import settle_time
from vslam_control.world.mujoco_plant import check_against_pinocchio, last_link_mass
from vslam_control.world.offline_loop import ClosedLoop

ROOT = Path(__file__).resolve().parents[1]
PAPER_MUJOCO = str(ROOT / 'config' / 'paper_mujoco.yaml')
GOAL_M = 1e-3                 # the tracking goal of the issue: RMS over the square at most 1 mm
ESTIMATE_SETTLED_M = 1e-3     # the estimate has converged once its position error stays below this
BEGIN, END = '<!-- mujoco_plant: begin -->', '<!-- mujoco_plant: end -->'
CAMERA_RECORD = ROOT / 'bench' / 'mujoco_camera.json'
PAYLOAD_SWEEP = (0.0, 0.01, 0.02, 0.03, 0.05, 0.1, 0.25)


def run_metrics(log, wall_s: float | None = None) -> dict:
    """The table's numbers of one run: tracking over the square, the estimate, when each settled."""
    m = compute_metrics(log, wall_s)
    err_track = np.linalg.norm(log.p_des - log.p_true, axis=1)
    err_est = np.linalg.norm(log.p_hat - log.p_true, axis=1)
    out = {'tracking_rms_mm': 1e3 * m['tracking']['rms_position_error_m'],
           'tracking_max_mm': 1e3 * m['tracking']['max_position_error_m'],
           'tracking_rms_deg': m['tracking']['rms_orientation_error_deg'],
           'estimation_final_mm': 1e3 * m['estimation']['final_position_error_m'],
           'estimate_settled_s': settle_time(log.t, err_est < ESTIMATE_SETTLED_M),
           'tracking_settled_s': settle_time(log.t, err_track < GOAL_M),
           'hold_release_s': m['startup_hold']['release_time_s'],
           'torque_saturated_fraction': m['torque']['saturated_fraction']}
    if wall_s is not None:
        out['real_time_factor'] = m['real_time_factor']
    return out


def offline(config: str, overrides: list[str]) -> dict:
    loop = ClosedLoop(load_scenario(config, overrides))
    t0 = time.perf_counter()
    result = loop.run()
    out = run_metrics(result.log, time.perf_counter() - t0)
    out['plant'] = loop.sim.description
    return out


def lockstep(overrides: list[str], composed: bool) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        bag = Path(tmp) / 'bag'
        cmd = [sys.executable, '-m', 'vslam_control.cli.run', '--config', PAPER_MUJOCO, '--bag', str(bag),
               '--no-metrics', *(['--composed'] if composed else []), *[a for o in overrides for a in ('--set', o)]]
        t0 = time.perf_counter()
        proc = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=3600)
        wall = time.perf_counter() - t0
        if proc.returncode != 0:
            raise SystemExit(f'vslam_run failed: {proc.stderr.strip().splitlines()[-1]}')
        log, _ = read_run_log(bag)
    out = run_metrics(log)
    out['wall_s'] = wall
    return out


def mismatch_cases(robot, q0: np.ndarray) -> dict[str, list[str]]:
    """The model-error cases (the controller keeps its model; MuJoCo's plant gets each)."""
    armature = 0.1 * np.diag(robot.mass_matrix(q0))
    arm = 'simulator_node.mujoco_armature=[' + ','.join(f'{a:.6g}' for a in armature) + ']'
    return {
        'Pinocchio plant (RK4, the controller\'s model)': ['simulator_node.plant=pinocchio'],
        'MuJoCo implicitfast, nominal': [],
        'MuJoCo RK4, nominal': ['simulator_node.mujoco_integrator=RK4'],
        'MuJoCo Euler, nominal': ['simulator_node.mujoco_integrator=Euler'],
        'payload +10 % of the last link': ['simulator_node.mujoco_payload_fraction=0.1'],
        'payload +25 % of the last link': ['simulator_node.mujoco_payload_fraction=0.25'],
        'dry friction (URDF friction as frictionloss)': ['simulator_node.mujoco_dry_friction=true'],
        'armature 10 % of M_ii(q0)': [arm],
        'all: payload +25 %, dry friction, armature': ['simulator_node.mujoco_payload_fraction=0.25',
                                                      'simulator_node.mujoco_dry_friction=true', arm],
    }


def payload_limit(sweep: dict[float, float]) -> float | None:
    """The payload fraction at which the tracking RMS reaches the goal (linear between the swept points)."""
    xs = sorted(sweep)
    for a, b in zip(xs, xs[1:]):
        ya, yb = sweep[a], sweep[b]
        if ya <= 1e3 * GOAL_M < yb:
            return a + (b - a) * (1e3 * GOAL_M - ya) / (yb - ya)
    return None


def measure(quick: bool, camera: bool) -> dict:
    duration = ['simulator_node.duration_s=10.0'] if quick else []
    scn = load_scenario(PAPER_MUJOCO, duration)
    loop = ClosedLoop(scn)
    robot = loop.robot
    t0 = time.perf_counter()
    check = check_against_pinocchio(robot, loop.sim.model, states=100)
    res: dict = {'quick': quick, 'duration_s': scn.value('simulator_node', 'duration_s'),
                 'model_check': {'states': check.states, 'mass_matrix_rel': check.mass_matrix,
                                 'bias_rel': check.bias, 'camera_m': check.camera_m,
                                 'seconds': time.perf_counter() - t0},
                 'last_link_mass_kg': last_link_mass(robot)}
    print(f"model check over {check.states} states: M {check.mass_matrix:.2e}, bias {check.bias:.2e} (relative), "
          f"camera {check.camera_m:.1e} m")
    # warm-up: the first run of a process loads the compiled kernels and fills the caches; timed runs come after
    for plant in ('mujoco', 'pinocchio'):
        offline(PAPER_MUJOCO, ['simulator_node.duration_s=1.0', f'simulator_node.plant={plant}'])
    res['offline_mujoco'] = offline(PAPER_MUJOCO, duration)
    res['offline_pinocchio'] = offline(PAPER_MUJOCO, duration + ['simulator_node.plant=pinocchio'])
    for key in ('offline_mujoco', 'offline_pinocchio'):
        r = res[key]
        print(f"{key}: tracking RMS {r['tracking_rms_mm']:.4f} mm (max {r['tracking_max_mm']:.4f}), estimate "
              f"{r['estimation_final_mm']:.2e} mm, real-time factor {r['real_time_factor']:.1f}")
    for name, composed in (('lockstep_separate', False), ('lockstep_composed', True)):
        r = res[name] = lockstep(duration, composed)
        print(f"{name}: tracking RMS {r['tracking_rms_mm']:.4f} mm (max {r['tracking_max_mm']:.4f}), estimate "
              f"{r['estimation_final_mm']:.2e} mm (settled below {1e3 * ESTIMATE_SETTLED_M:g} mm at "
              f"{r['estimate_settled_s']} s), {r['wall_s']:.0f} s wall")
    res['mismatch'] = {}
    for name, overrides in mismatch_cases(robot, loop.sim.q).items():
        r = res['mismatch'][name] = offline(PAPER_MUJOCO, duration + overrides)
        print(f"{name}: tracking RMS {r['tracking_rms_mm']:.3f} mm, max {r['tracking_max_mm']:.3f} mm, estimate "
              f"{r['estimation_final_mm']:.2e} mm, tracking settled {r['tracking_settled_s']} s")
    sweep = {f: offline(PAPER_MUJOCO, duration + [f'simulator_node.mujoco_payload_fraction={f}'])['tracking_rms_mm']
             for f in PAYLOAD_SWEEP}
    res['payload_sweep_rms_mm'] = {str(f): v for f, v in sweep.items()}
    res['payload_at_goal_fraction'] = payload_limit(sweep)
    print('payload sweep (fraction: RMS mm): ' + ', '.join(f'{f:g}: {v:.3f}' for f, v in sweep.items()))
    print(f"the tracking RMS reaches {1e3 * GOAL_M:g} mm at a payload of {res['payload_at_goal_fraction']} of the "
          f"last link ({res['payload_at_goal_fraction'] * res['last_link_mass_kg']:.3f} kg)"
          if res['payload_at_goal_fraction'] is not None else 'the goal holds over the whole sweep')
    if camera:
        cmd = [sys.executable, str(ROOT / 'bench' / 'mujoco_camera.py'), *(['--quick'] if quick else [])]
        proc = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=7200)
        if proc.returncode != 0:
            raise SystemExit(f"bench/mujoco_camera.py failed: {(proc.stderr.strip().splitlines() or ['?'])[-1]}")
        print(proc.stdout.rstrip())
        res['camera'] = json.loads(proc.stdout.strip().splitlines()[-1])
        res['camera_source'] = 'measured by this run (bench/mujoco_camera.py)'
    elif CAMERA_RECORD.is_file():
        res['camera'] = json.loads(CAMERA_RECORD.read_text())
        res['camera_source'] = f"{CAMERA_RECORD.relative_to(ROOT)} of {res['camera'].get('date', '?')}"
    return res


def _fmt_s(x) -> str:
    return '—' if x is None else f'{x:.2f}'


def mismatch_table(res: dict) -> str:
    rows = ['| plant (the controller keeps its Pinocchio model) | tracking RMS [mm] | max [mm] | '
            'estimate at the end [mm] | estimate below 1 mm from [s] | tracking below 1 mm from [s] |',
            '|---|---|---|---|---|---|']
    for name, r in res['mismatch'].items():
        rows.append(f"| {name} | {r['tracking_rms_mm']:.3f} | {r['tracking_max_mm']:.3f} | "
                    f"{r['estimation_final_mm']:.1e} | {_fmt_s(r['estimate_settled_s'])} | "
                    f"{_fmt_s(r['tracking_settled_s'])} |")
    return '\n'.join(rows)


def page_section(res: dict) -> str:
    mc, om, op = res['model_check'], res['offline_mujoco'], res['offline_pinocchio']
    ls, lc = res['lockstep_separate'], res['lockstep_composed']
    lines = [BEGIN, '## The loop on MuJoCo (issue 26)', '',
             f"`python bench/mujoco_plant.py{' --quick' if res['quick'] else ''}` on this machine "
             f"({res['duration_s']:g} s runs of config/paper_mujoco.yaml).", '',
             '| measured | value |', '|---|---|',
             f"| load check over {mc['states']} random states: largest relative difference of M | "
             f"{mc['mass_matrix_rel']:.1e} |",
             f"| ... of the bias forces C(q, q̇)q̇ + g(q) | {mc['bias_rel']:.1e} |",
             f"| offline on MuJoCo (implicitfast): tracking RMS / max | {om['tracking_rms_mm']:.4f} / "
             f"{om['tracking_max_mm']:.4f} mm |",
             f"| lockstep, separate processes: tracking RMS / max | {ls['tracking_rms_mm']:.4f} / "
             f"{ls['tracking_max_mm']:.4f} mm, estimate {ls['estimation_final_mm']:.1e} mm at the end |",
             f"| lockstep, composed: tracking RMS / max | {lc['tracking_rms_mm']:.4f} / "
             f"{lc['tracking_max_mm']:.4f} mm, estimate {lc['estimation_final_mm']:.1e} mm at the end |",
             f"| offline real-time factor, MuJoCo plant / Pinocchio plant | {om['real_time_factor']:.1f} / "
             f"{op['real_time_factor']:.1f} |"]
    cam = res.get('camera')
    if cam:
        for name, title in (('mujoco', "MuJoCo's rendered camera"), ('package', "the package's renderer")):
            r = cam['runs'][name]
            lines.append(f"| camera_mujoco.yaml ({cam['image']}, {cam['duration_s']:g} s) through {title}: tracking "
                         f"RMS / max, render and detection per frame | {r['tracking_rms_mm']:.2f} / "
                         f"{r['tracking_max_mm']:.2f} mm, {r['render_ms_per_frame']:.0f} ms, "
                         f"{r['detect_ms_per_frame']:.0f} ms ({res['camera_source']}) |")
    lines += ['', 'The model-error table is in [docs/mujoco.md](mujoco.md).', END]
    return '\n'.join(lines)


def mujoco_page_table(res: dict) -> str:
    at = res['payload_at_goal_fraction']
    sweep = ', '.join(f'{float(f) * 100:g} %: {v:.2f} mm' for f, v in res['payload_sweep_rms_mm'].items())
    text = [BEGIN, f"Measured by `python bench/mujoco_plant.py{' --quick' if res['quick'] else ''}` "
            f"({res['duration_s']:g} s runs of config/paper_mujoco.yaml; the square from 8 to 18 s).", '',
            mismatch_table(res), '',
            f'Payload sweep (fraction of the {res["last_link_mass_kg"]:g} kg the last joint carries: tracking RMS): '
            f'{sweep}.',
            (f"The tracking RMS reaches the 1 mm goal at a payload of {100 * at:.1f} % of the last link "
             f"({at * res['last_link_mass_kg']:.2f} kg)." if at is not None else
             'The 1 mm goal holds over the whole sweep.'), END]
    return '\n'.join(text)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument('--quick', action='store_true', help='10 s runs instead of the scenario\'s 20 s')
    ap.add_argument('--camera', action='store_true', help="also MuJoCo's rendered camera (bench/mujoco_camera.py)")
    ap.add_argument('--json', default=None, help='write the numbers to this file')
    ap.add_argument('--doc', action='store_true', help='rewrite the sections of docs/benchmarks.md and docs/mujoco.md')
    args = ap.parse_args(argv)
    res = measure(args.quick, args.camera)
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=2) + '\n')
    if args.doc:
        from study_scaling import write_doc

        write_doc(ROOT / 'docs' / 'benchmarks.md', page_section(res), BEGIN, END)
        write_doc(ROOT / 'docs' / 'mujoco.md', mujoco_page_table(res), BEGIN, END)
    print(json.dumps(res))
    return 0


if __name__ == '__main__':
    sys.exit(main())
