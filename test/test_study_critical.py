"""vslam_study --starts critical: starts at the undesired critical points of the observer's anchor potential (spec §6)
and of the controller potential (spec §7.3 (ii)), perturbed by ε; the continuous laws stay there, the hybrid ones
jump away at t = 0. Plus the aggregation (censoring, slope) and the page on synthetic records."""

import math
import subprocess
import sys
from dataclasses import asdict
from pathlib import Path

import numpy as np
import pytest

from vslam_control.method.lie import rot
from vslam_control.recording.metrics import error_series
from vslam_control.scenario.components import law_config
from vslam_control.scenario.schema import load_scenario
from vslam_control.studies.cells import aggregate
from vslam_control.studies.report import critical_page
from vslam_control.studies.starts import critical_axis_draw, critical_index, critical_start, observer_critical_geometry
from vslam_control.studies.study import StudySpec, controller_critical_points, critical_axes, spec_dict
from vslam_control.studies.task import _initial_potential, run_critical
from vslam_control.world.offline_loop import ClosedLoop

ROOT = Path(__file__).resolve().parents[1]
EPS = 1e-4
# runs = 1 seed per (critical point, ε); the observer family's runs last 1.5 s, the controller family's 3 s
SPEC = StudySpec(starts='critical', runs=1, epsilons=(1e-2, EPS), observer_duration_s=1.5, duration_s=3.0,
                 noise=('none',))


def _scenario(overrides, *extra):
    return load_scenario(SPEC.config, [*overrides, *extra])


def test_the_observer_starts_at_the_saddle_where_continuous_stays_and_hybrid_jumps_at_once():
    k = 2                                                       # Rot(π, v₃): the saddle with the smallest U
    run = next(i for i in range(6) if critical_index(SPEC, 'observer', 'warped', 'none', i) == (k, EPS, 0))
    overrides, info = critical_start(SPEC, 'observer', 'warped', k, EPS, 0)
    scn = _scenario(overrides, 'observer_node.variant=continuous', 'simulator_node.duration_s=1.5',
                    'controller_node.square_start_s=2.5')
    loop = ClosedLoop(scn)
    # The TRUE error X̃ = X X̂⁻¹ (spec §3) is the perturbed critical point: a rotation about the anchor centroid c.
    anchors = np.asarray(scn.value('/**', 'anchor_positions')).reshape(-1, 3)
    k_a = scn.value('observer_node', 'k_anchor')
    c = anchors.mean(axis=0)                                    # all four anchors are in view at the start
    q = k_a * (anchors - c).T @ (anchors - c)                   # Q = A₁ − bbᵀ/d, computed here independently
    lam, vecs = np.linalg.eigh(q)
    r, p = loop.robot.camera_pose(loop.sim.q)
    rh, ph = loop.observer.pose
    r_err, p_err = r @ rh.T, p - r @ rh.T @ ph
    w = critical_axis_draw(SPEC, 'observer', k, 0)
    assert np.linalg.norm(r_err - rot(EPS, w) @ rot(math.pi, vecs[:, k])) < 1e-12  # (arccos: ~1e-8 only)
    assert np.allclose(p_err, (np.eye(3) - r_err) @ c, atol=1e-12)
    u_star = 2.0 * (np.trace(q) - lam[k])                       # spec §6
    assert info['potential_critical'] == pytest.approx(u_star, rel=1e-12) and info['anchors_seen'] == 4
    assert observer_critical_geometry(_scenario([]))['critical_values'][k] == pytest.approx(u_star, rel=1e-12)
    u0 = _initial_potential(loop, 'observer')                   # measured from the first frame
    assert abs(u0 - u_star) < 1e-6 * u_star                     # O(ε²) off the critical value
    assert 179.99 < info['start_angle_deg'] < 180.0

    log = loop.run().log                                        # continuous: stays at the critical value …
    u = np.asarray(log.observer_potential)
    t = np.asarray(log.t)
    seen = np.isfinite(u)
    early = seen & (t <= 0.1)
    assert early.sum() >= 10 and np.all(np.abs(u[early] - u_star) < 1e-2 * u_star)
    assert len(log.observer_jump_times) == 0 and u[seen][-1] < 1e-6   # … then leaves it slowly, without a jump

    cont = asdict(run_critical(SPEC, 'observer', 'continuous', 'warped', 'none', run))
    hyb = asdict(run_critical(SPEC, 'observer', 'hybrid', 'warped', 'none', run))
    assert cont['potential_0'] == pytest.approx(u0, rel=1e-12) == hyb['potential_0']
    assert cont['observer_jumps'] == 0 and cont['t_escape_s'] > 0.1
    assert hyb['observer_jump_times_s'] == [0.0] and hyb['t_escape_s'] == 0.0    # one jump, at t = 0
    assert hyb['converged'] and cont['converged'] and hyb['t_converge_s'] < cont['t_converge_s'] - 0.1
    assert hyb['final_position_error_m'] < 1e-6 and hyb['final_orientation_error_deg'] < 1e-4


