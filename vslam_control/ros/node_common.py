"""What the four nodes share: parameters from the one schema, QoS, step bookkeeping, main()."""

from __future__ import annotations

import sys
import time
from collections import deque
from collections.abc import Callable

import rclpy
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, ParameterType
from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from vslam_control.contract import messages as m
from vslam_control.contract.topics import BY_NAME, DATA, TOPICS, Qos, Topic, allowed_publishers, topics_for
from vslam_control.errors import ConfigError
from vslam_control.ros.intrusion import CONFLICT, WATCH_PERIOD_S, Intrusion, SourceGuard, fqn
from vslam_control.scenario.schema import BORROWED, SCHEMA, SHARED, Param, Scenario, build_scenario, trusted_publishers

_TYPES = {'float': ParameterType.PARAMETER_DOUBLE, 'int': ParameterType.PARAMETER_INTEGER,
          'bool': ParameterType.PARAMETER_BOOL, 'str': ParameterType.PARAMETER_STRING,
          'float[]': ParameterType.PARAMETER_DOUBLE_ARRAY, 'int[]': ParameterType.PARAMETER_INTEGER_ARRAY,
          'str[]': ParameterType.PARAMETER_STRING_ARRAY}

MODES = ('lockstep', 'realtime')


def qos_profile(q: Qos) -> QoSProfile:
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST, depth=q.depth,
        reliability=ReliabilityPolicy.RELIABLE if q.reliability == 'reliable' else ReliabilityPolicy.BEST_EFFORT,
        durability=(DurabilityPolicy.TRANSIENT_LOCAL if q.durability == 'transient_local'
                    else DurabilityPolicy.VOLATILE))


def topic_qos(name: str) -> QoSProfile:
    return qos_profile(BY_NAME[name].qos)


def _descriptor(p: Param) -> ParameterDescriptor:
    text = p.description + (f" (one of: {', '.join(p.choices)})" if p.choices else '')
    d = ParameterDescriptor(description=text)
    if p.kind in ('float[]', 'int[]', 'str[]'):
        # Lists are checked by the schema; dynamic typing lets [0, 1] stand for [0.0, 1.0] as it does in YAML.
        d.dynamic_typing = True
        return d
    d.type = _TYPES[p.kind]
    if p.kind == 'float' and p.min is not None and p.max is not None:
        d.floating_point_range = [FloatingPointRange(from_value=float(p.min), to_value=float(p.max), step=0.0)]
    if p.kind == 'int' and p.min is not None and p.max is not None:
        d.integer_range = [IntegerRange(from_value=int(p.min), to_value=int(p.max), step=1)]
    return d


# Parameters every node declares besides the schema: how it is scheduled.
EXTRA = (Param('mode', 'str', 'lockstep', 'lockstep (deterministic, waits for inputs) or realtime (wall clock)',
               choices=MODES),)


def declare_scenario(node: Node, section: str) -> tuple[Scenario, str]:
    """Declare the shared and ``section`` parameters of the schema and return the validated scenario and mode.

    Sections of other nodes keep their defaults, except the parameters this node borrows from them
    (config.BORROWED, declared under the same names); the scenario is validated exactly as the offline tools do.
    """
    values: dict[str, dict] = {s: {} for s in SCHEMA}
    mode = 'lockstep'
    borrowed = BORROWED.get(section, {})
    for sec in (SHARED, section, *borrowed):
        for p in SCHEMA[sec]:
            if p.name == 'use_sim_time' or (sec in borrowed and p.name not in borrowed[sec]):
                continue                      # rclpy declares use_sim_time itself
            default = None if isinstance(p.default, list) and not p.default else p.default
            try:
                node.declare_parameter(p.name, default, _descriptor(p))
            except Exception as exc:          # rclpy raises several types for a bad override
                raise ConfigError(f'{section}.{p.name}', f'{type(exc).__name__}: {exc}') from None
            v = node.get_parameter(p.name).value
            if v is None and sec in borrowed:
                v = _from_params_files(sec, p.name)
            if v is not None:
                values[sec][p.name] = list(v) if isinstance(v, (list, tuple)) or hasattr(v, 'tolist') else v
    for p in EXTRA:
        try:
            node.declare_parameter(p.name, p.default, _descriptor(p))
        except Exception as exc:
            raise ConfigError(f'{section}.{p.name}', f'{type(exc).__name__}: {exc}') from None
        mode = node.get_parameter('mode').value
    if mode not in MODES:
        raise ConfigError(f'{section}.mode', f"unknown mode '{mode}' (choose one of {', '.join(MODES)})")
    raw = {s: {'ros__parameters': v} for s, v in values.items() if v}
    return build_scenario(raw, node.get_name()), mode


#: the arguments rclpy was initialised with (run_nodes): where a node finds its parameter files
INIT_ARGS: list[str] = []


def _from_params_files(section: str, key: str):
    """A borrowed parameter the node was not given itself, from ``section`` of the parameter files the process
    was started with (--params-file), so that `marker_detector_node --ros-args --params-file config/camera.yaml`
    knows the marker ids the scenario lists under landmark_node. The last file that sets it wins, as in rcl."""
    from pathlib import Path

    import yaml

    found = None
    args = INIT_ARGS
    for i, a in enumerate(args[:-1]):
        if a != '--params-file':
            continue
        try:
            raw = yaml.safe_load(Path(args[i + 1]).read_text()) or {}
        except (OSError, yaml.YAMLError):
            continue                     # rcl itself reports an unreadable parameter file
        body = raw.get(section, {}) if isinstance(raw, dict) else {}
        params = body.get('ros__parameters', {}) if isinstance(body, dict) else {}
        if isinstance(params, dict) and key in params:
            found = params[key]
    return found


