"""PublisherWatch.inspect (ros/intrusion.py) on a fake graph and a fake clock (issue 28, item 2): every publisher of
a topic is checked, not only the first; a second endpoint with the expected name is ambiguous within the grace and
a duplicate_publisher intrusion (kind exactly that, naming the node) after it, unless a restart is tolerated."""

from types import SimpleNamespace

import pytest

from vslam_control.ros.intrusion import DUPLICATE, UNEXPECTED, PublisherWatch

TOPIC = '/effort_command'
OWNER = '/controller_node'


class FakeGraph:
    """``get_publishers_info_by_topic`` over a mutable list of (namespace, node name) per topic."""

    def __init__(self):
        self.pubs: dict[str, list[tuple[str, str]]] = {}

    def get_publishers_info_by_topic(self, topic):
        return [SimpleNamespace(node_namespace=ns, node_name=n, endpoint_gid=bytes([i + 1]) * 16)
                for i, (ns, n) in enumerate(self.pubs.get(topic, []))]


class FakeClock:
    def __init__(self):
        self.t = 100.0

    def __call__(self):
        return self.t


def _watch(grace=5.0):
    graph, clock, found = FakeGraph(), FakeClock(), []
    watch = PublisherWatch(graph, {TOPIC: frozenset({OWNER})}, grace, found.append, now=clock)
    return watch, graph, clock, found


def test_one_expected_publisher_is_ok():
    watch, graph, _, found = _watch()
    graph.pubs[TOPIC] = [('/', 'controller_node')]
    assert watch.inspect(TOPIC) == 'ok'
    assert found == [] and watch.listed[TOPIC] == 1


@pytest.mark.parametrize('position', [0, 1, 2])
def test_a_foreign_publisher_is_an_intrusion_wherever_the_graph_lists_it(position):
    watch, graph, _, found = _watch()
    pubs = [('/', 'controller_node'), ('/', 'controller_node')]
    pubs.insert(position, ('/', 'rogue'))
    graph.pubs[TOPIC] = pubs
    assert watch.inspect(TOPIC) == 'intrusion'
    assert [(f.topic, f.kind, f.publisher) for f in found] == [(TOPIC, UNEXPECTED, '/rogue')]
    assert set(watch.foreign[TOPIC]) == {'/rogue'}


def test_the_expected_name_in_another_namespace_is_foreign():
    watch, graph, _, found = _watch()
    graph.pubs[TOPIC] = [('/', 'controller_node'), ('/other', 'controller_node')]
    assert watch.inspect(TOPIC) == 'intrusion'
    assert [(f.kind, f.publisher) for f in found] == [(UNEXPECTED, '/other/controller_node')]


def test_a_duplicate_expected_name_is_ambiguous_within_the_grace_then_a_duplicate_publisher_intrusion():
    watch, graph, clock, found = _watch(grace=5.0)
    graph.pubs[TOPIC] = [('/', 'controller_node'), ('/', 'controller_node')]
    assert watch.inspect(TOPIC) == 'ambiguous'
    clock.t += 4.9
    assert watch.inspect(TOPIC) == 'ambiguous'
    assert found == []
    clock.t += 0.2                                     # 5.1 s after it was first seen doubled
    assert watch.inspect(TOPIC) == 'intrusion'
    assert len(found) == 1
    f = found[0]
    assert (f.topic, f.kind, f.publisher) == (TOPIC, DUPLICATE, OWNER)
    assert f.detail.startswith('2 endpoints with the expected name')
    assert f.describe().startswith(f"{DUPLICATE} on {TOPIC} by node '{OWNER}'")
    # latched and reported once
    clock.t += 10.0
    assert watch.inspect(TOPIC) == 'intrusion'
    assert len(found) == 1 and watch.intrusions == found


def test_the_grace_restarts_when_the_duplicate_goes_away():
    watch, graph, clock, found = _watch(grace=5.0)
    graph.pubs[TOPIC] = [('/', 'controller_node'), ('/', 'controller_node')]
    assert watch.inspect(TOPIC) == 'ambiguous'
    clock.t += 4.0
    graph.pubs[TOPIC] = [('/', 'controller_node')]          # the stale endpoint's lease expired
    assert watch.inspect(TOPIC) == 'ok'
    clock.t += 2.0
    graph.pubs[TOPIC] = [('/', 'controller_node'), ('/', 'controller_node')]
    assert watch.inspect(TOPIC) == 'ambiguous'              # a new doubling: its own grace
    clock.t += 4.0
    assert watch.inspect(TOPIC) == 'ambiguous' and found == []
    clock.t += 1.5
    assert watch.inspect(TOPIC) == 'intrusion'
    assert [(f.kind, f.publisher) for f in found] == [(DUPLICATE, OWNER)]


