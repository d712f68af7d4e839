"""The cells of a study: its run records aggregated per estimator × controller × noise level (:func:`aggregate`),
or per family × estimator × controller × noise for the near-critical family (:func:`aggregate_critical`), with the
relative convergence criterion of the noisy cells (:func:`relative_criterion`; study.py describes both)."""

from __future__ import annotations

import math

import numpy as np

from vslam_control.studies.study import ORIENTATION_GRID_DEG, POSITION_GRID_M, StudySpec

# --------------------------------------------------------------------------- cells
#: runs with more observer jumps than this are listed per cell (a sign of chattering on anchor-set changes)
MANY_JUMPS = 3


def grid_index_at_or_below(grid, value: float) -> int | None:
    """Index of the largest grid threshold ≤ ``value`` (None when the value is below the whole grid)."""
    i = int(np.searchsorted(np.asarray(grid), value, side='right')) - 1
    return i if i >= 0 else None


def relative_criterion(rs: list[dict], factor: float, rms_keys=('steady_rms_position_m', 'steady_rms_orientation_deg'),
                       settle_keys=('settle_position_s', 'settle_orientation_s')) -> dict | None:
    """The relative criterion of a cell: the grid thresholds at or just below ``factor`` × the cell's median
    steady-state RMS (position, orientation), and each run's settle time under both (None: not within at the end).

    None when the records predate the threshold grids, or a threshold would fall below the grid, or above it (a
    steady error over 10 cm or 10° is no noise floor but a wrong equilibrium: the fixed criterion says so).
    """
    if not rs or any(k not in r for r in rs for k in (*rms_keys, *settle_keys)):
        return None
    limits = [factor * float(np.median([r[k] for r in rs])) for k in rms_keys]
    if limits[0] > POSITION_GRID_M[-1] or limits[1] > ORIENTATION_GRID_DEG[-1]:
        return None
    ip = grid_index_at_or_below(POSITION_GRID_M, limits[0])
    io = grid_index_at_or_below(ORIENTATION_GRID_DEG, limits[1])
    if ip is None or io is None:
        return None
    times = []
    for r in rs:
        tp, to = r[settle_keys[0]][ip], r[settle_keys[1]][io]
        times.append(None if tp is None or to is None else max(tp, to))
    return {'threshold_m': POSITION_GRID_M[ip], 'threshold_deg': ORIENTATION_GRID_DEG[io], 'times': times}


def _time_stats(times: list[float | None]) -> tuple[float, float | None, float | None]:
    """(converged fraction, median, 95th percentile) of the settle times of the runs that converged."""
    done = np.array([x for x in times if x is not None], dtype=float)
    return (len(done) / len(times) if times else 0.0, float(np.median(done)) if done.size else None,
            float(np.percentile(done, 95)) if done.size else None)


def aggregate(spec: StudySpec, results: list[dict]) -> list[dict]:
    """One entry per estimator × controller × noise level, in the order of :meth:`StudySpec.cells`.

    Noise-free cells: converged = within ``threshold_m`` and ``threshold_deg`` at the end. Other noise levels add
    the relative criterion (``relative_*``): within the grid thresholds at or just below ``relative_factor`` × the
    cell's median steady RMS, position and orientation.
    """
    results = [r for r in results if r.get('status') != 'failed']     # runs that raised: in no cell
    if spec.critical:
        return aggregate_critical(spec, results)
    cells = []
    for e, c, n in spec.cells():
        rs = [r for r in results if (r['estimator'], r['controller'], r['noise']) == (e, c, n)]
        if not rs:
            continue
        times = np.array([r['t_converge_s'] for r in rs if r['converged']], dtype=float)

        def med(key: str, rs: list[dict] = rs) -> float:
            return float(np.median([r[key] for r in rs]))
        cell = {
            'estimator': e, 'controller': c, 'noise': n, 'runs': len(rs),
            'converged_fraction': sum(r['converged'] for r in rs) / len(rs),
            'estimate_converged_fraction': sum(r['estimate_converged'] for r in rs) / len(rs),
            't_converge_median_s': float(np.median(times)) if times.size else None,
            't_converge_p95_s': float(np.percentile(times, 95)) if times.size else None,
            'steady_rms_position_m': med('steady_rms_position_m'),
            'steady_rms_estimation_m': med('steady_rms_estimation_m'),
            'final_position_error_median_m': med('final_position_error_m'),
            'jumps_mean': float(np.mean([r['observer_jumps'] + r['controller_jumps'] for r in rs])),
            'observer_jumps_mean': float(np.mean([r['observer_jumps'] for r in rs])),
            'controller_jumps_mean': float(np.mean([r['controller_jumps'] for r in rs])),
            'cost_us_per_update': med('cost_us_per_update'),
            'failed_runs': sorted(r['run'] for r in rs if not r['converged'])[:20],
            'observer_jumps_max': max(r['observer_jumps'] for r in rs),
            'many_jump_runs': sorted(r['run'] for r in rs if r['observer_jumps'] > MANY_JUMPS),
        }
        if 'steady_rms_orientation_deg' in rs[0]:
            cell['steady_rms_orientation_deg'] = med('steady_rms_orientation_deg')
        rel = relative_criterion(rs, spec.relative_factor) if n != 'none' else None
        if rel is not None:
            frac, t50, t95 = _time_stats(rel['times'])
            cell.update(relative_threshold_m=rel['threshold_m'], relative_threshold_deg=rel['threshold_deg'],
                        relative_converged_fraction=frac, relative_t_converge_median_s=t50,
                        relative_t_converge_p95_s=t95)
        cells.append(cell)
    return cells