def run_node(name: str, make: Callable[[], Node], args: list[str] | None = None) -> int:
    """main() of one node."""
    return run_nodes(name, [make], args)


def run_nodes(name: str, makers: list[Callable[..., Node]], args: list[str] | None = None,
              topics: tuple[Topic, ...] = TOPICS) -> int:
    """init, build the nodes (ConfigError → one line, exit 2), spin them on one EventsExecutor, clean exit.

    Several makers (node classes) compose nodes in one process (``vslam_run --composed``); their topics are then
    handed over in-process (:class:`LocalBus`) and still published to DDS for everyone else.
    """
    import signal

    from rclpy.executors import ExternalShutdownException
    from rclpy.experimental import EventsExecutor
    from rclpy.signals import SignalHandlerOptions

    # Our own SIGINT/SIGTERM handling: rclpy's would invalidate the context at once, before the nodes could
    # flush what they published (the recorder must get every message) and report their counts.
    INIT_ARGS[:] = list(args if args is not None else sys.argv)
    rclpy.init(args=INIT_ARGS, signal_handler_options=SignalHandlerOptions.NO)
    stop = STOP_REQUESTS
    stop.clear()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda signum, _frame: stop.append(signum))
    nodes: list = []
    bus = LocalBus((make.NODE_NAME for make in makers), topics) if len(makers) > 1 else None
    try:
        try:
            for make in makers:
                nodes.append(make(bus=bus) if bus is not None else make())
        except ConfigError as exc:
            print(f'{name}: error: {exc}', file=sys.stderr)
            return 2
        # Standalone (autostart, the default): configure every node, then activate them; a node that fails to
        # configure is one line and exit 2, as a bad parameter always was. Under a lifecycle manager
        # (autostart false: vslam_run) the nodes wait, unconfigured, for its transitions.
        managed = [node for node in nodes if isinstance(node, PipelineNode)]     # (vslam_viz is a plain node)
        if all(node.autostart for node in managed):
            for node in managed:
                if node.trigger_configure() != TransitionCallbackReturn.SUCCESS:
                    print(f'{name}: error: {node.configure_error}', file=sys.stderr)
                    return 2
            for node in managed:
                node.trigger_activate()
        executor = EventsExecutor()
        for node in nodes:
            executor.add_node(node)
        # From here on SIGINT/SIGTERM stop the process cleanly (before the handlers above, Python's default turns a
        # SIGINT into a KeyboardInterrupt traceback, e.g. in an import): what a supervisor or a test waits for.
        print(f'{name}: ready', file=sys.stderr, flush=True)
        try:
            spin(executor, stop=stop, bus=bus)
        except (KeyboardInterrupt, ExternalShutdownException):
            pass
        finally:
            run_slack()                  # reports put off by realtime nodes are published before the flush
            for node in nodes:
                node.flush()             # every node, so that composed nodes also reach the recorder
            executor.shutdown()
        return max(int(getattr(node, 'exit_code', 0)) for node in nodes)
    finally:
        for node in nodes:
            node.write_report()
            node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()


def spin(executor, context=None, stop: list | None = None, bus: LocalBus | None = None,
         until: Callable[[], bool] | None = None) -> None:
    """Spin until the context shuts down, ``stop`` is non-empty or ``until()`` is true.

    EventsExecutor.spin() of rclpy 7.1 (Jazzy wheels) neither fires timers nor returns on SIGINT/SIGTERM, and
    it keeps a core busy; spin_once with a timeout in a loop does all three right (measured here). With a bus,
    its in-process messages are handed over first, and DDS (timers, services, the outside world) is polled
    without blocking between batches of them, so neither side starves the other.
    """
    ctx = context or rclpy.get_default_context()
    while ctx.ok() and not stop and not (until is not None and until()):
        if bus is not None and bus.pending:
            bus.run(LocalBus.BATCH)
            executor.spin_once(timeout_sec=0.0)
        elif SLACK:
            # Reporting deferred by realtime nodes (PipelineNode.later): one item, then DDS and the timers again,
            # so a tick that falls due is late by one item at most, never by the whole camera step's reporting.
            run_slack(1)
            executor.spin_once(timeout_sec=0.0)
        else:
            executor.spin_once(timeout_sec=0.1)


#: Work a realtime node has put off until the loop is idle (PipelineNode.later), in order; run_nodes drains it
#: before the nodes flush at shutdown.
SLACK: deque = deque()


def run_slack(limit: int | None = None) -> int:
    """Run what was put off, oldest first: all of it, or at most ``limit`` items. Returns how many ran."""
    n = 0
    while SLACK and (limit is None or n < limit):
        SLACK.popleft()()
        n += 1
    return n