def test_a_tolerated_restart_is_not_an_intrusion_until_the_tolerance_ends():
    watch, graph, clock, found = _watch(grace=1.0)
    watch.tolerate_duplicates(OWNER, 3.0)
    graph.pubs[TOPIC] = [('/', 'controller_node'), ('/', 'controller_node')]
    assert watch.inspect(TOPIC) == 'ambiguous'
    clock.t += 2.5
    assert watch.inspect(TOPIC) == 'ambiguous' and found == []
    clock.t += 1.0                                     # the tolerance is over: the grace starts now
    assert watch.inspect(TOPIC) == 'ambiguous'
    clock.t += 1.1
    assert watch.inspect(TOPIC) == 'intrusion'
    assert [(f.kind, f.publisher) for f in found] == [(DUPLICATE, OWNER)]


def test_check_inspects_every_topic_and_counts_endpoints():
    graph, clock, found = FakeGraph(), FakeClock(), []
    allowed = {'/a': frozenset({'/n1'}), '/b': frozenset({'/n2'})}
    watch = PublisherWatch(graph, allowed, 5.0, found.append, now=clock)
    graph.pubs['/a'] = [('/', 'n1')]
    graph.pubs['/b'] = [('/', 'n2'), ('/', 'n1')]
    assert [(f.topic, f.kind, f.publisher) for f in watch.check()] == [('/b', UNEXPECTED, '/n1')]
    assert watch.listed == {'/a': 1, '/b': 2}


@pytest.mark.parametrize('realtime', [False, True])
def test_an_impersonators_messages_are_refused_once_its_duplicate_name_is_an_intrusion(realtime):
    """The impersonator path at the node's per-message check (SourceGuard.source_ok): a second writer with the
    expected name; lockstep uses its messages (step checks back them up) only within the grace, realtime never;
    after the grace the intrusion is of kind duplicate_publisher exactly."""
    from vslam_control.ros.intrusion import SourceGuard

    graph, clock, found = FakeGraph(), FakeClock(), []
    guard = SourceGuard(graph, {TOPIC: frozenset({OWNER})}, 5.0, found.append, realtime=realtime)
    guard.now = clock
    sub = SimpleNamespace(topic_name=TOPIC, get_publisher_count=lambda: len(graph.pubs[TOPIC]))
    guard.watch(TOPIC, sub)
    graph.pubs[TOPIC] = [('/', 'controller_node')]
    assert guard.source_ok(TOPIC)
    graph.pubs[TOPIC].append(('/', 'controller_node'))
    assert guard.source_ok(TOPIC) is (not realtime)
    clock.t += 5.1
    assert not guard.source_ok(TOPIC)
    assert [(f.topic, f.kind, f.publisher) for f in found] == [(TOPIC, DUPLICATE, OWNER)]


def test_a_conflicting_message_is_counted_before_the_node_hears_of_the_conflict():
    """InputGate.accept: a lockstep simulator ends the run (and publishes its last status) inside on_conflict, so
    the conflicting_message drop must already be counted when on_conflict is called."""
    import logging

    from vslam_control.ros.input_gate import InputGate

    gate = InputGate(SimpleNamespace(get_logger=lambda: logging.getLogger('test_publisher_watch')))
    heard = []
    gate.on_conflict = lambda topic, k: heard.append((topic, k, dict(gate.drops)))
    assert gate.accept(TOPIC, 7, 7, 7, digest=1)
    assert gate.accept(TOPIC, 7, 8, 8, digest=1) is False            # the same message again: a duplicate
    assert heard == [] and gate.drops == {f'{TOPIC}:duplicate': 1}
    assert gate.accept(TOPIC, 7, 8, 8, digest=2) is False
    assert heard == [(TOPIC, 7, {f'{TOPIC}:duplicate': 1, f'{TOPIC}:conflicting_message': 1})]
