"""The four pipeline nodes composed in one process on one EventsExecutor (``vslam_run --composed``).

Same nodes, same parameters, no inter-process hops: the fastest way to run a lockstep loop.
"""

from __future__ import annotations

import sys

from .controller_node import ControllerNode
from .landmark_node import LandmarkNode
from .node_common import run_nodes
from .observer_node import ObserverNode
from .simulator_node import SimulatorNode


def main(args: list[str] | None = None) -> int:
    return run_nodes('vslam_composed', [ObserverNode, ControllerNode, LandmarkNode, SimulatorNode], args)


if __name__ == '__main__':
    sys.exit(main())
