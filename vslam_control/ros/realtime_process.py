"""A realtime node process run the way ros2_control's controller_manager and realtime_tools run theirs: the spin
thread at a SCHED_FIFO priority where the system permits it, memory locked, the garbage collector out of the cycle,
optionally pinned to CPUs (``/**.realtime_priority``, ``realtime_lock_memory``, ``realtime_gc``, ``cpu_affinity``).

Applied once per process, when its first realtime node activates (the end of start-up: every import done, every
kernel loaded). What the system refuses is one warning line and the node runs on without it, as controller_manager
does when it cannot get its priority. No rclpy here: the node passes its logger's ``warning`` and ``info``.

The garbage collector: CPython collects when allocations outrun deallocations, at whatever point of a cycle that
happens; a full collection of a node's heap takes milliseconds. With ``realtime_gc: idle`` everything alive after
start-up is frozen (``gc.freeze``: never scanned again), automatic collection is off, and the spin loop collects the
young generation when it has nothing else to do (:func:`collect_when_idle`), so no collection runs inside a step.
"""

from __future__ import annotations

import ctypes
import gc
import os
import threading
from collections.abc import Callable
from dataclasses import dataclass

MCL_CURRENT, MCL_FUTURE = 1, 2          # <sys/mman.h>
#: young objects that make an idle collection worth it (CPython's own generation-0 threshold is 700-2000)
IDLE_COLLECT_AFTER = 700
#: every this many idle young collections, one of the middle generation too (as CPython's thresholds do)
MIDDLE_EVERY = 10
#: the process's other threads (DDS) run this much below the spin thread's priority, the recorder's threads
THREADS_BELOW, RECORDER_BELOW = 1, 2


@dataclass(frozen=True)
class RealtimeSettings:
    priority: int = 0                   # SCHED_FIFO priority 1-99; 0: the normal scheduler
    lock_memory: bool = False           # mlockall(MCL_CURRENT | MCL_FUTURE): no page faults in a cycle
    gc: str = 'python'                  # 'python': CPython's automatic collection; 'idle': frozen, collected when idle
    cpus: tuple[int, ...] = ()          # CPU affinity (empty: any)

    @property
    def any(self) -> bool:
        return bool(self.priority or self.lock_memory or self.gc == 'idle' or self.cpus)


_APPLIED: list[dict] = []               # what this process got, once
_IDLE = {'on': False, 'young': 0}


def settings_of(shared: dict) -> RealtimeSettings:
    """The settings of a scenario's ``/**`` section (validated by the schema)."""
    return RealtimeSettings(int(shared['realtime_priority']), bool(shared['realtime_lock_memory']),
                            str(shared['realtime_gc']), tuple(int(c) for c in shared['cpu_affinity']))


def threads() -> list[int]:
    """The thread ids of this process (Linux: /proc/self/task)."""
    try:
        return sorted(int(t) for t in os.listdir('/proc/self/task'))
    except OSError:
        return [threading.get_native_id()]


def set_fifo(priority: int, others: int | None = None) -> int:
    """SCHED_FIFO for the calling thread at ``priority`` and, unless ``others`` is None, for every other thread of
    the process at ``others``: the DDS threads (receive, events, asynchronous send) that Fast DDS started before,
    which deliver the loop's inputs and its messages to the recorder (left at the normal policy, they wait behind
    every busy process of the machine, and a deep reliable history overflows meanwhile). With
    SCHED_RESET_ON_FORK, so that a process or thread started later gets the normal policy. Raises OSError
    (PermissionError where the system refuses); returns the number of threads set."""
    policy = os.SCHED_FIFO | os.SCHED_RESET_ON_FORK
    me = threading.get_native_id()
    os.sched_setscheduler(0, policy, os.sched_param(priority))
    n = 1
    if others is not None:
        for tid in threads():
            if tid == me:
                continue
            try:
                os.sched_setscheduler(tid, policy, os.sched_param(others))
                n += 1
            except ProcessLookupError:      # a thread that ended meanwhile
                pass
    return n