class LocalBus:
    """In-process hand-off between composed nodes, as rclcpp's intra-process communication does it.

    A topic whose publisher node is composed in this process reaches the composed subscribers by reference,
    through one FIFO that the spin loop drains (never a nested call, so a lockstep loop cannot recurse), and is
    still published to DDS for everyone else (the recorder, tools). The composed subscribers do not subscribe
    to it over DDS as well: that delivery (take, deserialise, dispatch) is what the bus saves. So an outside
    publisher on such a topic is not heard inside the process; a composed process owns its topics. Subscribers
    only read the messages, and a publisher refills a message of its own only on topics no composed node
    subscribes to (:meth:`CountedPublisher.message`), so sharing them is safe.
    """

    BATCH = 64          # in-process callbacks between two non-blocking DDS polls

    #: per-step topics whose composed subscribers only read the message inside their callback (audited: they
    #: convert it to arrays at once), so a publisher may refill a message once its deliveries have run
    POOLED = frozenset({'/joint_states', '/ee_twist', '/ground_truth/ee_pose', '/vslam/pose', '/effort_command',
                        '/controller/desired_pose'})

    def __init__(self, node_names, topics: tuple[Topic, ...] = TOPICS):
        self.nodes = frozenset(node_names)
        self._publisher = {t.name: t.publisher for t in topics}
        self._callbacks: dict[str, list[Callable]] = {}
        self._queue: deque = deque()
        self.in_flight: dict[int, int] = {}      # id(message) → deliveries not yet run
        self._clock_source = None                # the TimeSource of share_clock

    def carries(self, topic: str) -> bool:
        return self._publisher.get(topic) in self.nodes

    def share_clock(self, node) -> bool:
        """Realtime: ``node``'s simulated-time clock follows /clock from the bus, through one TimeSource for the
        process, instead of its own /clock subscription over DDS. In realtime every period's /clock reaches every
        composed node's depth-1 subscription: four DDS deliveries and executor dispatches a period, about 0.15 ms of
        the 1 ms (in lockstep the bus's batches let those subscriptions drop most of them, which is cheaper than
        this, so lockstep keeps them). False if /clock is not published in this process or the node is on wall
        time."""
        from rclpy.time_source import TimeSource

        own = getattr(node, '_time_source', None)        # rclpy keeps a node's TimeSource there (no public getter)
        if not self.carries('/clock') or own is None or not own.ros_time_is_active:
            return False
        if self._clock_source is None:
            self._clock_source = TimeSource()
            self._clock_source.ros_time_is_active = True  # (no node: it subscribes to nothing itself)
            self.subscribe('/clock', self._clock_source.clock_callback)
        own.detach_node()                                 # drops the node's own /clock subscription
        self._clock_source.attach_clock(node.get_clock())
        return True

    def subscribe(self, topic: str, callback: Callable) -> None:
        self._callbacks.setdefault(topic, []).append(callback)

    def unsubscribe(self, topic: str, callback: Callable) -> None:
        self._callbacks[topic] = [cb for cb in self._callbacks.get(topic, ()) if cb is not callback]

    def local_subscribers(self, topic: str) -> int:
        return len(self._callbacks.get(topic, ()))

    def deliver(self, topic: str, msg) -> None:
        callbacks = self._callbacks.get(topic, ())
        if callbacks:
            key = id(msg)
            self.in_flight[key] = self.in_flight.get(key, 0) + len(callbacks)
            for cb in callbacks:
                self._queue.append((cb, msg))

    @property
    def pending(self) -> bool:
        return bool(self._queue)

    def run(self, limit: int) -> int:
        """Call up to ``limit`` queued callbacks (in publish order); returns how many ran."""
        queue, in_flight = self._queue, self.in_flight
        n = 0
        while queue and n < limit:
            cb, msg = queue.popleft()
            try:
                cb(msg)
            finally:
                key = id(msg)
                left = in_flight[key] - 1
                if left:
                    in_flight[key] = left
                else:
                    del in_flight[key]
            n += 1
        return n


#: Set by a signal or by a node that has finished its job (the simulator at the end of the run): the spin loop
#: returns, every node flushes what it published, then the process exits.
STOP_REQUESTS: list = []


def request_stop(reason: str = 'done') -> None:
    STOP_REQUESTS.append(reason)


class CountedPublisher:
    """A publisher that counts what it sent, so a run can prove the bag holds every published message."""

    def __init__(self, pub, counts: dict[str, int], topic: str, bus: LocalBus | None = None):
        self._pub, self._counts, self._topic = pub, counts, topic
        self._bus = bus if bus is not None and bus.carries(topic) else None
        self._scratch = None
        self._pool: list = []
        counts[topic] = 0

    def message(self):
        """A message to fill and publish: one kept by this publisher and refilled each time (publish serialises at
        once, so DDS keeps no reference to it). While in-process subscribers may still hold one (the bus hands over
        references): on a pooled topic (LocalBus.POOLED) one of a few kept messages whose deliveries have all run,
        otherwise a fresh one. (Building the nested message objects costs about 10 µs a message.)"""
        bus = self._bus
        if bus is not None and bus.local_subscribers(self._topic):
            if self._topic not in LocalBus.POOLED:
                return self._pub.msg_type()
            for msg in self._pool:
                if id(msg) not in bus.in_flight:
                    return msg
            msg = self._pub.msg_type()
            if len(self._pool) < 4:
                self._pool.append(msg)
            return msg
        if self._scratch is None:
            self._scratch = self._pub.msg_type()
        return self._scratch

    def publish(self, msg) -> None:
        self._pub.publish(msg)
        self._counts[self._topic] += 1
        if self._bus is not None:
            self._bus.deliver(self._topic, msg)

    def get_subscription_count(self) -> int:
        return self._pub.get_subscription_count()

    def wait_for_all_acked(self, timeout_s: float) -> bool:
        from rclpy.duration import Duration
        return self._pub.wait_for_all_acked(Duration(nanoseconds=int(timeout_s * 1e9)))


