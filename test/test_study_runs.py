"""The study's record log and execution loop (vslam_control.studies.runs): every run recorded once, resume after a cut
line, failed runs recorded with their error and counted, Ctrl-C leaves a resumable log, the scenario travels with the
task, an unreachable scheduler changes nothing. The real Dask cluster is test_study_cluster.py."""

import io
import json
import shutil
import signal
import socket
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

from conftest import Proc

import vslam_control.studies.task as task_mod
from vslam_control.cli import study as cli
from vslam_control.scenario.schema import load_scenario
from vslam_control.studies.cluster import check_fingerprints
from vslam_control.studies.runs import (
    LocalPool,
    Payload,
    Progress,
    RunLog,
    code_fingerprint,
    execute,
    portable_spec,
    run_record,
    scenario_files,
)
from vslam_control.studies.study import StudySpec, spec_dict
from vslam_control.studies.task import without_timing

ROOT = Path(__file__).resolve().parents[1]
STUDY = [sys.executable, '-m', 'vslam_control.cli.study']
# 8 runs of 3 simulated seconds (about 1.3 s each here)
SETTINGS = ['--runs', '4', '--estimators', 'hybrid', '--controllers', 'warped,paper', '--noise', 'none', '--duration',
            '3', '--square-start', '2']
TINY = [*SETTINGS, '--workers', '2']
TINY_SPEC = StudySpec(runs=4, estimators=('hybrid',), controllers=('warped', 'paper'), noise=('none',),
                      duration_s=3.0, square_start_s=2.0)


def _lines(path: Path) -> list[dict]:
    return [json.loads(x) for x in path.read_text().splitlines()[1:]]


def _by_key(spec, records) -> dict:
    out = {}
    for r in records:
        assert spec.task_key(r) not in out, f'{spec.task_key(r)} recorded twice'
        out[spec.task_key(r)] = json.dumps(without_timing(r))
    return out


# --------------------------------------------------------------------------- the record log
def _rec(run, **kw):
    return {'estimator': 'hybrid', 'controller': 'warped', 'noise': 'none', 'run': run, 'x': 0.1 + run, **kw}


def test_a_run_that_arrives_twice_is_recorded_once(tmp_path):
    log = RunLog.read(tmp_path / 'runs.jsonl', TINY_SPEC)
    log.begin()
    assert log.record(_rec(1)) and not log.record(_rec(1, x=9.0)) and log.record(_rec(2))
    log.close()
    lines = (tmp_path / 'runs.jsonl').read_text().splitlines()
    assert lines == [json.dumps({'spec': spec_dict(TINY_SPEC)}), json.dumps(_rec(1)), json.dumps(_rec(2))]
    assert log.duplicates == 1 and log.appended == 2


def test_resume_drops_a_cut_line_and_a_duplicate_with_a_warning(tmp_path):
    path = tmp_path / 'runs.jsonl'
    good = [json.dumps(_rec(1)), json.dumps(_rec(2, status='failed', error='E')), json.dumps(_rec(2)),
            json.dumps(_rec(1))]
    path.write_text('\n'.join([json.dumps({'spec': spec_dict(TINY_SPEC)}), *good]) + '\n' + json.dumps(_rec(3))[:20])
    log = RunLog.read(path, TINY_SPEC)
    warnings = log.warnings
    assert path.read_text().endswith(json.dumps(_rec(3))[:20])          # reading changes nothing
    assert [r['run'] for r in log.records] == [1, 2] and log.failed == []  # the success supersedes the failure
    assert any('cut short' in w and 'line 6' in w for w in warnings) and sum('twice' in w for w in warnings) == 2
    said = []
    log.begin(warn=said.append)
    assert said == warnings
    log.record(_rec(3))
    log.close()
    assert path.read_text().splitlines()[1:] == [good[0], good[2], json.dumps(_rec(3))]   # kept lines byte for byte


def test_failed_runs_are_kept_and_retry_failed_runs_them_again(tmp_path):
    path = tmp_path / 'runs.jsonl'
    path.write_text('\n'.join([json.dumps({'spec': spec_dict(TINY_SPEC)}), json.dumps(_rec(1)),
                               json.dumps(_rec(2, status='failed', error='E'))]) + '\n')
    kept = RunLog.read(path, TINY_SPEC)
    assert len(kept.failed) == 1 and ('hybrid', 'warped', 'none', 2) in kept.keys
    retry = RunLog.read(path, TINY_SPEC, retry_failed=True)
    assert retry.failed == [] and ('hybrid', 'warped', 'none', 2) not in retry.keys
    retry.begin()
    retry.close()
    assert len(path.read_text().splitlines()) == 2


