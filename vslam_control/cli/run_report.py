"""What vslam_run says about its run: the progress of simulated time while it runs; at its end the run report, which
compares what each node says it published with what the bag holds, and the CPU share of each process.
"""

from __future__ import annotations

import sys
from pathlib import Path


class Progress:
    """Simulated time of the run on stderr: a bar rewritten in place on a terminal, else a line every quarter."""

    def __init__(self, total_s: float):
        self.total = max(total_s, 1e-9)
        self.tty = sys.stderr.isatty()
        self.next_mark = 0.25

    def show(self, t: float) -> None:
        frac = min(t / self.total, 1.0)
        if self.tty:
            n = int(frac * 30)
            print(f'\r[{"#" * n}{"." * (30 - n)}] {t:6.2f} / {self.total:.2f} s sim', end='', file=sys.stderr,
                  flush=True)
        elif frac >= self.next_mark:
            print(f'simulated {t:.2f} / {self.total:.2f} s', file=sys.stderr, flush=True)
            self.next_mark += 0.25

    def done(self) -> None:
        if self.tty:
            print(file=sys.stderr)


def cpu_line(report: dict) -> str:
    """'simulator_node 35 %, ..., recorder 40 %' from the run report (CPU share of each process's lifetime)."""
    parts = [f"{'+'.join(p['nodes'])} {100 * p['cpu_fraction']:.0f} %" for p in report.get('cpu_per_process', [])]
    rec = report.get('recorder_cpu')
    if rec:
        parts.append(f"recorder {100 * rec['cpu_fraction']:.0f} %")
    return ', '.join(parts) or 'not reported'


def check_completeness(report_dir: Path, recorded: dict[str, int], bag: Path,
                        events: list[str], extra: dict | None = None,
                        every: dict[str, int] | None = None) -> tuple[str, bool, dict]:
    """Compare what each node says it published with what the bag holds; write both next to the bag's data.

    Returns the verdict, whether the bag is complete, and the report written."""
    import json

    published: dict[str, int] = {}
    nodes = []
    cpu: dict[str, dict] = {}           # per process: its nodes, CPU seconds and CPU share of its lifetime
    for f in sorted(report_dir.glob('*.json')):
        try:
            rep = json.loads(f.read_text())
        except (OSError, ValueError):
            continue
        nodes.append(rep.get('node', f.stem))
        for topic, n in rep.get('published', {}).items():
            published[topic] = published.get(topic, 0) + n      # /diagnostics has several writers
        if 'cpu_s' in rep:
            proc = cpu.setdefault(str(rep.get('pid')), {'nodes': [], 'cpu_s': rep['cpu_s'], 'wall_s': rep['wall_s']})
            proc['nodes'].append(rep.get('node', f.stem))
            proc['cpu_fraction'] = proc['cpu_s'] / max(proc['wall_s'], 1e-9)
    if not published:
        return 'no node reported its published counts (killed?)', False, {}
    # A topic recorded every k-th message holds ceil(n / k) of the n published.
    expected = {t: -(-n // (every or {}).get(t, 1)) for t, n in published.items()}
    lost = {t: n - recorded.get(t, 0) for t, n in expected.items() if recorded.get(t, 0) < n}
    # A node killed with SIGKILL cannot report; its restarted instance reports what it published itself, so
    # recorded ≥ published on its topics and nothing counts as lost.
    report = {'published': published, 'recorded': recorded, 'lost': lost, 'reporting_nodes': nodes,
              'cpu_per_process': list(cpu.values()), 'events': events, **(extra or {})}
    (bag / 'vslam_run_report.json').write_text(json.dumps(report, indent=2) + '\n')
    if lost:
        return 'messages missing from the bag: ' + ', '.join(f'{t} {n}' for t, n in lost.items()), False, report
    return (f'bag complete: all {sum(published.values())} published messages recorded ({len(nodes)} nodes '
            'reported)', True, report)
