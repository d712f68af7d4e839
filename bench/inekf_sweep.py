"""A fair InEKF (issue 14 part 5): its initial covariance and noise tuning, swept on the study's seeded draws.

    .venv/bin/python bench/inekf_sweep.py --runs 12 --noisy-runs 15 --confirm-runs 40 --confirm-noisy-runs 15
                                                      # runs the sweep (record + page): the committed record
    .venv/bin/python bench/inekf_sweep.py --from docs/study/inekf_sweep.json  # reprints / rewrites the page

Every run is ``vslam_control.studies.task.run_one(StudySpec(runs, duration_s=10, square_start_s=6, overrides=...),
'inekf', 'warped', noise, i)`` for i = 0 … runs−1: the same seeded draws (initial estimate error, landmark layout,
anchors, initial tracking error) as the committed study (docs/study/runs.jsonl), only the inekf_* parameters of
``observer_node`` differ. Noise level 'none' gets ``--runs`` runs, 'realistic' ``--noisy-runs``.

Stages (each at the best setting so far, by RULE below):

1. ``covariance``: initial attitude std × initial position std (``inekf_initial_rotation_std_rad``,
   ``inekf_initial_position_std_m``), at the committed noise tuning;
2. ``landmark``: the assumed landmark noise ``inekf_landmark_noise_m`` (anchor noise stays);
3. ``twist``: the assumed twist noise ``inekf_twist_noise_angular`` = ``inekf_twist_noise_linear`` (the earlier
   sweep of config.py's comment varied both together);
4. ``joint``: the 3 × 3 neighbourhood of the best (landmark, twist) pair in those two grids, jointly, repeated
   around the new best while it moves (at most ``JOINT_ROUNDS`` rounds);
5. ``check``: the covariance grid's extreme corners (smallest and largest stds) again, at the chosen noise tuning
   (does the covariance matter there?).

Scores per setting: noise-free converged and estimate-converged fractions (also per initial attitude-error bin);
realistic median steady-state RMS tracking and estimation error (the study's metrics, RunResult).

RULE (the chosen best): (1) eligible are the settings whose realistic median steady RMS tracking is at most
``1 + TIE`` times the old default's (the comparison must not buy convergence with noise performance); (2) among
them, the most noise-free runs converged + estimate-converged; (3) then the lowest realistic median steady RMS
tracking, values within ``TIE`` of the lowest counting as equal; (4) then the setting nearest the old default
(sum of |log10 ratio| over the parameters).

Finished runs are cached in ``--cache`` (one JSON line each), so an interrupted sweep resumes and settings shared
by stages run once. The record (``--out``) holds the command, the grids, every setting's numbers and runs, and the
chosen best; the page (``--page``) is generated from it.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import shlex
import subprocess
import sys
import time
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import asdict
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

ESTIMATOR, CONTROLLER = 'inekf', 'warped'
NOISES = ('none', 'realistic')
P = 'observer_node.inekf_'
#: the parameters swept, by short name → the observer_node keys they set
KEYS = {'rot': ('initial_rotation_std_rad',), 'pos': ('initial_position_std_m',), 'landmark': ('landmark_noise_m',),
        'twist': ('twist_noise_angular', 'twist_noise_linear')}
OLD_DEFAULT = {'rot': 1.0, 'pos': 1.0, 'landmark': 0.003, 'twist': 0.05}     # the committed study's tuning
GRID = {'rot': (0.1, 1.0, 10.0), 'pos': (0.1, 1.0, 10.0), 'landmark': (0.003, 0.01, 0.03, 0.1, 0.3),
        'twist': (0.01, 0.05, 0.2, 0.5, 1.0, 2.0, 5.0)}
JOINT_ROUNDS = 3
TIE = 0.05
#: initial attitude-error bins [deg] of the per-bin fractions (every tenth run of the study is within 5° of 180°)
BINS_DEG = ((0.0, 90.0), (90.0, 150.0), (150.0, 175.0), (175.0, 180.01))
RULE = (f'(1) eligible: realistic median steady RMS tracking <= {1 + TIE:g} x the old default\'s; (2) most '
        f'noise-free runs converged + estimate-converged; (3) lowest realistic median steady RMS tracking, within '
        f'{TIE:.0%} counting as equal; (4) nearest the old default (sum of |log10 ratio|)')


def overrides(setting: dict) -> tuple[str, ...]:
    return tuple(f'{P}{key}={setting[name]!r}' for name in sorted(setting) for key in KEYS[name])


def label(setting: dict) -> str:
    return ', '.join(f'{k}={setting[k]:g}' for k in ('rot', 'pos', 'landmark', 'twist'))


def _spec(runs: int):
    from vslam_control.studies.study import StudySpec

    return StudySpec(runs=runs, duration_s=10.0, square_start_s=6.0)


def _task(args):
    from vslam_control.studies.study import StudySpec
    from vslam_control.studies.task import run_one

    setting, noise, run, runs = args

    spec = StudySpec(runs=runs, duration_s=10.0, square_start_s=6.0, overrides=overrides(setting))
    r = asdict(run_one(spec, ESTIMATOR, CONTROLLER, noise, run))
    keep = ('run', 'attitude_error_deg', 'position_error_m', 'converged', 'estimate_converged', 't_converge_s',
            'steady_rms_position_m', 'steady_rms_estimation_m', 'final_position_error_m',
            'final_orientation_error_deg', 'wall_s')
    return setting, noise, {k: r[k] for k in keep}


def _key(setting: dict, noise: str, run: int) -> str:
    return json.dumps([sorted(setting.items()), noise, run])


# --------------------------------------------------------------------------- scoring
def score(setting: dict, runs: dict[str, list[dict]]) -> dict:
    nf, rl = runs['none'], runs['realistic']
    out = {'setting': setting, 'label': label(setting), 'overrides': list(overrides(setting))}
    out['none'] = {
        'runs': len(nf), 'converged': sum(r['converged'] for r in nf),
        'estimate_converged': sum(r['estimate_converged'] for r in nf),
        'converged_fraction': sum(r['converged'] for r in nf) / len(nf),
        'estimate_converged_fraction': sum(r['estimate_converged'] for r in nf) / len(nf),
        'steady_rms_estimation_median_m': float(np.median([r['steady_rms_estimation_m'] for r in nf])),
        'steady_rms_position_median_m': float(np.median([r['steady_rms_position_m'] for r in nf])),
        'by_attitude_bin': [_bin(nf, lo, hi) for lo, hi in BINS_DEG]}
    out['realistic'] = {
        'runs': len(rl), 'converged_fraction': sum(r['converged'] for r in rl) / len(rl),
        'estimate_converged_fraction': sum(r['estimate_converged'] for r in rl) / len(rl),
        'steady_rms_position_median_m': float(np.median([r['steady_rms_position_m'] for r in rl])),
        'steady_rms_estimation_median_m': float(np.median([r['steady_rms_estimation_m'] for r in rl]))}
    return out


def _bin(rs: list[dict], lo: float, hi: float) -> dict:
    b = [r for r in rs if lo <= r['attitude_error_deg'] < hi]
    return {'deg': [lo, min(hi, 180.0)], 'runs': len(b), 'converged': sum(r['converged'] for r in b),
            'estimate_converged': sum(r['estimate_converged'] for r in b)}


def distance_to_old(setting: dict) -> float:
    return sum(abs(math.log10(setting[k] / OLD_DEFAULT[k])) for k in OLD_DEFAULT)


def choose(scored: list[dict]) -> dict:
    """The best setting by RULE."""
    old = next(s for s in scored if s['setting'] == OLD_DEFAULT)
    limit = (1 + TIE) * old['realistic']['steady_rms_position_median_m']
    eligible = [s for s in scored if s['realistic']['steady_rms_position_median_m'] <= limit]
    top = max(s['none']['converged'] + s['none']['estimate_converged'] for s in eligible)
    eligible = [s for s in eligible if s['none']['converged'] + s['none']['estimate_converged'] == top]
    low = min(s['realistic']['steady_rms_position_median_m'] for s in eligible)
    eligible = [s for s in eligible if s['realistic']['steady_rms_position_median_m'] <= (1 + TIE) * low]
    return min(eligible, key=lambda s: (distance_to_old(s['setting']), s['realistic']['steady_rms_position_median_m']))


# --------------------------------------------------------------------------- running
class Runner:
    def __init__(self, runs: int, noisy_runs: int, workers: int, cache: Path):
        self.n = {'none': runs, 'realistic': noisy_runs}
        self.workers = workers
        self.cache = cache
        self.spec_runs = runs
        self.done: dict[str, dict] = {}
        head = {'spec': _spec_dict(_spec(runs)), 'estimator': ESTIMATOR, 'controller': CONTROLLER}
        if cache.exists():
            lines = cache.read_text().splitlines()
            if lines and _draws(json.loads(lines[0])) == _draws(head):
                for line in lines[1:]:
                    try:
                        r = json.loads(line)
                    except ValueError:
                        continue                      # a line torn by a kill: run again
                    self.done[r['key']] = r['result']
            else:
                cache.rename(cache.with_suffix('.jsonl.old'))
        if not cache.exists():
            cache.parent.mkdir(parents=True, exist_ok=True)
            cache.write_text(json.dumps(head) + '\n')
        self.executed = 0

    def evaluate(self, settings: list[dict], counts: dict[str, int] | None = None) -> list[dict]:
        counts = counts or self.n
        todo = [(s, n, i, self.spec_runs) for s in settings for n in NOISES for i in range(counts[n])
                if _key(s, n, i) not in self.done]
        if todo:
            print(f'inekf_sweep: {len(settings)} settings, {len(todo)} runs to do, {self.workers} workers',
                  file=sys.stderr)
            t0 = time.monotonic()
            with self.cache.open('a') as log, ProcessPoolExecutor(max_workers=self.workers) as pool:
                queue = iter(todo)
                first = [next(queue) for _ in range(min(len(todo), 2 * self.workers))]
                pending = {pool.submit(_task, t) for t in first}
                finished = 0
                while pending:
                    complete, pending = wait(pending, return_when=FIRST_COMPLETED)
                    for fut in complete:
                        s, n, r = fut.result()
                        key = _key(s, n, r['run'])
                        self.done[key] = r
                        log.write(json.dumps({'key': key, 'result': r}) + '\n')
                        log.flush()
                        finished += 1
                        nxt = next(queue, None)
                        if nxt is not None:
                            pending.add(pool.submit(_task, nxt))
                    if finished % 20 == 0 or not pending:
                        rate = finished / max(time.monotonic() - t0, 1e-9)
                        print(f'inekf_sweep: {finished}/{len(todo)} runs, {rate:.2f} runs/s', file=sys.stderr)
            self.executed += len(todo)
        return [score(s, self.runs_of(s, counts)) for s in settings]

    def runs_of(self, setting: dict, counts: dict[str, int] | None = None) -> dict[str, list[dict]]:
        counts = counts or self.n
        return {n: [self.done[_key(setting, n, i)] for i in range(counts[n])] for n in NOISES}


def _draws(head: dict) -> dict:
    """What the cached runs depend on: the spec without its run counts (run i's draw depends on seed and i)."""
    spec = {k: v for k, v in head.get('spec', {}).items() if k not in ('runs', 'noisy_runs')}
    return {**head, 'spec': spec}


def _spec_dict(spec) -> dict:
    from vslam_control.studies.study import spec_dict

    return spec_dict(spec)


def sweep(args) -> dict:
    import vslam_control.studies.task  # noqa: F401
    import vslam_control.world.offline_loop  # noqa: F401  (imported before the workers fork: every stage runs the same code)

    runner = Runner(args.runs, args.noisy_runs, args.workers, Path(args.cache))
    t0 = time.monotonic()
    scored: dict[str, dict] = {}
    stages = []

    def stage(name: str, settings: list[dict]) -> dict:
        new = runner.evaluate(settings)
        for s in new:
            scored.setdefault(s['label'], s)
        best = choose(list(scored.values()))
        stages.append({'stage': name, 'settings': [s['label'] for s in new], 'best_so_far': best['label']})
        _print_table(new, best, f'stage {name}')
        return best['setting']

    best = stage('covariance', [{**OLD_DEFAULT, 'rot': r, 'pos': p} for r in args.rot for p in args.pos])
    best = stage('landmark', [{**best, 'landmark': x} for x in args.landmark])
    best = stage('twist', [{**best, 'twist': x} for x in args.twist])
    for round_ in range(1, JOINT_ROUNDS + 1):
        li, ti = args.landmark.index(best['landmark']), args.twist.index(best['twist'])
        new = stage(f'joint {round_}', [{**best, 'landmark': x, 'twist': y}
                                        for x in args.landmark[max(li - 1, 0): li + 2]
                                        for y in args.twist[max(ti - 1, 0): ti + 2]])
        if new == best:
            break
        best = new
    corners = sorted({(min(args.rot), min(args.pos)), (max(args.rot), max(args.pos)), (best['rot'], best['pos'])})
    best = stage('check', [{**best, 'rot': r, 'pos': p} for r, p in corners])
    all_scored = list(scored.values())
    chosen = choose(all_scored)
    confirm = []
    if args.confirm_runs:
        counts = {'none': args.confirm_runs, 'realistic': args.confirm_noisy_runs or args.noisy_runs}
        confirm = runner.evaluate([OLD_DEFAULT] + ([chosen['setting']] if chosen['setting'] != OLD_DEFAULT else []),
                                  counts)
        _print_table(confirm, chosen, f"confirmation ({counts['none']} noise-free, {counts['realistic']} realistic)")
        confirm = [{**c, 'runs': runner.runs_of(c['setting'], counts)} for c in confirm]
    return {
        'command': ' '.join(['.venv/bin/python', 'bench/inekf_sweep.py', *map(shlex.quote, sys.argv[1:])]),
        'spec': _spec_dict(_spec(args.runs)), 'estimator': ESTIMATOR, 'controller': CONTROLLER,
        'runs': {'none': args.runs, 'realistic': args.noisy_runs},
        'grid': {'rot': list(args.rot), 'pos': list(args.pos), 'landmark': list(args.landmark),
                 'twist': list(args.twist)},
        'parameters': {k: [P + key for key in v] for k, v in KEYS.items()},
        'old_default': OLD_DEFAULT, 'rule': RULE, 'stages': stages,
        'settings': [{**s, 'runs': {n: [runner.done[_key(s['setting'], n, i)] for i in range(runner.n[n])]
                                    for n in NOISES}} for s in all_scored],
        'best': chosen['label'], 'best_setting': chosen['setting'], 'best_overrides': chosen['overrides'],
        'confirmation': confirm,
        'wall_s': time.monotonic() - t0, 'runs_executed': runner.executed, 'machine': _machine(args.workers),
    }


def _machine(workers: int) -> dict:
    info = {'python': platform.python_version(), 'cpus': os.cpu_count(), 'workers': workers,
            'platform': platform.platform()}
    try:
        proc = subprocess.run(['git', 'rev-parse', 'HEAD'], cwd=ROOT, capture_output=True, text=True, timeout=10)
        dirty = subprocess.run(['git', 'status', '--porcelain', '--untracked-files=no'], cwd=ROOT,
                               capture_output=True, text=True, timeout=10)
        if proc.returncode == 0:
            info['commit'] = proc.stdout.strip()
            info['modified_files'] = sorted(line[3:] for line in dirty.stdout.splitlines())
    except (OSError, subprocess.SubprocessError):
        pass
    return info


# --------------------------------------------------------------------------- output
def _mm(x: float) -> str:
    return f'{1e3 * x:.3g}'


def _row(s: dict, best: str) -> list[str]:
    st, nf, rl = s['setting'], s['none'], s['realistic']
    bins = ' / '.join(f"{b['estimate_converged']}/{b['runs']}" for b in nf['by_attitude_bin'])
    return [('**' if s['label'] == best else '') + f"{st['rot']:g}", f"{st['pos']:g}", f"{st['landmark']:g}",
            f"{st['twist']:g}", f"{nf['converged_fraction']:.0%}", f"{nf['estimate_converged_fraction']:.0%}", bins,
            _mm(nf['steady_rms_estimation_median_m']), _mm(rl['steady_rms_position_median_m']),
            _mm(rl['steady_rms_estimation_median_m']), f"{rl['converged_fraction']:.0%}"]


HEADER = ['rot std [rad]', 'pos std [m]', 'landmark σ [m]', 'twist σ', 'none: converged', 'none: est. converged',
          'none: est. conv. by attitude error ' + ' / '.join(f'{lo:g}-{min(hi, 180):g}°' for lo, hi in BINS_DEG),
          'none: RMS est. [mm]', 'realistic: RMS tracking [mm]', 'realistic: RMS est. [mm]', 'realistic: converged']


def _print_table(scored: list[dict], best: dict, title: str) -> None:
    print(f'\n{title} (best so far: {best["label"]})')
    short = ['rot', 'pos', 'lmk', 'twist', 'conv', 'est', 'est by att. bin', 'rmsE mm', 'R:rmsT mm', 'R:rmsE mm',
             'R:conv']
    rows = [short] + [[c.replace('**', '*') for c in _row(s, best['label'])] for s in scored]
    widths = [max(len(r[i]) for r in rows) for i in range(len(short))]
    for r in rows:
        print('  '.join(c.rjust(w) for c, w in zip(r, widths)))


def _total_runs(rec: dict) -> int:
    """Distinct runs in the record (the confirmation repeats the sweep's first runs)."""
    keys = {(s['label'], n, r['run']) for s in rec['settings'] + rec.get('confirmation', [])
            for n, rs in s['runs'].items() for r in rs}
    return len(keys)


def markdown(rec: dict) -> str:
    best = rec['best']
    src = rec.get('confirmation') or rec['settings']            # the summary: on the most runs there are
    old = next(s for s in src if s['setting'] == rec['old_default'])
    chosen = next((s for s in src if s['label'] == best), old)
    lines = [
        '# A fair InEKF: initial covariance and noise tuning', '',
        '<!-- generated by bench/inekf_sweep.py from docs/study/inekf_sweep.json; do not edit by hand -->', '',
        f"Produced by `{rec['command']}` ({rec['wall_s'] / 60:.1f} min for the {rec['runs_executed']} runs it "
        f"executed on {rec['machine']['workers']} workers, {rec['machine']['cpus']} CPUs; "
        f"{_total_runs(rec) - rec['runs_executed']} more came from the run cache of an earlier invocation); "
        "this page by "
        "`.venv/bin/python bench/inekf_sweep.py --from docs/study/inekf_sweep.json`. "
        f"Estimator `{rec['estimator']}`, controller `{rec['controller']}`, runs 0…{rec['runs']['none'] - 1} "
        f"noise-free and 0…{rec['runs']['realistic'] - 1} at noise level 'realistic' of the study's seeded draws "
        f"(`StudySpec(runs={rec['spec']['runs']}, duration_s={rec['spec']['duration_s']:g}, "
        f"square_start_s={rec['spec']['square_start_s']:g})`, seed {rec['spec']['seed']}).", '',
        f"Chosen by the rule {rec['rule']}: **{best}** (old default {old['label']}).", '',
        f"| ({old['none']['runs']} noise-free, {old['realistic']['runs']} realistic runs) | old default | chosen |",
        '|---|---|---|',
        f"| noise-free converged | {old['none']['converged_fraction']:.0%} | "
        f"{chosen['none']['converged_fraction']:.0%} |",
        f"| noise-free estimate converged | {old['none']['estimate_converged_fraction']:.0%} | "
        f"{chosen['none']['estimate_converged_fraction']:.0%} |",
        f"| noise-free median steady RMS estimation [mm] | {_mm(old['none']['steady_rms_estimation_median_m'])} | "
        f"{_mm(chosen['none']['steady_rms_estimation_median_m'])} |",
        f"| realistic median steady RMS tracking [mm] | {_mm(old['realistic']['steady_rms_position_median_m'])} | "
        f"{_mm(chosen['realistic']['steady_rms_position_median_m'])} |",
        f"| realistic median steady RMS estimation [mm] | "
        f"{_mm(old['realistic']['steady_rms_estimation_median_m'])} | "
        f"{_mm(chosen['realistic']['steady_rms_estimation_median_m'])} |", '',
        'Reading it. The initial covariance changes nothing measurable (stages `covariance` and `check`): with '
        'anchors in view the first update collapses P to about (HᵀN⁻¹H)⁻¹ whatever P₀ ≫ N was, and its correction '
        'is the linearised least-squares one. What decides convergence from large attitude errors is how far the '
        'filter trusts the map it initialised itself at the wrong first-frame pose (landmark σ) and how fast it '
        'forgets (twist σ). Noise-free no setting converges in closed loop within the '
        f"{rec['spec']['duration_s']:g} s: the start-up hold releases only when the measurement potential U falls "
        'below `controller_node.hold_release_potential` (1e-6 noise-free), and U includes the map residuals, which '
        'a filter that trusts its anchors over its map fits slowly; the camera stays at its start pose (median '
        f"steady RMS tracking {_mm(chosen['none']['steady_rms_position_median_m'])} mm, old "
        f"{_mm(old['none']['steady_rms_position_median_m'])} mm). Runs from the cache may have been executed by "
        'an earlier invocation (on the commit of `machine` or an earlier one).', '',
        'Per setting (bold: chosen). "est. conv. by attitude error" counts noise-free estimate-converged runs / '
        'runs per bin of the initial attitude error. RMS values are medians over the runs of the steady-state '
        f"(last {rec['spec']['steady_window_s']:g} s) RMS; twist σ is the assumed std of ω [rad/s] and v [m/s].", '']
    if rec.get('confirmation'):
        c = rec['confirmation']
        lines += [f"## Confirmation: {c[0]['none']['runs']} noise-free and {c[0]['realistic']['runs']} realistic "
                  'runs', '', 'The old default and the chosen setting on more of the same draws (after the choice; '
                  'it does not change it).', '', '| ' + ' | '.join(HEADER) + ' |', '|' + '---|' * len(HEADER)]
        lines += ['| ' + ' | '.join(x + ('**' if x.startswith('**') else '') for x in _row(s, best)) + ' |'
                  for s in c]
        lines.append('')
    for st in rec['stages']:
        rows = [s for s in rec['settings'] if s['label'] in st['settings']]
        lines += [f"## Stage `{st['stage']}` (best so far: {st['best_so_far']})", '',
                  '| ' + ' | '.join(HEADER) + ' |', '|' + '---|' * len(HEADER)]
        lines += ['| ' + ' | '.join(c + ('**' if c.startswith('**') else '') for c in _row(s, best)) + ' |'
                  for s in rows]
        lines.append('')
    return '\n'.join(lines)


def _floats(text: str) -> tuple[float, ...]:
    return tuple(float(x) for x in text.split(',') if x.strip())


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument('--runs', type=int, default=12, help='noise-free runs per setting (default: %(default)s)')
    ap.add_argument('--noisy-runs', type=int, default=15, help="runs per setting at 'realistic' (default: %(default)s)")
    ap.add_argument('--confirm-runs', type=int, default=40, help='afterwards, the old default and the chosen '
                    'setting again on this many noise-free runs (0: no confirmation; it does not change the choice)')
    ap.add_argument('--confirm-noisy-runs', type=int, default=15, help="... and on this many at 'realistic'")
    ap.add_argument('--workers', type=int, default=2, help='worker processes (default: %(default)s)')
    ap.add_argument('--rot', type=_floats, default=GRID['rot'], help='initial attitude stds [rad], comma-separated')
    ap.add_argument('--pos', type=_floats, default=GRID['pos'], help='initial position stds [m], comma-separated')
    ap.add_argument('--landmark', type=_floats, default=GRID['landmark'], help='landmark noise stds [m]')
    ap.add_argument('--twist', type=_floats, default=GRID['twist'], help='twist noise stds (ω and v)')
    ap.add_argument('--out', default=str(ROOT / 'docs/study/inekf_sweep.json'), help='the record (JSON)')
    ap.add_argument('--page', default=str(ROOT / 'docs/inekf_sweep.md'), help='the markdown page ("" for none)')
    ap.add_argument('--cache', default=str(ROOT / 'out/inekf_sweep/runs.jsonl'), help='finished runs (resume)')
    ap.add_argument('--from', dest='from_record', default=None, help='reprint / rewrite the page from this record')
    args = ap.parse_args(argv)
    if args.from_record:
        rec = json.loads(Path(args.from_record).read_text())
        for st in rec['stages']:
            best = next(s for s in rec['settings'] if s['label'] == st['best_so_far'])
            _print_table([s for s in rec['settings'] if s['label'] in st['settings']], best, f"stage {st['stage']}")
        if rec.get('confirmation'):
            best = next(s for s in rec['settings'] if s['label'] == rec['best'])
            _print_table(rec['confirmation'], best, 'confirmation')
    else:
        if args.workers < 1 or args.runs < 1 or args.noisy_runs < 1:
            ap.error('--workers, --runs and --noisy-runs need at least 1')
        rec = sweep(args)
        out = Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        tmp = out.with_suffix('.json.tmp')
        tmp.write_text(json.dumps(rec, indent=1) + '\n')
        tmp.replace(out)
        print(f'inekf_sweep: record {out}', file=sys.stderr)
    print(f"\nchosen: {rec['best']}  ({rec['rule']})\noverrides: {' '.join(rec['best_overrides'])}")
    if args.page:
        page = Path(args.page)
        page.parent.mkdir(parents=True, exist_ok=True)
        page.write_text(markdown(rec) + '\n')
        print(f'inekf_sweep: page {page}', file=sys.stderr)
    return 0


if __name__ == '__main__':
    sys.exit(main())
