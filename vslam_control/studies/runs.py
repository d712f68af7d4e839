"""Running a study's runs and recording each exactly once: the record log, the task, the loop, progress, Ctrl-C.

``vslam_study`` runs the tasks of a :class:`~vslam_control.studies.study.StudySpec` on a *backend*: local worker
processes (:class:`LocalPool`, the default) or a Dask cluster (:class:`vslam_control.studies.cluster.DaskCluster`,
``--scheduler``). Both go through :func:`execute` and :class:`RunLog`, so recording, exactly-once, failures and
resume are one code path:

* **The task** is :func:`run_record` (module level, so a Dask worker imports it from the installed package): it gets
  the spec and the scenario as data (:class:`Payload`: the scenario file and its robot file travel with the task, so a
  worker needs only the package), makes one run and returns its record. A run that raises becomes a record with
  ``status: failed`` and its error: the exception never leaves the task, so Dask never retries it.
* **The record log** ``DIR/runs.jsonl`` (:class:`RunLog`): a header ``{"spec": ...}``, then one JSON line per run,
  appended by the client as the run arrives with one ``write`` of the whole line. A run is keyed by its identity
  (:meth:`StudySpec.task_key`: cell and run index); a key already in the log is not written again (a run a lost
  worker's retry or a second arrival brings back). On resume the keys in the log are skipped; a line cut short (a
  killed client) is dropped with a warning and its run made again; ``--retry-failed`` runs the failed ones again.
* **Progress**: one updating line on a terminal (done, failed, running, pending, runs/min, ETA), a plain line every
  30 s otherwise. **Ctrl-C** (or SIGTERM) cancels what is pending, keeps what arrived and returns 130; a second one
  exits at once.

A record depends only on (spec, cell, run): the same bytes from a local process and from a Dask worker, apart from
the wall-clock fields (``task.TIMING_FIELDS``).
"""

from __future__ import annotations

import hashlib
import json
import os
import queue
import signal
import sys
import tempfile
import threading
import time
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import asdict, dataclass, field, replace
from functools import lru_cache
from pathlib import Path

from vslam_control.errors import ConfigError
from vslam_control.studies.study import StudySpec, spec_dict

FAILED = 'failed'
#: A record of a run that raised: the key fields, ``status`` and ``error``.
FAILED_FIELDS = ('status', 'error')


class StudyAborted(RuntimeError):
    """The study cannot go on (a worker with other code, a lost scheduler, a broken pool): what arrived is kept."""


def is_failed(record: dict) -> bool:
    return record.get('status') == FAILED


# --------------------------------------------------------------------------- the task (runs on a worker)
@dataclass(frozen=True)
class ScenarioFiles:
    """The scenario file and the robot file it names, as text: what a worker needs besides the package."""

    name: str            # the scenario's file name (its stem is the scenario's name)
    text: str
    robot_name: str      # the robot file's name
    robot_text: str

    @property
    def digest(self) -> str:
        h = hashlib.sha256()
        for part in (self.name, self.text, self.robot_name, self.robot_text):
            h.update(part.encode())
            h.update(b'\0')
        return h.hexdigest()[:16]


def scenario_files(spec: StudySpec) -> ScenarioFiles:
    """Read the study's scenario and robot file here (the client), to send them with every task."""
    from vslam_control.scenario.schema import SHARED, load_scenario, resolve_data_file

    path = resolve_data_file(spec.config)
    scn = load_scenario(spec.config, list(spec.overrides))
    robot = scn.resolve(scn.value(SHARED, 'robot_file'))
    return ScenarioFiles(path.name, path.read_text(), robot.name, robot.read_text())


@lru_cache(maxsize=8)
def _materialised(files: ScenarioFiles) -> tuple[str, str]:
    """The worker's copies of the scenario and robot files (written once per host and content)."""
    d = Path(tempfile.gettempdir()) / f'vslam_study-{os.getuid()}' / files.digest
    d.mkdir(parents=True, exist_ok=True)
    out = []
    for name, text in ((files.name, files.text), (files.robot_name, files.robot_text)):
        target = d / name
        if not target.is_file() or target.read_text() != text:
            tmp = d / f'.{name}.{os.getpid()}.{threading.get_ident()}'
            tmp.write_text(text)
            tmp.replace(target)          # atomic: other worker processes on this host may write the same file
        out.append(str(target))
    return out[0], out[1]


def portable_spec(spec: StudySpec, files: ScenarioFiles | None) -> StudySpec:
    """The spec as the worker runs it: the scenario and robot file from the task's copies (None: as given)."""
    if files is None:
        return spec
    scenario, robot = _materialised(files)
    return replace(spec, config=scenario, overrides=(*spec.overrides, f'/**.robot_file={robot}'))


