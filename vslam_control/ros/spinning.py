"""Running nodes: main() of one node or of nodes composed in one process (init, build, configure and activate,
spin, flush, report, exit code), the spin loop, and the stop requests that end it."""

from __future__ import annotations

import sys
from collections.abc import Callable

import rclpy
from rclpy.lifecycle import TransitionCallbackReturn
from rclpy.node import Node

from vslam_control.contract.topics import TOPICS, Topic
from vslam_control.errors import ConfigError
from vslam_control.ros.local_bus import LocalBus
from vslam_control.ros.parameters import INIT_ARGS
from vslam_control.ros.pipeline_node import PipelineNode
from vslam_control.ros.pipeline_outputs import SLACK, run_slack
from vslam_control.ros.realtime_process import collect_when_idle
from vslam_control.ros.realtime_process import leave as leave_realtime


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
            leave_realtime()             # the teardown at the normal policy, the collector on (realtime_process)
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
            collect_when_idle()          # realtime_gc idle: the young garbage, now that nothing waits
            executor.spin_once(timeout_sec=0.1)


#: Set by a signal or by a node that has finished its job (the simulator at the end of the run): the spin loop
#: returns, every node flushes what it published, then the process exits.
STOP_REQUESTS: list = []


def request_stop(reason: str = 'done') -> None:
    STOP_REQUESTS.append(reason)
