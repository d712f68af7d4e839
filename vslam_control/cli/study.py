"""``vslam_study``: Monte-Carlo study of global convergence (vslam_control.studies.study), in parallel worker processes.

    vslam_study --config paper.yaml --runs 200 --workers 2 --out out/study
    vslam_study --starts critical --runs 3 --noisy-runs 2 --workers 2 --out out/study_critical
    vslam_study --from out/study --page docs/results.md        # the results page from a finished study
    vslam_study ... --scheduler tcp://HOST:PORT      # the runs on a Dask cluster (vslam_control.studies.cluster)

Every finished run is appended to ``DIR/runs.jsonl`` as it arrives, once per run (cell and run index), so an
interrupted study (Ctrl-C: exit 130) loses nothing and the same command resumes it; a run that raised is recorded as
failed with its error (``--retry-failed`` runs it again). At the end ``DIR/study.json`` (one entry per estimator ×
controller × noise level in ``cells``) and the figures are written. The execution (local processes or a Dask
cluster), the record log and the progress line are vslam_control.studies.runs; this module is the command line.

``--starts critical`` is the near-critical family (vslam_control.studies.task.run_critical): starts at the undesired
critical points of the observer's and the controller's potentials, perturbed by each ε of ``--epsilons``; its
cells are fixed (observer family: hybrid and continuous observers with the warped controller; controller family:
warped and smooth controllers with the hybrid observer started exact). The results page of a random study gets a
near-critical section when a critical study sits beside it in ``study_critical/`` (or ``--critical-from DIR``).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from vslam_control.cli.common import prepare_out_dir, run_tool, write_json_atomic
from vslam_control.errors import ConfigError


def build_parser() -> argparse.ArgumentParser:
    from vslam_control.studies.study import CONTROLLERS, EPSILONS, ESTIMATORS, NOISE_LEVELS, STARTS, StudySpec

    d = StudySpec()
    ap = argparse.ArgumentParser(prog='vslam_study', description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument('--config', default=d.config, help='base scenario (default: paper.yaml)')
    ap.add_argument('--runs', type=int, default=d.runs, help='seeded runs per cell (default: %(default)s)')
    ap.add_argument('--noisy-runs', type=int, default=None,
                    help='runs per cell at noise levels other than none (default: --runs)')
    ap.add_argument('--workers', type=int, default=None,
                    help='local worker processes (default: one per CPU; not with --scheduler)')
    ap.add_argument('--scheduler', default=None, metavar='tcp://HOST:PORT',
                    help='run on the Dask cluster of this scheduler instead of local processes')
    ap.add_argument('--scheduler-timeout', type=float, default=10.0, metavar='S',
                    help='seconds to wait for the scheduler to answer (default: %(default)s)')
    ap.add_argument('--retry-failed', action='store_true',
                    help='resume: run again the runs recorded as failed (default: keep their records)')
    ap.add_argument('--out', default=None, help='output directory (study.json, runs.jsonl, figures)')
    ap.add_argument('--seed', type=int, default=d.seed)
    ap.add_argument('--estimators', default=None, help=f"comma-separated (default: all: {','.join(ESTIMATORS)})")
    ap.add_argument('--controllers', default=None,
                    help=f"comma-separated (default: all: {','.join(CONTROLLERS)})")
    ap.add_argument('--noise', default=','.join(NOISE_LEVELS), help='noise levels, comma-separated (default: all)')
    ap.add_argument('--duration', type=float, default=d.duration_s,
                    help='simulated seconds per run (critical starts: of the controller family)')
    ap.add_argument('--starts', choices=STARTS, default=d.starts,
                    help='random: seeded draws (default); critical: the near-critical family')
    ap.add_argument('--epsilons', default=','.join(f'{e:g}' for e in EPSILONS),
                    help='critical starts: perturbation angles ε [rad], comma-separated (default: %(default)s)')
    ap.add_argument('--observer-duration', type=float, default=d.observer_duration_s,
                    help='critical starts: simulated seconds per run of the observer family (default: %(default)s)')
    ap.add_argument('--relative-factor', type=float, default=d.relative_factor,
                    help='noisy cells: converged within this × the cell\'s median steady RMS (default: %(default)s)')
    ap.add_argument('--critical-from', default=None,
                    help='the near-critical study for the page (default: study_critical/ beside --from, if any)')
    ap.add_argument('--square-start', type=float, default=d.square_start_s, help='time the square starts [s]')
    ap.add_argument('--set', dest='overrides', action='append', default=[], metavar='SECTION.KEY=VALUE',
                    help='override a parameter of the base scenario in every run (repeatable)')
    ap.add_argument('--from', dest='from_dir', default=None, help='use the finished study in this directory')
    ap.add_argument('--page', default=None, help='write the results page (markdown) here')
    return ap


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return run_tool('vslam_study', lambda: _run(args))


def _spec(args):
    from vslam_control.studies.study import CONTROLLERS, CRITICAL_FAMILIES, ESTIMATORS, StudySpec, validate_spec

    def names(text: str) -> tuple[str, ...]:
        return tuple(x.strip() for x in text.split(',') if x.strip())
    try:
        epsilons = tuple(float(x) for x in names(args.epsilons))
    except ValueError:
        raise ConfigError('--epsilons', f'not a comma-separated list of numbers: {args.epsilons}') from None
    kw = {}
    if args.starts == 'critical':
        for opt, given in (('--estimators', args.estimators), ('--controllers', args.controllers)):
            if given is not None:
                raise ConfigError(opt, 'fixed by --starts critical (the cells of each family)')
        pairs = [p for fam in CRITICAL_FAMILIES.values() for p in fam]
        kw = dict(estimators=tuple(dict.fromkeys(e for e, _ in pairs)),
                  controllers=tuple(dict.fromkeys(c for _, c in pairs)), epsilons=epsilons,
                  observer_duration_s=args.observer_duration)
    else:
        kw = dict(estimators=names(args.estimators) if args.estimators is not None else ESTIMATORS,
                  controllers=names(args.controllers) if args.controllers is not None else CONTROLLERS)
    spec = StudySpec(config=args.config, runs=args.runs, seed=args.seed, noise=names(args.noise),
                     noisy_runs=args.noisy_runs, duration_s=args.duration, square_start_s=args.square_start,
                     overrides=tuple(args.overrides), starts=args.starts, relative_factor=args.relative_factor, **kw)
    validate_spec(spec)
    return spec


def _load_study(directory: str | Path, option: str) -> tuple[dict, list[dict]]:
    """A finished study: study.json and its records (the runs that finished; failed ones are in study.json)."""
    from vslam_control.studies.runs import RunLog
    from vslam_control.studies.study import spec_from_dict

    src = Path(directory) / 'study.json'
    if not src.is_file():
        raise ConfigError(option, f'no study.json in {directory}')
    study = json.loads(src.read_text())
    return study, RunLog.read(Path(directory) / 'runs.jsonl', spec_from_dict(study['spec'])).records


def _figures(spec, runs: list[dict], out: Path) -> list[Path]:
    from vslam_control.recording.plots import critical_figure, study_figures

    if spec.critical:
        from vslam_control.studies.cells import critical_times

        return [critical_figure(runs, out, critical_times(spec, runs)[0])]
    return study_figures(runs, out, threshold_m=spec.threshold_m)


def _run(args) -> int:
    from vslam_control.studies.cells import aggregate
    from vslam_control.studies.study import spec_from_dict

    if args.from_dir:
        study, runs = _load_study(args.from_dir, '--from')
        spec = spec_from_dict(study['spec'])
        out = Path(args.from_dir)
        _figures(spec, runs, out)                                    # the figures, redrawn from the records
    else:
        if not args.out:
            raise ConfigError('--out', 'needed (the directory for study.json, runs.jsonl and the figures)')
        spec = _spec(args)
        outcome, log, out = _execute(spec, args)
        if outcome.interrupted:
            return 130
        runs = log.records
        study = _write_study(spec, runs, out, {**outcome.info, 'elapsed_s': round(outcome.elapsed_s, 1),
                                               'runs_executed': outcome.executed}, log.failed)
    if args.page:
        from vslam_control.studies.report import critical_page, results_page

        page = Path(args.page)
        critical = None
        if spec.critical:
            text = critical_page(study, runs, out, page)
        else:
            crit_dir = Path(args.critical_from) if args.critical_from else out.parent / 'study_critical'
            if args.critical_from or (crit_dir / 'study.json').is_file():
                critical = (*_load_study(crit_dir, '--critical-from'), crit_dir)
            text = results_page(study, runs, out, page, critical=critical)
        page.parent.mkdir(parents=True, exist_ok=True)
        page.write_text(text)
        print(f'vslam_study: results page {page}' + (f' (near-critical section from {critical[2]})'
                                                     if critical else ''), file=sys.stderr)
    _print_cells(aggregate(spec, runs), spec.critical)
    failed = study.get('failed_runs', []) if not args.from_dir else []
    if failed:
        print(f"vslam_study: {len(failed)} runs failed, first: {failed[0]['run']}: {failed[0]['error']} (recorded "
              'in runs.jsonl; --retry-failed runs them again)', file=sys.stderr)
        return 1
    return 0


def _backend(args):
    from vslam_control.studies.runs import LocalPool

    if args.scheduler:
        if args.workers is not None:
            raise ConfigError('--workers', "not with --scheduler (the cluster's workers run the study)")
        from vslam_control.studies.cluster import DaskCluster

        return DaskCluster(args.scheduler, args.scheduler_timeout)
    workers = args.workers if args.workers is not None else (os.cpu_count() or 1)
    if workers < 1:
        raise ConfigError('--workers', 'needs at least 1')
    return LocalPool(workers)


def _execute(spec, args):
    """Read the record log, reach the backend, then run what is not recorded yet (vslam_control.studies.runs). The
    log is only read until the backend answers: an unreachable scheduler leaves it as it was."""
    from vslam_control.studies.runs import RunLog, StudyAborted, execute

    log = RunLog.read(Path(args.out) / 'runs.jsonl', spec, retry_failed=args.retry_failed)
    backend = _backend(args)
    backend.start()
    try:
        out = prepare_out_dir('vslam_study', args.out)
        log.begin()
        try:
            return execute(spec, log, backend), log, out
        except StudyAborted as exc:
            raise ConfigError('study', f'stopped: {exc}; the {len(log.records) + len(log.failed)} runs recorded are '
                                       f'kept in {log.path}, the same command resumes') from None
        finally:
            log.close()
    finally:
        backend.close()


def _write_study(spec, runs: list[dict], out: Path, execution: dict | None = None,
                 failed: list[dict] | None = None) -> dict:
    from vslam_control.studies.cells import aggregate
    from vslam_control.studies.starts import controller_reachability
    from vslam_control.studies.study import CRITICAL_FAMILIES, ORIENTATION_GRID_DEG, POSITION_GRID_M, spec_dict

    cells = aggregate(spec, runs)
    figures = _figures(spec, runs, out) if runs else []          # every run failed: nothing to draw
    study = {'spec': spec_dict(spec), 'cells': cells, 'figures': [p.name for p in figures],
             'machine': _machine()}
    if execution is not None:
        study['execution'] = execution          # this invocation's wall time (a resumed study: the rest only)
    if failed:                                  # runs that raised: their records hold the error (not in the cells)
        study['failed_runs'] = [{'run': '/'.join(str(r[k]) for k in spec.key_fields()), 'error': r['error']}
                                for r in sorted(failed, key=spec.task_key)]
    if spec.critical:
        # Which controller critical points an arm start can reach at all (the family uses the reachable ones).
        study['reachability'] = [x for c in dict.fromkeys(c for _, c in CRITICAL_FAMILIES['controller'])
                                 for x in controller_reachability(spec, c)]
    if runs and 'settle_position_s' in runs[0]:
        study['settle_grids'] = {'position_m': list(POSITION_GRID_M), 'orientation_deg': list(ORIENTATION_GRID_DEG)}
    write_json_atomic(out / 'study.json', study)
    return study


def _machine() -> dict:
    """Where and with which code the study ran (the git commit, when the package is a git checkout)."""
    import platform
    import subprocess

    info = {'python': platform.python_version(), 'cpus': os.cpu_count(), 'platform': platform.platform()}
    try:
        proc = subprocess.run(['git', 'rev-parse', 'HEAD'], cwd=Path(__file__).resolve().parent,
                              capture_output=True, text=True, timeout=10)
        if proc.returncode == 0:
            info['commit'] = proc.stdout.strip()
    except (OSError, subprocess.SubprocessError):
        pass
    return info


def _print_cells(cells: list[dict], critical: bool = False) -> None:
    def num(v, scale=1.0, fmt='.2f'):
        return '-' if v is None else format(v * scale, fmt)
    if critical:
        print('| family | law | noise | ε | runs | converged | censored | t50 [s] | t max [s] | escape t50 [s] | '
              'observer jumps (mean / max) |')
        print('|---|---|---|---|---|---|---|---|---|---|---|')
        for c in cells:
            for b in c['by_epsilon']:
                print(f"| {c['family']} | {c['law']} | {c['noise']} | {b['epsilon']:g} | {b['runs']} | "
                      f"{b['converged']} | {b['censored']} | {num(b['t_median_s'])} | {num(b['t_max_s'])} | "
                      f"{num(b['t_escape_median_s'])} | {b['observer_jumps_mean']:.2f} / {b['observer_jumps_max']} |")
        return
    print('| estimator | controller | noise | runs | converged | t50 [s] | t95 [s] | steady RMS [mm] | jumps | '
          'µs/update |')
    print('|---|---|---|---|---|---|---|---|---|---|')
    for c in cells:
        print(f"| {c['estimator']} | {c['controller']} | {c['noise']} | {c['runs']} | "
              f"{100 * c['converged_fraction']:.1f} % | {num(c['t_converge_median_s'])} | "
              f"{num(c['t_converge_p95_s'])} | {num(c['steady_rms_position_m'], 1e3, '.3f')} | "
              f"{c['jumps_mean']:.2f} | {c['cost_us_per_update']:.0f} |")


if __name__ == '__main__':
    sys.exit(main())