def test_a_run_that_raises_is_a_failed_record_and_other_code_is_refused():
    spec = StudySpec(runs=1, overrides=('observer_node.k_o=-1',))          # the run cannot build its scenario
    rec = run_record(Payload(spec), ('hybrid', 'warped', 'none', 0))
    assert rec['status'] == 'failed' and rec['error'].startswith('ConfigError: observer_node.k_o')
    assert spec.task_key(rec) == ('hybrid', 'warped', 'none', 0)
    assert '_refused' in run_record(Payload(spec, fingerprint='0.0.0+other'), ('hybrid', 'warped', 'none', 0))
    ours = code_fingerprint()
    assert check_fingerprints({'tcp://a:1': ours, 'tcp://b:2': ours}, ours) is None
    why = check_fingerprints({'tcp://a:1': ours, 'tcp://b:2': '0.0.0+other'}, ours)
    assert 'tcp://b:2' in why and '0.0.0+other' in why and ours in why and '\n' not in why


def test_the_scenario_travels_with_the_task(tmp_path, monkeypatch):
    """A scenario and robot file the worker does not have: the task carries them, the worker runs from its copies."""
    src = tmp_path / 'mine'
    (src / 'arms').mkdir(parents=True)
    shutil.copy(ROOT / 'config' / 'robots' / 'long_arm.urdf', src / 'arms' / 'my_arm.urdf')
    text = (ROOT / 'config' / 'paper.yaml').read_text()
    assert 'robot_file: robots/long_arm.urdf' in text
    (src / 'custom.yaml').write_text(text.replace('robot_file: robots/long_arm.urdf', 'robot_file: arms/my_arm.urdf'))
    spec = StudySpec(config=str(src / 'custom.yaml'), runs=1)
    files = scenario_files(spec)
    assert files.robot_name == 'my_arm.urdf' and 'robot_file: arms/my_arm.urdf' in files.text
    shutil.rmtree(src)                                                     # gone on "the worker"
    monkeypatch.chdir(tmp_path)
    there = portable_spec(spec, files)
    scn = load_scenario(there.config, list(there.overrides))
    assert scn.name == 'custom' and scn.resolve(scn.value('/**', 'robot_file')).name == 'my_arm.urdf'


def test_progress_is_one_line_on_a_terminal_and_plain_lines_otherwise():
    class Tty(io.StringIO):
        def isatty(self):
            return True
    tty, plain = Tty(), io.StringIO()
    for stream in (tty, plain):
        p = Progress(10, stream, every_s=0.0)
        p.update(3, 1, 2, 4, 4)
        p.finish(9, 1, 0, 0, 10)
    assert tty.getvalue().count('\r\x1b[K') == 2 and tty.getvalue().endswith('\n')
    assert '3/10 done, 1 failed, 2 running, 4 pending' in tty.getvalue() and 'ETA' in tty.getvalue()
    assert plain.getvalue().count('\n') == 2 and '\r' not in plain.getvalue()


# --------------------------------------------------------------------------- the loop
@dataclass
class _Fake:
    estimator: str
    controller: str
    noise: str
    run: int
    value: float


class _TwiceBackend(LocalPool):
    """Threads instead of processes, and every result delivered twice (a second arrival of the same run)."""

    def __init__(self):
        super().__init__(2, executor=ThreadPoolExecutor)

    def submit(self, payload, task):
        super().submit(payload, task).result()        # the twin, first: reported to the loop like any arrival
        return super().submit(payload, task)


def test_execute_records_each_run_once_when_it_arrives_twice(tmp_path, monkeypatch):
    def fake(spec, e, c, n, i):
        if i == 1:
            raise RuntimeError('boom')
        return _Fake(e, c, n, i, 0.5 * i)
    monkeypatch.setattr(task_mod, 'run_task', fake)
    log = RunLog.read(tmp_path / 'runs.jsonl', TINY_SPEC)
    log.begin()
    backend = _TwiceBackend()
    backend.start()
    outcome = execute(TINY_SPEC, log, backend, stream=io.StringIO())
    backend.close()
    log.close()
    records = _lines(tmp_path / 'runs.jsonl')
    keys = [TINY_SPEC.task_key(r) for r in records]
    assert sorted(keys) == sorted(TINY_SPEC.tasks()) and len(set(keys)) == len(keys) == 8
    assert outcome.info['duplicate_arrivals'] == 8 and outcome.executed == 8
    failed = [r for r in records if r.get('status') == 'failed']
    assert [r['run'] for r in failed] == [1, 1] and failed[0]['error'] == 'RuntimeError: boom'