class InputGate:
    """Input hygiene of a node: what is dropped, why, and how often (issue 4: drop, never propagate).

    Every check counts its drops under ``topic:reason`` and logs a throttled warning; the counts go into the
    node's status topic. The cheap checks (frame, stamp, step window) come first, so a flood of bad messages is
    rejected before any array is built (issue 13).
    """

    #: steps of each topic whose accepted message is remembered, to recognise a second, different message for
    #: a step already consumed (bounded memory: about 100 bytes per entry)
    LEDGER_STEPS = 1024

    def __init__(self, node: Node):
        self.node = node
        self.drops: dict[str, int] = {}
        self._next_warning: dict[str, float] = {}
        self._ledger: dict[str, dict[int, tuple[int | None, int]]] = {}
        self.dt_ns = 1
        self.last_k = -1                 # the newest step accepted on any topic (stamps the node's reports)
        #: the publisher epoch of a topic (changes when its set of publisher endpoints changes), refreshed
        #: from the graph on a conflict (SourceGuard.refresh_epoch); a conflict across epochs is a restarted
        #: publisher replaying old steps, not an intrusion
        self.epoch: Callable[[str, bool], int] = lambda topic, refresh: 0
        #: called with (topic, step) when two different messages claim one step: an intrusion
        self.on_conflict: Callable[[str, int], None] = lambda topic, k: None

    @property
    def total(self) -> int:
        return sum(self.drops.values())

    def summary(self) -> str:
        return ';'.join(f'{k}={v}' for k, v in sorted(self.drops.items()))

    def drop(self, topic: str, reason: str, detail: str = '') -> bool:
        key = f'{topic}:{reason}'
        n = self.drops[key] = self.drops.get(key, 0) + 1
        # At most one warning per topic:reason and second, throttled here: rclpy's own throttle costs 1.2 ms per
        # suppressed call (it inspects the caller's frame), which turned a 200 Hz flood of bad messages into a
        # stalled loop. A flood costs a counter increment per message.
        now = time.monotonic()
        if now >= self._next_warning.get(key, 0.0):
            self._next_warning[key] = now + 1.0
            self.node.get_logger().warning(f'dropped {topic} ({reason}{": " + detail if detail else ""}; '
                                           f'{n} so far)')
        return False

    def frame(self, topic: str, frame_id: str, expected: str) -> bool:
        if frame_id != expected:
            return self.drop(topic, 'wrong_frame', f"'{frame_id}' instead of '{expected}'")
        return True

    def step_of(self, topic: str, header, frame: str | None = None, grid: bool = True) -> int | None:
        """The control step a message claims (its stamp on the k·dt grid), or None if it is dropped: wrong frame,
        negative stamp, or a stamp between steps (no node of the pipeline stamps one). ``grid=False``: the stamp in
        nanoseconds (inputs from outside the pipeline's clock, e.g. a camera driver)."""
        if frame is not None and header.frame_id != frame:
            self.drop(topic, 'wrong_frame', f"'{header.frame_id}' instead of '{frame}'")
            return None
        ns = int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)
        if ns < 0:
            self.drop(topic, 'negative_stamp')
            return None
        if not grid:
            return ns
        k, rest = divmod(ns, self.dt_ns)
        if rest:
            self.drop(topic, 'off_grid', f'stamp {ns} ns is not a multiple of {self.dt_ns} ns')
            return None
        return k

    def admit(self, topic: str, k: int, lo: int, hi: int) -> bool:
        """The cheap part of :meth:`accept`, before the message is parsed: a future step, or a past one the ledger
        no longer remembers, is dropped at once (a flood of them costs a dict lookup each)."""
        if k > hi:
            return self.drop(topic, 'future', f'step {k} while waiting for steps up to {hi}')
        if k < lo and k not in self._ledger.get(topic, ()):
            return self.drop(topic, 'stale', f'step {k} while waiting for step {lo}')
        return True

    def accept(self, topic: str, k: int, lo: int, hi: int, digest: int | None = None) -> bool:
        """Accept the message for step ``k`` only inside the window [lo, hi] the node is waiting for.

        Nothing outside the window moves any state: a future stamp (k > hi) is dropped, and so is a step already
        done (k < lo). A second message for a step remembered in the ledger is a duplicate if its ``digest``
        equals the first's, and otherwise an intrusion (two different messages for one step of a single-writer
        topic), unless the topic's publisher was replaced in between (a restart replaying old steps). ``digest``
        None: any second message for the step conflicts (topics whose content is too large to hash per message).
        """
        if k > hi:
            return self.drop(topic, 'future', f'step {k} while waiting for steps up to {hi}')
        ledger = self._ledger.get(topic)
        if ledger is None:
            ledger = self._ledger[topic] = {}
        seen = ledger.get(k)
        if seen is not None:
            if digest is not None and seen[0] == digest:
                return self.drop(topic, 'duplicate')
            epoch = self.epoch(topic, True)
            if seen[1] != 0 and epoch != seen[1]:      # 0: written before the graph was first looked at
                ledger[k] = (digest, epoch)
                return self.drop(topic, 'replayed', f'step {k} again from a new publisher (restarted)')
            self.drop(topic, 'conflicting_message', f'a second, different message for step {k}')
            self.on_conflict(topic, k)          # after the count: a lockstep simulator ends the run at once
            return False
        if k < lo:
            return self.drop(topic, 'stale', f'step {k} while waiting for step {lo}')
        ledger[k] = (digest, self.epoch(topic, False))
        if k > self.last_k:
            self.last_k = k
        if len(ledger) > self.LEDGER_STEPS:
            del ledger[next(iter(ledger))]        # the oldest entry (steps arrive roughly in order)
        return True


#: lockstep: how far ahead of the step being processed a node holds inputs (a restarted node catching up on the
#: history of its inputs gets them in a burst, faster than it processes them); as deep as that history
HOLD_STEPS = DATA.depth


_KERNELS_WARM: list[float] = []


