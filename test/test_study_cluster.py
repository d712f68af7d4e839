"""vslam_study on a real Dask cluster on localhost: a ``dask scheduler`` and two ``dask worker`` processes (the CLI
that ``distributed`` installs), one of them SIGKILLed in the middle of a study; Ctrl-C on a cluster study.

The workers run without a nanny (``--no-nanny``): the worker process is then the whole worker, and SIGKILL of it is
a worker the cluster loses for good (its connection drops, the scheduler removes it and gives its tasks to the
other). With a nanny, killing the worker process only restarts it, and killing the nanny leaves its worker child to
notice on its own; neither is the lost machine the test is about.

Checked: the study completes (exit 0); every run is recorded exactly once; the records, and the study.json cells, are
those of the same study made by local worker processes (apart from the wall-clock fields, task.TIMING_FIELDS:
compared as the JSON text of everything else); and the fault happened: records before the kill < all, the client saw
the worker leave, and the scheduler counted tasks that were running on the lost worker (``suspicious``).
"""

import json
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import Proc

from vslam_control.studies.study import StudySpec
from vslam_control.studies.task import without_timing

pytestmark = pytest.mark.alone       # a scheduler, two workers and a study at once

ROOT = Path(__file__).resolve().parents[1]
STUDY = [sys.executable, '-m', 'vslam_control.cli.study']
DASK = str(Path(sys.executable).parent / 'dask')
# 12 runs of 3 simulated seconds (about 1.3 s each here, so the kill comes with most of the study to go)
SETTINGS = ['--runs', '6', '--estimators', 'hybrid', '--controllers', 'warped,paper', '--noise', 'none', '--duration',
            '3', '--square-start', '2']
SPEC = StudySpec(runs=6, estimators=('hybrid',), controllers=('warped', 'paper'), noise=('none',), duration_s=3.0,
                 square_start_s=2.0)
N = 12


def _records(out: Path) -> list[dict]:
    return [json.loads(x) for x in (out / 'runs.jsonl').read_text().splitlines()[1:]]


def _by_key(records: list[dict]) -> dict:
    out = {}
    for r in records:
        assert SPEC.task_key(r) not in out, f'{SPEC.task_key(r)} recorded twice'
        out[SPEC.task_key(r)] = json.dumps(without_timing(r))
    return out


def _cells_text(out: Path) -> str:
    cells = json.loads((out / 'study.json').read_text())['cells']
    return json.dumps([without_timing(c) for c in cells], indent=2)