def test_failed_runs_are_counted_on_the_page_and_retried(tmp_path, monkeypatch):
    """Through the command (in this process, threads for workers): a run that raises is recorded as failed, the study
    still ends, the page counts it, exit 1; resumed with --retry-failed it is made and the study is whole."""
    real = task_mod.run_task

    def flaky(spec, *task):
        if task[-1] == 1:
            raise RuntimeError('the run broke')
        return real(spec, *task)
    monkeypatch.setattr(task_mod, 'run_task', flaky)
    monkeypatch.setattr(cli, '_backend', lambda args: LocalPool(args.workers, executor=ThreadPoolExecutor))
    out = tmp_path / 'study'
    args = ['--runs', '2', '--estimators', 'hybrid', '--controllers', 'warped', '--noise', 'none', '--duration', '3',
            '--square-start', '2', '--workers', '2', '--out', str(out)]
    assert cli.main([*args, '--page', str(out / 'page.md')]) == 1
    study = json.loads((out / 'study.json').read_text())
    assert study['failed_runs'] == [{'run': 'hybrid/warped/none/1', 'error': 'RuntimeError: the run broke'}]
    assert study['cells'][0]['runs'] == 1
    page = (out / 'page.md').read_text()
    assert '## Failed runs' in page and '1 run raised' in page and '| hybrid/warped/none/1 | RuntimeError' in page
    assert cli.main(args) == 1                                               # resumed: the failure is kept
    monkeypatch.setattr(task_mod, 'run_task', real)
    assert cli.main([*args, '--retry-failed']) == 0
    records = _lines(out / 'runs.jsonl')
    assert sorted(r['run'] for r in records) == [0, 1] and not any('status' in r for r in records)
    assert 'failed_runs' not in json.loads((out / 'study.json').read_text())


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(('127.0.0.1', 0))
        return s.getsockname()[1]


def test_an_unreachable_scheduler_is_one_line_and_leaves_the_log_as_it_was(tmp_path):
    out = tmp_path / 'study'
    out.mkdir()
    torn = json.dumps({'spec': spec_dict(TINY_SPEC)}) + '\n' + json.dumps(_rec(0))[:30]   # a resume would repair it
    (out / 'runs.jsonl').write_text(torn)
    addr = f'tcp://127.0.0.1:{_free_port()}'
    proc = subprocess.run([*STUDY, *SETTINGS, '--scheduler', addr, '--scheduler-timeout', '1', '--out', str(out)],
                          cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and len(proc.stderr.strip().splitlines()) == 1, proc.stderr
    assert addr in proc.stderr and '--scheduler' in proc.stderr
    assert (out / 'runs.jsonl').read_text() == torn and sorted(p.name for p in out.iterdir()) == ['runs.jsonl']
    both = subprocess.run([*STUDY, *TINY, '--scheduler', addr, '--out', str(tmp_path / 'x')], cwd=ROOT,
                          capture_output=True, text=True, timeout=120)
    assert both.returncode == 2 and '--workers' in both.stderr and not (tmp_path / 'x').exists()


# --------------------------------------------------------------------------- Ctrl-C
def test_ctrl_c_leaves_a_resumable_log(tmp_path):
    """A real SIGINT once two runs are recorded: exit 130, every line whole, nothing pending left running; the same
    command then finishes the study with the records an uninterrupted study makes."""
    out, ref = tmp_path / 'cut', tmp_path / 'ref'
    proc = Proc([*STUDY, *TINY, '--out', str(out)], cwd=ROOT)
    try:
        proc.wait_until(lambda: (out / 'runs.jsonl').is_file() and len(_lines(out / 'runs.jsonl')) >= 2,
                        'two records', timeout=120)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err
    assert 'interrupted' in err and 'the same command resumes' in err and 'Traceback' not in err
    before = _lines(out / 'runs.jsonl')                          # every line parses
    assert 2 <= len(before) < 8 and not (out / 'study.json').exists()
    resumed = subprocess.run([*STUDY, *TINY, '--out', str(out)], cwd=ROOT, capture_output=True, text=True,
                             timeout=300)
    assert resumed.returncode == 0 and f'({len(before)} done before)' in resumed.stderr, resumed.stderr
    whole = subprocess.run([*STUDY, *TINY, '--out', str(ref)], cwd=ROOT, capture_output=True, text=True,
                           timeout=300)
    assert whole.returncode == 0, whole.stderr
    assert _by_key(TINY_SPEC, _lines(out / 'runs.jsonl')) == _by_key(TINY_SPEC, _lines(ref / 'runs.jsonl'))


def test_a_second_ctrl_c_exits_at_once():
    """The first SIGINT only asks the loop to stop (it cancels, keeps what arrived); a second one exits with 130 at
    once, whatever the loop is waiting for."""
    code = ('import os, signal, threading\n'
            'from vslam_control.studies.runs import _Stop\n'
            'with _Stop() as stop:\n'
            '    os.kill(os.getpid(), signal.SIGINT)\n'
            '    assert stop.hit\n'
            '    print("first", flush=True)\n'
            '    os.kill(os.getpid(), signal.SIGINT)\n'
            '    threading.Event().wait(60)\n'
            'print("not reached", flush=True)\n')
    proc = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 130 and proc.stdout == 'first\n' and 'interrupted again' in proc.stderr, proc.stderr