@lru_cache(maxsize=1)
def code_fingerprint() -> str:
    """The package's version and a hash of its Python sources: workers must run the client's code."""
    from vslam_control import __version__

    root = Path(__file__).resolve().parents[1]          # the whole package, not only studies/
    h = hashlib.sha256(__version__.encode())
    for p in sorted(root.rglob('*.py')):
        if '__pycache__' in p.parts:
            continue
        h.update(p.relative_to(root).as_posix().encode() + b'\0' + p.read_bytes() + b'\0')
    return f'{__version__}+{h.hexdigest()[:12]}'


@dataclass(frozen=True)
class Payload:
    """What every task carries besides its cell and run: the spec, the scenario files, the client's code."""

    spec: StudySpec
    files: ScenarioFiles | None = None
    fingerprint: str | None = None        # None: no check (local worker processes fork the client)


def failed_record(spec: StudySpec, task: tuple, error: str) -> dict:
    return {**dict(zip(spec.key_fields(), task)), 'status': FAILED, 'error': error}


def run_record(payload: Payload, task: tuple) -> dict:
    """One run of the study: its record, or a failed record with the error (never an exception).

    A worker whose code differs from the client's returns ``{'_refused': ...}``: the client stops the study."""
    from vslam_control.studies.task import run_task

    spec = payload.spec
    if payload.fingerprint is not None and payload.fingerprint != code_fingerprint():
        return {'_refused': f'a worker (pid {os.getpid()}) runs vslam_control {code_fingerprint()}, the client '
                            f'{payload.fingerprint}: install the same version on every worker'}
    try:
        return asdict(run_task(portable_spec(spec, payload.files), *task))
    except Exception as exc:                                 # noqa: BLE001  (any error of the run is its record)
        return failed_record(spec, task, f'{type(exc).__name__}: {exc}')


# --------------------------------------------------------------------------- the record log
def _warn(msg: str) -> None:
    print(f'vslam_study: warning: {msg}', file=sys.stderr)


class RunLog:
    """``runs.jsonl``: every run once, keyed by :meth:`StudySpec.task_key`.

    :meth:`read` only reads (and refuses a study with other settings); :meth:`begin` then writes what the reading
    decided (the header of a new log, or the log without its cut-short line, duplicates and, with ``retry_failed``,
    failed runs) and opens it for appending."""

    def __init__(self, path: Path, spec: StudySpec):
        self.path, self.spec = Path(path), spec
        self.header = json.dumps({'spec': spec_dict(spec)})
        self.records: list[dict] = []        # finished runs, in the order they were recorded
        self.failed: list[dict] = []         # runs that raised (status: failed)
        self._lines: list[str] = []          # the kept lines as read (rewritten byte for byte on a repair)
        self._keys: set[tuple] = set()
        self._rewrite = True                 # a new log: the header is written
        self._fd: int | None = None
        self.duplicates = 0                  # arrivals of a key already recorded (not written)
        self.appended = 0                    # lines this invocation wrote
        self.warnings: list[str] = []        # what reading found (a cut line, a duplicate), said by begin()

    @classmethod
    def read(cls, path: Path, spec: StudySpec, retry_failed: bool = False) -> RunLog:
        log = cls(path, spec)
        warn = log.warnings.append           # said by begin(): nothing is said or changed before the backend is up
        if not log.path.is_file():
            return log
        text = log.path.read_text()
        lines = text.split('\n')
        complete = lines[:-1]                 # the last piece has no newline: empty, or a line cut short
        if lines[-1]:
            complete.append(lines[-1])
        if not complete or (len(complete) == 1 and lines[-1]):
            return log                        # empty, or only a header cut short: a new log
        try:
            head = json.loads(complete[0])
        except ValueError:
            head = {}
        if not isinstance(head, dict) or head.get('spec') != spec_dict(spec):
            raise ConfigError('--out', f'{log.path.parent} holds a study with other settings; choose another --out')
        by_key: dict[tuple, tuple[dict, str]] = {}
        repair = not text.endswith('\n')
        for n, line in enumerate(complete[1:], start=2):
            try:
                rec = json.loads(line)
                key = spec.task_key(rec)
            except (ValueError, KeyError, TypeError):
                cut = n == len(complete) and not text.endswith('\n')
                warn(f'{log.path}: line {n} is ' + ('cut short (a killed study?)' if cut else 'not a record')
                     + ': dropped, its run is made again')
                repair = True
                continue
            if key in by_key:
                if is_failed(by_key[key][0]) and not is_failed(rec):
                    by_key[key] = (rec, line)     # a success supersedes a failure of the same run
                warn(f'{log.path}: line {n}: run {"/".join(map(str, key))} is recorded twice: kept once')
                repair = True
                continue
            by_key[key] = (rec, line)
        if retry_failed and any(is_failed(r) for r, _ in by_key.values()):
            by_key = {k: v for k, v in by_key.items() if not is_failed(v[0])}
            repair = True
        log._rewrite = repair
        for key, (rec, line) in by_key.items():
            log._keys.add(key)
            (log.failed if is_failed(rec) else log.records).append(rec)
            log._lines.append(line)
        return log

    @property
    def keys(self) -> set[tuple]:
        return set(self._keys)

    def begin(self, warn=_warn) -> None:
        """Say and write what :meth:`read` decided, then open the log for appending."""
        for w in self.warnings:
            warn(w)
        if self._rewrite:
            tmp = self.path.with_suffix('.jsonl.tmp')
            tmp.write_text(''.join(x + '\n' for x in [self.header, *self._lines]))
            tmp.replace(self.path)
        self._fd = os.open(self.path, os.O_WRONLY | os.O_APPEND)

    def record(self, rec: dict) -> bool:
        """Append a run's record as one whole line, unless its key is already in the log (then False)."""
        key = self.spec.task_key(rec)
        if key in self._keys:
            self.duplicates += 1
            return False
        data = (json.dumps(rec) + '\n').encode()
        view = memoryview(data)
        while view:                           # one write; the loop only covers a short write (disk full, ...)
            view = view[os.write(self._fd, view):]
        self._keys.add(key)
        (self.failed if is_failed(rec) else self.records).append(rec)
        self.appended += 1
        return True

    def close(self) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None