@pytest.fixture(scope='module')
def local_study(tmp_path_factory):
    """The reference: the same study on local worker processes."""
    out = tmp_path_factory.mktemp('local') / 'study'
    proc = subprocess.run([*STUDY, *SETTINGS, '--workers', '2', '--out', str(out)], cwd=ROOT, capture_output=True,
                          text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    return out


@pytest.fixture(scope='module')
def cluster(tmp_path_factory):
    """A scheduler and two workers (no nanny), started from a directory without the source tree."""
    cwd = tmp_path_factory.mktemp('cluster')
    procs = []
    try:
        sched = Proc([DASK, 'scheduler', '--host', '127.0.0.1', '--port', '0', '--no-dashboard'], cwd=cwd)
        procs.append(sched)
        addr = re.search(r'tcp://[\d.]+:\d+', sched.wait_for_line('Scheduler at:', timeout=60)).group(0)
        workers = {}
        for name in ('w1', 'w2'):
            w = Proc([DASK, 'worker', addr, '--nworkers', '1', '--nthreads', '1', '--no-nanny', '--no-dashboard',
                      '--name', name], cwd=cwd)
            procs.append(w)
            workers[name] = w
        for w in workers.values():
            w.wait_for_line('Registered to:', timeout=60)
        yield addr, sched, workers
    finally:
        for p in reversed(procs):
            if p.poll() is None:
                p.kill()
            p.communicate(timeout=30)


def _count(out: Path) -> int:
    return len(_records(out)) if (out / 'runs.jsonl').is_file() else 0


def _on_scheduler(addr: str, fn):
    from distributed import Client

    with Client(addr, timeout=30, set_as_default=False) as client:
        return client.run_on_scheduler(fn)


def _poll_scheduler(addr: str, fn, done, timeout: float = 60.0):
    """fn(scheduler) polled until done(value) (a value the scheduler reaches by itself, soon), or the time runs out."""
    from distributed import Client

    deadline = time.monotonic() + timeout
    with Client(addr, timeout=30, set_as_default=False) as client:
        while not done(value := client.run_on_scheduler(fn)) and time.monotonic() < deadline:
            time.sleep(0.05)
    return value


def test_a_study_survives_a_lost_worker_with_every_run_once_and_the_local_records(cluster, local_study, tmp_path):
    addr, sched, workers = cluster
    out = tmp_path / 'study'
    study = Proc([*STUDY, *SETTINGS, '--scheduler', addr, '--out', str(out)], cwd=ROOT)
    try:
        study.wait_until(lambda: _count(out) >= 2, 'two records', timeout=180)
        before = _count(out)
        workers['w2'].kill()                                             # SIGKILL: the worker is gone for good
        workers['w2'].communicate(timeout=30)
        _, err = study.communicate(timeout=300)
    finally:
        if study.poll() is None:
            study.kill()
    assert study.returncode == 0, err
    # the fault happened in the middle, and was seen by the client and the scheduler
    assert workers['w2'].returncode == -signal.SIGKILL and 2 <= before < N
    assert 'left the cluster' in err
    execution = json.loads((out / 'study.json').read_text())['execution']
    assert execution['workers_lost'] == 1 and execution['workers_seen'] == 2
    sched.wait_for_line('Remove worker', timeout=30)
    suspicious = _on_scheduler(addr, lambda dask_scheduler: sum(p.suspicious
                                                               for p in dask_scheduler.task_prefixes.values()))
    assert suspicious >= 1                          # a run was in progress on the lost worker and was made again
    # every run exactly once, the local study's records and cells
    records = _records(out)
    assert len(records) == N and sorted(_by_key(records)) == sorted(SPEC.tasks())
    assert _by_key(records) == _by_key(_records(local_study))
    assert _cells_text(out) == _cells_text(local_study)


def test_ctrl_c_cancels_the_cluster_tasks_and_the_study_resumes(cluster, local_study, tmp_path):
    addr, _, _ = cluster
    out = tmp_path / 'study'
    study = Proc([*STUDY, *SETTINGS, '--scheduler', addr, '--out', str(out)], cwd=ROOT)
    try:
        study.wait_until(lambda: _count(out) >= 1, 'a record', timeout=180)
        study.send_signal(signal.SIGINT)
        _, err = study.communicate(timeout=60)
    finally:
        if study.poll() is None:
            study.kill()
    assert study.returncode == 130, err
    assert 'the same command resumes' in err and 'Traceback' not in err
    before = _records(out)
    assert 1 <= len(before) < N
    # nothing of the study is left on the scheduler (the client cancelled its pending tasks); polled, not slept
    assert _poll_scheduler(addr, lambda dask_scheduler: len(dask_scheduler.tasks), lambda n: n == 0) == 0
    resumed = subprocess.run([*STUDY, *SETTINGS, '--scheduler', addr, '--out', str(out)], cwd=ROOT,
                             capture_output=True, text=True, timeout=300)
    assert resumed.returncode == 0 and f'({len(before)} done before)' in resumed.stderr, resumed.stderr
    assert _by_key(_records(out)) == _by_key(_records(local_study))


def test_workers_with_other_code_are_refused_at_start_up(cluster):
    """The start-up check asks the real workers for their code (Client.run): a client whose code differs is refused
    with one line naming a worker, before anything is submitted."""
    from vslam_control.errors import ConfigError
    from vslam_control.studies.cluster import DaskCluster

    addr, _, workers = cluster
    backend = DaskCluster(addr)
    ours = backend.fingerprint
    backend.fingerprint = '0.0.0+not-this-code'
    with pytest.raises(ConfigError) as exc:
        backend.start()
    text = str(exc.value)
    assert '--scheduler' in text and 'tcp://127.0.0.1:' in text and ours in text and '\n' not in text
    assert backend.client is None                                   # closed again
    same = DaskCluster(addr)
    same.start()                                                    # the same code: accepted
    try:
        assert same.workers
    finally:
        same.close()
