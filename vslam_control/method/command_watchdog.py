"""The command watchdog's logic (issue 25, item 4): the safe hold when the controller stops commanding.

ros2_control's forward_command_controller applies the newest command array on every update and has no timeout, so
an arm whose controller process dies or stalls keeps its last torque: a law torque with its feedforward, which
accelerates the arm for as long as nothing else is sent. The watchdog sits beside the controller as the command
topic's second declared writer (contract/topics.py) and, once it has seen a first command, sends the safe-hold
torque (``controller.safe_hold_torque``: gravity compensation and joint damping, the controller's own safe mode)
for every joint state while no command has come for ``timeout_s``; when the commands resume it goes quiet.

No ROS and no clock of its own: the caller hands it the times (monotonic seconds, the arrival of each message), so
the state machine is tested without waiting.

States: ``waiting`` (no command yet: not armed, the drive's own start-up hold applies), ``watching`` (commands
come), ``holding`` (no command for longer than the timeout: every joint state is answered with the hold torque).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vslam_control.method.controller import safe_hold_torque

WAITING, WATCHING, HOLDING = 'waiting', 'watching', 'holding'


@dataclass
class WatchdogCounts:
    commands: int = 0            # controller commands seen
    fires: int = 0               # times it started holding
    hold_commands: int = 0       # hold torques sent
    resumes: int = 0             # times the commands came back while it held
    longest_silence_s: float = 0.0   # the longest gap between two commands seen so far (an ongoing one included)
    last_fire_s: float = float('nan')    # when it last started holding (the caller's clock)
    last_fire_silence_s: float = float('nan')   # how long the commands had been silent then


class CommandWatchdog:
    """The timeout state machine. ``robot``: the model the hold torque is computed with (``rnea``);
    ``timeout_s``: the silence after which it holds; ``bandwidth``: the damping of the hold [rad/s]."""

    def __init__(self, robot, timeout_s: float, bandwidth: float):
        if not timeout_s > 0:
            raise ValueError(f'timeout_s must be > 0 (got {timeout_s})')
        self.robot = robot
        self.timeout_s = float(timeout_s)
        self.bandwidth = float(bandwidth)
        self.state = WAITING
        self.last_command_s: float | None = None
        self.counts = WatchdogCounts()

    def command(self, t: float) -> bool:
        """A command from the controller arrived at ``t``. True if it ends a hold (the watchdog goes quiet)."""
        c = self.counts
        if self.last_command_s is not None:
            c.longest_silence_s = max(c.longest_silence_s, t - self.last_command_s)
        c.commands += 1
        self.last_command_s = t
        resumed = self.state == HOLDING
        if resumed:
            c.resumes += 1
        self.state = WATCHING
        return resumed

    def silence_s(self, t: float) -> float:
        """How long no command has come at ``t`` (0 before the first)."""
        return 0.0 if self.last_command_s is None else max(t - self.last_command_s, 0.0)

    def due(self, t: float) -> bool:
        """Would a joint state arriving at ``t`` be answered with the hold torque?"""
        return self.state == HOLDING or (self.state == WATCHING and self.silence_s(t) > self.timeout_s)

    def joint_state(self, t: float, q: np.ndarray, dq: np.ndarray) -> np.ndarray | None:
        """A joint state arrived at ``t``: the hold torque (model order) to send now, or None (commands come, or
        none came yet)."""
        if not self.due(t):
            return None
        silence = self.silence_s(t)
        c = self.counts
        if self.state == WATCHING:
            self.state = HOLDING
            c.fires += 1
            c.last_fire_s, c.last_fire_silence_s = t, silence
        c.longest_silence_s = max(c.longest_silence_s, silence)
        c.hold_commands += 1
        return safe_hold_torque(self.robot, q, dq, self.bandwidth)

    def status(self, t: float) -> dict:
        """What the node reports (its /diagnostics values)."""
        c = self.counts
        return {'state': self.state, 'command_timeout_s': self.timeout_s, 'silence_s': self.silence_s(t),
                'commands': c.commands, 'fires': c.fires, 'hold_commands': c.hold_commands, 'resumes': c.resumes,
                'longest_silence_s': c.longest_silence_s, 'last_fire_silence_s': c.last_fire_silence_s}
