"""Input admission: the checks a message passes before a node uses it (InputGate: frame, stamp, step window,
duplicates and conflicts, each drop counted), the upper bounds of the step window (HOLD_STEPS in lockstep,
WallBound in realtime) and the digest that tells a duplicate from a conflicting message."""

from __future__ import annotations

import time
from collections.abc import Callable

from rclpy.node import Node

from vslam_control.contract.topics import DATA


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
        self.taken: dict[str, int] = {}          # messages accepted, by topic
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

    def took(self, topic: str) -> None:
        """Count a message used without :meth:`accept` (inputs without a step or ledger: the forward_command
        array, the watchdog's inputs), for the node's input watch (recording/health.InputWatch)."""
        self.taken[topic] = self.taken.get(topic, 0) + 1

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
        self.took(topic)
        if k > self.last_k:
            self.last_k = k
        if len(ledger) > self.LEDGER_STEPS:
            del ledger[next(iter(ledger))]        # the oldest entry (steps arrive roughly in order)
        return True


#: lockstep: how far ahead of the step being processed a node holds inputs (a restarted node catching up on the
#: history of its inputs gets them in a burst, faster than it processes them); as deep as that history
HOLD_STEPS = DATA.depth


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

    def reset(self) -> None:
        """Forget the origin (the source's clock jumped): the next message is taken on trust again."""
        self.offset = self._first = None

    def seen(self, k: int) -> None:
        now = self._now()
        off = k - now / self.unit_s
        if self.offset is None or off > self.offset:
            if self._first is None:
                self._first = now
            self.offset = off


#: realtime: this many messages of one topic in a row refused as older (or newer) than the window say that the
#: source's clock jumped, not that single messages came out of order (reordering never refuses a run of them)
CLOCK_JUMP_MESSAGES = 25


class StampWindow:
    """realtime: which stamps of one topic a node takes, on the clock of whatever stamps them (an arm's ROS time,
    a camera driver's clock; nanoseconds, no grid).

    A stamp is taken if it is newer than the last one taken (``strictly_newer``; else not older than
    ``history_ns`` before it, for frames that may come out of order) and not ahead of the node's estimate of that
    clock now (WallBound, in ns). Refused stamps are counted by the gate (``stale``, ``future``). A run of
    :data:`CLOCK_JUMP_MESSAGES` refused in one direction is the source's clock stepping (an NTP step, a restarted
    drive): reported once as a jump (``on_jump(topic, direction, stamp_ns)``, direction −1 back, +1 ahead), counted
    under ``topic:clock_jump``, and the window restarts at the new clock, so the node follows the new time instead of
    refusing it for ever. What a jump means for the node's state is the node's decision (the controller holds).
    """

    def __init__(self, gate: InputGate, topic: str, wall: WallBound, strictly_newer: bool = True,
                 history_ns: int = 0, jump_messages: int = CLOCK_JUMP_MESSAGES):
        self.gate, self.topic, self.wall = gate, topic, wall
        self.strictly_newer = strictly_newer
        self.history_ns = int(history_ns)
        self.jump_messages = int(jump_messages)
        self.last_ns: int | None = None
        self.lo, self.hi = -2 ** 62, 2 ** 62
        self.jumps = 0
        self._run = 0                  # refused in a row, signed by direction
        self.on_jump: Callable[[str, int, int], None] = lambda topic, direction, ns: None

    def admit(self, ns: int) -> bool:
        """The cheap check before the message is parsed (counts a refusal); sets :attr:`lo` and :attr:`hi`, the
        window for InputGate.accept. A stamp already taken is left to accept (a duplicate, or a conflict)."""
        last = self.last_ns
        if last is None:
            self.lo = -2 ** 62
        else:
            self.lo = last + 1 if self.strictly_newer else last - self.history_ns
        self.hi = hi = self.wall.hi()
        if ns < self.lo and ns not in self.gate._ledger.get(self.topic, ()):
            return self._refused(ns, -1, 'stale', f'stamp {ns} ns, {(last - ns) * 1e-9:.6f} s before the newest '
                                 f'taken ({last} ns)')
        if ns > hi:
            return self._refused(ns, +1, 'future', f'stamp {ns} ns is {(ns - hi) * 1e-9:.3f} s ahead of this '
                                 "node's estimate of the source's clock")
        return True

    def taken(self, ns: int) -> None:
        """The message passed every check: its stamp moves the window."""
        self._run = 0
        if self.last_ns is None or ns > self.last_ns:
            self.last_ns = ns
        self.wall.seen(ns)

    def _refused(self, ns: int, direction: int, reason: str, detail: str) -> bool:
        self._run = self._run + direction if self._run * direction >= 0 else direction
        self.gate.drop(self.topic, reason, detail)
        if abs(self._run) >= self.jump_messages:
            self._run = 0
            self.jumps += 1
            self.gate.drop(self.topic, 'clock_jump', f"the source's clock jumped {'back' if direction < 0 else 'ahead'}"
                           f' (stamp {ns} ns)')
            self.last_ns = None
            self.wall.reset()
            self.on_jump(self.topic, direction, ns)
        return False


def digest(*arrays) -> int:
    """A keyed hash (SipHash) of the arrays' bytes: equal messages, equal digests."""
    return hash(tuple(a.tobytes() for a in arrays))
