"""Study throughput on a Dask cluster with 1 and 2 workers, the per-task cost of the path, and a 100-worker estimate.

    python bench/study_scaling.py [--runs 10] [--duration 4] [--noop 2000] [--json bench/study_scaling.json]
                                  [--doc docs/benchmarks.md] [--no-local]

Starts a ``dask scheduler`` and ``dask worker`` processes (no nanny, one thread each) on localhost and runs the same
fixed study through the code ``vslam_study --scheduler`` uses (vslam_control.studies.runs.execute with
vslam_control.studies.cluster.DaskCluster, records appended to a runs.jsonl in a temporary folder) with 1, 2, 2 and
1 workers (ABBA: a drift of this shared machine's speed cancels in the means); for comparison the same on local
worker processes (``--workers 1`` and ``2``, same order). Workers are warmed up first (imports and one short closed
loop), so the numbers are steady-state runs per minute.

The per-task cost of the path is measured with a task that does nothing, through the same backend (keys, window,
``wait``, the record log): *latency* with the study's window on one worker (the time a run's result takes to come
back and be recorded, which the window hides behind the runs that are queued), *capacity* with a window of 1000 on
two workers (how many records per second the client and the scheduler can take at most). From those and the time a
run takes on one worker it estimates 100 workers (see :func:`estimate`).

``--exclusive`` measures while holding the machine-wide test lock of test/conftest.py exclusively (as a test marked
``alone``): test suites on this machine wait meanwhile, so they do not take the cores the workers are measured on
(other loads still can: the load average is recorded).

``--doc`` rewrites the study-scaling section of docs/benchmarks.md (between its markers; appended if absent) and
leaves the rest of the page alone. ``bench/run_all.py`` runs this with ``quick`` settings and renders the same
section. A benchmark, not a test: the numbers depend on the machine and its load (the 1-minute load average before
and after each measurement is in the JSON).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from contextlib import contextmanager, nullcontext
from pathlib import Path

DASK = str(Path(sys.executable).parent / 'dask')
BEGIN, END = '<!-- study_scaling: begin -->', '<!-- study_scaling: end -->'


# --------------------------------------------------------------------------- a cluster on localhost
class LocalDask:
    """A scheduler and worker processes started with the dask CLI; logs in a temporary folder."""

    def __init__(self, tmp: Path):
        self.tmp, self.procs, self.workers = tmp, [], []
        info = tmp / 'scheduler.json'
        self.procs.append(subprocess.Popen(
            [DASK, 'scheduler', '--host', '127.0.0.1', '--port', '0', '--no-dashboard', '--scheduler-file', str(info)],
            stdout=subprocess.DEVNULL, stderr=(tmp / 'scheduler.log').open('w'), cwd=tmp))
        deadline = time.monotonic() + 60
        while not info.is_file() or not info.read_text().strip():
            if time.monotonic() > deadline or self.procs[0].poll() is not None:
                raise RuntimeError('the scheduler did not start: ' + (tmp / 'scheduler.log').read_text()[-2000:])
            time.sleep(0.05)
        self.address = json.loads(info.read_text())['address']
        from distributed import Client

        self.client = Client(self.address, timeout=30, set_as_default=False)

    def resize(self, n: int) -> None:
        """Start or stop workers until ``n`` run (a new one warmed up: imports and one short closed loop)."""
        while len(self.workers) < n:
            k = len(self.procs)
            p = subprocess.Popen([DASK, 'worker', self.address, '--nworkers', '1', '--nthreads', '1', '--no-nanny',
                                  '--no-dashboard', '--name', f'w{k}'], stdout=subprocess.DEVNULL,
                                 stderr=(self.tmp / f'w{k}.log').open('w'), cwd=self.tmp)
            self.procs.append(p)
            self.workers.append(p)
            self.client.wait_for_workers(len(self.workers), timeout=120)
            self.client.run(_warm_up)
        while len(self.workers) > n:
            p = self.workers.pop()
            p.terminate()
            p.wait(timeout=30)
            deadline = time.monotonic() + 60
            while len(self.client.nthreads()) > len(self.workers) and time.monotonic() < deadline:
                time.sleep(0.05)

    def close(self) -> None:
        self.client.close()
        for p in reversed(self.procs):
            p.terminate()
        for p in self.procs:
            try:
                p.wait(timeout=30)
            except subprocess.TimeoutExpired:
                p.kill()


def _warm_up() -> str:
    """On a worker: the imports and one short closed loop, so the first measured run is not the first run."""
    from vslam_control.scenario.schema import load_scenario
    from vslam_control.world.offline_loop import run_closed_loop

    run_closed_loop(load_scenario('paper.yaml', ['simulator.duration_s=0.5']))
    return 'warm'


def _noop_record(payload, task) -> dict:
    """The cheapest task of the study's shape: the run's key fields only."""
    return dict(zip(payload.spec.key_fields(), task))


@contextmanager
def machine_lock():
    """The exclusive side of test/conftest.py's machine lock (turnstile first, then the lock)."""
    import fcntl

    d = Path(tempfile.gettempdir())
    with open(d / 'vslam_control_tests.turnstile', 'a') as gate, open(d / 'vslam_control_tests.lock', 'a') as lock:
        fcntl.flock(gate, fcntl.LOCK_EX)
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)
            fcntl.flock(gate, fcntl.LOCK_UN)


