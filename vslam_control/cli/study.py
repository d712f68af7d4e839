"""``vslam_study``: Monte-Carlo study of global convergence (vslam_control.study), in parallel worker processes.

    vslam_study --config paper.yaml --runs 200 --workers 2 --out out/study
    vslam_study --from out/study --page docs/results.md        # the results page from a finished study

Every finished run is appended to ``DIR/runs.jsonl`` at once, so an interrupted study loses nothing and the
same command resumes it. At the end ``DIR/study.json`` (one entry per estimator × controller × noise level in
``cells``) and the figures are written.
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
    from ..study import CONTROLLERS, ESTIMATORS, NOISE_LEVELS, StudySpec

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
    ap.add_argument('--estimators', default=','.join(ESTIMATORS), help='comma-separated (default: all)')
    ap.add_argument('--controllers', default=','.join(CONTROLLERS), help='comma-separated (default: all)')
    ap.add_argument('--noise', default=','.join(NOISE_LEVELS), help='noise levels, comma-separated (default: all)')
    ap.add_argument('--duration', type=float, default=d.duration_s, help='simulated seconds per run')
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
    from ..study import StudySpec, validate_spec

    def names(text: str) -> tuple[str, ...]:
        return tuple(x.strip() for x in text.split(',') if x.strip())
    spec = StudySpec(config=args.config, runs=args.runs, seed=args.seed, estimators=names(args.estimators),
                     controllers=names(args.controllers), noise=names(args.noise), noisy_runs=args.noisy_runs,
                     duration_s=args.duration, square_start_s=args.square_start, overrides=tuple(args.overrides))
    validate_spec(spec)
    return spec


def _worker(task):
    from ..study import run_one

    spec, e, c, n, i = task
    try:
        return asdict(run_one(spec, e, c, n, i)), None
    except ConfigError as exc:
        return None, f'{e}/{c}/{n} run {i}: {exc}'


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


def _run(args) -> int:
    from ..study import aggregate, spec_from_dict

    if args.from_dir:
        src = Path(args.from_dir) / 'study.json'
        if not src.is_file():
            raise ConfigError('--from', f'no study.json in {args.from_dir}')
        study = json.loads(src.read_text())
        spec = spec_from_dict(study['spec'])
        runs = _load_runs(Path(args.from_dir) / 'runs.jsonl', study['spec'])
        out = Path(args.from_dir)
        from ..plots import study_figures

        study_figures(runs, out, threshold_m=spec.threshold_m)      # the figures, redrawn from the records
    else:
        if not args.out:
            raise ConfigError('--out', 'needed (the directory for study.json, runs.jsonl and the figures)')
        if args.workers < 1:
            raise ConfigError('--workers', 'needs at least 1')
        spec = _spec(args)
        out = prepare_out_dir('vslam_study', args.out)
        runs = _execute(spec, out, args.workers)
        study = _write_study(spec, runs, out)
    if args.page:
        from ..study_report import results_page

        page = Path(args.page)
        page.parent.mkdir(parents=True, exist_ok=True)
        page.write_text(results_page(study, runs, out, page))
        print(f'vslam_study: results page {page}', file=sys.stderr)
    _print_cells(aggregate(spec, runs))
    return 0


def _execute(spec, out: Path, workers: int) -> list[dict]:
    from ..study import spec_dict

    log_path = out / 'runs.jsonl'
    spec_d = spec_dict(spec)
    runs = _load_runs(log_path, spec_d)
    done = {(r['estimator'], r['controller'], r['noise'], r['run']) for r in runs}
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
    return runs


def _write_study(spec, runs: list[dict], out: Path) -> dict:
    from ..plots import study_figures
    from ..study import aggregate, spec_dict

    cells = aggregate(spec, runs)
    figures = study_figures(runs, out, threshold_m=spec.threshold_m)
    study = {'spec': spec_dict(spec), 'cells': cells, 'figures': [p.name for p in figures],
             'machine': _machine()}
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


def _print_cells(cells: list[dict]) -> None:
    def num(v, scale=1.0, fmt='.2f'):
        return '-' if v is None else format(v * scale, fmt)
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
