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
from collections.abc import Callable
from dataclasses import dataclass

MCL_CURRENT, MCL_FUTURE = 1, 2          # <sys/mman.h>
#: young objects that make an idle collection worth it (CPython's own generation-0 threshold is 700-2000)
IDLE_COLLECT_AFTER = 700
#: every this many idle young collections, one of the middle generation too (as CPython's thresholds do)
MIDDLE_EVERY = 10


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


def apply(settings: RealtimeSettings, warning: Callable[[str], None], info: Callable[[str], None]) -> dict:
    """Give this process what ``settings`` ask for, once (later calls return the first result). Returns what was
    applied: ``{'policy': 'SCHED_FIFO 50' | 'normal', 'memory_locked': bool, 'gc': 'idle' | 'python',
    'cpus': [...]}``; each refusal is one ``warning`` line, the summary one ``info`` line."""
    if _APPLIED:
        return _APPLIED[0]
    got = {'policy': 'normal', 'memory_locked': False, 'gc': 'python', 'cpus': sorted(os.sched_getaffinity(0))}
    if settings.cpus:
        try:
            os.sched_setaffinity(0, settings.cpus)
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
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(settings.priority))
            got['policy'] = f'SCHED_FIFO {settings.priority}'
        except (PermissionError, OSError) as exc:
            warning(f'realtime: SCHED_FIFO priority {settings.priority} refused ({exc.strerror or exc}); normal '
                    'scheduling (allow rtprio for the user in /etc/security/limits.conf, as for ros2_control)')
    if settings.gc == 'idle':
        gc.collect()                    # what start-up left as garbage, then the survivors are never scanned again
        gc.freeze()
        gc.disable()
        _IDLE['on'], _IDLE['young'] = True, 0
        got['gc'] = 'idle'
    _APPLIED.append(got)
    info(f"realtime: {got['policy']}, memory {'locked' if got['memory_locked'] else 'not locked'}, "
         f"gc {got['gc']}, CPUs {got['cpus']}")
    return got


def collect_when_idle() -> int:
    """Called by the spin loop when nothing is pending: the young generation's collection if it has grown enough
    (and now and then the middle one's). Returns the objects collected; 0 (and nothing done) unless ``realtime_gc``
    is ``idle``."""
    if not _IDLE['on'] or gc.get_count()[0] < IDLE_COLLECT_AFTER:
        return 0
    _IDLE['young'] += 1
    return gc.collect(1 if _IDLE['young'] % MIDDLE_EVERY == 0 else 0)
