"""A realtime node process as ros2_control's controller_manager runs its loop (ros/realtime_process.py): SCHED_FIFO,
locked memory, the garbage collector frozen and collected only when idle, CPU affinity; a refusal is one warning
line. Each case runs in a child process: the settings are the whole process's."""

import json
import math
import subprocess
import sys
from pathlib import Path

from vslam_control.ros import realtime_process as rp
from vslam_control.scenario.schema import SHARED, load_scenario

ROOT = Path(__file__).resolve().parents[1]

CHILD = r'''
import gc, json, os, sys, threading
from vslam_control.ros import realtime_process as rp
refuse = sys.argv[1] == 'refuse'
if refuse:
    def no(*a, **k):
        raise PermissionError(1, 'Operation not permitted')
    os.sched_setscheduler = no
# a thread started before (as Fast DDS starts its threads before the node activates)
ready, stop = threading.Event(), threading.Event()
other = {}
def dds_like():
    other['tid'] = threading.get_native_id()
    ready.set()
    stop.wait()
t = threading.Thread(target=dds_like); t.start(); ready.wait()
warnings, infos = [], []
got = rp.apply(rp.RealtimeSettings(priority=20, lock_memory=True, gc='idle', cpus=(0,)), warnings.append,
               infos.append)
again = rp.apply(rp.RealtimeSettings(), warnings.append, infos.append)
locked_kb = int(next(l.split()[1] for l in open('/proc/self/status') if l.startswith('VmLck:')))
def sched(tid):
    if refuse:
        return -1, -1
    return os.sched_getscheduler(tid) & ~os.SCHED_RESET_ON_FORK, os.sched_getparam(tid).sched_priority
later = {}
def started_after():
    later['sched'] = sched(0)
t2 = threading.Thread(target=started_after); t2.start(); t2.join()
child_policy = int(os.popen(sys.executable + ' -c "import os; print(os.sched_getscheduler(0))"').read())
other_sched, me_sched = sched(other['tid']), sched(0)
stop.set(); t.join()

class Cycle:
    pass

import weakref
c = Cycle(); c.me = c; alive = weakref.ref(c); del c            # garbage only a collection frees
for _ in range(rp.IDLE_COLLECT_AFTER):
    x = Cycle(); x.me = x; del x
before_idle = alive() is not None
collected = rp.collect_when_idle()
frozen, gc_on = gc.get_freeze_count(), gc.isenabled()
left, left_again = rp.leave(), rp.leave()
after_leave = {'me': sched(0), 'gc_enabled': gc.isenabled(), 'frozen': gc.get_freeze_count(),
               'locked_kb': int(next(l.split()[1] for l in open('/proc/self/status') if l.startswith('VmLck:'))),
               'left': [left, left_again], 'idle_collects': rp.collect_when_idle()}
print(json.dumps({'after_leave': after_leave, 'got': got, 'again_is_first': again is got, 'warnings': warnings, 'infos': infos,
                  'me': me_sched, 'other': other_sched, 'later': later['sched'], 'child': child_policy,
                  'fifo': os.SCHED_FIFO, 'affinity': sorted(os.sched_getaffinity(0)),
                  'locked_kb': locked_kb, 'gc_enabled': gc_on, 'frozen': frozen,
                  'cycle_alive_before_idle': before_idle, 'collected': collected, 'cycle_alive_after': alive() is not None}))
'''


def _child(mode: str) -> dict:
    proc = subprocess.run([sys.executable, '-c', CHILD, mode], capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout.strip().splitlines()[-1])


def test_the_process_gets_fifo_locked_memory_idle_gc_and_its_cpu():
    r = _child('grant')
    if r['warnings']:
        # the machine refuses SCHED_FIFO or mlockall (no CAP_SYS_NICE / RLIMIT_MEMLOCK): that is one line each,
        # and the rest still applies; the refusal path itself is the next test's
        assert all(w.startswith('realtime: ') and '\n' not in w for w in r['warnings'])
    else:
        # the spin thread at the priority, the threads started before it one below, later ones and child processes
        # at the normal policy (SCHED_RESET_ON_FORK: no process vslam_run starts inherits FIFO)
        assert r['me'] == [r['fifo'], 20] and r['other'] == [r['fifo'], 20 - rp.THREADS_BELOW]
        assert r['later'] == [0, 0] and r['child'] == 0
        assert r['got']['policy'] == 'SCHED_FIFO 20' and r['got']['threads'] >= 2
        assert r['locked_kb'] > 0 and r['got']['memory_locked']
    assert r['affinity'] == [0] and r['got']['cpus'] == [0]
    assert not r['gc_enabled'] and r['frozen'] > 0 and r['got']['gc'] == 'idle'
    # the garbage waited for the idle collection, which freed it
    assert r['cycle_alive_before_idle'] and r['collected'] > 0 and not r['cycle_alive_after']
    assert r['again_is_first'] and len(r['infos']) == 1 and r['got']['policy'] in r['infos'][0]   # once per process
    # leaving the realtime part (before the teardown): normal policy, the collector on and unfrozen, memory unlocked
    left = r['after_leave']
    assert left['left'] == [True, False] and left['me'] == [0, 0]
    assert left['gc_enabled'] and left['frozen'] == 0 and left['locked_kb'] == 0 and left['idle_collects'] == 0


