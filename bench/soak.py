"""Soak: resident memory of every process of a long ``vslam_run``, lockstep and realtime (issue 13, "Long runs").

    python bench/soak.py [--duration 150] [--modes lockstep,realtime] [--sample-s 1] [--warmup-s 20]
                         [--json bench/soak.json]

Runs ``python -m vslam_control.cli.run`` (vslam_run) once per mode for ``--duration`` simulated seconds, recording
into a bag under a temporary folder (deleted afterwards). Every ``--sample-s`` wall seconds it reads VmRSS from
/proc/<pid>/status of vslam_run itself (which hosts the recorder) and of every process below it (found through the
ppid field of /proc/<pid>/stat; a node is named by its ``-m vslam_control.ros.<name>`` command line). The simulated
time of each sample is vslam_run's own progress line (its stderr is a pseudo-terminal, so it shows the progress bar
continuously). For each process it prints the RSS at the end of the warm-up (``--warmup-s`` simulated seconds), at
the end of stepping, and the growth per simulated hour: the slope of a least-squares line of RSS against simulated
time over the samples after the warm-up. Target: at most ``--target-mb-per-h`` (1 MB) per simulated hour for every
process; PASS/FAIL per process. A benchmark, not a test: the numbers depend on the machine and its load.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import pty
import re
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

MB = 1e6
PROGRESS = re.compile(r'(\d+\.\d+) / (\d+\.\d+) s sim')      # the progress bar of vslam_run on a terminal
PROGRESS_PLAIN = re.compile(r'simulated (\d+\.\d+) / (\d+\.\d+) s')


# --------------------------------------------------------------------------- /proc
def children_of(root: int) -> list[int]:
    """Every live descendant of ``root`` (one pass over /proc/*/stat; its ppid field)."""
    parent: dict[int, int] = {}
    for entry in os.listdir('/proc'):
        if not entry.isdigit():
            continue
        try:
            stat = Path(f'/proc/{entry}/stat').read_text()
        except OSError:
            continue                                # exited meanwhile
        fields = stat.rsplit(')', 1)[-1].split()    # after "pid (comm)": state ppid ...
        parent[int(entry)] = int(fields[1])
    out, frontier = [], [root]
    while frontier:
        p = frontier.pop()
        kids = [c for c, pp in parent.items() if pp == p]
        out += kids
        frontier += kids
    return out


def rss_bytes(pid: int) -> tuple[int, int] | None:
    """(VmRSS, RssAnon) in bytes: all resident pages, and the anonymous ones only (the heap, the stacks, numpy
    buffers: what a leak grows; VmRSS also counts the pages of the libraries and files the process has touched)."""
    try:
        fields = dict(line.split(':', 1) for line in Path(f'/proc/{pid}/status').read_text().splitlines()
                      if line.startswith(('VmRSS:', 'RssAnon:')))
        return int(fields['VmRSS'].split()[0]) * 1024, int(fields['RssAnon'].split()[0]) * 1024
    except (OSError, KeyError, ValueError):
        pass
    return None


def process_name(pid: int) -> str | None:
    """'observer_node' for ``python -m vslam_control.ros.observer_node ...``, 'vslam_run' for the run itself."""
    try:
        argv = Path(f'/proc/{pid}/cmdline').read_bytes().split(b'\0')
    except OSError:
        return None
    argv = [a.decode(errors='replace') for a in argv if a]
    if not argv:
        return None                                 # a zombie
    for i, a in enumerate(argv[:-1]):
        if a == '-m':
            mod = argv[i + 1]
            if mod == 'vslam_control.cli.run':
                return 'vslam_run'
            return mod.rsplit('.', 1)[-1]
    return Path(argv[0]).name


# --------------------------------------------------------------------------- one run
class ProgressReader:
    """Reads vslam_run's stderr (a pseudo-terminal) in a thread: the latest simulated time and the text's tail."""

    def __init__(self, fd: int):
        self.fd = fd
        self.sim_s = 0.0
        self.total_s: float | None = None
        self.tail = ''
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        buf = ''
        while True:
            try:
                data = os.read(self.fd, 65536)
            except OSError:                         # EIO: every writer closed its end
                break
            if not data:
                break
            buf = (buf + data.decode(errors='replace'))[-4096:]
            found = PROGRESS.findall(buf) or PROGRESS_PLAIN.findall(buf)
            if found:
                self.sim_s, self.total_s = float(found[-1][0]), float(found[-1][1])
            self.tail = (self.tail + data.decode(errors='replace'))[-20000:]

    def join(self, timeout: float) -> None:
        self._thread.join(timeout)


def soak_run(mode: str, duration: float, sample_s: float, config: str) -> dict:
    """One vslam_run: per process (labelled by name) its samples [wall s, simulated s, RSS bytes]."""
    tmp = Path(tempfile.mkdtemp(prefix='soak_'))
    master, slave = pty.openpty()
    proc = None
    try:
        cmd = [sys.executable, '-m', 'vslam_control.cli.run', '--config', config, '--duration', str(duration),
               '--mode', mode, '--bag', str(tmp / f'bag_{mode}'), '--no-metrics']
        t0 = time.monotonic()
        proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=slave)
        os.close(slave)
        slave = -1
        reader = ProgressReader(master)
        names: dict[int, str] = {proc.pid: 'vslam_run'}
        samples: list[tuple[float, float, dict[int, int]]] = []
        next_t = t0
        while proc.poll() is None:
            now = time.monotonic()
            if now < next_t:
                try:
                    proc.wait(timeout=next_t - now)
                except subprocess.TimeoutExpired:
                    pass
                continue
            next_t += sample_s
            sim = reader.sim_s
            rss = {}
            for pid in [proc.pid, *children_of(proc.pid)]:
                if pid not in names:
                    name = process_name(pid)
                    if name is None:
                        continue
                    names[pid] = name
                value = rss_bytes(pid)
                if value is not None:
                    rss[pid] = value
            samples.append((time.monotonic() - t0, sim, rss))
        wall = time.monotonic() - t0
        reader.join(timeout=5.0)
        series = {label: {'pid': pid,
                          'series': [[round(w, 3), sim, *rss[pid]] for w, sim, rss in samples if pid in rss]}
                  for pid, label in _labels(names).items()}
        return {'mode': mode, 'returncode': proc.returncode, 'wall_s': wall, 'duration_s': reader.total_s or duration,
                'processes': series, 'stderr_tail': _without_progress(reader.tail)[-3000:]}
    finally:
        if proc is not None and proc.poll() is None:     # interrupted: let vslam_run stop its nodes first
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        if slave >= 0:
            os.close(slave)
        os.close(master)
        shutil.rmtree(tmp, ignore_errors=True)


def _without_progress(text: str) -> str:
    """The text as a terminal would show it: of each line, what follows its last carriage return."""
    return '\n'.join(line.rsplit('\r', 1)[-1] for line in text.replace('\r\n', '\n').split('\n'))


# --------------------------------------------------------------------------- analysis
def fit(series: list[list[float]], warmup_s: float, total_s: float) -> dict:
    """RSS at the end of the warm-up and of stepping, and the least-squares growth per simulated hour, of one
    process's samples [wall s, simulated s, RSS bytes, RssAnon bytes] (RssAnon: its growth too, as
    ``anon_growth_bytes_per_sim_hour``). Only samples while stepping count: after the warm-up, and before the
    simulated time reached its last value (later ones are the shutdown, which frees memory: a realtime run's last
    step is before ``total_s``, so the bound alone let the shutdown into the fit and pulled the slope below 0)."""
    last = max((row[1] for row in series), default=0.0)
    rows = [row for row in series if warmup_s <= row[1] < min(total_s, last)]
    pts = [(row[1], row[2]) for row in rows]
    if len(pts) < 3 or pts[-1][0] <= pts[0][0]:
        return {'samples_fitted': len(pts), 'rss_warmup_end_bytes': None, 'rss_end_bytes': None,
                'growth_bytes_per_sim_hour': None, 'anon_growth_bytes_per_sim_hour': None}
    times = [t for t, _ in pts]
    slope, _ = statistics.linear_regression(times, [float(r) for _, r in pts])
    anon = None
    if all(len(row) > 3 for row in rows):          # (outputs before RssAnon was sampled have none)
        anon = statistics.linear_regression(times, [float(row[3]) for row in rows])[0] * 3600.0
    return {'samples_fitted': len(pts), 'fitted_from_s': pts[0][0], 'fitted_to_s': pts[-1][0],
            'rss_warmup_end_bytes': pts[0][1], 'rss_end_bytes': pts[-1][1],
            'growth_bytes_per_sim_hour': slope * 3600.0, 'anon_growth_bytes_per_sim_hour': anon}


def sim_rate(series: list[list[float]], total_s: float) -> float | None:
    """Simulated seconds per wall second while stepping (first to last sample with 0 < simulated time < total)."""
    pts = [(row[0], row[1]) for row in series if 0.0 < row[1] < total_s]
    if len(pts) < 2 or pts[-1][0] <= pts[0][0]:
        return None
    return (pts[-1][1] - pts[0][1]) / (pts[-1][0] - pts[0][0])


def analyse(run: dict, warmup_s: float, target_mb_per_h: float) -> dict:
    """Every process of one run: the fit, and PASS (True) / FAIL (False) against the target (None: too few
    samples, e.g. a short-lived helper process)."""
    total = run['duration_s']
    procs = {}
    for label, proc in run['processes'].items():
        row = {'pid': proc['pid'], **fit(proc['series'], warmup_s, total)}
        g = row['growth_bytes_per_sim_hour']
        row['passed'] = None if g is None else g <= target_mb_per_h * MB
        row['series'] = proc['series']
        procs[label] = row
    root = run['processes'].get('vslam_run', {'series': []})['series']
    return {'mode': run['mode'], 'returncode': run['returncode'], 'duration_s': total, 'wall_s': run['wall_s'],
            'sim_s_per_wall_s': sim_rate(root, total), 'warmup_s': warmup_s, 'processes': procs,
            **({'stderr_tail': run['stderr_tail']} if run['returncode'] != 0 else {})}


def _labels(names: dict[int, str]) -> dict[int, str]:
    """pid → a unique label: the name, and name#2, ... if it occurs more than once (a restarted node)."""
    out, seen = {}, {}
    for pid in sorted(names):
        n = names[pid]
        seen[n] = seen.get(n, 0) + 1
        out[pid] = n if seen[n] == 1 else f'{n}#{seen[n]}'
    return out


def print_table(results: list[dict], target_mb_per_h: float) -> None:
    print(f'{"mode":<9} {"process":<22} {"RSS warm-up end":>16} {"RSS end":>10} {"growth / sim h":>15} '
          f'{"target":>8} {"":>4} {"anon / sim h":>13}')
    for res in results:
        for label, row in res['processes'].items():
            g = row['growth_bytes_per_sim_hour']
            if g is None:
                print(f'{res["mode"]:<9} {label:<22} {"(too few samples)":>16}')
                continue
            verdict = 'PASS' if row['passed'] else 'FAIL'
            anon = row.get('anon_growth_bytes_per_sim_hour')
            anon_txt = f'{anon / MB:>+8.2f} MB/h' if anon is not None else ''
            print(f'{res["mode"]:<9} {label:<22} {row["rss_warmup_end_bytes"] / MB:>13.1f} MB '
                  f'{row["rss_end_bytes"] / MB:>7.1f} MB {g / MB:>+11.2f} MB/h {"≤ " + str(target_mb_per_h):>8} '
                  f'{verdict:>4} {anon_txt}')
        rtf = res['sim_s_per_wall_s']
        rtf_txt = f'{rtf:.2f}' if rtf is not None else 'n/a'
        print(f'{res["mode"]:<9} ({res["duration_s"]:g} s simulated in {res["wall_s"]:.0f} s wall, '
              f'{rtf_txt} simulated s per wall s while stepping, vslam_run exit code {res["returncode"]})')


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument('--duration', type=float, default=150.0, help='simulated seconds per run (default 150)')
    ap.add_argument('--modes', default='lockstep,realtime', help='comma-separated: lockstep, realtime')
    ap.add_argument('--sample-s', type=float, default=1.0, help='wall seconds between RSS samples (default 1)')
    ap.add_argument('--warmup-s', type=float, default=20.0,
                    help='simulated seconds excluded from the fit (default 20)')
    ap.add_argument('--target-mb-per-h', type=float, default=1.0,
                    help='allowed growth per simulated hour, MB (default 1)')
    ap.add_argument('--config', default='paper.yaml', help='scenario (default config/paper.yaml)')
    ap.add_argument('--json', default=None, help='output file (default bench/soak.json; with --reanalyse: none)')
    ap.add_argument('--reanalyse', metavar='JSON', default=None,
                    help='do not run: fit the samples of an earlier output again (e.g. with another --warmup-s)')
    args = ap.parse_args()
    if args.reanalyse:
        old = json.loads(Path(args.reanalyse).read_text())
        runs, duration, sample_s = old['runs'], old['duration_s'], old['sample_s']
    else:
        modes = [m.strip() for m in args.modes.split(',') if m.strip()]
        bad = [m for m in modes if m not in ('lockstep', 'realtime')]
        if bad or not modes:
            ap.error(f'--modes: unknown mode(s) {", ".join(bad) or "(none)"}')
        duration, sample_s, runs = args.duration, args.sample_s, []
        args.json = args.json or 'bench/soak.json'
    if args.warmup_s >= duration:
        ap.error('--warmup-s must be shorter than --duration')
    results = []
    for mode in ([] if args.reanalyse else modes):
        print(f'soak: {mode}, {duration:g} s simulated ...', file=sys.stderr, flush=True)
        run = soak_run(mode, duration, sample_s, args.config)
        if run['returncode'] != 0:
            print(f'soak: vslam_run ({mode}) exited with code {run["returncode"]}:\n{run["stderr_tail"][-1500:]}',
                  file=sys.stderr)
        runs.append(run)
    results = [analyse(run, args.warmup_s, args.target_mb_per_h) for run in runs]
    print_table(results, args.target_mb_per_h)
    if args.json:
        machine = old['machine'] if args.reanalyse else {
            'python': platform.python_version(), 'platform': platform.platform(), 'cpus': os.cpu_count(),
            'load_average_at_end': os.getloadavg()}
        out = {'duration_s': duration, 'sample_s': sample_s, 'warmup_s': args.warmup_s,
               'target_bytes_per_sim_hour': args.target_mb_per_h * MB, 'machine': machine, 'runs': results}
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(out, indent=1) + '\n')
        print(f'wrote {args.json}')
    ok = all(r['returncode'] == 0 and all(p['passed'] is not False for p in r['processes'].values())
             for r in results)
    return 0 if ok else 1


if __name__ == '__main__':
    sys.exit(main())