# --------------------------------------------------------------------------- near-critical cells
def _fit_slope(eps: list[float], times: list[float]) -> float | None:
    """Least-squares slope of t against log10(1/ε) [s per decade] (None with fewer than two distinct ε)."""
    x = np.log10(1.0 / np.asarray(eps, dtype=float))
    if len(set(x.tolist())) < 2:
        return None
    return float(np.polyfit(x, np.asarray(times, dtype=float), 1)[0])


def critical_times(spec: StudySpec, results: list[dict]) -> tuple[dict, dict]:
    """Each near-critical run's time to converge under its cell's criterion, keyed by (family, estimator,
    controller, noise, run), and each cell's thresholds: noise-free the fixed ones, with noise the relative
    criterion of the cell (pooled over ε and critical points). None: not converged within the run (censored)."""
    times, thresholds = {}, {}
    for f, e, c, n in spec.cells():
        rs = [r for r in results if (r['family'], r['estimator'], r['controller'], r['noise']) == (f, e, c, n)]
        if not rs:
            continue
        if n == 'none':
            ts = [r['t_converge_s'] if r['converged'] else None for r in rs]
            thresholds[(f, e, c, n)] = (spec.threshold_m, spec.threshold_deg)
        else:
            rel = relative_criterion(rs, spec.relative_factor)
            ts = rel['times'] if rel else [None] * len(rs)
            thresholds[(f, e, c, n)] = (rel['threshold_m'], rel['threshold_deg']) if rel else (None, None)
        times.update({(f, e, c, n, r['run']): x for r, x in zip(rs, ts)})
    return times, thresholds


def aggregate_critical(spec: StudySpec, results: list[dict]) -> list[dict]:
    """One entry per family × estimator × controller × noise, with per-ε and per-(critical point, ε) statistics.

    The time to converge is the family's (estimate or tracking), by :func:`critical_times`. A run that did not
    converge within its duration is *censored*: it counts as ≥ duration (a median above the censoring level is
    reported as None).
    """
    all_times, thresholds = critical_times(spec, results)
    cells = []
    for f, e, c, n in spec.cells():
        rs = [dict(r, _t=all_times[(f, e, c, n, r['run'])]) for r in
              sorted((r for r in results if (r['family'], r['estimator'], r['controller'], r['noise'])
                      == (f, e, c, n)), key=lambda r: r['run'])]
        if not rs:
            continue
        thr = thresholds[(f, e, c, n)]
        duration = rs[0]['duration_s']

        def stats(sub: list[dict], f: str = f) -> dict:
            ts = np.array([math.inf if r['_t'] is None else r['_t'] for r in sub])
            med = float(np.median(ts))
            esc = np.array([math.inf if r['t_escape_s'] is None else r['t_escape_s'] for r in sub])
            return {'runs': len(sub), 'converged': int(np.isfinite(ts).sum()),
                    'censored': int((~np.isfinite(ts)).sum()),
                    't_median_s': med if math.isfinite(med) else None,
                    't_max_s': float(ts.max()) if np.isfinite(ts).all() else None,
                    't_min_s': float(ts.min()) if np.isfinite(ts.min()) else None,
                    't_escape_median_s': float(np.median(esc)) if math.isfinite(float(np.median(esc))) else None,
                    'observer_jumps_mean': float(np.mean([r['observer_jumps'] for r in sub])),
                    'observer_jumps_max': max(r['observer_jumps'] for r in sub),
                    'controller_jumps_mean': float(np.mean([r['controller_jumps'] for r in sub])),
                    'first_jump_at_start': sum(bool((r['observer_jump_times_s'] if f == 'observer' else
                                                     r['controller_jump_times_s'])[:1] == [0.0]) for r in sub),
                    'joint_limit_runs': sum(r['joint_limit_steps'] > 0 for r in sub),
                    'potential_rel_dev_max': max(abs(r['potential_0'] - r['potential_critical'])
                                                 / r['potential_critical'] for r in sub)}
        by_eps = [{'epsilon': eps, **stats([r for r in rs if r['epsilon'] == eps])} for eps in spec.epsilons
                  if any(r['epsilon'] == eps for r in rs)]
        by_axis = []
        for a in sorted({r['axis'] for r in rs}):
            ra = [r for r in rs if r['axis'] == a]
            nearest = min(ra, key=lambda r: r['epsilon'])
            by_axis.append({'axis': a, 'potential_critical': ra[0]['potential_critical'],
                            'eigenvalue': ra[0].get('eigenvalue'), 'start_angle_deg': nearest['start_angle_deg'],
                            'by_epsilon': [{'epsilon': eps, **stats([r for r in ra if r['epsilon'] == eps])}
                                           for eps in spec.epsilons if any(r['epsilon'] == eps for r in ra)]})
        done = [r for r in rs if r['_t'] is not None]
        cells.append({
            'family': f, 'estimator': e, 'controller': c, 'noise': n, 'law': e if f == 'observer' else c,
            'runs': len(rs), 'duration_s': duration, 'threshold_m': thr[0], 'threshold_deg': thr[1],
            **{k: v for k, v in stats(rs).items() if k != 'runs'},
            'slope_s_per_decade': _fit_slope([r['epsilon'] for r in done], [r['_t'] for r in done]),
            'steady_rms_position_m': float(np.median([r['steady_rms_position_m'] for r in rs])),
            'steady_rms_orientation_deg': float(np.median([r['steady_rms_orientation_deg'] for r in rs])),
            'many_jump_runs': [r['run'] for r in rs if r['observer_jumps'] > MANY_JUMPS],
            'by_epsilon': by_eps, 'by_axis': by_axis,
        })
    return cells