def apply(settings: RealtimeSettings, warning: Callable[[str], None], info: Callable[[str], None]) -> dict:
    """Give this process what ``settings`` ask for, once (later calls return the first result). Called from the
    thread that spins the executor (the control loop's): it gets ``priority``, the process's other threads
    ``priority - 1`` (:data:`THREADS_BELOW`). Returns what was applied: ``{'policy': 'SCHED_FIFO 50' | 'normal',
    'threads': n, 'memory_locked': bool, 'gc': 'idle' | 'python', 'cpus': [...]}``; each refusal is one
    ``warning`` line, the summary one ``info`` line."""
    if _APPLIED:
        return _APPLIED[0]
    got = {'policy': 'normal', 'threads': 0, 'memory_locked': False, 'gc': 'python',
           'cpus': sorted(os.sched_getaffinity(0))}
    if settings.cpus:
        try:
            for tid in threads():
                os.sched_setaffinity(tid, settings.cpus)
            got['cpus'] = sorted(os.sched_getaffinity(0))
        except OSError as exc:
            warning(f'realtime: CPU affinity {list(settings.cpus)} refused ({exc.strerror or exc}); running on any CPU')
    if settings.lock_memory:
        libc = ctypes.CDLL(None, use_errno=True)
        if libc.mlockall(MCL_CURRENT | MCL_FUTURE) == 0:
            got['memory_locked'] = True
        else:
            err = ctypes.get_errno()
            warning(f'realtime: mlockall refused ({os.strerror(err)}); memory not locked (raise RLIMIT_MEMLOCK, '
                    'e.g. memlock in /etc/security/limits.conf)')
    if settings.priority:
        try:
            got['threads'] = set_fifo(settings.priority, max(1, settings.priority - THREADS_BELOW))
            got['policy'] = f'SCHED_FIFO {settings.priority}'
        except OSError as exc:
            warning(f'realtime: SCHED_FIFO priority {settings.priority} refused ({exc.strerror or exc}); normal '
                    'scheduling (allow rtprio for the user in /etc/security/limits.conf, as for ros2_control)')
    if settings.gc == 'idle':
        gc.collect()                    # what start-up left as garbage, then the survivors are never scanned again
        gc.freeze()
        gc.disable()
        _IDLE['on'], _IDLE['young'] = True, 0
        got['gc'] = 'idle'
    _APPLIED.append(got)
    info(f"realtime: {got['policy']}" + (f" ({got['threads']} threads)" if got['threads'] else '') +
         f", memory {'locked' if got['memory_locked'] else 'not locked'}, gc {got['gc']}, CPUs {got['cpus']}")
    return got


def apply_recorder(priority: int, warning: Callable[[str], None]) -> str:
    """vslam_run's own process (the recorder) beside node processes at SCHED_FIFO ``priority``: every thread at
    ``priority - RECORDER_BELOW`` (at least 1), so that the loop's processes starve neither its DDS threads nor its
    callbacks (a recorder left at the normal policy beside three busy processes lost a third of the messages),
    while the loop still goes first. Returns the policy it got ('SCHED_FIFO n' or 'normal', with one warning)."""
    prio = max(1, priority - RECORDER_BELOW)
    try:
        set_fifo(prio, prio)
    except OSError as exc:
        warning(f'realtime: SCHED_FIFO priority {prio} for the recorder refused ({exc.strerror or exc}); normal '
                'scheduling')
        return 'normal'
    _APPLIED.append({'policy': f'SCHED_FIFO {prio}', 'threads': len(threads()), 'memory_locked': False,
                     'gc': 'python', 'cpus': sorted(os.sched_getaffinity(0))})
    return _APPLIED[-1]['policy']


def leave() -> bool:
    """The end of the realtime part, before the process flushes and tears down: every thread back to the normal
    policy, the collector unfrozen and on again, memory unlocked. So the teardown (destroying subscriptions, the
    executor, the context, the interpreter's last collection) runs exactly as in a process that was never
    scheduled. Left at FIFO, the spin thread tore everything down while the DDS threads, starved by busy
    processes, could still be inside a listener callback of a subscription being destroyed (the EventsExecutor's
    known teardown races, rclpy#1644, rmw_fastrtps#717), and with the collector off every cycle of the run was
    first collected at interpreter exit, after rclpy's shutdown. True if there was anything to undo."""
    if not _APPLIED or _APPLIED[0].get('left'):
        return False
    got = _APPLIED[0]
    got['left'] = True
    if got['policy'] != 'normal':
        for tid in threads():
            try:
                os.sched_setscheduler(tid, os.SCHED_OTHER, os.sched_param(0))
            except OSError:                 # ended meanwhile; (lowering one's own policy is always allowed)
                pass
    if got['memory_locked']:
        ctypes.CDLL(None, use_errno=True).munlockall()
    if got['gc'] == 'idle':
        _IDLE['on'] = False
        gc.unfreeze()
        gc.enable()
    return True


