"""The evidence that a fault happened, collected from its run: from the loop's objects for an offline run
(:func:`run_offline`), from the bag and its run report for a vslam_run (:func:`read_fault_evidence`), and what the
bag says about the nodes' health (:func:`read_diagnostics`). ``rehearsal/faults.py`` runs the faults;
``rehearsal/fault_checks.py`` compares it with what each fault injects.
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import numpy as np


def run_offline(fault):
    """The offline loop of ``fault`` (a faults.Fault), with the observer deliveries and the plant's clamp counter
    recorded per step.

    The probes record what the nodes publish: one observer status per delivery with a report (stamped with the
    delivery step, carrying the frame stamp, its measurement count and the late-frame counters; dead reckoning when
    the frame had no measurement), and the plant's cumulative ``torque_clamps`` stamped with the step it has
    reached, as /simulator/status is.
    """
    from vslam_control.scenario.schema import load_scenario
    from vslam_control.world.offline_loop import ClosedLoop

    loop = ClosedLoop(load_scenario(fault.config, [*fault.overrides, f'simulator_node.duration_s={fault.duration}']))
    sim, fusion, dt = loop.sim, loop.fusion, loop.scn.control_dt
    n = int(round(fault.duration / dt))
    clamp_t, clamp_n = np.zeros(n), np.zeros(n, dtype=np.int64)
    deliveries: list[tuple[float, float, int, float]] = []
    nonfinite = [0]
    step, correct_frames = sim.step, fusion.correct_frames

    def probed_step(tau):
        nonfinite[0] += int(np.count_nonzero(~np.isfinite(np.asarray(tau, dtype=float))))
        i = sim.step_index
        step(tau)
        if i < n:
            clamp_t[i], clamp_n[i] = sim.t, sim.torque_clamps

    def probed_correct_frames(frames, dt_):
        k = fusion.step                    # the step the estimate refers to: the delivery step
        got = correct_frames(frames, dt_)
        if got is not None and got.report is not None:
            deliveries.append((k * dt, got.stamp_step * dt, got.measurements, (k - got.stamp_step) * dt))
        return got

    holding: list[tuple[float, bool]] = []
    control = loop.controller.step

    def probed_control(t, *args, **kwargs):
        out = control(t, *args, **kwargs)
        holding.append((t, bool(out.holding)))
        return out

    sim.step, fusion.correct_frames, loop.controller.step = probed_step, probed_correct_frames, probed_control
    res = loop.run()
    d = np.array(deliveries, dtype=float).reshape(-1, 4)
    evidence = {
        'kills': [], 'restarts': [], 'killed_instance_messages': {}, 'observer_rejoins_s': [], 'foreign_messages': {},
        'observer': {'delivered_s': d[:, 0], 'frame_s': d[:, 1], 'measurements': d[:, 2].astype(np.int64),
                     'dead_reckoning': d[:, 2] == 0, 'latency_s': d[:, 3]},
        'late_frames_compensated': int(fusion.compensated), 'late_frames_uncompensated': int(fusion.uncompensated),
        'torque_clamps': (clamp_t, clamp_n),
        'controller_holds': _intervals(holding),
        'nonfinite_torque_values': nonfinite[0],
        'raw_nonfinite_torques': res.extra.get('raw_nonfinite_torques'),
        'heartbeats': [], 'intrusion_reports': [], 'controller_safe_mode': [], 'controller_status_s': [],
    }
    return res.log, evidence, 0


_KILLED = re.compile(r'killed (\S+) \(SIGKILL\) at simulated t = ([-+0-9.eE]+) s')
_RESTARTED = re.compile(r'(\S+) exited with code (-?\d+); restarted at simulated t = ([-+0-9.eE]+) s')


def read_fault_evidence(bag: str | Path, report: dict | None = None) -> dict:
    """The evidence of a vslam_run bag: its run report's events and the status topics (see ``faults.run_fault``)."""
    from vslam_control.contract import topics as tp
    from vslam_control.contract.messages import ns_from_stamp, parse_float, status_values
    from vslam_control.recording.bag_reader import open_reader

    bag = Path(bag)
    if report is None:
        report = json.loads((bag / 'vslam_run_report.json').read_text())
    events = report.get('events', [])
    kills = [(m[1], float(m[2])) for e in events if (m := _KILLED.search(e))]
    restarts = [(m[1], int(m[2]), float(m[3])) for e in events if (m := _RESTARTED.search(e))]
    # A SIGKILLed node cannot report what it published; its restarted instance reports its own messages only. The
    # difference on the node's topics is what the killed instance published before it died.
    pub, recd = report.get('published', {}), report.get('recorded', {})
    restarted = {n for n, _, _ in restarts}
    killed_msgs = {node: {t.name: recd.get(t.name, 0) - pub.get(t.name, 0) for t in tp.TOPICS
                          if t.publisher == node and t.name in pub}
                   for node in restarted}
    # A node that ran once published exactly what the bag holds; more in the bag came from outside the run. On a
    # topic every node writes (/diagnostics) a killed instance's messages are unreported too.
    foreign = {t.name: recd.get(t.name, 0) - pub[t.name] for t in tp.TOPICS
               if t.name in pub and t.publisher not in restarted and recd.get(t.name, 0) > pub[t.name]
               and not (t.publisher == tp.ANY_PIPELINE_NODE and restarted)}

    obs: list[tuple[float, float, int, bool, float, int, int]] = []
    clamps: list[tuple[float, int]] = []
    raw: list[str] = []
    holding: list[tuple[float, bool]] = []
    nonfinite = 0
    wanted = {'/vslam/status', '/simulator/status', '/controller/status', '/effort_command'}
    reader = open_reader(bag)
    try:
        conns = [c for c in reader.connections if c.topic in wanted]
        for conn, _, data in reader.messages(connections=conns):
            msg = reader.deserialize(data, conn.msgtype)
            if conn.topic == '/effort_command':
                nonfinite += int(np.count_nonzero(~np.isfinite(np.asarray(msg.effort, dtype=float))))
                continue
            t = ns_from_stamp(msg.header.stamp) * 1e-9
            if conn.topic == '/vslam/status':
                v = status_values(msg, tp.OBSERVER_STATUS)
                if v is not None:
                    obs.append((t, parse_float(v.get('frame_stamp_s', '')), int(v.get('measurements', -1)),
                                v.get('mode') == 'dead_reckoning', parse_float(v.get('latency_s', '')),
                                int(v.get('late_frames_compensated', 0)), int(v.get('late_frames_uncompensated', 0))))
            elif conn.topic == '/simulator/status':
                v = status_values(msg, tp.SIMULATOR_STATUS)
                if v is not None and 'torque_clamps' in v:
                    clamps.append((t, int(v['torque_clamps'])))
            else:
                v = status_values(msg, tp.CONTROLLER_STATUS)
                if v is not None and 'holding' in v:
                    holding.append((t, v['holding'].strip().lower() == 'true'))
                if v is not None and 'raw_nonfinite_torques' in v:
                    raw.append(v['raw_nonfinite_torques'])
    finally:
        reader.close()
    frame_s = np.array([o[1] for o in obs])
    # In receive order a restarted observer shows up as frame stamps going back: it re-publishes from the oldest
    # step the topics' history still held when it joined.
    rejoins = [float(frame_s[i]) for i in range(1, len(frame_s)) if frame_s[i] < frame_s[i - 1]]
    clamps.sort()
    return {
        'kills': kills, 'restarts': restarts, 'killed_instance_messages': killed_msgs, 'observer_rejoins_s': rejoins,
        'foreign_messages': foreign,
        'observer': {'delivered_s': np.array([o[0] for o in obs]), 'frame_s': frame_s,
                     'measurements': np.array([o[2] for o in obs], dtype=np.int64),
                     'dead_reckoning': np.array([o[3] for o in obs], dtype=bool),
                     'latency_s': np.array([o[4] for o in obs])},
        'late_frames_compensated': obs[-1][5] if obs else 0, 'late_frames_uncompensated': obs[-1][6] if obs else 0,
        'torque_clamps': (np.array([c[0] for c in clamps]), np.array([c[1] for c in clamps], dtype=np.int64)),
        'controller_holds': _intervals(sorted(holding, key=lambda h: h[0])),
        'nonfinite_torque_values': nonfinite,
        'raw_nonfinite_torques': int(raw[-1]) if raw else None,
        **read_diagnostics(bag),
    }


