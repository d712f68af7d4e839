"""What a forward_command arm does when controller_node dies or stalls, with and without the command watchdog
(issue 25, item 4).

    python bench/controller_death.py [--config paper.yaml] [--faults kill stall] [--watchdog off on]
                                     [--at 12.0] [--stall-ms 200] [--timeout 0.1] [--duration 18] [--repeats 1]
                                     [--keep DIR] [--json FILE]

Each run is ``vslam_run --mode realtime`` with ``/**.command_interface=forward_command`` (and
``/**.command_watchdog=true`` for the watchdog rows), separate processes, the simulator applying the newest command
array for ever (forward_command_controller's semantics). At ``--at`` seconds after the simulator starts stepping
(mid-square in paper.yaml: the square runs from 8 to 18 s) this script finds the run's controller_node among the
processes vslam_run started (its own children, by module name) and sends it SIGKILL (``kill``; vslam_run runs with
``--restart controller_node`` so that the run goes on without it, as a supervised deployment does), or SIGSTOP and
SIGCONT ``--stall-ms`` later (``stall``). From the bag (log times are the recorder's wall clock, stamps the
simulated steps) it measures:

- the fault's step: the last state the controller answered before it (its last /controller/desired_pose);
- how long the arm ran on the controller's last torque: from that step to the first joint state whose applied
  effort differs from it (``on_last_torque_s``; when nothing else came until the end of the run, the rest of the
  run, flagged ``until_end``), and what came instead (``hold``: one of the watchdog's arrays; ``controller``: the
  controller's answer again);
- with the watchdog, the time to the safe hold (``to_hold_s``, the same quantity when what came was the hold);
- how far the camera moved from where it was at the fault within 0.2, 0.5, 1 and 2 s, and the fastest joint;
- the largest tracking error (true vs desired camera position) in the 2 s after the fault, where the controller
  published a reference, against the largest in the 2 s before it.

Times are simulated seconds; in realtime the simulator follows the wall clock (missed periods are integrated at the
next tick), so they are wall seconds too. The last line is one JSON object of every run and the medians. A benchmark,
not a test: the numbers depend on the load of the machine.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
WINDOWS_S = (0.2, 0.5, 1.0, 2.0)
MODULE = 'vslam_control.ros.controller_node'


# --------------------------------------------------------------------------- the processes
def _children(pid: int) -> dict[int, int]:
    """pid → parent pid of every process."""
    out = {}
    for d in Path('/proc').iterdir():
        if d.name.isdigit():
            try:
                out[int(d.name)] = int((d / 'stat').read_text().rsplit(')', 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                pass
    return out


def controller_pid(root: int) -> int | None:
    """The controller_node started by the vslam_run process ``root`` (a descendant of it, by its module name):
    other runs on the machine have controllers of their own."""
    parents = _children(root)
    tree, grew = {root}, True
    while grew:
        grew = False
        for pid, ppid in parents.items():
            if ppid in tree and pid not in tree:
                tree.add(pid)
                grew = True
    for pid in sorted(tree - {root}):
        try:
            cmd = Path(f'/proc/{pid}/cmdline').read_bytes().split(b'\0')
        except OSError:
            continue
        if MODULE.encode() in cmd:
            return pid
    return None


def _wait_for_line(path: Path, text: str, proc, timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f'vslam_run exited with {proc.returncode} before {text!r}')
        try:
            if text in path.read_text(errors='replace'):
                return
        except OSError:
            pass
        time.sleep(0.01)
    raise RuntimeError(f'no {text!r} in {path} within {timeout:g} s')


def one_run(args, fault: str, watchdog: bool, bag: Path) -> dict:
    cmd = [sys.executable, '-m', 'vslam_control.cli.run', '--config', args.config, '--mode', 'realtime',
           '--duration', str(args.duration), '--bag', str(bag), '--no-metrics', '--no-viz',
           '--stall-timeout', '600', '--set', '/**.command_interface=forward_command']
    for extra in args.set:
        cmd += ['--set', extra]
    if watchdog:
        cmd += ['--set', '/**.command_watchdog=true',
                '--set', f'command_watchdog_node.command_timeout_s={args.timeout}']
    if fault == 'kill':
        cmd += ['--restart', 'controller_node']
    log = bag.parent / f'{bag.name}.log'
    with open(log, 'w') as out:
        proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, cwd=ROOT)
        try:
            _wait_for_line(bag / 'logs' / 'simulator_node.log', 'graph connected, starting', proc, 900.0)
            t_start = time.monotonic()
            pid = controller_pid(proc.pid)
            if pid is None:
                raise RuntimeError('no controller_node among the processes of the run')
            time.sleep(max(t_start + args.at - time.monotonic(), 0.0))
            t_fault_ns = time.time_ns()
            if fault == 'kill':
                os.kill(pid, signal.SIGKILL)
                t_end_ns = t_fault_ns
            else:
                os.kill(pid, signal.SIGSTOP)
                time.sleep(args.stall_ms / 1000.0)
                os.kill(pid, signal.SIGCONT)
                t_end_ns = time.time_ns()
            code = proc.wait(timeout=900)
        finally:
            if proc.poll() is None:
                proc.send_signal(signal.SIGINT)
                proc.wait(timeout=60)
    row = {'fault': fault, 'watchdog': watchdog, 'exit_code': code, 'load_average_1min': os.getloadavg()[0],
           'fault_wall_s': (t_end_ns - t_fault_ns) * 1e-9, 't_fault_ns': t_fault_ns, 't_end_ns': t_end_ns}
    (bag.parent / f'{bag.name}.fault.json').write_text(json.dumps(row))
    row.update(analyse(bag, t_fault_ns, t_end_ns, *_hold_model(args.config)))
    return row


def _hold_model(config: str):
    """The robot model and hold bandwidth of the scenario (what the watchdog computes its hold with)."""
    from vslam_control.scenario.components import build_robot
    from vslam_control.scenario.schema import load_scenario

    scn = load_scenario(config)
    return build_robot(scn), float(scn.value('controller_node', 'hold_bandwidth'))


# --------------------------------------------------------------------------- the bag
def _by_name(msg, names) -> tuple:
    """(stamp, effort, position, velocity) of a joint state in the model's joint order, whatever its own order and
    extra joints (the rehearsal's arm lists them as joint_state_broadcaster does)."""
    index = [list(msg.name).index(n) for n in names]
    return (_ns(msg), np.asarray(msg.effort, float)[index], np.asarray(msg.position, float)[index],
            np.asarray(msg.velocity, float)[index])


def _read(bag: Path) -> dict[str, list]:
    from vslam_control.recording.bag_reader import open_reader

    want = ('/joint_states', '/ground_truth/ee_pose', '/controller/desired_pose', '/effort_controller/commands',
            '/simulator/status')
    out: dict[str, list] = {t: [] for t in want}
    reader = open_reader(bag)
    try:
        conns = [c for c in reader.connections if c.topic in want]
        for conn, log_ns, raw in reader.messages(connections=conns):
            out[conn.topic].append((log_ns, reader.deserialize(raw, conn.msgtype)))
    finally:
        reader.close()
    return out


def _ns(msg) -> int:
    return int(msg.header.stamp.sec) * 10**9 + int(msg.header.stamp.nanosec)


def _p(msg) -> np.ndarray:
    return np.array([msg.pose.position.x, msg.pose.position.y, msg.pose.position.z])


def analyse(bag: Path, t_fault_ns: int, t_end_ns: int, robot, bandwidth: float) -> dict:
    d = _read(bag)
    des = [(log, _ns(m), _p(m)) for log, m in d['/controller/desired_pose']]
    before = [x for x in des if x[0] < t_fault_ns]
    if not before:
        return {'error': 'no controller answer before the fault'}
    k_fault = before[-1][1]                          # the last state the controller answered (ns)
    # The controller's first answer after the fault (a restarted one, or the stalled one continued), by log time: the
    # first after t_end that ends a silence of at least 50 ms (answers sent before the fault and recorded after it
    # follow the earlier ones without a gap).
    logs = [x[0] for x in des]
    back_ns = next((logs[i] for i in range(1, len(logs))
                    if logs[i] >= t_end_ns and logs[i] - logs[i - 1] >= 50_000_000), None)
    controller_after = [np.asarray(m.data, float) for log, m in d['/effort_controller/commands']
                        if back_ns is not None and log >= back_ns]
    states = sorted((_by_name(m, robot.joint_names) for _, m in d['/joint_states']), key=lambda s: s[0])
    t_last = states[-1][0]
    from vslam_control.method.controller import safe_hold_torque

    # What ends the run on the last torque: the first state after the fault whose applied effort is the safe hold of
    # one of the states just before it (the watchdog's arrays; the simulator's own hold is counted in its status),
    # or one of the controller's answers after the fault.
    switched = None
    for i, (k, tau, _, _) in enumerate(states):
        if k <= k_fault:
            continue
        if any(np.allclose(tau, safe_hold_torque(robot, q, dq, bandwidth), rtol=0, atol=1e-6)
               for _, _, q, dq in states[max(i - 40, 0):i]):
            switched = (k, 'hold')
            break
        if any(np.allclose(tau, c, rtol=0, atol=1e-9) for c in controller_after[:50]):
            switched = (k, 'controller')
            break
    row: dict = {'fault_t_s': k_fault * 1e-9, 'run_end_t_s': t_last * 1e-9,
                 'controller_back_after_s': None if back_ns is None else (back_ns - t_fault_ns) * 1e-9}
    if switched is None:
        row.update(on_last_torque_s=(t_last - k_fault) * 1e-9, until_end=True, then='nothing')
    else:
        row.update(on_last_torque_s=(switched[0] - k_fault) * 1e-9, until_end=False, then=switched[1])
        if switched[1] == 'hold':
            row['to_hold_s'] = row['on_last_torque_s']
    truth = sorted(((_ns(m), _p(m)) for _, m in d['/ground_truth/ee_pose']), key=lambda s: s[0])
    t_true = np.array([k for k, _ in truth])
    p_true = np.array([p for _, p in truth])
    i0 = int(np.searchsorted(t_true, k_fault))
    p0 = p_true[min(i0, len(p_true) - 1)]
    for w in WINDOWS_S:
        sel = (t_true >= k_fault) & (t_true <= k_fault + int(w * 1e9))
        row[f'moved_{w:g}s_mm'] = float(np.max(np.linalg.norm(p_true[sel] - p0, axis=1)) * 1e3) if sel.any() else None
    vel = [(k, v) for k, _, _, v in states if k_fault <= k <= k_fault + 2 * 10**9]
    row['max_joint_speed_2s'] = float(max(np.max(np.abs(v)) for _, v in vel)) if vel else None
    by_stamp = dict(zip(t_true.tolist(), p_true))

    def err(lo: int, hi: int) -> float | None:
        e = [np.linalg.norm(by_stamp[k] - p) for _, k, p in des if lo <= k <= hi and k in by_stamp]
        return float(max(e) * 1e3) if e else None
    row['tracking_max_2s_before_mm'] = err(k_fault - 2 * 10**9, k_fault)
    row['tracking_max_2s_after_mm'] = err(k_fault, k_fault + 2 * 10**9)
    finals = [m for _, m in d['/simulator/status']]
    if finals:
        vals = {kv.key: kv.value for kv in finals[-1].status[0].values}
        row['joint_limit_hits'] = vals.get('joint_limit_hits')
        row['deadline_misses'] = vals.get('deadline_misses')
        row['ticks'] = vals.get('ticks')
    return row


# --------------------------------------------------------------------------- main
def _line(r: dict) -> str:
    def f(key, unit='', fmt='.3f'):
        v = r.get(key)
        return '-' if v is None else f'{v:{fmt}}{unit}'
    last = f('on_last_torque_s', ' s') + (' (to the end of the run)' if r.get('until_end') else f" then {r['then']}")
    return (f"{r['fault']:5s} watchdog {'on ' if r['watchdog'] else 'off'}: at t = {f('fault_t_s', ' s', '.2f')}, "
            f"on the last torque {last}; moved {f('moved_0.2s_mm', '', '.0f')} / {f('moved_0.5s_mm', '', '.0f')} / "
            f"{f('moved_1s_mm', '', '.0f')} / {f('moved_2s_mm', ' mm', '.0f')} in 0.2/0.5/1/2 s; tracking max "
            f"{f('tracking_max_2s_before_mm', '', '.1f')} mm before, {f('tracking_max_2s_after_mm', ' mm', '.1f')} "
            f"after; joint limit hits {r.get('joint_limit_hits')}; load {r['load_average_1min']:.1f}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument('--config', default='paper.yaml')
    ap.add_argument('--faults', nargs='+', default=['kill', 'stall'], choices=('kill', 'stall'))
    ap.add_argument('--watchdog', nargs='+', default=['off', 'on'], choices=('off', 'on'))
    ap.add_argument('--at', type=float, default=12.0, help='seconds after the start of stepping (default 12: the '
                                                           'square\'s second side)')
    ap.add_argument('--stall-ms', type=float, default=200.0)
    ap.add_argument('--timeout', type=float, default=0.1, help='command_watchdog_node.command_timeout_s')
    ap.add_argument('--duration', type=float, default=18.0, help='simulated seconds of each run')
    ap.add_argument('--repeats', type=int, default=1)
    ap.add_argument('--set', action='append', default=[], metavar='NODE.PARAM=VALUE',
                    help="vslam_run --set for every run (e.g. simulator_node.nan_efforts=false: the applied effort "
                         "in the joint states is what tells the hold)")
    ap.add_argument('--keep', default=None, help='keep the bags in this directory')
    ap.add_argument('--json', default=None, help='also write the JSON object here')
    ap.add_argument('--analyse', default=None, metavar='DIR',
                    help='no runs: analyse the bags a --keep DIR of an earlier call left (with their fault times)')
    args = ap.parse_args(argv)
    if args.analyse:
        rows = []
        for f in sorted(Path(args.analyse).glob('*.fault.json')):
            row = json.loads(f.read_text())
            row.update(analyse(f.parent / f.name[:-len('.fault.json')], row['t_fault_ns'], row['t_end_ns'],
                               *_hold_model(args.config)))
            rows.append(row)
            print(_line(row) if 'error' not in row else f"{f.name}: {row['error']}", flush=True)
        return _report(args, rows)
    work = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix='controller_death_'))
    work.mkdir(parents=True, exist_ok=True)
    rows = []
    for i in range(args.repeats):
        for fault in args.faults:
            for wd in args.watchdog:
                bag = work / f'{fault}_{wd}_{i}'
                if bag.exists():
                    shutil.rmtree(bag)
                try:
                    row = one_run(args, fault, wd == 'on', bag)
                except (RuntimeError, subprocess.TimeoutExpired) as exc:
                    row = {'fault': fault, 'watchdog': wd == 'on', 'error': str(exc),
                           'load_average_1min': os.getloadavg()[0]}
                rows.append(row)
                print(_line(row) if 'error' not in row else f"{fault} watchdog {wd}: {row['error']}", flush=True)
    if not args.keep:
        shutil.rmtree(work, ignore_errors=True)
    return _report(args, rows)


def _report(args, rows: list[dict]) -> int:
    summary = {}
    for fault in args.faults:
        for wd in args.watchdog:
            sel = [r for r in rows if r['fault'] == fault and r['watchdog'] == (wd == 'on') and 'error' not in r]
            if not sel:
                continue
            keys = ('on_last_torque_s', 'to_hold_s', 'moved_0.2s_mm', 'moved_0.5s_mm', 'moved_2s_mm',
                    'tracking_max_2s_before_mm', 'tracking_max_2s_after_mm', 'load_average_1min')
            summary[f'{fault}_watchdog_{wd}'] = {
                k: statistics.median(v) for k in keys if (v := [r[k] for r in sel if r.get(k) is not None])}
            summary[f'{fault}_watchdog_{wd}']['until_end'] = sum(bool(r.get('until_end')) for r in sel)
    result = {'bench': 'controller_death', 'config': args.config, 'at_s': args.at, 'stall_ms': args.stall_ms,
              'command_timeout_s': args.timeout, 'duration_s': args.duration, 'runs': rows, 'median': summary}
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=1) + '\n')
    print(json.dumps(result))
    return 0


if __name__ == '__main__':
    sys.exit(main())