def test_the_controller_starts_at_its_critical_point_where_smooth_stays_and_warped_jumps_at_once():
    assert critical_axes(SPEC, 'controller', 'smooth') == (2,) == critical_axes(SPEC, 'controller', 'warped')
    results = {}
    for law in ('smooth', 'warped'):
        cp = next(x for x in controller_critical_points(law_config(_scenario([], f'controller_node.variant={law}')))
                  if x['axis'] == 2)
        overrides, info = critical_start(SPEC, 'controller', law, 2, EPS, 0)
        duration = 1.5 if law == 'smooth' else 3.0
        scn = _scenario(overrides, f'controller_node.variant={law}', f'simulator_node.duration_s={duration}',
                        f'controller_node.square_start_s={duration + 1}')
        loop = ClosedLoop(scn)
        ref = loop.controller.trajectory.sample(0.0)
        r, p = loop.robot.camera_pose(loop.sim.q)
        w = critical_axis_draw(SPEC, 'controller', 2, 0)
        assert np.linalg.norm(ref.R.T @ r - cp['R'] @ rot(EPS, w)) < 1e-12          # X_e = X_d⁻¹X at the start
        assert np.allclose(ref.R.T @ (p - ref.p), cp['p'], atol=1e-12)
        assert np.all(loop.sim.q > loop.robot.q_lower) and np.all(loop.sim.q < loop.robot.q_upper)
        assert not loop.controller.holding or not scn.value('controller_node', 'startup_hold')
        u0 = _initial_potential(loop, 'controller')
        assert abs(u0 - cp['U']) < 1e-6 * cp['U'] and cp['U'] == pytest.approx(180.0)
        results[law] = (loop.run().log, info)
    log, info = results['smooth']
    err = error_series(log)
    assert len(log.controller_jump_times) == 0
    assert np.min(err['orientation_tracking_deg']) > 179.0                # still at the half turn after 1.5 s
    assert np.all(np.abs(np.asarray(log.controller_potential) - 180.0) < 0.5)
    log, info = results['warped']
    err = error_series(log)
    assert list(log.controller_jump_times) == [0.0]                        # one jump, at t = 0
    assert info['start_angle_deg'] == pytest.approx(152.0, abs=0.5)
    assert err['orientation_tracking_deg'][-1] < 0.05 and err['position_tracking_m'][-1] < 1e-3   # converged


def _record(family, e, c, run, eps, t, axis=0, noise='none', jumps=0):
    return dict(family=family, estimator=e, controller=c, noise=noise, run=run, axis=axis, epsilon=eps, seed=0,
                start_angle_deg=179.0, potential_critical=10.0, potential_0=10.0 + eps, eigenvalue=1.0,
                anchors_seen=4, duration_s=4.0, converged=t is not None, t_converge_s=t, t_escape_s=t,
                steady_rms_position_m=1e-9, steady_rms_orientation_deg=1e-9, settle_position_s=[], settle_orientation_s=[],
                tracking_converged=True, t_tracking_s=0.0, estimate_converged=t is not None, t_estimate_s=t,
                observer_jumps=jumps, controller_jumps=0, observer_jump_times_s=[0.0] * jumps,
                controller_jump_times_s=[], joint_limit_steps=0, velocity_clamp_steps=0, wall_s=1.0)


