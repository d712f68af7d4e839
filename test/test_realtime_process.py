"""A realtime node process as ros2_control's controller_manager runs its loop (ros/realtime_process.py): SCHED_FIFO,
locked memory, the garbage collector frozen and collected only when idle, CPU affinity; a refusal is one warning
line. Each case runs in a child process: the settings are the whole process's."""

import json
import subprocess
import sys
from pathlib import Path

from vslam_control.ros import realtime_process as rp
from vslam_control.scenario.schema import SHARED, load_scenario

ROOT = Path(__file__).resolve().parents[1]

CHILD = r'''
import gc, json, os, sys
from vslam_control.ros import realtime_process as rp
refuse = sys.argv[1] == 'refuse'
if refuse:
    def no(*a, **k):
        raise PermissionError(1, 'Operation not permitted')
    os.sched_setscheduler = no
warnings, infos = [], []
got = rp.apply(rp.RealtimeSettings(priority=20, lock_memory=True, gc='idle', cpus=(0,)), warnings.append,
               infos.append)
again = rp.apply(rp.RealtimeSettings(), warnings.append, infos.append)
locked_kb = int(next(l.split()[1] for l in open('/proc/self/status') if l.startswith('VmLck:')))

class Cycle:
    pass

import weakref
c = Cycle(); c.me = c; alive = weakref.ref(c); del c            # garbage only a collection frees
for _ in range(rp.IDLE_COLLECT_AFTER):
    x = Cycle(); x.me = x; del x
before_idle = alive() is not None
collected = rp.collect_when_idle()
print(json.dumps({'got': got, 'again_is_first': again is got, 'warnings': warnings, 'infos': infos,
                  'policy': os.sched_getscheduler(0), 'fifo': os.SCHED_FIFO, 'affinity': sorted(os.sched_getaffinity(0)),
                  'locked_kb': locked_kb, 'gc_enabled': gc.isenabled(), 'frozen': gc.get_freeze_count(),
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
        assert r['policy'] == r['fifo'] and r['got']['policy'] == 'SCHED_FIFO 20'
        assert r['locked_kb'] > 0 and r['got']['memory_locked']
    assert r['affinity'] == [0] and r['got']['cpus'] == [0]
    assert not r['gc_enabled'] and r['frozen'] > 0 and r['got']['gc'] == 'idle'
    # the garbage waited for the idle collection, which freed it
    assert r['cycle_alive_before_idle'] and r['collected'] > 0 and not r['cycle_alive_after']
    assert r['again_is_first'] and len(r['infos']) == 1 and r['got']['policy'] in r['infos'][0]   # once per process


def test_a_refused_priority_is_one_warning_line_and_the_rest_still_applies():
    r = _child('refuse')
    fifo = [w for w in r['warnings'] if 'SCHED_FIFO' in w]
    assert len(fifo) == 1 and 'refused' in fifo[0] and '\n' not in fifo[0]
    assert r['got']['policy'] == 'normal' and r['policy'] != r['fifo']
    assert r['got']['gc'] == 'idle' and r['affinity'] == [0]


def test_nothing_is_collected_when_idle_collection_is_off():
    assert not rp.RealtimeSettings().any
    assert rp.collect_when_idle() == 0                    # this process never applied realtime_gc idle


def test_the_settings_come_from_the_scenario():
    shared = load_scenario('paper.yaml', ['realtime_priority=50', 'realtime_gc=idle', 'cpu_affinity=[1]']
                           ).sections[SHARED]
    assert rp.settings_of(shared) == rp.RealtimeSettings(50, False, 'idle', (1,))
