"""``vslam_study --scheduler tcp://HOST:PORT``: a study's runs on a running Dask cluster (``distributed``).

The client (``vslam_study``) submits each run as one Dask task, :func:`vslam_control.studies.runs.run_record` with the
spec and the scenario as data, and records the results as they arrive with the same loop and record log as a local
study (:func:`vslam_control.studies.runs.execute`); this module is only the backend: connecting, checking the workers'
code, submitting, waiting, cancelling.

* **Keys.** A task's Dask key is the study's digest and the run's identity (cell, run index), so one run is one
  task on the scheduler; ``retries=0``: a run that raises is a failed record made on the worker, never a retried
  task. A run whose worker is lost is rescheduled by Dask itself (the run is deterministic, its record the same); a
  run that kills ``distributed.scheduler.allowed-failures`` workers in a row comes back as ``KilledWorker`` and is
  recorded as failed.
* **Window.** Twice the cluster's threads (plus two) are submitted at a time, refreshed every second, so workers that
  join (an adaptive cluster, Slurm jobs that start late) get work, and Ctrl-C has little to cancel.
* **Same code.** At start-up every worker reports :func:`~vslam_control.studies.runs.code_fingerprint` (the package
  version and a hash of its sources, by ``Client.run``); a worker with other code stops the study before it starts
  with one line. A worker that joins later is checked by each task it runs.
* **Unreachable scheduler**: one line naming the address, exit 2, the record log untouched.
"""

from __future__ import annotations

import hashlib
import logging
import time
from contextlib import contextmanager

from vslam_control.errors import ConfigError
from vslam_control.studies.runs import Arrivals, Payload, StudyAborted, code_fingerprint, failed_record, scenario_files
from vslam_control.studies.study import StudySpec


@contextmanager
def _quiet(name: str, level: int = logging.CRITICAL):
    """distributed logs every connection retry; while connecting, the one error line is ours."""
    logger = logging.getLogger(name)
    old = logger.level
    logger.setLevel(level)
    try:
        yield
    finally:
        logger.setLevel(old)


class DaskCluster(Arrivals):
    """The backend of a study on the Dask scheduler at ``address``."""

    def __init__(self, address: str, timeout_s: float = 10.0):
        super().__init__()
        self.address, self.timeout_s = address, timeout_s
        self.client = None
        self.fingerprint = code_fingerprint()
        self.threads = 0
        self.workers: set[str] = set()
        self.seen: set[str] = set()
        self.left: set[str] = set()
        self.max_workers = 0
        self._last_tick = -1e9
        self._prefix = ''

    def describe(self) -> str:
        return (f'Dask scheduler {self.address} ({len(self.workers)} workers, {self.threads} threads'
                + (': runs start when workers join' if not self.workers else '') + ')')

    def start(self) -> None:
        try:
            from distributed import Client
        except ImportError as exc:                       # pragma: no cover (an install without the dependency)
            raise ConfigError('--scheduler', f'needs dask[distributed] ({exc})') from None
        with _quiet('distributed'):
            try:
                self.client = Client(self.address, timeout=self.timeout_s, set_as_default=True)
            except Exception as exc:                     # noqa: BLE001  (OSError, TimeoutError, ValueError, ...)
                reason = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
                raise ConfigError('--scheduler', f'cannot reach the Dask scheduler at {self.address} '
                                                 f'({reason})') from None
        try:
            theirs = self.client.run(code_fingerprint)
        except Exception as exc:                         # noqa: BLE001  (a worker without the package)
            self.close()
            raise ConfigError('--scheduler', f'the workers of {self.address} cannot run vslam_control '
                                             f'({type(exc).__name__}: {exc}): install vslam_control '
                                             f'{self.fingerprint} on every worker') from None
        bad = check_fingerprints(theirs, self.fingerprint)
        if bad:
            self.close()
            raise ConfigError('--scheduler', bad)
        self._refresh()

    def payload(self, spec: StudySpec) -> Payload:
        from vslam_control.studies.study import spec_dict

        self._prefix = hashlib.sha256(repr((spec_dict(spec), self.fingerprint)).encode()).hexdigest()[:10]
        return Payload(spec, scenario_files(spec), self.fingerprint)

    def key(self, task: tuple) -> str:
        return f'vslam_study-{self._prefix}-' + '-'.join(map(str, task))

    def window(self) -> int:
        return 2 * self.threads + 2

    def submit(self, payload: Payload, task: tuple):
        from vslam_control.studies.runs import run_record

        return self.track(self.client.submit(run_record, payload, task, key=self.key(task), retries=0))

    def result(self, fut, spec: StudySpec, task: tuple) -> dict:
        from distributed import CancelledError
        from distributed.scheduler import KilledWorker

        try:
            return fut.result()
        except CancelledError:
            raise StudyAborted(f'the scheduler {self.address} dropped run {"/".join(map(str, task))} (restarted or '
                               'lost?)') from None
        except KilledWorker as exc:
            return failed_record(spec, task, f'KilledWorker: {exc}')
        except Exception as exc:                         # noqa: BLE001  (the task's result did not come back)
            return failed_record(spec, task, f'{type(exc).__name__}: {exc}')

    def running(self, futures) -> int:
        keys = {f.key for f in futures}
        try:
            return sum(k in keys for ks in self.client.processing().values() for k in ks)
        except Exception:                                # noqa: BLE001  (progress only)
            return 0

    def _refresh(self) -> list[str]:
        nthreads = self.client.nthreads()
        now = set(nthreads)
        notes = []
        for w in sorted(now - self.workers):
            if self.seen:
                notes.append(f'vslam_study: worker {w} joined')
        for w in sorted(self.workers - now):
            self.left.add(w)
            notes.append(f'vslam_study: worker {w} left the cluster ({len(self.left)} lost so far): Dask gives its '
                         'runs in progress to the others')
        self.workers = now
        self.seen |= now
        self.max_workers = max(self.max_workers, len(now))
        self.threads = sum(nthreads.values())
        return notes

    def tick(self) -> list[str]:
        if time.monotonic() - self._last_tick < 1.0:
            return []
        self._last_tick = time.monotonic()
        try:
            return self._refresh()
        except Exception:                                # noqa: BLE001  (the next result or wait says more)
            return []

    def cancel(self, futures) -> None:
        if self.client is not None and futures:
            try:
                self.client.cancel(list(futures), force=True)
            except Exception:                            # noqa: BLE001  (the scheduler may be gone)
                pass
        self.close()

    def close(self) -> None:
        if self.client is not None:
            with _quiet('distributed'):
                try:
                    self.client.close(timeout=10)
                except Exception:                        # noqa: BLE001
                    pass
            self.client = None

    def info(self) -> dict:
        return {'workers': self.max_workers, 'scheduler': self.address, 'workers_seen': len(self.seen),
                'workers_lost': len(self.left)}


def check_fingerprints(theirs: dict, ours: str) -> str | None:
    """None when every worker runs the client's code, else the one-line reason."""
    bad = {w: fp for w, fp in theirs.items() if fp != ours}
    if not bad:
        return None
    w, fp = sorted(bad.items())[0]
    return (f'worker {w} runs vslam_control {fp}, this client {ours} ({len(bad)} of {len(theirs)} workers differ): '
            'install the same version on every worker')