def warm_kernels(logger=None) -> float:
    """Compile or load every numba kernel of the per-step path once per process (simulation.compile_kernels), at
    configure: a realtime node that met them at its first step stalled for as long as that took (under a second
    from a warm cache, 17-24 s from an empty one, when the drive held the arm for the whole start-up). Returns the
    seconds it took the first time (0 afterwards)."""
    if _KERNELS_WARM:
        return 0.0
    from vslam_control.world.offline_loop import compile_kernels

    seconds = compile_kernels()
    _KERNELS_WARM.append(seconds)
    if logger is not None:
        logger.info(f'compiled kernels ready in {seconds:.2f} s')
    return seconds


class WallBound:
    """realtime: the newest step a message may claim now. The pipeline's stamps follow the wall clock; the bound
    is the wall clock plus the smallest lag seen so far (the largest k − t/dt over accepted messages), plus a
    slack. The first message is taken on trust (no origin before it), and for ``start_s`` after it the slack is
    ``start_s``: the first message is often an old one (the transient-local history a late subscriber is sent
    first), and with the normal slack the fresh ones behind it were all dropped as future (1643 joint states in the
    first 2.5 s of a realtime run) until the history had raised the bound."""

    def __init__(self, unit_s: float, slack_s: float = 0.25, start_s: float = 2.0):
        import time
        self._now = time.monotonic
        self.unit_s = unit_s
        self.slack = slack_s / unit_s
        self.start_slack = max(start_s, slack_s) / unit_s
        self.start_s = start_s
        self.offset: float | None = None
        self._first: float | None = None

    def hi(self) -> int:
        if self.offset is None:
            return 2 ** 62
        now = self._now()
        slack = self.start_slack if now - self._first < self.start_s else self.slack
        return int(now / self.unit_s + self.offset + slack)

    def seen(self, k: int) -> None:
        now = self._now()
        off = k - now / self.unit_s
        if self.offset is None or off > self.offset:
            if self._first is None:
                self._first = now
            self.offset = off


def digest(*arrays) -> int:
    """A keyed hash (SipHash) of the arrays' bytes: equal messages, equal digests."""
    return hash(tuple(a.tobytes() for a in arrays))


