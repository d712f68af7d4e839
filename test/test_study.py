"""vslam_study: the Monte-Carlo study tool (a small study, its numbers checked), draws, resume, bad input."""

import json
import math
import subprocess
import sys
from dataclasses import asdict
from pathlib import Path

import pytest

from vslam_control.study import StudySpec, aggregate, draw, run_one, settle_time

ROOT = Path(__file__).resolve().parents[1]
STUDY = [sys.executable, '-m', 'vslam_control.cli.study']
SMALL = ['--runs', '20', '--estimators', 'hybrid,paper,inekf', '--controllers', 'warped,paper', '--noise', 'none',
         '--duration', '7', '--square-start', '5', '--workers', '2']
REQUIRED = ('estimator', 'controller', 'noise', 'runs', 'converged_fraction', 't_converge_median_s', 't_converge_p95_s',
            'steady_rms_position_m', 'jumps_mean', 'cost_us_per_update')


@pytest.fixture(scope='module')
def small_study(tmp_path_factory):
    out = tmp_path_factory.mktemp('study') / 'small'
    proc = subprocess.run([*STUDY, *SMALL, '--out', str(out), '--page', str(out / 'results.md')], cwd=ROOT,
                          capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr
    study = json.loads((out / 'study.json').read_text())
    runs = [json.loads(x) for x in (out / 'runs.jsonl').read_text().splitlines()[1:]]
    return out, study, runs, proc


def _cell(study, e, c):
    return next(x for x in study['cells'] if x['estimator'] == e and x['controller'] == c)


def test_study_cells_have_the_required_keys_and_counts(small_study):
    _, study, runs, _ = small_study
    assert len(study['cells']) == 6 and len(runs) == 120
    for cell in study['cells']:
        assert all(k in cell for k in REQUIRED) and cell['runs'] == 20 and cell['noise'] == 'none'
        assert cell['cost_us_per_update'] > 0


def test_corrected_laws_converge_in_every_run_from_any_start(small_study):
    _, study, runs, _ = small_study
    hw = _cell(study, 'hybrid', 'warped')
    assert hw['converged_fraction'] == 1.0
    assert hw['t_converge_median_s'] <= hw['t_converge_p95_s'] < 7.0
    starts = [r['attitude_error_deg'] for r in runs if r['estimator'] == 'hybrid' and r['controller'] == 'warped']
    assert max(starts) > 175.0 and min(starts) < 90.0             # near-antipodal and ordinary starts


def test_the_printed_laws_fail_as_the_spec_predicts(small_study):
    _, study, runs, _ = small_study
    gauge = _cell(study, 'paper', 'warped')                       # landmark-only observer: the gauge is free
    assert gauge['converged_fraction'] == 0.0 and gauge['final_position_error_median_m'] > 0.1
    wrong = [r for r in runs if r['estimator'] == 'hybrid' and r['controller'] == 'paper'
             and r['final_orientation_error_deg'] > 1.0]         # a wrong equilibrium of the printed controller
    assert wrong and _cell(study, 'hybrid', 'paper')['converged_fraction'] < 1.0


def test_a_run_is_reproducible_from_its_seed(small_study):
    _, _, runs, _ = small_study
    spec = StudySpec(runs=20, estimators=('hybrid',), controllers=('warped',), noise=('none',), duration_s=7.0,
                     square_start_s=5.0)
    again = asdict(run_one(spec, 'hybrid', 'warped', 'none', 3))
    rec = next(r for r in runs if (r['estimator'], r['controller'], r['run']) == ('hybrid', 'warped', 3))
    for key in ('attitude_error_deg', 'final_position_error_m', 't_converge_s', 'observer_jumps'):
        assert again[key] == rec[key], key


def test_figures_and_page_name_the_command_and_the_numbers(small_study):
    out, study, _, _ = small_study
    for name in study['figures']:
        assert (out / name).read_bytes()[:8] == b'\x89PNG\r\n\x1a\n'
    page = (out / 'results.md').read_text()
    assert 'vslam_study --config paper.yaml --runs 20' in page and 'vslam_study --from' in page
    hw = _cell(study, 'hybrid', 'warped')
    assert f"{100 * hw['converged_fraction']:.1f} % of 20 runs converged" in page


def test_an_interrupted_study_resumes_and_other_settings_are_refused(small_study, tmp_path):
    out, _, runs, _ = small_study
    copy = tmp_path / 'resume'
    copy.mkdir()
    lines = (out / 'runs.jsonl').read_text().splitlines()
    (copy / 'runs.jsonl').write_text('\n'.join(lines[:-3]) + '\n' + lines[-3][: len(lines[-3]) // 2])  # torn line
    proc = subprocess.run([*STUDY, *SMALL, '--out', str(copy)], cwd=ROOT, capture_output=True, text=True,
                          timeout=900)
    assert proc.returncode == 0, proc.stderr
    assert '(117 done before)' in proc.stderr
    redone = [json.loads(x) for x in (copy / 'runs.jsonl').read_text().splitlines()[1:]]   # every line whole
    assert len(redone) == 120 and len({(r['estimator'], r['controller'], r['run']) for r in redone}) == 120
    other = subprocess.run([*STUDY, '--runs', '3', '--out', str(copy)], cwd=ROOT, capture_output=True, text=True,
                           timeout=120)
    assert other.returncode == 2 and len(other.stderr.strip().splitlines()) == 1 and 'other settings' in other.stderr


@pytest.mark.parametrize('args, param', [
    (['--estimators', 'hybrid,kalman'], '--estimators'),
    (['--runs', '0'], '--runs'),
    (['--duration', '1'], '--duration'),
    (['--set', 'observer_node.k_o=-1'], 'observer_node.k_o'),
])
def test_bad_study_arguments_are_one_line_errors(args, param, tmp_path):
    proc = subprocess.run([*STUDY, *args, '--out', str(tmp_path / 'x')], cwd=ROOT, capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 2 and len(proc.stderr.strip().splitlines()) == 1, proc.stderr
    assert param in proc.stderr and not (tmp_path / 'x').exists()


def test_draws_are_the_same_in_every_cell_and_cover_so3():
    spec = StudySpec(runs=40)
    a = [draw(spec, i)[1]['attitude_error_deg'] for i in range(40)]
    assert a == [draw(spec, i)[1]['attitude_error_deg'] for i in range(40)]
    assert all(a[i] >= 175.0 for i in range(0, 40, 10))            # every tenth within 5° of 180°
    assert min(a) < 60.0 and sum(x < 175.0 for x in a) >= 30        # the rest Haar-uniform: mostly large angles


def test_settle_time_and_aggregate_on_known_values():
    import numpy as np
    t = np.arange(10) * 0.5
    assert settle_time(t, np.array([0, 1, 0, 1, 1, 1, 1, 1, 1, 1], bool)) == 1.5
    assert settle_time(t, np.ones(10, bool)) == 0.0 and settle_time(t, np.r_[np.ones(9), 0].astype(bool)) is None
    spec = StudySpec(estimators=('hybrid',), controllers=('warped',), noise=('none',))
    base = dict(estimator='hybrid', controller='warped', noise='none', steady_rms_position_m=1e-5,
                steady_rms_estimation_m=1e-6, final_position_error_m=1e-5, observer_jumps=1, controller_jumps=0,
                cost_us_per_update=100.0, estimate_converged=True)
    runs = [dict(base, run=i, converged=i < 3, t_converge_s=float(i) if i < 3 else None) for i in range(4)]
    cell = aggregate(spec, runs)[0]
    assert cell['converged_fraction'] == 0.75 and cell['t_converge_median_s'] == 1.0
    assert math.isclose(cell['t_converge_p95_s'], 1.9) and cell['jumps_mean'] == 1.0 and cell['failed_runs'] == [3]