def read_diagnostics(bag: str | Path) -> dict:
    """What a vslam_run bag says about the nodes' health: ``heartbeats`` (every node's reports on /diagnostics,
    health.HeartbeatRecord, in recorded order), ``intrusion_reports`` ((t, name, message) of the ERROR reports with
    an intrusion_kind), ``controller_safe_mode``, the intervals in which /controller/status said safe_mode, and
    ``controller_status_s``, the stamps of /controller/status (those the controller's heartbeats can have)."""
    from vslam_control.contract import topics as tp
    from vslam_control.contract.messages import ns_from_stamp, status_values
    from vslam_control.recording.bag_reader import open_reader
    from vslam_control.recording.health import INTRUSION_KEY, heartbeats_of

    beats, intrusions, safe = [], [], []
    reader = open_reader(Path(bag))
    try:
        conns = [c for c in reader.connections if c.topic in ('/diagnostics', '/controller/status')]
        for conn, _, data in reader.messages(connections=conns):
            msg = reader.deserialize(data, conn.msgtype)
            t = ns_from_stamp(msg.header.stamp) * 1e-9
            if conn.topic == '/controller/status':
                v = status_values(msg, tp.CONTROLLER_STATUS)
                if v is not None and 'safe_mode' in v:
                    safe.append((t, v['safe_mode'].strip().lower() == 'true'))
                continue
            beats.extend(heartbeats_of(msg))
            intrusions.extend((t, st.name, st.message) for st in msg.status
                              if any(kv.key == INTRUSION_KEY for kv in st.values))
    finally:
        reader.close()
    safe.sort(key=lambda s: s[0])
    return {'heartbeats': beats, 'intrusion_reports': intrusions, 'controller_safe_mode': _intervals(safe),
            'controller_status_s': [t for t, _ in safe]}


def _intervals(samples: list[tuple[float, bool]]) -> list[tuple[float, float]]:
    """(start, end) of the runs of True in time-ordered (t, flag) samples; end is the first False (inf: never)."""
    out: list[tuple[float, float]] = []
    start = None
    for t, flag in samples:
        if flag and start is None:
            start = t
        elif not flag and start is not None:
            out.append((float(start), float(t)))
            start = None
    if start is not None:
        out.append((float(start), math.inf))
    return out