def test_a_refused_priority_is_one_warning_line_and_the_rest_still_applies():
    r = _child('refuse')
    fifo = [w for w in r['warnings'] if 'SCHED_FIFO' in w]
    assert len(fifo) == 1 and 'refused' in fifo[0] and '\n' not in fifo[0]
    assert r['got']['policy'] == 'normal' and r['got']['threads'] == 0
    assert r['got']['gc'] == 'idle' and r['affinity'] == [0]


def test_nothing_is_collected_when_idle_collection_is_off():
    assert not rp.RealtimeSettings().any
    assert rp.collect_when_idle() == 0                    # this process never applied realtime_gc idle


def test_the_settings_come_from_the_scenario():
    shared = load_scenario('paper.yaml', ['realtime_priority=50', 'realtime_gc=idle', 'cpu_affinity=[1]']
                           ).sections[SHARED]
    assert rp.settings_of(shared) == rp.RealtimeSettings(50, False, 'idle', (1,))


def test_the_recorder_gets_fifo_below_the_nodes_or_one_warning():
    code = ('import json, os, sys; from vslam_control.ros import realtime_process as rp; w = []; '
            'got = rp.apply_recorder(int(sys.argv[1]), w.append); '
            'print(json.dumps([got, w, os.sched_getparam(0).sched_priority]))')
    for prio in (50, 2):
        proc = subprocess.run([sys.executable, '-c', code, str(prio)], capture_output=True, text=True, timeout=60,
                              cwd=ROOT)
        got, warnings, now = json.loads(proc.stdout.strip().splitlines()[-1])
        if warnings:                                           # refused here: one line, normal scheduling
            assert got == 'normal' and len(warnings) == 1 and 'refused' in warnings[0]
        else:
            want = max(1, prio - rp.RECORDER_BELOW)
            assert got == f'SCHED_FIFO {want}' and now == want


def test_lateness_is_the_delay_beyond_the_best_case_on_any_clock():
    """Stamps on a clock 1000 s off, delivered 0.2 ms after their stamp, one 5 ms late: lateness 0 but that one."""
    now = [0]
    late = rp.Lateness(now_ns=lambda: now[0])
    offset = 1000 * 10 ** 9
    for k in range(200):
        stamp = k * 10 ** 6
        now[0] = stamp + offset + 200_000 + (5_000_000 if k == 150 else 0)
        late.seen('/ee_twist' if k != 150 else '/landmarks', stamp)
    st = late.status()
    assert st['input_late_p50_ms'] == 0 and st['input_late_max_ms'] == 5.0 and st['input_late_worst'] == '/landmarks'
    assert st['input_late_p99_ms'] <= 5.0
    assert math.isnan(rp.Lateness().status()['input_late_p99_ms'])


def test_lateness_follows_a_drifting_clock():
    """The offset is a recent minimum: a clock that drifts 1 ms per block is not read as growing lateness."""
    now = [0]
    late = rp.Lateness(now_ns=lambda: now[0])
    n = 4 * rp.Lateness.WINDOW
    for k in range(n):
        now[0] = k * 10 ** 6 + (k // rp.Lateness.WINDOW) * 10 ** 6
        late.seen('/joint_states', k * 10 ** 6)
    assert late.status()['input_late_max_ms'] <= 1.0 + 1e-9


def test_realtime_inputs_keep_a_bounded_backlog():
    """contract.topics.REALTIME_BACKLOG_S as KEEP_LAST depths: seconds of the topic's own rate, at least one; topics
    outside the table (the intrusion reports on /diagnostics) keep their depth."""
    from vslam_control.contract.topics import realtime_depth

    assert realtime_depth('/ee_twist', 1000.0, 100.0) == 10 and realtime_depth('/joint_states', 500.0, 30.0) == 5
    assert realtime_depth('/landmarks', 1000.0, 100.0) == 20 and realtime_depth('/landmarks', 500.0, 15.0) == 3
    assert realtime_depth('/vslam/pose', 1000.0, 100.0) == 1 and realtime_depth('/vslam/status', 1000.0, 10.0) == 1
    assert realtime_depth('/diagnostics', 1000.0, 100.0) is None
