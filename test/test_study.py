"""vslam_study: the Monte-Carlo study tool (a small study, its numbers checked), draws, resume, bad input, and the
relative convergence criterion of the noisy cells."""

import json
import math
import subprocess
import sys
from dataclasses import asdict
from pathlib import Path

import numpy as np
import pytest

from vslam_control.studies.cells import aggregate, relative_criterion
from vslam_control.studies.starts import draw
from vslam_control.studies.study import ORIENTATION_GRID_DEG, POSITION_GRID_M, StudySpec, spec_dict, spec_from_dict
from vslam_control.studies.task import run_one, settle_time, settle_times

ROOT = Path(__file__).resolve().parents[1]
STUDY = [sys.executable, '-m', 'vslam_control.cli.study']
# 10 noise-free runs per cell (run 0 is near-antipodal, the rest cover SO(3)) and 2 noisy ones: 48 runs, ~1.5 min.
SMALL = ['--runs', '10', '--noisy-runs', '2', '--estimators', 'hybrid,paper', '--controllers', 'warped,paper',
         '--noise', 'none,realistic', '--duration', '7', '--square-start', '5', '--workers', '2']
N_RUNS = 4 * 10 + 4 * 2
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


def _cell(study, e, c, n='none'):
    return next(x for x in study['cells'] if (x['estimator'], x['controller'], x['noise']) == (e, c, n))


def test_study_cells_have_the_required_keys_and_counts(small_study):
    _, study, runs, _ = small_study
    assert len(study['cells']) == 8 and len(runs) == N_RUNS
    for cell in study['cells']:
        assert all(k in cell for k in REQUIRED) and cell['runs'] == (10 if cell['noise'] == 'none' else 2)
        assert cell['cost_us_per_update'] > 0


def test_corrected_laws_converge_in_every_run_from_any_start(small_study):
    _, study, runs, _ = small_study
    hw = _cell(study, 'hybrid', 'warped')
    assert hw['converged_fraction'] == 1.0
    assert hw['t_converge_median_s'] <= hw['t_converge_p95_s'] < 7.0
    starts = [r['attitude_error_deg'] for r in runs if r['estimator'] == 'hybrid' and r['controller'] == 'warped'
              and r['noise'] == 'none']
    assert max(starts) > 175.0 and min(starts) < 90.0             # near-antipodal and ordinary starts


def test_the_printed_laws_fail_as_the_spec_predicts(small_study):
    _, study, runs, _ = small_study
    gauge = _cell(study, 'paper', 'warped')                       # landmark-only observer: the gauge is free
    assert gauge['converged_fraction'] == 0.0 and gauge['final_position_error_median_m'] > 0.1
    wrong = [r for r in runs if r['estimator'] == 'hybrid' and r['controller'] == 'paper' and r['noise'] == 'none'
             and r['final_orientation_error_deg'] > 1.0]         # a wrong equilibrium of the printed controller
    assert wrong and _cell(study, 'hybrid', 'paper')['converged_fraction'] < 1.0


def test_a_run_is_reproducible_from_its_seed(small_study):
    _, _, runs, _ = small_study
    spec = StudySpec(runs=10, estimators=('hybrid',), controllers=('warped',), noise=('none',), duration_s=7.0,
                     square_start_s=5.0)
    again = asdict(run_one(spec, 'hybrid', 'warped', 'none', 3))
    rec = next(r for r in runs if (r['estimator'], r['controller'], r['noise'], r['run'])
               == ('hybrid', 'warped', 'none', 3))
    for key in ('attitude_error_deg', 'final_position_error_m', 't_converge_s', 'observer_jumps', 'settle_position_s',
                'settle_orientation_s', 'steady_rms_orientation_deg'):
        assert again[key] == rec[key], key


def test_figures_and_page_name_the_command_and_the_numbers(small_study):
    out, study, _, _ = small_study
    for name in study['figures']:
        assert (out / name).read_bytes()[:8] == b'\x89PNG\r\n\x1a\n'
    page = (out / 'results.md').read_text()
    assert 'vslam_study --config paper.yaml --runs 10 --noisy-runs 2' in page and 'vslam_study --from' in page
    hw = _cell(study, 'hybrid', 'warped')
    assert f"{100 * hw['converged_fraction']:.1f} % of 10 runs converged" in page
    assert 'Near the undesired critical points' not in page       # no near-critical study beside this one