# --------------------------------------------------------------------------- measurements
def _load() -> float:
    return round(os.getloadavg()[0], 2)


def _study(spec, backend, tmp: Path, name: str) -> dict:
    import io

    from vslam_control.studies.runs import RunLog, execute

    d = tmp / name
    d.mkdir()
    log = RunLog.read(d / 'runs.jsonl', spec)
    log.begin()
    load0 = _load()
    try:
        out = execute(spec, log, backend, stream=io.StringIO())
    finally:
        log.close()
    assert out.executed == len(spec.tasks()) and not log.failed, (out, log.failed[:1])
    walls = [r['wall_s'] for r in log.records]
    return {'runs': out.executed, 'elapsed_s': round(out.elapsed_s, 2),
            'runs_per_min': round(60.0 * out.executed / out.elapsed_s, 2),
            'closed_loop_wall_s_median': round(sorted(walls)[len(walls) // 2], 3),
            # the share of the workers' time inside closed loops: what scheduling and recording leave to the runs
            'busy_fraction': round(sum(walls) / (out.info['workers'] * out.elapsed_s), 3),
            'load_average_1min': [load0, _load()]}


def measure(runs: int = 10, duration: float = 4.0, noop: int = 2000, local: bool = True) -> dict:
    import cloudpickle

    from vslam_control.studies.cluster import DaskCluster
    from vslam_control.studies.runs import LocalPool
    from vslam_control.studies.study import StudySpec

    if __name__ != '__main__':             # imported by run_all.py: the workers cannot import bench/ modules
        cloudpickle.register_pickle_by_value(sys.modules[__name__])
    spec = StudySpec(runs=runs, estimators=('hybrid',), controllers=('warped', 'paper'), noise=('none',),
                     duration_s=duration, square_start_s=duration - 1.0)
    res: dict = {'study': {'runs': len(spec.tasks()), 'duration_s': duration, 'cells': 'hybrid × warped, paper'},
                 'machine': {'cpus': os.cpu_count(), 'python': platform.python_version(),
                             'platform': platform.platform()}}

    class Noop(DaskCluster):
        def __init__(self, address, window=None):
            super().__init__(address)
            self._window = window

        def window(self):
            return self._window or super().window()

        def submit(self, payload, task):
            return self.track(self.client.submit(_noop_record, payload, task, key=self.key(task), retries=0))

    order = (1, 2, 2, 1)            # ABBA: a drift of the machine's speed during the run cancels in the means
    seen: dict[str, list[dict]] = {}

    def note(kind: str, n: int, m: dict) -> None:
        seen.setdefault(f'{kind}_{n}_workers', []).append(m)
        print(f"{kind}, {n} worker(s): {m['runs_per_min']:.1f} runs/min (load {m['load_average_1min']})", flush=True)

    with tempfile.TemporaryDirectory(prefix='study_scaling') as t:
        tmp = Path(t)
        cluster = LocalDask(tmp)
        try:
            for i, n in enumerate(order):
                cluster.resize(n)
                backend = DaskCluster(cluster.address)
                backend.start()
                try:
                    note('dask', n, _study(spec, backend, tmp, f'dask{i}'))
                finally:
                    backend.close()
            nspec = StudySpec(runs=noop // 2, estimators=('hybrid',), controllers=('warped', 'paper'), noise=('none',))
            for label, n, window in (('overhead_latency', 1, None), ('overhead_capacity', 2, 1000)):
                cluster.resize(n)
                backend = Noop(cluster.address, window=window)
                backend.start()
                try:
                    res[label] = {**_study_noop(nspec, backend, tmp, label), 'window': window or 2 * n + 2,
                                  'workers': n}
                finally:
                    backend.close()
                print(f"{label}: {res[label]['ms_per_task']:.2f} ms per task", flush=True)
        finally:
            cluster.close()
        if local:
            for i, n in enumerate(order):
                pool = LocalPool(n)
                pool.start()
                try:
                    note('local', n, _study(spec, pool, tmp, f'local{i}'))
                finally:
                    pool.close()
    for key, ms in seen.items():
        res[key] = {'runs_per_min': round(sum(m['runs_per_min'] for m in ms) / len(ms), 2),
                    'closed_loop_wall_s_median': round(sorted(m['closed_loop_wall_s_median'] for m in ms)[len(ms) // 2],
                                                       3),
                    'load_average_1min': [ms[0]['load_average_1min'][0], ms[-1]['load_average_1min'][1]],
                    'busy_fraction': round(sum(m['busy_fraction'] for m in ms) / len(ms), 3),
                    'spread': round(max(m['runs_per_min'] for m in ms) / min(m['runs_per_min'] for m in ms) - 1, 3),
                    'measurements': ms}
    res['dask_ratio_2_over_1'] = round(res['dask_2_workers']['runs_per_min'] / res['dask_1_workers']['runs_per_min'],
                                       3)
    if local:
        res['local_ratio_2_over_1'] = round(res['local_2_workers']['runs_per_min']
                                            / res['local_1_workers']['runs_per_min'], 3)
    res['estimate_100_workers'] = estimate(res)
    return res


def _study_noop(spec, backend, tmp: Path, name: str) -> dict:
    import io

    from vslam_control.studies.runs import RunLog, execute

    d = tmp / name
    d.mkdir()
    log = RunLog.read(d / 'runs.jsonl', spec)
    log.begin()
    try:
        out = execute(spec, log, backend, stream=io.StringIO())
    finally:
        log.close()
    assert out.executed == len(spec.tasks())
    return {'tasks': out.executed, 'elapsed_s': round(out.elapsed_s, 3),
            'ms_per_task': round(1e3 * out.elapsed_s / out.executed, 3),
            'tasks_per_s': round(out.executed / out.elapsed_s, 1)}


def estimate(res: dict, workers: int = 100) -> dict:
    """Runs per minute with ``workers`` workers of this machine's speed, one thread each.

    A worker makes a run in T = 60 / (runs/min with one Dask worker) seconds, the per-task cost of the path included
    (with the study's window a worker's next run is already queued on it, so the latency L of a result is hidden;
    counted in full, it would cost a factor T / (T + L)). W workers want W / T records per second; the client and the
    scheduler take at most C (the no-op capacity). So: runs/min = 60 · min(W / T · T / (T + L), C), and the number of
    workers at which the client becomes the limit is C · T."""
    t = 60.0 / res['dask_1_workers']['runs_per_min']
    lat = res['overhead_latency']['ms_per_task'] / 1e3
    cap = res['overhead_capacity']['tasks_per_s']
    per_worker = 60.0 / t
    ideal = workers * per_worker
    worst = ideal * t / (t + lat)
    # The committed study (docs/study): 3,600 runs of 10 s simulated in about an hour with 2 local workers (README).
    committed_run_s = 60.0 * 60.0 * 2 / 3600
    committed_rate = min(workers * 60.0 / committed_run_s, 60.0 * cap)
    return {'workers': workers, 'run_s_one_worker': round(t, 3), 'latency_s': round(lat, 4),
            'capacity_tasks_per_s': cap, 'runs_per_min': round(min(worst, 60.0 * cap), 0),
            'runs_per_min_ideal': round(ideal, 0), 'efficiency_latency_counted': round(t / (t + lat), 4),
            'client_limit_workers': int(cap * t), 'committed_run_s': committed_run_s,
            'committed_runs_per_min': round(committed_rate, 0),
            'committed_study_minutes': round(3600 / committed_rate, 1),
            'committed_100x_hours': round(360000 / committed_rate / 60.0, 1),
            'committed_records_per_s': round(committed_rate / 60.0, 1)}


# --------------------------------------------------------------------------- the page section
def page_section(r: dict) -> str:
    d1, d2 = r['dask_1_workers'], r['dask_2_workers']
    e, lat, cap = r['estimate_100_workers'], r['overhead_latency'], r['overhead_capacity']
    lines = [BEGIN, '## Studies on a Dask cluster (issue 17)', '',
             f"`python bench/study_scaling.py{' --exclusive' if r.get('exclusive') else ''}` on this machine "
             f"({r['machine']['cpus']} CPUs, shared with other jobs): "
             f"a `dask scheduler` and `dask worker --nthreads 1 --no-nanny` processes on localhost, the same "
             f"{r['study']['runs']}-run study ({r['study']['cells']}, {r['study']['duration_s']:g} s simulated per "
             'run) through the code of `vslam_study --scheduler`, workers warmed up; measured with 1, 2, 2, 1 workers '
             'in that order (means of the two; each: '
             + '; '.join(f"{kind} {n}: " + ', '.join(f"{m['runs_per_min']:.1f}" for m in r[f'{kind}_{n}_workers']
                                                      .get('measurements', []))
                         for kind in ('dask', 'local') for n in (1, 2) if f'{kind}_{n}_workers' in r)
             + ' runs/min).', '',
             '| backend | workers | runs/min | ratio to 1 worker | median closed-loop wall per run [s] | '
             'load average before, after |', '|---|---|---|---|---|---|']
    for kind in ('dask', 'local'):
        if f'{kind}_1_workers' not in r:
            continue
        for n in (1, 2):
            m = r[f'{kind}_{n}_workers']
            ratio = m['runs_per_min'] / r[f'{kind}_1_workers']['runs_per_min']
            lines.append(f"| {'Dask cluster' if kind == 'dask' else 'local processes'} | {n} | "
                         f"{m['runs_per_min']:.1f} | {ratio:.2f} | {m['closed_loop_wall_s_median']:.2f} | "
                         f"{m['load_average_1min'][0]:.2f}, {m['load_average_1min'][1]:.2f} |")
    ratio = r['dask_ratio_2_over_1']
    kinds = [k for k in ('dask', 'local') if f'{k}_1_workers' in r]
    spread = max(r[f'{k}_{n}_workers']['spread'] for k in kinds for n in (1, 2))
    busy = '; '.join(f"{'Dask' if k == 'dask' else 'local'} {r[f'{k}_1_workers']['busy_fraction']:.2f} with one "
                     f"worker, {r[f'{k}_2_workers']['busy_fraction']:.2f} with two" for k in kinds)
    lines += ['', f"Ratio 2 workers / 1 worker on the cluster: **{ratio:.2f}** (target ≥ 1.8: "
              + ('met' if ratio >= 1.8 else '**not met**') + ')'
              + (f"; local processes {r['local_ratio_2_over_1']:.2f} in the same run" if 'local_ratio_2_over_1' in r
                 else '') + '. '
              f"The two measurements of one setting differ by up to {100 * spread:.0f} % and the closed-loop wall time "
              f"of one run (median) was {d1['closed_loop_wall_s_median']:.2f} s in the 1-worker measurements against "
              f"{d2['closed_loop_wall_s_median']:.2f} s in the 2-worker ones: the speed of this shared VM drifts with "
              'the other jobs on it (load averages above), so one ratio carries that drift. What the scheduling '
              'itself costs shows in the *busy fraction*, the share of the workers\' time spent inside closed '
              f"loops (the runs' closed-loop wall times over workers × elapsed; the rest of a run, its draw and "
              f"scenario, the metrics, is outside): {busy}.", '',
              f"Per-task cost of the path (a no-op task through the same backend, keys, window and record log): "
              f"**{lat['ms_per_task']:.2f} ms** per task with the study's window on one worker "
              f"({lat['tasks']} tasks, the round trip client → scheduler → worker → client and the record written), "
              f"and a capacity of **{cap['tasks_per_s']:.0f} records/s** with a window of {cap['window']} on two "
              f"workers ({cap['ms_per_task']:.2f} ms per task: client, scheduler and worker on these two cores).", '',
              f"**Estimate for {e['workers']} workers** (`estimate` in bench/study_scaling.py). Each worker is a "
              'process of its own with its next run already queued on it (the window), so the workers do not wait '
              'on one another and W workers make W / T runs per second as long as the client and the scheduler keep '
              f"up; T = {e['run_s_one_worker']:.2f} s per run here (one worker, these "
              f"{r['study']['duration_s']:g} s runs). {e['workers']} workers want "
              f"{e['workers'] / e['run_s_one_worker']:.0f} records/s; the client and the scheduler took up to "
              f"{e['capacity_tasks_per_s']:.0f}/s here while sharing two cores with the workers and other jobs (the "
              'Dask documentation puts the overhead of a task at 200 µs to 1 ms, one to five thousand tasks/s for a '
              'scheduler on a core of its own), so they would be the limit only beyond about '
              f"{e['client_limit_workers']} workers of this run length. The latency of a result "
              f"({1e3 * e['latency_s']:.1f} ms) is hidden by the queued runs; counted in full it would cost "
              f"{100 * (1 - e['efficiency_latency_counted']):.1f} %. So: about **{e['runs_per_min']:.0f} runs/min** "
              f"with {e['workers']} workers as fast as this machine's cores were in this run. For the committed "
              f"study's runs (10 s simulated; 3,600 runs in about an hour on 2 workers, {e['committed_run_s']:.1f} s "
              f"per run): about {e['committed_runs_per_min']:.0f} runs/min, the committed study in "
              f"{e['committed_study_minutes']:.1f} min and one 100× larger (360,000 runs) in "
              f"{e['committed_100x_hours']:.1f} h, at {e['committed_records_per_s']:.0f} records/s, within the "
              'capacity measured here. Beyond the client\'s limit a task would have to carry several runs (not done: '
              'one run per task keeps what a lost worker costs to one run).',
              END]
    return '\n'.join(lines)


def write_doc(doc: Path, section: str, begin: str = BEGIN, end: str = END) -> None:
    """``section`` (which starts with ``begin`` and ends with ``end``) in place of the page's, or appended."""
    text = doc.read_text() if doc.is_file() else ''
    if begin in text and end in text:
        head, rest = text.split(begin, 1)
        text = head + section + rest.split(end, 1)[1]
    else:
        text = text.rstrip('\n') + '\n\n' + section + '\n'
    doc.write_text(text)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument('--runs', type=int, default=10, help='runs per cell (2 cells; default: %(default)s)')
    ap.add_argument('--duration', type=float, default=4.0, help='simulated seconds per run (default: %(default)s)')
    ap.add_argument('--noop', type=int, default=2000, help='no-op tasks per overhead measurement')
    ap.add_argument('--no-local', action='store_true', help='skip the local-process comparison')
    ap.add_argument('--exclusive', action='store_true', help='hold the machine-wide test lock while measuring')
    ap.add_argument('--json', default=str(Path(__file__).resolve().parent / 'study_scaling.json'))
    ap.add_argument('--doc', default=None, help='rewrite the study-scaling section of this page')
    args = ap.parse_args()
    with machine_lock() if args.exclusive else nullcontext():
        res = measure(args.runs, args.duration, args.noop, local=not args.no_local)
    res['exclusive'] = args.exclusive
    Path(args.json).write_text(json.dumps(res, indent=2) + '\n')
    section = page_section(res)
    if args.doc:
        write_doc(Path(args.doc), section)
    print(section)
    return 0


if __name__ == '__main__':
    sys.exit(main())