# --------------------------------------------------------------------------- backends
def _worker_signals() -> None:
    """A local worker: Ctrl-C is the client's (it stops the workers itself); SIGTERM ends the worker (not the
    client's handler, which a forked worker would otherwise inherit)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)


class Arrivals:
    """The futures a backend hands out, in the order they finish: each reports itself (``add_done_callback``, a
    concurrent.futures and a Dask future alike) to a queue the loop reads, so an arrival costs O(1) whatever the
    number in flight."""

    def __init__(self):
        self._done: queue.SimpleQueue = queue.SimpleQueue()

    def track(self, fut):
        fut.add_done_callback(self._done.put)
        return fut

    def wait(self, timeout: float) -> list:
        """The futures finished since the last call; waits up to ``timeout`` for the first."""
        try:
            out = [self._done.get(timeout=timeout)]
        except queue.Empty:
            return []
        while True:
            try:
                out.append(self._done.get_nowait())
            except queue.Empty:
                return out


class LocalPool(Arrivals):
    """Worker processes on this machine (``--workers K``)."""

    def __init__(self, workers: int, executor=ProcessPoolExecutor):
        super().__init__()
        self.workers, self._executor_cls, self.pool = workers, executor, None

    def describe(self) -> str:
        return f'{self.workers} workers'

    def start(self) -> None:
        kw = {'initializer': _worker_signals} if self._executor_cls is ProcessPoolExecutor else {}
        self.pool = self._executor_cls(max_workers=self.workers, **kw)

    def payload(self, spec: StudySpec) -> Payload:
        return Payload(spec, scenario_files(spec))

    def window(self) -> int:
        return 2 * self.workers

    def submit(self, payload: Payload, task: tuple):
        return self.track(self.pool.submit(run_record, payload, task))

    def result(self, fut, spec: StudySpec, task: tuple) -> dict:
        try:
            return fut.result()
        except BrokenProcessPool as exc:
            raise StudyAborted(f'a worker process died ({exc})') from None

    def running(self, futures) -> int:
        return min(sum(f.running() for f in futures), self.workers)

    def tick(self) -> list[str]:
        return []

    def cancel(self, futures) -> None:
        for f in futures:
            f.cancel()
        self.close(terminate=True)

    def close(self, terminate: bool = False) -> None:
        if self.pool is None:
            return
        procs = list((getattr(self.pool, '_processes', None) or {}).values()) if terminate else []
        self.pool.shutdown(wait=not terminate, cancel_futures=terminate)
        for p in procs:                       # the runs in progress: not waited for (Ctrl-C)
            if p.is_alive():
                p.terminate()
        for p in procs:
            p.join(timeout=10)
        self.pool = None

    def info(self) -> dict:
        return {'workers': self.workers}


# --------------------------------------------------------------------------- progress and signals
def _duration(s: float) -> str:
    if s < 90:
        return f'{s:.0f} s'
    if s < 5400:
        return f'{s / 60:.0f} min'
    return f'{s / 3600:.1f} h'


class Progress:
    """done / failed / running / pending, runs per minute, ETA: one line rewritten in place on a terminal, a plain
    line every ``every_s`` otherwise."""

    def __init__(self, total: int, stream=None, every_s: float = 30.0):
        self.total, self.stream = total, stream or sys.stderr
        self.tty = bool(getattr(self.stream, 'isatty', lambda: False)())
        self.every_s = 0.5 if self.tty else every_s
        self.t0 = time.monotonic()
        self._last = -1e9 if self.tty else self.t0       # plain lines: the first after every_s
        self._shown = False

    def line(self, done: int, failed: int, running: int, pending: int, new: int) -> str:
        elapsed = time.monotonic() - self.t0
        rate = 60.0 * new / elapsed if elapsed > 0 else 0.0
        left = self.total - done - failed
        eta = _duration(60.0 * left / rate) if rate > 0 and left else ('-' if left else '0 s')
        return (f'vslam_study: {done}/{self.total} done, {failed} failed, {running} running, {pending} pending, '
                f'{rate:.1f} runs/min, ETA {eta}')

    def due(self) -> bool:
        return time.monotonic() - self._last >= self.every_s

    def update(self, *counts, force: bool = False) -> None:
        if not force and not self.due():
            return
        self._last = time.monotonic()
        text = self.line(*counts)
        if self.tty:
            self.stream.write('\r\x1b[K' + text)
            self._shown = True
        else:
            self.stream.write(text + '\n')
        self.stream.flush()

    def note(self, text: str) -> None:
        """A line of its own (a worker left, ...), above the progress line."""
        self.stream.write(('\r\x1b[K' if self.tty else '') + text + '\n')
        self.stream.flush()
        self._last = -1e9

    def finish(self, *counts) -> None:
        self.update(*counts, force=True)
        if self.tty and self._shown:
            self.stream.write('\n')
            self.stream.flush()


class _Stop:
    """SIGINT/SIGTERM set a flag the loop polls (nothing is cut in the middle of a write); a second one exits."""

    def __init__(self):
        self.hit = False
        self._old = {}

    def _handler(self, signum, frame):
        if self.hit:
            os.write(2, b'\nvslam_study: interrupted again: exit now\n')
            os._exit(130)
        self.hit = True

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            for s in (signal.SIGINT, signal.SIGTERM):
                self._old[s] = signal.signal(s, self._handler)
        return self

    def __exit__(self, *exc):
        for s, h in self._old.items():
            signal.signal(s, h)


# --------------------------------------------------------------------------- the loop
@dataclass
class Outcome:
    interrupted: bool = False
    executed: int = 0                     # records written by this invocation
    elapsed_s: float = 0.0
    info: dict = field(default_factory=dict)


def execute(spec: StudySpec, log: RunLog, backend, stream=None, every_s: float = 30.0) -> Outcome:
    """Run every task whose key is not in ``log`` on ``backend`` (started), recording each as it arrives."""
    todo = [t for t in spec.tasks() if t not in log.keys]
    payload = backend.payload(spec)
    stream = stream or sys.stderr
    total = len(spec.tasks())
    print(f'vslam_study: {len(spec.cells())} cells, {total} runs ({total - len(todo)} done before), '
          f'{backend.describe()}, writing {log.path.parent}', file=stream, flush=True)
    progress = Progress(total, stream, every_s)
    outcome, pending, queue = Outcome(), {}, iter(todo)
    t0 = time.monotonic()
    exhausted = False

    def counts():
        running = backend.running(list(pending))
        return (len(log.records), len(log.failed), running,
                total - len(log.records) - len(log.failed) - running, log.appended)

    def take(fut):
        task = pending.pop(fut, None)
        rec = backend.result(fut, spec, task)
        if '_refused' in rec:
            raise StudyAborted(rec['_refused'])
        log.record(rec)

    try:
        with _Stop() as stop:
            while not stop.hit:
                while not exhausted and len(pending) < backend.window():
                    task = next(queue, None)
                    if task is None:
                        exhausted = True
                        break
                    pending[backend.submit(payload, task)] = task
                if not pending:
                    break
                for fut in backend.wait(timeout=0.5):
                    if fut in pending or not fut.cancelled():
                        take(fut)
                for text in backend.tick():
                    progress.note(text)
                if progress.due():
                    progress.update(*counts())
            if stop.hit:
                outcome.interrupted = True
                for fut in [f for f in pending if f.done() and not f.cancelled()]:
                    try:
                        take(fut)                 # what arrived is kept
                    except Exception:             # noqa: BLE001
                        pass
                cancelled = len(pending)
                backend.cancel(list(pending))
                pending.clear()
                progress.finish(*counts())
                print(f'vslam_study: interrupted: {cancelled} runs in progress or pending cancelled; '
                      f'{len(log.records) + len(log.failed)} of {total} runs are in {log.path}: the same command '
                      'resumes the study', file=stream, flush=True)
            else:
                progress.finish(*counts())
    except StudyAborted:
        backend.cancel(list(pending))
        raise
    finally:
        outcome.executed = log.appended
        outcome.elapsed_s = time.monotonic() - t0
        outcome.info = backend.info()
        if log.duplicates:
            outcome.info['duplicate_arrivals'] = log.duplicates
    return outcome