def test_an_interrupted_study_resumes_and_other_settings_are_refused(small_study, tmp_path):
    out, _, runs, _ = small_study
    copy = tmp_path / 'resume'
    copy.mkdir()
    lines = (out / 'runs.jsonl').read_text().splitlines()
    (copy / 'runs.jsonl').write_text('\n'.join(lines[:-3]) + '\n' + lines[-3][: len(lines[-3]) // 2])  # torn line
    proc = subprocess.run([*STUDY, *SMALL, '--out', str(copy)], cwd=ROOT, capture_output=True, text=True,
                          timeout=900)
    assert proc.returncode == 0, proc.stderr
    assert f'({N_RUNS - 3} done before)' in proc.stderr
    redone = [json.loads(x) for x in (copy / 'runs.jsonl').read_text().splitlines()[1:]]   # every line whole
    keys = {(r['estimator'], r['controller'], r['noise'], r['run']) for r in redone}
    assert len(redone) == N_RUNS and len(keys) == N_RUNS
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


# --------------------------------------------------------------------------- the relative criterion (noisy cells)
def test_the_threshold_grids_reproduce_the_fixed_criterion(small_study):
    """Every run records its settle times on the grids; at the grid points 1 mm and 0.05° their conjunction is the
    fixed criterion's time to converge, run by run (checked on the real records)."""
    _, _, runs, _ = small_study
    ip, io = POSITION_GRID_M.index(1e-3), ORIENTATION_GRID_DEG.index(0.05)
    assert len(POSITION_GRID_M) == 41 and len(ORIENTATION_GRID_DEG) == 41
    converged = 0
    for r in runs:
        assert len(r['settle_position_s']) == len(POSITION_GRID_M) and len(r['settle_orientation_s']) == 41
        tp, to = r['settle_position_s'][ip], r['settle_orientation_s'][io]
        if r['converged']:
            converged += 1
            assert math.isclose(max(tp, to), r['t_converge_s'], abs_tol=1e-6), r['run']
        else:
            assert tp is None or to is None
        done = [x for x in r['settle_position_s'] if x is not None]   # larger thresholds are met no later
        assert done == sorted(done, reverse=True)
    assert converged >= 10


def test_noisy_cells_are_judged_by_the_relative_criterion(small_study):
    out, study, runs, _ = small_study
    judged = 0
    for e, c in (('hybrid', 'warped'), ('hybrid', 'paper'), ('paper', 'warped')):
        cell = _cell(study, e, c, 'realistic')
        rs = [r for r in runs if (r['estimator'], r['controller'], r['noise']) == (e, c, 'realistic')]
        limits = [3.0 * float(np.median([r[k] for r in rs])) for k in ('steady_rms_position_m',
                                                                       'steady_rms_orientation_deg')]
        if limits[0] > POSITION_GRID_M[-1] or limits[1] > ORIENTATION_GRID_DEG[-1]:
            assert 'relative_threshold_m' not in cell            # a wrong equilibrium is no noise floor
            continue
        judged += 1
        for key, grid, limit in (('relative_threshold_m', POSITION_GRID_M, limits[0]),
                                 ('relative_threshold_deg', ORIENTATION_GRID_DEG, limits[1])):
            assert cell[key] in grid and limit / 1.3 < cell[key] <= limit      # the grid point at or just below
    assert 'relative_threshold_m' not in _cell(study, 'paper', 'warped', 'realistic')    # the gauge: metres off
    assert judged >= 1
    hw = _cell(study, 'hybrid', 'warped', 'realistic')
    assert 1e-3 < hw['relative_threshold_m'] < 1e-2                 # above the 1 mm floor, a few mm
    assert hw['relative_converged_fraction'] == 1.0 and hw['converged_fraction'] < 1.0
    assert 0.0 < hw['relative_t_converge_median_s'] < 7.0
    assert 'relative_converged_fraction' not in _cell(study, 'hybrid', 'warped')          # noise-free: unchanged
    page = (out / 'results.md').read_text()
    assert '## Convergence under noise: the relative criterion' in page
    assert f"| hybrid | warped | realistic | 2 | {100 * hw['relative_converged_fraction']:.1f} % ʳ |" in page
    worst = max(r['observer_jumps'] for r in runs)
    assert f'Whole-study maximum: {worst} observer jumps in one run' in page


def test_relative_criterion_and_aggregate_on_synthetic_records():
    grid_p, grid_o = np.array(POSITION_GRID_M), np.array(ORIENTATION_GRID_DEG)
    spec = StudySpec(estimators=('hybrid',), controllers=('warped',), noise=('realistic',))
    base = dict(estimator='hybrid', controller='warped', noise='realistic', steady_rms_estimation_m=1e-3,
                final_position_error_m=1e-3, observer_jumps=1, controller_jumps=0, cost_us_per_update=1.0,
                estimate_converged=False, converged=False, t_converge_s=None)
    # steady RMS 1 mm and 0.02° (median): thresholds at or just below 3 mm and 0.06°: 2.5 mm and 0.05°
    runs = []
    for i, (rms_p, rms_o) in enumerate(((0.9e-3, 0.03), (1e-3, 0.02), (5e-3, 0.01))):
        sp = [None if g < 2e-3 else 9.0 - g for g in grid_p]           # settles from 9 − threshold …
        so = [None if g < 0.04 else 3.0 * i + 8.0 for g in grid_o]    # … and orientation at 8, 11, 14 s
        runs.append(dict(base, run=i, steady_rms_position_m=rms_p, steady_rms_orientation_deg=rms_o,
                         settle_position_s=sp, settle_orientation_s=so))
    rel = relative_criterion(runs, 3.0)
    assert rel['threshold_m'] == 2.5e-3 and rel['threshold_deg'] == 0.05
    assert rel['times'] == [9.0 - 2.5e-3, 11.0, 14.0]                 # the later of the two settle times
    runs[2]['settle_orientation_s'] = [None if g < 0.1 else 1.0 for g in grid_o]     # not within 0.05° at the end
    cell = aggregate(spec, runs)[0]
    assert cell['relative_threshold_m'] == 2.5e-3 and cell['relative_threshold_deg'] == 0.05
    assert cell['relative_converged_fraction'] == 2 / 3 and cell['converged_fraction'] == 0.0
    assert cell['relative_t_converge_median_s'] == (9.0 - 2.5e-3 + 11.0) / 2
    assert cell['observer_jumps_max'] == 1 and cell['many_jump_runs'] == []
    assert relative_criterion([dict(r, steady_rms_position_m=1e-7) for r in runs], 3.0) is None   # below the grid
    legacy = [{k: v for k, v in r.items() if not k.startswith('settle_')} for r in runs]
    assert relative_criterion(legacy, 3.0) is None and 'relative_threshold_m' not in aggregate(spec, legacy)[0]


def test_settle_times_on_a_grid_match_settle_time():
    t = np.arange(200) * 0.01
    rng = np.random.default_rng(3)
    err = np.exp(-t) * (1.0 + 0.5 * rng.random(200))
    grid = [1e-3, 0.05, 0.2, 0.5, 3.0]
    assert settle_times(t, err, grid) == [None if settle_time(t, err < g) is None else
                                          round(settle_time(t, err < g), 6) for g in grid]
    assert settle_times(t, err, [3.0]) == [0.0] and settle_times(t, err, [1e-3]) == [None]


def test_a_random_study_keeps_its_old_spec_and_record_layout():
    """New fields of the near-critical family stay out of a random study's spec (an old study directory resumes and
    is read as before), and the record's old fields come first, unchanged in order."""
    head = json.loads((ROOT / 'docs' / 'study' / 'runs.jsonl').open().readline())['spec']
    assert spec_dict(spec_from_dict(head)) == head
    assert 'starts' not in spec_dict(StudySpec()) and spec_dict(StudySpec(starts='critical'))['starts'] == 'critical'
    old = json.loads((ROOT / 'docs' / 'study' / 'runs.jsonl').read_text().splitlines()[1])
    from vslam_control.studies.task import RunResult
    fields = list(RunResult.__dataclass_fields__)
    assert fields[:len(old)] == list(old)


@pytest.mark.parametrize('cell', [('continuous', 'smooth', 'none', 1), ('paper', 'warped', 'none', 2),
                                  ('hybrid', 'paper', 'none', 28), ('hybrid', 'warped', 'realistic', 3)])
def test_committed_study_records_reproduce(cell):
    """docs/study's records are what today's code computes: one record each of a cell kept from an earlier run of the
    study (the continuous and printed observers, unchanged since) and of the cells run again after issue 14 (hybrid:
    the jump fix, including run 28 that lost its estimate before; noisy: the threshold grids)."""
    lines = (ROOT / 'docs' / 'study' / 'runs.jsonl').read_text().splitlines()
    spec = spec_from_dict(json.loads(lines[0])['spec'])
    rec = next(r for r in map(json.loads, lines[1:]) if (r['estimator'], r['controller'], r['noise'], r['run']) == cell)
    again = asdict(run_one(spec, *cell))
    # The kept cells' records come from the study's first run (commit 1dc46846ad7b); the hot-path pass since then
    # reordered floating-point sums (closed-loop logs equal to 1e-10). The compiled kernels of issue 16 reorder them
    # again (poses and torques within 5e-14, the controller potential 4e-12; these records within rel 3.7e-11). So
    # every float agrees to rounding, not bit for bit; counts, flags and names agree exactly.
    for key in rec:
        if key in ('wall_s', 'cost_us_per_update'):
            continue
        if isinstance(rec[key], float):
            assert again[key] == pytest.approx(rec[key], rel=1e-9, abs=1e-12), key
        else:
            assert again[key] == rec[key], key
