"""The four pipeline nodes composed in one process on one EventsExecutor (``vslam_run --composed``).

Same nodes, same parameters, no inter-process hops: the fastest way to run a lockstep loop.
"""

from __future__ import annotations

import sys

import rclpy

from ..errors import ConfigError
from .controller_node import ControllerNode
from .landmark_node import LandmarkNode
from .node_common import spin
from .observer_node import ObserverNode
from .simulator_node import SimulatorNode


def main(args: list[str] | None = None) -> int:
    from rclpy.executors import ExternalShutdownException
    from rclpy.experimental import EventsExecutor

    rclpy.init(args=args if args is not None else sys.argv)
    nodes = []
    try:
        try:
            for cls in (ObserverNode, ControllerNode, LandmarkNode, SimulatorNode):
                nodes.append(cls())
        except ConfigError as exc:
            print(f'vslam_composed: error: {exc}', file=sys.stderr)
            return 2
        executor = EventsExecutor()
        for n in nodes:
            executor.add_node(n)
        try:
            spin(executor)
        except (KeyboardInterrupt, ExternalShutdownException):
            pass
        finally:
            executor.shutdown()
        return max(int(getattr(n, 'exit_code', 0)) for n in nodes)
    finally:
        for n in nodes:
            n.on_shutdown()
            n.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()


if __name__ == '__main__':
    sys.exit(main())