def test_aggregate_censors_runs_that_did_not_converge_and_fits_the_slope():
    spec = StudySpec(starts='critical', runs=3, epsilons=(1e-1, 1e-2, 1e-4), noise=('none',))
    runs = []
    for j, eps in enumerate(spec.epsilons):
        for s, extra in enumerate((0.0, 0.1, 0.2)):
            i = j * 3 + s
            runs.append(_record('observer', 'hybrid', 'warped', i, eps, 0.5, jumps=1 if s else 5))
            t = 1.0 + 0.5 * math.log10(1 / eps) + extra      # 0.5 s per decade
            runs.append(_record('observer', 'continuous', 'warped', i, eps, None if (eps == 1e-4 and s) else t))
    cells = aggregate(spec, runs)
    hyb = next(c for c in cells if c['law'] == 'hybrid')
    cont = next(c for c in cells if c['law'] == 'continuous')
    assert hyb['slope_s_per_decade'] == pytest.approx(0.0, abs=1e-12) and hyb['censored'] == 0
    assert hyb['many_jump_runs'] == [0, 3, 6] and hyb['observer_jumps_max'] == 5
    assert cont['slope_s_per_decade'] == pytest.approx(0.5, abs=0.05) and cont['censored'] == 2
    b = {x['epsilon']: x for x in cont['by_epsilon']}
    assert b[1e-1]['t_median_s'] == pytest.approx(1.6) and b[1e-1]['t_max_s'] == pytest.approx(1.7)
    assert b[1e-4]['censored'] == 2 and b[1e-4]['t_median_s'] is None and b[1e-4]['t_max_s'] is None
    assert b[1e-4]['t_min_s'] == pytest.approx(3.0) and b[1e-4]['converged'] == 1
    assert cont['by_axis'][0]['by_epsilon'][1]['t_median_s'] == pytest.approx(2.1)
    page = critical_page({'spec': spec_dict(spec), 'cells': cells, 'figures': ['critical_time_vs_epsilon.png']},
                         runs, ROOT / 'docs' / 'study_critical', ROOT / 'docs' / 'x.md')
    assert 'vslam_study --starts critical --config paper.yaml --runs 3' in page
    assert '| observer | continuous | 9 | 1.60 (1.50–1.70) | 2.10 (2.00–2.20) | ≥ 4 (2/3 censored) |' in page


def test_critical_starts_refuse_a_choice_of_cells():
    proc = subprocess.run([sys.executable, '-m', 'vslam_control.cli.study', '--starts', 'critical', '--estimators',
                           'hybrid', '--out', '/nonexistent/x'], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and len(proc.stderr.strip().splitlines()) == 1 and '--estimators' in proc.stderr


def test_the_committed_near_critical_records_render_their_section(tmp_path):
    """docs/study_critical: the page of the random study gets the section (the command, the starts, the numbers);
    `--from` the critical directory alone makes a page of its own and redraws the figure."""
    import json
    import shutil

    from vslam_control.studies.report import results_page

    crit = ROOT / 'docs' / 'study_critical'
    study = json.loads((crit / 'study.json').read_text())
    runs = [json.loads(x) for x in (crit / 'runs.jsonl').read_text().splitlines()[1:]]
    rand = ROOT / 'docs' / 'study'
    rstudy = json.loads((rand / 'study.json').read_text())
    page = results_page(rstudy, [], rand, ROOT / 'docs' / 'results.md', critical=(study, runs, crit))
    assert '## Near the undesired critical points' in page and 'vslam_study --starts critical' in page
    cont = next(c for c in study['cells'] if (c['family'], c['law'], c['noise']) == ('observer', 'continuous', 'none'))
    hyb = next(c for c in study['cells'] if (c['family'], c['law'], c['noise']) == ('observer', 'hybrid', 'none'))
    eps = min(study['spec']['epsilons'])
    t = {c['law']: next(b for b in c['by_epsilon'] if b['epsilon'] == eps)['t_median_s'] for c in (cont, hyb)}
    assert f"hybrid {t['hybrid']:.2f} s against continuous {t['continuous']:.2f} s" in page    # the claims row
    assert t['continuous'] > t['hybrid'] and cont['slope_s_per_decade'] > 5 * abs(hyb['slope_s_per_decade'])
    assert all(r['potential_0'] > 0 for r in runs) and len(runs) == sum(c['runs'] for c in study['cells'])
    shutil.copytree(crit, tmp_path / 'study_critical')
    (tmp_path / 'study_critical' / 'critical_time_vs_epsilon.png').unlink()
    proc = subprocess.run([sys.executable, '-m', 'vslam_control.cli.study', '--from', str(tmp_path / 'study_critical'),
                           '--page', str(tmp_path / 'page.md')], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    alone = (tmp_path / 'page.md').read_text()
    assert alone.startswith('# Near-critical starts, measured') and '### What differs' in alone
    assert (tmp_path / 'study_critical' / 'critical_time_vs_epsilon.png').read_bytes()[:4] == b'\x89PNG'   # redrawn
