"""command_watchdog_node: the safe hold of a forward_command arm whose controller stops commanding (issue 25, item 4).

ros2_control's forward_command_controller applies the newest /effort_controller/commands array on every update, for
ever: an arm whose controller_node dies or stalls keeps its last torque. This node reads /joint_states and the
command topic and, once the controller has sent a first command, answers every joint state with the safe-hold
torque (``controller.safe_hold_torque``: gravity compensation and damping, the controller's own safe mode, in the
order of /**.joints) while no command has come for ``command_watchdog_node.command_timeout_s`` (wall clock); when
the commands resume it goes quiet. The logic is ``method/command_watchdog.py``; this is its rclpy adapter.

It is the command topic's declared second writer (contract/topics.py, ``/**.command_watchdog``), so the nodes' and
vslam_run's intrusion detection accept it and still flag any other publisher. It hears its own arrays on the command
topic and tells them apart by content (the last few it sent). The joint states are taken as joint_state_broadcaster
publishes them (by name, extra joints ignored) without a step check: their stamps only say when, and the hold is
computed from the newest one. Its health on /diagnostics: OK while it watches, ERROR while it holds, WARN for the
rest of the run once it has held (recording/health.py).

Realtime only (in lockstep the simulator would take a hold as the answer to a step); not with the composed pipeline
(its simulator hears the controller in-process only).
"""

from __future__ import annotations

import sys
import time
from collections import deque

from vslam_control.contract import messages as m
from vslam_control.contract.topics import COMMAND_TOPIC
from vslam_control.errors import ConfigError
from vslam_control.method.command_watchdog import HOLDING, CommandWatchdog
from vslam_control.ros.pipeline_node import PipelineNode
from vslam_control.ros.spinning import run_node
from vslam_control.scenario.components import build_robot, command_order
from vslam_control.scenario.schema import SHARED

#: a heartbeat every this many joint states (and at once on a change of state)
REPORT_EVERY = 100
#: how many of its own arrays it remembers to tell them from the controller's
OWN_ECHOES = 32


class CommandWatchdogNode(PipelineNode):
    NODE_NAME = 'command_watchdog_node'

    def setup(self) -> None:
        self.scn, self.mode = self.load_parameters('command_watchdog_node')
        shared = self.scn.sections[SHARED]
        if shared['command_interface'] != 'forward_command':
            raise ConfigError(f'{SHARED}.command_interface', 'the command watchdog needs forward_command')
        if self.mode != 'realtime':
            raise ConfigError('command_watchdog_node.mode', 'realtime only: a lockstep simulator would take a hold '
                              'sent after a timeout as the answer to a step')
        self.robot = build_robot(self.scn)
        self.names = list(self.robot.joint_names)
        self.order = command_order(self.scn, self.robot)       # model index of each value of the array
        self.watchdog = CommandWatchdog(self.robot, self.scn.value('command_watchdog_node', 'command_timeout_s'),
                                        self.scn.value('controller_node', 'hold_bandwidth'))
        self.topic = COMMAND_TOPIC['forward_command']
        self.pub_cmd = self.counted_publisher(m.msg_class('Float64MultiArray'), self.topic)
        self._own: deque[bytes] = deque(maxlen=OWN_ECHOES)
        self._states = 0
        self._last_state = self.watchdog.state
        self.subscribe(m.msg_class('JointState'), '/joint_states', self._on_joints, latest_only=True)
        self.subscribe(m.msg_class('Float64MultiArray'), self.topic, self._on_command, latest_only=True)

    def _on_command(self, msg) -> None:
        data = bytes(msg.data)
        if data in self._own:                      # its own hold, heard back
            return
        if not self.source_ok(self.topic):         # an intruder's array is no sign of a live controller
            return
        self.gate.took(self.topic)
        if self.watchdog.command(time.monotonic()):
            self.get_logger().info('commands resumed: quiet again')

    def _on_joints(self, msg) -> None:
        topic = '/joint_states'
        if not self.source_ok(topic):
            return
        self.gate.took(topic)
        t = time.monotonic()
        was = self.watchdog.state
        if self.watchdog.due(t):                   # (the state is parsed only when a hold is to be sent)
            try:
                q, dq = m.joint_state_arrays(msg, self.names)
            except m.MessageError as exc:
                self.gate.drop(topic, 'malformed', str(exc))
                return
            tau = self.watchdog.joint_state(t, q, dq)
            out = m.make_float64_array(tau[self.order], into=self.pub_cmd.message())
            self._own.append(bytes(out.data))
            self.pub_cmd.publish(out)
            if was != HOLDING:
                self.get_logger().warning(f'no command for {self.watchdog.silence_s(t):.3f} s: holding the arm with '
                                          'the safe torque (gravity compensation and damping)')
        self._states += 1
        state = self.watchdog.state
        if state != self._last_state or self._states % REPORT_EVERY == 1:
            self._last_state = state
            ns = m.ns_from_stamp(msg.header.stamp)
            values = {**self.watchdog.status(t), **self.input_status()}
            self.later(lambda: self.report_health(ns, values))

def main(args: list[str] | None = None) -> int:
    return run_node('command_watchdog_node', CommandWatchdogNode, args)


if __name__ == '__main__':
    sys.exit(main())
