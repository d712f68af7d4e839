"""vslam_viz: the derived topics for the ROS tools (robot description, TF, markers, paths, errors), live, for a
pipeline that runs without vslam_run's recorder (``ros2 launch vslam_control vslam.launch.py``).

The same :class:`vslam_control.recording.visualization.DerivedTopics` as the recorder, fed by raw subscriptions to its
source topics; every derived topic whose message package is installed is published (with a full ROS 2 install
all of them; in the PyPI venv all but /tf and /tf_static, which need tf2_msgs). It reads the scenario file itself
(``-p scenario:=FILE``, the file the nodes got as their params file), so it needs no section of its own.

    vslam_viz --ros-args -p scenario:=config/paper.yaml
"""

from __future__ import annotations

import sys

from rcl_interfaces.msg import ParameterDescriptor
from rclpy.node import Node

from vslam_control.contract import messages as m
from vslam_control.contract.topics import BY_NAME
from vslam_control.errors import ConfigError
from vslam_control.recording.visualization import DerivedTopics
from vslam_control.ros.qos import qos_profile
from vslam_control.ros.recorder import _message_class
from vslam_control.ros.spinning import run_node
from vslam_control.scenario.schema import load_scenario


class VizNode(Node):
    NODE_NAME = 'vslam_viz'

    def __init__(self, **kwargs):
        super().__init__(self.NODE_NAME, **kwargs)
        self.declare_parameter('scenario', 'paper.yaml', ParameterDescriptor(
            description='the scenario file the pipeline runs (a name in the package config/ or a path)'))
        scn = load_scenario(self.get_parameter('scenario').value)
        self.derived = DerivedTopics.from_scenario(scn)
        self.pubs = {}
        for t in self.derived.topics:
            cls = _message_class(t.msgtype)
            if cls is not None:
                self.pubs[t.name] = self.create_publisher(cls, t.name, qos_profile(t.qos))
        missing = [t.name for t in self.derived.topics if t.name not in self.pubs]
        if missing:
            self.get_logger().warning(f"not published (message package not installed): {', '.join(missing)}")
        for name in self.derived.sources:
            topic = BY_NAME[name]
            self.create_subscription(m.msg_class(topic.msgtype.rsplit('/', 1)[-1]), name, self._callback(name),
                                     qos_profile(topic.qos), raw=True)
        self._publish(self.derived.start())
        self.exit_code = 0

    def _callback(self, name: str):
        feed, publish = self.derived.feed, self._publish

        def callback(raw: bytes) -> None:
            out = feed(name, raw)
            if out:
                publish(out)
        return callback

    def _publish(self, out) -> None:
        for topic, data in out:
            pub = self.pubs.get(topic)
            if pub is not None:
                pub.publish(data)

    def write_report(self) -> None:
        """(run_nodes' exit hook: this node keeps no report.)"""

    def flush(self) -> None:
        """On shutdown: each path with its last pose, the last map."""
        try:
            self._publish(self.derived.finish())
        except Exception:           # noqa: BLE001 - the context may be gone already
            pass


def _make():
    try:
        return VizNode()
    except (OSError, ValueError) as exc:
        raise ConfigError('scenario', str(exc)) from None


def main(args: list[str] | None = None) -> int:
    return run_node('vslam_viz', _make, args)


if __name__ == '__main__':
    sys.exit(main())
