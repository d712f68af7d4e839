"""A garbage flood against a realtime run: deadline misses with and without it (issue 13, target ≤ 1.2×).

    python bench/flood.py [--duration 20] [--repeats 2] [--rate 200] [--json bench/flood.json]

An outside process joins the run's domain (``vslam_run --no-isolate --mode realtime``, separate processes, the
paper scenario at 1 kHz) and publishes invalid messages on every input topic of the pipeline at ``--rate`` Hz per
topic: NaN content, wrong frames, stamps between steps, negative and far-future stamps, cycling. The nodes must
reject them before any expensive work (the stamp and source checks come before parsing). Runs with and without the
flood alternate; the simulator's final /simulator/status gives the deadline misses. A benchmark, not a test: it
prints its numbers.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

INPUTS = ('/effort_command', '/joint_states', '/ee_twist', '/ground_truth/ee_pose', '/landmarks', '/vslam/pose',
          '/vslam/status')
NAMES = ['slew', 'lift', 'tilt', 'wrist_yaw', 'wrist_pitch', 'wrist_roll']
MS = 1_000_000


def flooder(domain: int, rate: float) -> int:
    """The outside process: invalid messages on every input topic until killed."""
    os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    import numpy as np
    import rclpy
    from rclpy.node import Node

    from vslam_control.contract import messages as m
    from vslam_control.contract.topics import BY_NAME
    from vslam_control.ros.qos import topic_qos

    rclpy.init(domain_id=domain)
    node = Node('flooder')
    clock = [0]

    def on_clock(msg):
        clock[0] = max(clock[0], msg.clock.sec * 10**9 + msg.clock.nanosec)
    node.create_subscription(m.msg_class('Clock'), '/clock', on_clock, topic_qos('/clock'))
    pubs = {t: node.create_publisher(m.msg_class(BY_NAME[t].msgtype.rsplit('/', 1)[-1]), t, topic_qos(t))
            for t in INPUTS}
    nan6 = np.full(6, np.nan)
    eye = np.eye(3)
    kinds = ('nan', 'frame', 'off_grid', 'negative', 'far_future')
    sent = [0]

    def garbage(topic: str, kind: str):
        ns = {'off_grid': clock[0] + 1, 'negative': -MS, 'far_future': clock[0] + 10**12}.get(kind, clock[0])
        frame = 'nowhere' if kind == 'frame' else None
        vec = nan6 if kind == 'nan' else np.zeros(6)
        if topic in ('/effort_command', '/joint_states'):
            return m.make_joint_state(ns, NAMES, vec, vec, vec)
        if topic == '/ee_twist':
            return m.make_twist_stamped(ns, frame or 'camera', vec)
        if topic in ('/ground_truth/ee_pose', '/vslam/pose'):
            return m.make_pose_stamped(ns, frame or 'base_link', eye, vec[:3])
        if topic == '/landmarks':
            return m.make_point_cloud(ns, frame or 'camera', np.arange(100, 104), np.tile(vec[:3], (4, 1)))
        return m.make_status(ns, 'vslam_observer', {'potential': float(vec[0]), 'measurements': 4})

    def tick():
        kind = kinds[sent[0] % len(kinds)]
        for topic, pub in pubs.items():
            pub.publish(garbage(topic, kind))
        sent[0] += 1
    node.create_timer(1.0 / rate, tick)
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, Exception):       # noqa: BLE001 - killed by the benchmark
        pass
    return 0


def realtime_run(duration: float, flood_rate: float | None) -> dict:
    from rosbags.highlevel import AnyReader

    from vslam_control.contract.messages import status_values

    bag = Path(tempfile.mkdtemp(prefix='flood_')) / 'bag'
    cmd = [sys.executable, '-m', 'vslam_control.cli.run', '--no-isolate', '--mode', 'realtime', '--duration',
           str(duration), '--bag', str(bag), '--no-metrics']
    run = subprocess.Popen(cmd, stderr=subprocess.PIPE, text=True)
    flood = None
    lines = []
    for line in run.stderr:
        lines.append(line)
        found = re.search(r'ROS_DOMAIN_ID=(\d+)', line)
        if found and flood_rate is not None and flood is None:
            flood = subprocess.Popen([sys.executable, __file__, '--flooder', found[1], '--rate', str(flood_rate)],
                                     stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    run.wait()
    if flood is not None:
        flood.terminate()
        flood.wait()
    last = None
    with AnyReader([bag]) as reader:
        conns = [c for c in reader.connections if c.topic == '/simulator/status']
        for c, _, raw in reader.messages(connections=conns):
            vals = status_values(reader.deserialize(raw, c.msgtype), 'vslam_simulator')
            if vals is not None:
                last = vals
    report = json.loads((bag / 'vslam_run_report.json').read_text())
    steps = int(last['step'])
    return {'flood_hz_per_topic': flood_rate, 'exit_code': run.returncode, 'steps': steps,
            'deadline_misses': int(last['deadline_misses']),
            'deadline_miss_fraction': int(last['deadline_misses']) / max(steps, 1),
            'dropped_by_simulator': int(last['dropped_messages']), 'intrusions_reported': len(report['intrusions']),
            'recorded_messages': sum(report['recorded'].values()),
            'published_by_pipeline': sum(report['published'].values())}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument('--duration', type=float, default=20.0, help='simulated (= wall) seconds per run')
    ap.add_argument('--repeats', type=int, default=2, help='runs of each kind, alternating')
    ap.add_argument('--rate', type=float, default=200.0, help='garbage messages per second per input topic')
    ap.add_argument('--json', default=str(Path(__file__).with_name('flood.json')))
    ap.add_argument('--flooder', type=int, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.flooder is not None:
        return flooder(args.flooder, args.rate)
    rows = []
    t0 = time.monotonic()
    for _ in range(args.repeats):
        for rate in (None, args.rate):
            rows.append(realtime_run(args.duration, rate))
            r = rows[-1]
            print(f"{'flood ' + format(rate, 'g') + ' Hz/topic' if rate else 'no flood':<22} misses "
                  f"{r['deadline_misses']:>6} / {r['steps']} ({100 * r['deadline_miss_fraction']:.2f} %), "
                  f"simulator dropped {r['dropped_by_simulator']}, intrusions reported {r['intrusions_reported']}, "
                  f"exit {r['exit_code']}", flush=True)
    quiet = statistics.median(r['deadline_miss_fraction'] for r in rows if r['flood_hz_per_topic'] is None)
    loud = statistics.median(r['deadline_miss_fraction'] for r in rows if r['flood_hz_per_topic'] is not None)
    ratio = loud / quiet if quiet > 0 else float('inf') if loud > 0 else 1.0
    print(f'\nmedian deadline-miss fraction: {100 * quiet:.2f} % without, {100 * loud:.2f} % with a '
          f'{args.rate:g} Hz garbage flood on each of {len(INPUTS)} input topics: ratio {ratio:.2f} '
          f"(target ≤ 1.2: {'met' if ratio <= 1.2 else 'NOT met'}); {time.monotonic() - t0:.0f} s")
    Path(args.json).write_text(json.dumps({'runs': rows, 'median_miss_fraction_quiet': quiet,
                                           'median_miss_fraction_flood': loud, 'ratio': ratio,
                                           'duration_s': args.duration, 'rate_hz_per_topic': args.rate},
                                          indent=2) + '\n')
    return 0


if __name__ == '__main__':
    sys.exit(main())
