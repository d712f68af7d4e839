"""The pipeline nodes composed in one process on one EventsExecutor (``vslam_run --composed``).

Same nodes, same parameters, no inter-process hops: the fastest way to run a lockstep loop.
``--sensor ideal|camera`` (before ``--ros-args``) picks the landmark sensor: landmark_node, or camera_node +
marker_detector_node.
"""

from __future__ import annotations

import sys

from vslam_control.contract.topics import FORWARD_COMMAND_TOPICS, topics_for
from vslam_control.ros.camera_node import CameraNode
from vslam_control.ros.controller_node import ControllerNode
from vslam_control.ros.landmark_node import LandmarkNode
from vslam_control.ros.marker_detector_node import MarkerDetectorNode
from vslam_control.ros.observer_node import ObserverNode
from vslam_control.ros.simulator_node import SimulatorNode
from vslam_control.ros.spinning import run_nodes

SENSOR_NODES = {'ideal': [LandmarkNode], 'camera': [CameraNode, MarkerDetectorNode]}


def main(args: list[str] | None = None) -> int:
    argv = list(sys.argv if args is None else args)
    sensor = 'ideal'
    if '--sensor' in argv:
        i = argv.index('--sensor')
        if i + 1 >= len(argv) or argv[i + 1] not in SENSOR_NODES:
            print(f"vslam_composed: error: --sensor needs one of {', '.join(SENSOR_NODES)}", file=sys.stderr)
            return 2
        sensor = argv[i + 1]
        del argv[i:i + 2]
    makers = [ObserverNode, ControllerNode, *SENSOR_NODES[sensor], SimulatorNode]
    # The bus hands over a topic whose publisher is composed here: both command interfaces' topics (only the one
    # /**.command_interface selects has a publisher and subscribers).
    return run_nodes('vslam_composed', makers, argv, topics_for(sensor) + FORWARD_COMMAND_TOPICS)


if __name__ == '__main__':
    sys.exit(main())