class PipelineNode(LifecycleNode):
    """Base of the pipeline nodes: managed (lifecycle) nodes with counted publishers, input checks and a shutdown
    report of what was published.

    The lifecycle, as Nav2 and ros2_control bring nodes up:

    - constructed (unconfigured): only ``report_file`` and ``autostart`` are declared;
    - ``configure``: :meth:`setup` (the subclass) declares and validates its parameters with the schema, builds
      the robot model and the law, creates its publishers; subscriptions are noted, not made. A
      :class:`ConfigError` (or any other exception) fails the transition: the node stays unconfigured, the reason
      is logged as ``configure failed: <reason>`` and kept in :attr:`configure_error`;
    - ``activate``: the subscriptions are made and :meth:`activate` (the subclass) starts what it publishes on
      its own (the simulator's start-up, the true landmarks). The simulator starts stepping only when every
      subscriber is matched, so it waits for the other nodes' activation;
    - ``deactivate``: the subscriptions are destroyed, so the node stops publishing (the controller overrides
      this: it keeps answering with its safe torque, see ControllerNode.deactivate);
    - ``cleanup`` / ``shutdown``: publishers, subscriptions, timers and the parameter callback are released; a
      second ``configure`` builds everything again from the (possibly changed) parameters.
    """

    #: the node's name in the topic table (topics.TOPICS), known before it is built (LocalBus needs it)
    NODE_NAME = ''

    def __init__(self, bus: LocalBus | None = None, **kwargs):
        super().__init__(self.NODE_NAME, **kwargs)
        import time
        self._t_created = time.monotonic()
        self.bus = bus
        self.published: dict[str, int] = {}
        self._counted: list[CountedPublisher] = []
        self._sub_specs: list[tuple] = []            # (msg_type, topic, callback, latest_only), made on activate
        self._subs: list[tuple] = []                 # (topic, subscription or None for the bus, callback)
        self._made_timers: list = []
        self._param_callback = None
        self.active = False
        self.configure_error = ''
        self.gate = InputGate(self)
        self.guard: SourceGuard | None = None
        self.declare_parameter('report_file', '', ParameterDescriptor(
            description='write the published message counts here as JSON on shutdown (empty: do not)'))
        self.autostart = bool(self.declare_parameter('autostart', True, ParameterDescriptor(
            description='configure and activate at start-up (standalone use); false: wait for a lifecycle '
                        'manager (vslam_run) to drive the transitions')).value)

    # ------------------------------------------------------------------ lifecycle
    def setup(self) -> None:
        """configure: parameters, model, publishers (the subclass's constructor work)."""

    def activate(self) -> None:
        """After the subscriptions are made on activate: start what the node publishes by itself."""

    def deactivate(self) -> None:
        """deactivate: stop taking inputs (default), so nothing more is published."""
        self._unsubscribe_all()

    def start(self) -> None:
        """configure, then activate (what autostart does); a failed configure raises its ConfigError."""
        if self.trigger_configure() != TransitionCallbackReturn.SUCCESS:
            raise ConfigError(self.NODE_NAME, f'configure failed: {self.configure_error}')
        self.trigger_activate()

    def _LifecycleNodeMixin__change_state(self, transition_id: int) -> TransitionCallbackReturn:
        """rclpy 7.1's change_state service raises out of its callback for a transition the current state does not
        have (a request by id), which kills the node: here such a request is refused (FAILURE), as rclcpp does."""
        from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy

        try:
            return LifecycleNode._LifecycleNodeMixin__change_state(self, transition_id)
        except _rclpy.RCLError as exc:
            self.get_logger().warning(f'refused lifecycle transition {transition_id} in state '
                                      f'{self._state_machine.current_state[1]}: {exc}')
            return TransitionCallbackReturn.FAILURE

    def declare_parameter(self, name, value=None, descriptor=None, ignore_override=False):
        """Declared once per process: a configure after cleanup (or after a failed one) reads the parameters the
        node already has, with the values they were given since."""
        if self.has_parameter(name):
            return self.get_parameter(name)
        if descriptor is None:
            return super().declare_parameter(name, value, ignore_override=ignore_override)
        return super().declare_parameter(name, value, descriptor, ignore_override)

    def create_timer(self, *args, **kwargs):
        timer = super().create_timer(*args, **kwargs)
        self._made_timers.append(timer)
        return timer

    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        try:
            self.setup()
        except Exception as exc:                     # any reason is the node's answer to configure, in one line
            self.configure_error = str(exc) if isinstance(exc, ConfigError) else f'{type(exc).__name__}: {exc}'
            if not self.autostart:               # (standalone, run_nodes prints the one line and exits 2)
                self.get_logger().error(f'configure failed: {self.configure_error}')
            self._release()
            return TransitionCallbackReturn.FAILURE
        if getattr(self, 'mode', '') == 'realtime':
            warm_kernels(self.get_logger())
        self.configure_error = ''
        return TransitionCallbackReturn.SUCCESS

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        if not self._subs:                            # (a node that kept its inputs while inactive has them)
            for spec in self._sub_specs:
                self._make_subscription(*spec)
        self.active = True
        self.activate()
        if self.bus is not None and getattr(self, 'mode', '') == 'realtime':
            self.bus.share_clock(self)
        return super().on_activate(state)

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        self.active = False
        self.deactivate()
        return super().on_deactivate(state)

    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._release()
        return TransitionCallbackReturn.SUCCESS

    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        self.active = False
        self._release()
        return TransitionCallbackReturn.SUCCESS

    def on_error(self, state: LifecycleState) -> TransitionCallbackReturn:
        self.active = False
        self._release()
        return TransitionCallbackReturn.SUCCESS

    def _release(self) -> None:
        """Everything configure made: subscriptions, timers, publishers, the parameter callback."""
        self._unsubscribe_all()
        self._sub_specs.clear()
        for timer in self._made_timers:
            self.destroy_timer(timer)
        self._made_timers.clear()
        for pub in self._counted:
            self.destroy_publisher(pub._pub)
        self._counted.clear()
        if self._param_callback is not None:
            self.remove_on_set_parameters_callback(self._param_callback)
            self._param_callback = None
        self.guard = None
        self._heartbeat = None                       # (its idle timer is among the timers above)

    def _unsubscribe_all(self) -> None:
        for topic, sub, callback in self._subs:
            if sub is None:
                self.bus.unsubscribe(topic, callback)
            else:
                self.destroy_subscription(sub)
            if self.guard is not None:
                self.guard.unwatch(topic)
        self._subs.clear()

    def load_parameters(self, section: str) -> tuple[Scenario, str]:
        """Declare and validate the node's parameters (declare_scenario), then set up its input checks: the step
        grid, and the intrusion guard over the topics this node subscribes to (ros/intrusion.py)."""
        from rclpy.clock import Clock, ClockType

        scn, mode = declare_scenario(self, section)
        self.gate = InputGate(self)                   # a configure after cleanup starts its counts afresh
        self.gate.dt_ns = int(round(scn.control_dt * 1e9))
        shared = scn.sections[SHARED]
        sensor = shared['sensor']
        trusted = trusted_publishers(scn)
        namespace = self.get_namespace()
        allowed = {t.name: frozenset(fqn(namespace, n) for n in allowed_publishers(t, sensor))
                   | trusted.get(t.name, frozenset())
                   for t in topics_for(sensor, shared['command_interface']) if self.NODE_NAME in t.subscribers}
        self.guard = guard = SourceGuard(self, allowed, shared['duplicate_publisher_grace_s'], self._on_intrusion,
                                         realtime=mode == 'realtime', enabled=shared['intrusion_detection'])
        self.gate.epoch = guard.epoch_of
        self.gate.on_conflict = lambda topic, k: guard.report(
            Intrusion(topic, CONFLICT, '', f'two different messages for step {k}'))
        self.pub_diagnostics = self.counted_publisher(m.msg_class('DiagnosticArray'), '/diagnostics')
        if guard.enabled and allowed:
            self._watch_timer = self.create_timer(WATCH_PERIOD_S, guard.check,
                                                  clock=Clock(clock_type=ClockType.STEADY_TIME))
        return scn, mode

    def _on_intrusion(self, intrusion: Intrusion) -> None:
        """Latched: logged with topic and node, counted, /diagnostics ERROR, then the node's own reaction."""
        self.get_logger().error(f'intrusion: {intrusion.describe()}')
        vals = {'intrusion_kind': intrusion.kind, 'topic': intrusion.topic, 'publisher': intrusion.publisher,
                'detail': intrusion.detail, 'intrusions': len(self.guard.intrusions) if self.guard else 1}
        self.pub_diagnostics.publish(m.make_status(self.gate.dt_ns * max(self.gate.last_k, 0), self.get_name(),
                                                   vals, level=2, message='intrusion: ' + intrusion.describe()))
        self.intruded(intrusion)

    def intruded(self, intrusion: Intrusion) -> None:
        """The node's reaction to an intrusion on its inputs (default: none beyond the report)."""

    @property
    def intrusions(self) -> int:
        return len(self.guard.intrusions) if self.guard is not None else 0

    def input_status(self) -> dict:
        """The input-hygiene fields of every node's status: drops by reason and intrusions."""
        return {'dropped_messages': self.gate.total, 'drops': self.gate.summary(), 'intrusions': self.intrusions}

    def source_ok(self, topic: str) -> bool:
        """The per-message source check (one publisher on the subscription, or the lockstep step checks)."""
        if self.guard is None or self.guard.source_ok(topic):
            return True
        return self.gate.drop(topic, 'untrusted_source', 'more than one publisher: the message cannot be '
                              'attributed')

    # ------------------------------------------------------------------ run-time parameter changes
    #: parameters this node applies while running; all others are rejected (restart the node to change them)
    RUNTIME_PARAMETERS: frozenset[str] = frozenset()

    def enable_runtime_parameters(self, section: str) -> None:
        """Validate every run-time change with the schema and the node's own checks; reject with the reason."""
        from rcl_interfaces.msg import SetParametersResult

        self._section = section

        def callback(params) -> SetParametersResult:
            try:
                self._try_parameters(section, params)
            except ConfigError as exc:
                self.get_logger().warning(f'rejected parameter change: {exc}')
                return SetParametersResult(successful=False, reason=str(exc))
            return SetParametersResult(successful=True)
        self._param_callback = callback
        self.add_on_set_parameters_callback(callback)

    def _try_parameters(self, section: str, params) -> None:
        sections = {s: dict(v) for s, v in self.scn.sections.items()}
        changed = []
        for prm in params:
            sec = section if prm.name in sections[section] else SHARED if prm.name in sections[SHARED] else None
            if sec is None:
                continue                              # not a scenario parameter (mode, report_file, ...)
            if prm.name not in self.RUNTIME_PARAMETERS:
                raise ConfigError(f'{section}.{prm.name}', 'cannot be changed while running; restart the node')
            value = prm.value
            sections[sec][prm.name] = list(value) if hasattr(value, '__len__') and not isinstance(value, str) \
                else value
            changed.append(prm.name)
        if not changed:
            return
        raw = {sec: {'ros__parameters': v} for sec, v in sections.items()}
        new = build_scenario(raw, self.scn.name, self.scn.path)
        self.apply_scenario(new, changed)             # raises ConfigError to reject; applies on success
        self.scn = new
        self.get_logger().info(f"applied {', '.join(changed)}")

    def apply_scenario(self, scn: Scenario, changed: list[str]) -> None:
        raise ConfigError(f'{self._section}.{changed[0]}', 'cannot be changed while running')

    def counted_publisher(self, msg_type, topic: str) -> CountedPublisher:
        pub = CountedPublisher(self.create_publisher(msg_type, topic, topic_qos(topic)), self.published, topic,
                               self.bus)
        self._counted.append(pub)
        return pub

    def subscribe(self, msg_type, topic: str, callback: Callable, latest_only: bool = False) -> None:
        """Subscribe with the topic's QoS, in-process if its publisher is composed with this node: at once while
        active, else when the node is activated (configure only notes it).

        ``latest_only``: keep only the newest unread message (depth 1, RELIABLE, volatile; compatible with the
        topic's publisher), for realtime inputs where an older sample behind a newer one is worthless.
        """
        self._sub_specs.append((msg_type, topic, callback, latest_only))
        if self.active:
            self._make_subscription(msg_type, topic, callback, latest_only)

    def _make_subscription(self, msg_type, topic: str, callback: Callable, latest_only: bool) -> None:
        if self.bus is not None and self.bus.carries(topic):
            self.bus.subscribe(topic, callback)
            self._subs.append((topic, None, callback))
            return
        qos = topic_qos(topic)
        if latest_only:
            qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=qos.reliability,
                             durability=DurabilityPolicy.VOLATILE)
        sub = self.create_subscription(msg_type, topic, callback, qos)
        self._subs.append((topic, sub, callback))
        self.watch(topic, sub)

    def watch(self, topic: str, subscription) -> None:
        """Check the publishers of ``subscription`` (an input on the table's ``topic``) on every message."""
        if self.guard is not None:
            self.guard.watch(topic, subscription)

    def subscriber_count(self, topic: str) -> int:
        """Subscribers over DDS plus the composed ones on the bus."""
        local = self.bus.local_subscribers(topic) if self.bus is not None else 0
        return self.count_subscribers(topic) + local

    def later(self, fn: Callable[[], None]) -> None:
        """Reporting off the realtime critical path: in realtime ``fn`` runs when the spin loop is idle (after the
        step's torque, in order, one item between two polls of DDS and the timers), in lockstep at once.

        A camera step of the composed realtime loop did all its reporting at once (the observer's status and map,
        the controller's and the simulator's statuses, the heartbeats: about a millisecond) and so overran that
        period: a deadline miss at every camera frame. The messages keep the stamps of their step."""
        if getattr(self, 'mode', 'lockstep') == 'realtime':
            SLACK.append(fn)
        else:
            fn()

    def flush(self, timeout_s: float = 6.0) -> bool:
        """Wait until every subscriber (the recorder too) has acknowledged what was published.

        Generous on purpose: on a loaded machine the recorder can be seconds behind, and what is not acknowledged
        when the node exits is lost. Stays below vslam_run's 8 s wait before SIGTERM.
        """
        import time

        if not self.context.ok():
            return True                  # already flushed before the context was shut down

        deadline = time.monotonic() + timeout_s
        ok = True
        for pub in self._counted:
            ok &= pub.wait_for_all_acked(max(deadline - time.monotonic(), 0.0))
        return ok

    def write_report(self) -> None:
        """At process exit: flush, log what was published and dropped, write ``report_file``."""
        import json
        import os
        import time

        if not self.flush():
            self.get_logger().warning('not every published message was acknowledged before shutdown')
        if not self.configure_error:             # (a node that never got configured has nothing to say)
            self.get_logger().info('published ' + ', '.join(f'{t}={n}' for t, n in self.published.items()))
        if self.gate.drops or self.intrusions:
            self.get_logger().info(f'dropped {self.gate.summary() or "nothing"}; intrusions {self.intrusions}')
        path = self.get_parameter('report_file').value
        if path:
            t = os.times()
            # CPU of the whole process: composed nodes share one (the pid tells them apart from separate ones)
            with open(path, 'w') as fh:
                json.dump({'node': self.get_name(), 'published': self.published, 'pid': os.getpid(),
                           'cpu_s': t.user + t.system, 'wall_s': time.monotonic() - self._t_created}, fh)

    def report_health(self, ns: int, values: dict) -> None:
        """The node's heartbeat on /diagnostics (recording/health.py): called with each status the node publishes
        (stamp ``ns``, its values); reports once per simulated second and at once when a condition changes level,
        and, while the simulated clock runs on without a status from the node, idle reports (Heartbeat.idle)."""
        beat = getattr(self, '_heartbeat', None)
        if beat is None:
            from pathlib import Path

            from vslam_control.recording.health import IDLE_AFTER_S, RULES, Heartbeat
            beat = self._heartbeat = Heartbeat(RULES[self.NODE_NAME])
            name = f'{self.get_name()}: {beat.rule.what}'
            hardware_id = Path(str(self.scn.sections[SHARED]['robot_file'])).stem     # the arm

            def send(report) -> None:
                msg = m.make_status(beat.stamp_ns, name, report.values, level=report.level, message=report.message)
                msg.status[0].hardware_id = hardware_id
                self.pub_diagnostics.publish(msg)

            def idle() -> None:
                report = beat.idle(self.get_clock().now().nanoseconds, self.input_status())
                if report is not None:
                    send(report)
            self._send_health = send
            if getattr(self, 'mode', '') == 'realtime' and self.get_parameter('use_sim_time').value:
                # Realtime only (a lockstep loop waits for every node: nothing runs on while one is silent), with
                # stamps and clock in simulated time; polled on the wall clock, as the intrusion watch is.
                from rclpy.clock import Clock, ClockType
                self._idle_timer = self.create_timer(IDLE_AFTER_S / 2, idle,
                                                     clock=Clock(clock_type=ClockType.STEADY_TIME))
        report = beat.update(ns, values)
        if report is not None:
            self._send_health(report)


