"""Who may publish on a node's inputs, and what happens when someone else does (issue 13).

The topic table (topics.py) names each topic's one publisher node. DDS Security is not available in the PyPI
wheels, so identity comes from the ROS graph: what a node can and cannot tell apart.

- It CAN tell how many publisher endpoints its subscription is matched with (``get_publisher_count``, a DDS
  reader's matched-writer count: 2-4 µs, checked on every message, and a message can only come from a matched
  writer), and the node name, namespace and GID of every publisher endpoint on a topic
  (``get_publishers_info_by_topic``, ~100 µs, looked up only when the count is not 1 and on a 4 Hz watch).
  Measured here: the graph already lists a new publisher when its first message is delivered.
- It CANNOT tell which endpoint sent a given message: rclpy 7.1's message info has timestamps and sequence
  numbers only, and the EventsExecutor rejects two-argument callbacks. So while a topic has more than one
  publisher, no message on it can be attributed, and none is used (realtime) or each is checked against the
  step it claims (lockstep: two different messages for one step are an intrusion, see InputGate.accept).

Rules, per input topic:
- a publisher whose node is not the table's (or its namespace is not the node's own) is an intrusion at once;
- a second endpoint with the expected name is ambiguous for ``duplicate_publisher_grace_s`` (the endpoint of a
  SIGKILLed node stays in the graph until its lease expires: vslam_run's profile sets 3 s), then an intrusion:
  an impersonator cannot hide behind a restart for longer than that;
- an intrusion is latched: logged with topic and node, counted, published on /diagnostics at level ERROR, and
  handed to the node (the controller goes to safe mode, a realtime simulator applies its own safe torque).

Not covered: a publisher that takes the expected name after killing the real node (nothing in the graph
differs), one that matches, sends and leaves between two checks of a message's source (the step checks still
apply), and service clients (parameter services are reachable by anyone in the domain: use vslam_run --isolate).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass

#: intrusion kinds (the ``kind`` value on /diagnostics)
UNEXPECTED = 'unexpected_publisher'
DUPLICATE = 'duplicate_publisher'
CONFLICT = 'conflicting_message'

WATCH_PERIOD_S = 0.25
UNKNOWN_NODE = '_NODE_NAME_UNKNOWN_'      # rmw's name for an endpoint whose participant has not named its nodes


@dataclass(frozen=True)
class Intrusion:
    topic: str
    kind: str
    publisher: str        # fully qualified node name of the intruder ('' when a message conflict names none)
    detail: str

    def describe(self) -> str:
        who = f" by node '{self.publisher}'" if self.publisher else ''
        return f'{self.kind} on {self.topic}{who}: {self.detail}'


def fqn(namespace: str, name: str) -> str:
    return (namespace.rstrip('/') + '/' + name) if namespace not in ('', '/') else '/' + name


class PublisherWatch:
    """The graph side of intrusion detection over a set of topics (a node's inputs, or vslam_run's whole table).

    ``allowed[topic]``: fully qualified node names that may publish on it. ``now`` is a monotonic clock (wall
    seconds). Found intrusions are reported once each through ``on_intrusion``.
    """

    def __init__(self, graph, allowed: dict[str, frozenset[str]], grace_s: float,
                 on_intrusion: Callable[[Intrusion], None], now: Callable[[], float] = time.monotonic):
        self.graph = graph                    # anything with get_publishers_info_by_topic (an rclpy Node)
        self.allowed = dict(allowed)
        self.grace_s = float(grace_s)
        self.on_intrusion = on_intrusion
        self.now = now
        self.intrusions: list[Intrusion] = []
        self._reported: set[tuple[str, str, str]] = set()
        self._ambiguous_since: dict[str, float] = {}
        self._unnamed_since: dict[str, float] = {}
        self._tolerate_until: dict[str, float] = {}     # node fqn → a restart's stale endpoint is expected
        #: every foreign publisher seen: topic → {fqn: first-seen monotonic time}
        self.foreign: dict[str, dict[str, float]] = {}
        self.listed: dict[str, int] = {}                # publisher endpoints the graph listed at the last look
        self.resolved: dict[str, str] = {}              # table name → the name in the graph (remapped, namespaced)
        self._gids: dict[str, frozenset[bytes]] = {}
        self._epoch: dict[str, int] = {}

    def epoch_of(self, topic: str, refresh: bool = False) -> int:
        """A number that changes whenever the set of publisher endpoints (GIDs) on ``topic`` changes, as last seen
        (``refresh``: look at the graph now)."""
        if refresh and topic in self.allowed:
            self.inspect(topic)
        return self._epoch.get(topic, 0)

    def tolerate_duplicates(self, node_fqn: str, seconds: float) -> None:
        """A restart of ``node_fqn`` leaves its old endpoints in the graph for a lease: not an intrusion."""
        self._tolerate_until[node_fqn] = self.now() + seconds

    def report(self, intrusion: Intrusion) -> None:
        key = (intrusion.topic, intrusion.kind, intrusion.publisher)
        if key in self._reported:
            return
        self._reported.add(key)
        self.intrusions.append(intrusion)
        self.on_intrusion(intrusion)

    def inspect(self, topic: str) -> str:
        """'ok', 'ambiguous' (duplicate expected names within the grace) or 'intrusion' for one topic now."""
        infos = self.graph.get_publishers_info_by_topic(self.resolved.get(topic, topic))
        allowed = self.allowed[topic]
        names = [fqn(i.node_namespace, i.node_name) for i in infos]
        self.listed[topic] = len(names)
        gids = frozenset(bytes(i.endpoint_gid) for i in infos)
        if gids != self._gids.get(topic):
            self._gids[topic] = gids
            self._epoch[topic] = self._epoch.get(topic, 0) + 1
        verdict = 'ok'
        now = self.now()
        unnamed = [n for n in names if UNKNOWN_NODE in n]
        if unnamed:
            # The endpoint is known before its participant's node names are (they come in a separate discovery
            # message): unattributed for now; a plain DDS writer that never names a node stays so, and after the
            # grace it is an intrusion.
            names = [n for n in names if UNKNOWN_NODE not in n]
            since = self._unnamed_since.setdefault(topic, now)
            if now - since > self.grace_s:
                self.report(Intrusion(topic, UNEXPECTED, '(a DDS participant without a ROS node name)',
                                      f'unnamed for more than {self.grace_s:g} s'))
                return 'intrusion'
        else:
            self._unnamed_since.pop(topic, None)
        for name in names:
            if name not in allowed:
                self.foreign.setdefault(topic, {}).setdefault(name, now)
                self.report(Intrusion(topic, UNEXPECTED, name, f'{len(names)} publishers, allowed only '
                                      f"{', '.join(sorted(allowed))}"))
                verdict = 'intrusion'
        if verdict == 'intrusion':
            return verdict
        doubled = sorted({n for n in names if names.count(n) > 1})
        if not doubled or all(self._tolerate_until.get(n, -1.0) >= now for n in doubled):
            self._ambiguous_since.pop(topic, None)
            return 'ok' if not (doubled or unnamed) else 'ambiguous'
        since = self._ambiguous_since.setdefault(topic, now)
        if now - since > self.grace_s:
            self.report(Intrusion(topic, DUPLICATE, doubled[0], f'{names.count(doubled[0])} endpoints with the '
                                  f'expected name for more than {self.grace_s:g} s'))
            return 'intrusion'
        return 'ambiguous'

    def check(self, topics: Iterable[str] | None = None) -> list[Intrusion]:
        """Inspect every watched topic (or ``topics``); returns the intrusions found so far."""
        for topic in (self.allowed if topics is None else topics):
            self.inspect(topic)
        return self.intrusions


class SourceGuard(PublisherWatch):
    """A node's per-message source check on its DDS input subscriptions (bus-delivered inputs cannot be reached
    from outside the process and are only watched)."""

    def __init__(self, graph, allowed: dict[str, frozenset[str]], grace_s: float,
                 on_intrusion: Callable[[Intrusion], None], realtime: bool, enabled: bool = True):
        super().__init__(graph, allowed, grace_s, on_intrusion)
        self.realtime = realtime
        self.enabled = enabled
        self._subs: dict[str, object] = {}
        self._verdict: dict[str, tuple[int, float, str]] = {}    # topic → (matched count, when, verdict)
        #: inputs whose messages carry no stamp (the forward_command array): no step check backs up a message from
        #: an ambiguous source, so there, as in realtime, none is used
        self.unstamped: set[str] = set()

    def report(self, intrusion: Intrusion) -> None:
        """With ``intrusion_detection`` off only the step checks' conflicts are intrusions (foreign publishers are
        still noted, in :attr:`foreign`)."""
        if self.enabled or intrusion.kind == CONFLICT:
            super().report(intrusion)

    def watch(self, topic: str, subscription) -> None:
        if subscription is not None and topic in self.allowed:
            self._subs[topic] = subscription
            self.resolved[topic] = subscription.topic_name

    def unwatch(self, topic: str) -> None:
        """The subscription on ``topic`` is gone (the node was deactivated)."""
        self._subs.pop(topic, None)
        self._verdict.pop(topic, None)

    def source_ok(self, topic: str) -> bool:
        """May the message just taken on ``topic`` be used? True while its subscription has one publisher."""
        sub = self._subs.get(topic)
        if sub is None or not self.enabled:
            return True
        n = sub.get_publisher_count()
        if n <= 1:
            return True
        now = self.now()
        cached = self._verdict.get(topic)
        if cached is None or cached[0] != n or now - cached[1] > WATCH_PERIOD_S:
            verdict = self.inspect(topic)
            if verdict == 'ok' and self.listed.get(topic, 0) < n:
                # The subscription is matched with more writers than the graph lists yet: not attributable.
                verdict = 'ambiguous'
            cached = (n, now, verdict)
            self._verdict[topic] = cached
        # Lockstep checks every message against the step it claims (InputGate.accept); realtime has no such
        # check, so while the source is ambiguous nothing is used.
        return cached[2] == 'ok' or (cached[2] == 'ambiguous' and not self.realtime and topic not in self.unstamped)