def collect_when_idle() -> int:
    """Called by the spin loop when nothing is pending: the young generation's collection if it has grown enough
    (and now and then the middle one's). Returns the objects collected; 0 (and nothing done) unless ``realtime_gc``
    is ``idle``."""
    if not _IDLE['on'] or gc.get_count()[0] < IDLE_COLLECT_AFTER:
        return 0
    _IDLE['young'] += 1
    return gc.collect(1 if _IDLE['young'] % MIDDLE_EVERY == 0 else 0)


class Lateness:
    """How late a realtime node acts on its inputs: for each message with a header, the time from its stamp to the
    callback, less the smallest such time of the recent messages (the clocks' offset plus the best-case delivery:
    the stamps may be on any clock, the arm's or the simulation's, as the controller's delay estimate also assumes).
    So 0 is "as early as this node ever gets it", and a backlog worked through, a starved process or a collection
    inside a cycle show up as lateness. The offset is the minimum over the last one or two blocks of ``WINDOW``
    messages (a drifting clock is followed); :meth:`status` gives p50, p99 and max over the last ``WINDOW``
    messages, in ms, and the topic of the largest."""

    WINDOW = 1000

    def __init__(self, now_ns: Callable[[], int] | None = None):
        import time

        self.now_ns = now_ns or time.monotonic_ns
        self._min_prev = self._min_cur = None
        self._in_block = 0
        self._late = [0.0] * self.WINDOW       # ring of the last lateness values [s]
        self._topic = [''] * self.WINDOW
        self.n = 0

    def seen(self, topic: str, stamp_ns: int) -> float:
        """One message of ``topic`` stamped ``stamp_ns``, arriving now; returns its lateness [s]."""
        d = self.now_ns() - stamp_ns
        if self._min_cur is None or d < self._min_cur:
            self._min_cur = d
        self._in_block += 1
        if self._in_block >= self.WINDOW:
            self._min_prev, self._min_cur, self._in_block = self._min_cur, None, 0
        offset = self._min_cur if self._min_prev is None else (
            self._min_prev if self._min_cur is None else min(self._min_prev, self._min_cur))
        late = (d - offset) * 1e-9
        i = self.n % self.WINDOW
        self._late[i], self._topic[i] = late, topic
        self.n += 1
        return late

    def timed(self, topic: str, callback: Callable) -> Callable:
        """``callback`` with the lateness of every message that has a header stamp noted first."""
        seen = self.seen

        def timed_callback(msg) -> None:
            header = getattr(msg, 'header', None)
            if header is not None:
                stamp = header.stamp
                seen(topic, stamp.sec * 1_000_000_000 + stamp.nanosec)
            callback(msg)
        return timed_callback

    def status(self) -> dict:
        """``input_late_p50_ms``, ``input_late_p99_ms``, ``input_late_max_ms``, ``input_late_worst`` (the topic of
        the max) over the last WINDOW messages (NaN and '' before the first)."""
        m = min(self.n, self.WINDOW)
        if not m:
            return {'input_late_p50_ms': float('nan'), 'input_late_p99_ms': float('nan'),
                    'input_late_max_ms': float('nan'), 'input_late_worst': ''}
        vals = sorted(self._late[:m])
        worst = max(range(m), key=self._late.__getitem__)
        return {'input_late_p50_ms': 1e3 * vals[(m - 1) // 2], 'input_late_p99_ms': 1e3 * vals[int(0.99 * (m - 1))],
                'input_late_max_ms': 1e3 * vals[-1], 'input_late_worst': self._topic[worst]}
