"""``vslam_study``: Monte-Carlo study of global convergence (vslam_control.study), in parallel worker processes.

    vslam_study --config paper.yaml --runs 200 --workers 2 --out out/study
    vslam_study --starts critical --runs 3 --noisy-runs 2 --workers 2 --out out/study_critical
    vslam_study --from out/study --page docs/results.md        # the results page from a finished study

Every finished run is appended to ``DIR/runs.jsonl`` at once, so an interrupted study loses nothing and the
same command resumes it. At the end ``DIR/study.json`` (one entry per estimator × controller × noise level in
``cells``) and the figures are written.

``--starts critical`` is the near-critical family (vslam_control.study.run_critical): starts at the undesired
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
import time
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import asdict
from pathlib import Path

from ..errors import ConfigError
from .common import prepare_out_dir, run_tool, write_json_atomic


def build_parser() -> argparse.ArgumentParser:
    from ..study import CONTROLLERS, EPSILONS, ESTIMATORS, NOISE_LEVELS, STARTS, StudySpec

    d = StudySpec()
    ap = argparse.ArgumentParser(prog='vslam_study', description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument('--config', default=d.config, help='base scenario (default: paper.yaml)')
    ap.add_argument('--runs', type=int, default=d.runs, help='seeded runs per cell (default: %(default)s)')
    ap.add_argument('--noisy-runs', type=int, default=None,
                    help='runs per cell at noise levels other than none (default: --runs)')
    ap.add_argument('--workers', type=int, default=os.cpu_count() or 1, help='worker processes')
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
    from ..study import CONTROLLERS, CRITICAL_FAMILIES, ESTIMATORS, StudySpec, validate_spec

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


def _worker(task):
    from ..study import run_task

    spec, *t = task
    try:
        return asdict(run_task(spec, *t)), None
    except ConfigError as exc:
        return None, f"{'/'.join(map(str, t[:-1]))} run {t[-1]}: {exc}"


def _load_runs(path: Path, spec_d: dict) -> list[dict]:
    """The runs a previous invocation finished (same settings), skipping a torn last line."""
    if not path.exists():
        return []
    lines = path.read_text().splitlines()
    try:
        head = json.loads(lines[0]) if lines else {}
    except ValueError:
        head = {}
    if head.get('spec') != spec_d:
        raise ConfigError('--out', f'{path.parent} holds a study with other settings; choose another --out')
    runs, torn = [], False
    for line in lines[1:]:
        try:
            runs.append(json.loads(line))
        except ValueError:
            torn = True           # a line cut by a kill: that run is simply run again
    if torn or not path.read_text().endswith('\n'):
        # Rewrite without the torn line, so that new records do not get appended to it.
        tmp = path.with_suffix('.jsonl.tmp')
        tmp.write_text(''.join(json.dumps(x) + '\n' for x in [head, *runs]))
        tmp.replace(path)
    return runs


def _load_study(directory: str | Path, option: str) -> tuple[dict, list[dict]]:
    src = Path(directory) / 'study.json'
    if not src.is_file():
        raise ConfigError(option, f'no study.json in {directory}')
    study = json.loads(src.read_text())
    return study, _load_runs(Path(directory) / 'runs.jsonl', study['spec'])


def _figures(spec, runs: list[dict], out: Path) -> list[Path]:
    from ..plots import critical_figure, study_figures

    if spec.critical:
        from ..study import critical_times

        return [critical_figure(runs, out, critical_times(spec, runs)[0])]
    return study_figures(runs, out, threshold_m=spec.threshold_m)


def _run(args) -> int:
    from ..study import aggregate, spec_from_dict

    if args.from_dir:
        study, runs = _load_study(args.from_dir, '--from')
        spec = spec_from_dict(study['spec'])
        out = Path(args.from_dir)
        _figures(spec, runs, out)                                    # the figures, redrawn from the records
    else:
        if not args.out:
            raise ConfigError('--out', 'needed (the directory for study.json, runs.jsonl and the figures)')
        if args.workers < 1:
            raise ConfigError('--workers', 'needs at least 1')
        spec = _spec(args)
        out = prepare_out_dir('vslam_study', args.out)
        runs, execution = _execute(spec, out, args.workers)
        study = _write_study(spec, runs, out, execution)
    if args.page:
        from ..study_report import critical_page, results_page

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
    return 0


def _execute(spec, out: Path, workers: int) -> tuple[list[dict], dict]:
    from ..study import spec_dict

    log_path = out / 'runs.jsonl'
    spec_d = spec_dict(spec)
    runs = _load_runs(log_path, spec_d)
    done = {spec.task_key(r) for r in runs}
    todo = [t for t in spec.tasks() if t not in done]
    if not log_path.exists():
        log_path.write_text(json.dumps({'spec': spec_d}) + '\n')
    print(f'vslam_study: {len(spec.cells())} cells, {len(spec.tasks())} runs ({len(done)} done before), '
          f'{workers} workers, writing {out}', file=sys.stderr)
    t0, errors = time.monotonic(), []
    with log_path.open('a') as log, ProcessPoolExecutor(max_workers=workers) as pool:
        pending = {pool.submit(_worker, (spec, *t)) for t in todo[: 4 * workers]}
        queue = iter(todo[4 * workers:])
        finished = 0
        while pending:
            complete, pending = wait(pending, return_when=FIRST_COMPLETED)
            for fut in complete:
                result, error = fut.result()
                if error:
                    errors.append(error)
                else:
                    log.write(json.dumps(result) + '\n')
                    log.flush()
                    runs.append(result)
                finished += 1
                nxt = next(queue, None)
                if nxt is not None:
                    pending.add(pool.submit(_worker, (spec, *nxt)))
            if finished and finished % 50 == 0 or not pending:
                rate = finished / max(time.monotonic() - t0, 1e-9)
                left = (len(todo) - finished) / max(rate, 1e-9)
                print(f'vslam_study: {finished}/{len(todo)} runs, {rate:.2f} runs/s, ~{left / 60:.0f} min left',
                      file=sys.stderr)
    if errors:
        raise ConfigError('study', f'{len(errors)} runs could not be built, first: {errors[0]}')
    return runs, {'workers': workers, 'elapsed_s': round(time.monotonic() - t0, 1), 'runs_executed': len(todo)}


def _write_study(spec, runs: list[dict], out: Path, execution: dict | None = None) -> dict:
    from ..study import (
        CRITICAL_FAMILIES,
        ORIENTATION_GRID_DEG,
        POSITION_GRID_M,
        aggregate,
        controller_reachability,
        spec_dict,
    )

    cells = aggregate(spec, runs)
    figures = _figures(spec, runs, out)
    study = {'spec': spec_dict(spec), 'cells': cells, 'figures': [p.name for p in figures],
             'machine': _machine()}
    if execution is not None:
        study['execution'] = execution          # this invocation's wall time (a resumed study: the rest only)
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
