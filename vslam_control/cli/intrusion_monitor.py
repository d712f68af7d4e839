"""vslam_run's own watch for intrusions into its run: publishers in the graph that the topic table does not allow,
and the intrusions the nodes report on /diagnostics (ros/intrusion.py does the graph side for both).
"""

from __future__ import annotations

import sys
import time

from vslam_control.scenario.components import pipeline_topics
from vslam_control.scenario.schema import SHARED, trusted_publishers


class IntrusionMonitor:
    """vslam_run's own watch on the run's graph (every single-writer topic of the table, and /diagnostics), and the
    intrusions the nodes report on /diagnostics (ros/intrusion.py). The recorder node is its graph view."""

    def __init__(self, recorder, scn, sensor: str, sim_time_s, mode: str = 'lockstep'):
        from vslam_control.contract.topics import allowed_publishers
        from vslam_control.ros.intrusion import PublisherWatch

        self.enabled = bool(scn.value(SHARED, 'intrusion_detection'))
        self.grace_s = float(scn.value(SHARED, 'duplicate_publisher_grace_s'))
        trusted = trusted_publishers(scn)
        allowed = {t.name: frozenset('/' + n for n in allowed_publishers(t, sensor)) | trusted.get(t.name, frozenset())
                   for t in pipeline_topics(scn, mode)}
        self.sim_time_s = sim_time_s
        self.found: list[str] = []                        # one line per intrusion, in the order seen
        self.first_seen_s: dict[tuple[str, str], float] = {}
        self.watch = PublisherWatch(recorder, allowed, self.grace_s, self._found_by_graph)
        self._next = 0.0

    def _found_by_graph(self, intrusion) -> None:
        self.first_seen_s.setdefault((intrusion.topic, intrusion.publisher), self.sim_time_s())
        self._add(f'{intrusion.describe()} (seen by vslam_run)')

    def _add(self, line: str) -> None:
        if line not in self.found:
            self.found.append(line)
            print(f'\nvslam_run: intrusion: {line}', file=sys.stderr)

    def on_diagnostics(self, raw: bytes) -> None:
        """A node's report on /diagnostics (level ERROR with an intrusion_kind)."""
        from rclpy.serialization import deserialize_message

        from vslam_control.contract import messages as m
        try:
            msg = deserialize_message(raw, m.msg_class('DiagnosticArray'))
        except Exception:                       # noqa: BLE001 - an undecodable report is itself not ours
            return
        for st in msg.status:
            level = st.level[0] if isinstance(st.level, bytes) else int(st.level)
            if level >= 2 and any(kv.key == 'intrusion_kind' for kv in st.values):
                self._add(f'{st.name} reports {st.message}')

    def poll(self, now: bool = False) -> None:
        """Look at the graph (every 0.25 s, or ``now``)."""
        if self.enabled and (now or time.monotonic() >= self._next):
            self._next = time.monotonic() + 0.25
            self.watch.check()

    def restarted(self, name: str) -> None:
        """A restart leaves the old endpoints in the graph until their lease expires (3 s in the run's profile)."""
        self.watch.tolerate_duplicates('/' + name, self.grace_s)

    def foreign_publishers(self) -> dict[str, list[dict]]:
        out: dict[str, list[dict]] = {}
        for topic, names in self.watch.foreign.items():
            for name in names:
                ns, _, node = name.rpartition('/')
                out.setdefault(topic, []).append({'node': node, 'namespace': ns or '/',
                                                  'first_seen_s': self.first_seen_s.get((topic, name))})
        return out