class StepClock:
    """Step index k ↔ stamp in integer nanoseconds (t_k = k·dt, exact for the rates the schema allows)."""

    def __init__(self, scn: Scenario):
        self.dt = scn.control_dt
        self.dt_ns = int(round(self.dt * 1e9))
        self.every = scn.camera_every

    def ns(self, k: int) -> int:
        return k * self.dt_ns

    def step(self, ns: int) -> int:
        return int(round(ns / self.dt_ns))

    def is_camera_step(self, k: int) -> bool:
        return k % self.every == 0


class FrameSensorNode(PipelineNode):
    """Base of the nodes that turn the true camera pose into camera frames (landmark_node, camera_node).

    On every /ground_truth/ee_pose (one per control step) the pose is read where the subclass needs it
    (:meth:`needs_pose`: camera steps, or every step for an exposure), a frame is taken on camera steps
    (:meth:`take_frame`), and the frames whose delivery step (sensors.MeasurementDelay: injected latency, in
    order) has come are published with their own stamp (:meth:`publish_frame`).
    """

    def start_frames(self) -> None:
        """Call at the end of the subclass's setup (needs ``self.scn``)."""
        from vslam_control.scenario.components import build_measurement_delay

        self.steps = StepClock(self.scn)
        shared = self.scn.sections[SHARED]
        self.base_frame, self.camera_frame = shared['base_frame'], shared['camera_frame']
        self.delay = build_measurement_delay(self.scn)
        self.in_flight: deque = deque()      # (stamp step, delivery step, frame)
        self.last_k = -1
        self.wall = WallBound(self.steps.dt)
        self.subscribe(m.msg_class('PoseStamped'), '/ground_truth/ee_pose', self._on_pose)

    def needs_pose(self, k: int) -> bool:
        return self.steps.is_camera_step(k)

    def observe(self, k: int, R, p) -> None:
        """Every pose that was read (before the frame of a camera step is taken)."""

    def take_frame(self, k: int, R, p):
        raise NotImplementedError

    def publish_frame(self, k: int, frame) -> None:
        raise NotImplementedError

    def _on_pose(self, msg) -> None:
        topic, gate = '/ground_truth/ee_pose', self.gate
        k = gate.step_of(topic, msg.header, self.base_frame)
        if k is None or not self.source_ok(topic):
            return
        # lockstep: the next step exactly (any, before the first pose); realtime: newer, not ahead of the wall
        lo = self.last_k + 1
        hi = self.wall.hi() if self.mode == 'realtime' else (lo if self.last_k >= 0 else 2 ** 62)
        if not gate.admit(topic, k, lo, hi):
            return
        # The pose is checked on every step, before the ledger (also where the subclass does not need it): a bad
        # one never uses up its step, so the real pose for it is still taken.
        try:
            R, p = m.pose_to_arrays(msg.pose)
        except m.MessageError as exc:
            self.gate.drop(topic, 'malformed', str(exc))
            return
        if not gate.accept(topic, k, lo, hi, digest(R, p)):
            return
        self.last_k = k
        self.wall.seen(k)
        if self.needs_pose(k):
            self.observe(k, R, p)
            if self.steps.is_camera_step(k):
                self.in_flight.append((k, self.delay.arrival(k), self.take_frame(k, R, p)))
        while self.in_flight and self.in_flight[0][1] <= k:
            j, _, frame = self.in_flight.popleft()
            self.publish_frame(j, frame)
