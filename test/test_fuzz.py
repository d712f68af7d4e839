"""Fuzzed input: 10,000 random and corrupted messages per node. Each node drops exactly the corrupted ones, counts
each under the reason of the first of its checks that fails, reports the counts in its status, and keeps answering
the valid ones with finite outputs within the URDF limits.

The sending side keeps a model of the node's InputGate (issue 13): per input topic, the window of steps the node
waits for and its ledger of the last 1024 steps it accepted (with what content). For every message, the model gives
the ``topic:reason`` counter it must land in, the first check that fails in the node's order: the frame (wrong_frame);
the stamp (negative_stamp; off_grid, not a multiple of the 1 ms control period); the window (future: after it; stale:
before it and not in the ledger); the content (malformed, implausible); the ledger (an identical second message for
an accepted step: duplicate). The node's final status must hold exactly those counts. A different second message for
an accepted step would be an intrusion (conflicting_message), latched: the fuzz never sends one (the model refuses
it), test_input_drops has it as each node's last case.

The windows, as the sender knows them. simulator_node (lockstep): the one step it waits for. controller_node
(lockstep): on all three inputs, the step it computes and up to HOLD_STEPS after it (held until their step); the run
starts at step K0 (the controller joins there), so the steps before it were never accepted. observer_node
(realtime): per topic, after the last step accepted, up to a wall-clock bound (input_gate.WallBound) that is at
least that step + 249 (the bound's 250-step slack, less a rounding) and below FAR for the whole test (asserted);
stamps in between are never sent. landmark_node (lockstep): the step after the last pose accepted (a pose for every
step); it reads the pose only on camera steps, once its gate (ledger included) took it, so there a malformed pose
uses up the step, elsewhere it is not counted at all, and a second pose for a remembered step is a duplicate only if
its raw fields are the same (else a conflict, never sent).

Synchronisation is on what the nodes publish, never on sleeps: the floods go in batches far below the topics' history
depth (1000), each closed by a valid message whose answer is awaited, so no message is lost in a queue. That is also
why the simulator and the controller run in lockstep here: in realtime their /effort_command and /joint_states
subscriptions keep only the newest message (depth 1), and what they skip there is never read, so never counted. The
observer runs in realtime, where every message is read as it comes.

DDS keeps the order of one topic's messages, not across topics. The controller's window moves when a step is
computed, which takes its three inputs, so when it reads a message it is at a step the sender knows only within a
range: not before the first step it has not answered yet, not after the first step whose inputs are not all sent. A
bad message whose reason differs across that range is never sent (the model is asked at both ends: the reason is
monotone in the step, future below, stale above).

landmark_node has no status topic: it runs in this process (same class, same subscriptions over DDS) and its
InputGate is read directly.
"""

import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from vslam_control.contract.topics import DATA
from vslam_control.scenario.schema import load_scenario

NAMES = ['slew', 'lift', 'tilt', 'wrist_yaw', 'wrist_pitch', 'wrist_roll']
Q0 = np.array([0.0, -0.9, 1.2, 0.0, -0.3, 0.0])
N_MESSAGES = 10_000
BATCH = 250                      # messages between two synchronisations (history depth: 1000)
MS = 1_000_000                   # one control step (1 kHz) in ns
NONFINITE = (np.nan, np.inf, -np.inf)
PARAMS = str(Path(__file__).resolve().parents[1] / 'config' / 'paper.yaml')
ANCHORS = np.array([[5.0, -1.0, 0.5], [5.5, 1.0, 0.7], [4.8, 0.3, 2.3], [6.0, -0.4, 1.8]])
LEDGER = 1024                    # steps of a topic a node remembers (InputGate.LEDGER_STEPS)
AHEAD = 1000                     # steps: well ahead of a lockstep window
FAR = 10**7                      # steps (2.8 h): realtime future stamps are at least this (above any wall bound here)
NEAR = 249                       # steps: a realtime stamp at most this far after the topic's last one is never future
UNBOUNDED = 2**62
HOLD_STEPS = DATA.depth          # lockstep controller: inputs this far ahead are held (the topics' history depth)
CONFLICT = 'conflicting_message'
STAMP_FAULTS = ('stamp_negative', 'stamp_off_grid', 'stamp_future', 'stamp_stale', 'stamp_remembered')
STAMP_REASONS = ('negative_stamp', 'off_grid', 'future', 'stale', 'duplicate')


def _robot():
    from vslam_control.scenario.components import build_robot
    return build_robot(load_scenario('paper.yaml'))


ROBOT = _robot()
TAU_MAX = ROBOT.tau_max                        # per joint, from the URDF <limit effort>
R0, P0 = ROBOT.camera_pose(Q0)


def _stamp(msg):
    return msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec


def _drops(vals):
    """The status's drops as a dict, checked against its dropped_messages total."""
    from vslam_control.contract.messages import parse_drops

    out = parse_drops(vals['drops'])
    assert sum(out.values()) == int(vals['dropped_messages'])
    return out


class Ambiguous(Exception):
    """The message's reason depends on what the node has read on other topics: not sent."""


class Gate:
    """The sender's model of the node's InputGate, and what was sent.

    ``ledger[topic]``: step → the key of the content accepted for it, oldest first, at most LEDGER steps (the node's
    ledger; equal keys for equal digests: a copy carries its original's key). A window is (lo, hi): the steps the
    node accepts now.
    """

    def __init__(self, probe):
        self.probe = probe
        self.ledger: dict[str, dict[int, object]] = {}
        self.expected: Counter = Counter()       # topic:reason → drops the node must count
        self.faults: Counter = Counter()         # topic:fault → messages sent with that fault
        self.multi = 0                           # messages with more than one fault
        self.sent = 0
        self.took = False                        # the gate took the step of the last message sent
        self.grid = True                         # stamps off the step grid are refused (realtime: no grid)

    def reason(self, topic, ns, window, frame_ok=True, content=None, key=None, read_after=False):
        """The counter a message lands in (None: accepted), in the node's order of checks. ``content``: the reason its
        content fails for (None: valid); ``key``: what its valid content is; ``read_after``: the content is read only
        once the gate has taken the step (landmark_node)."""
        lo, hi = window
        if not frame_ok:
            return 'wrong_frame'
        if ns < 0:
            return 'negative_stamp'
        k, rest = divmod(ns, MS)
        if rest and self.grid:
            return 'off_grid'
        ledger = self.ledger.get(topic, {})
        if k > hi:
            return 'future'
        if k < lo and k not in ledger:
            return 'stale'
        if content is not None and not read_after:
            return content
        if k in ledger:
            return 'duplicate' if key is not None and ledger[k] == key else CONFLICT
        return content

    def decide(self, topic, ns, windows, **kw):
        """The reason under each window the node may be in when it reads the message: one answer, or Ambiguous."""
        reasons = {self.reason(topic, ns, w, **kw) for w in windows}
        if len(reasons) != 1:
            raise Ambiguous(reasons)
        return reasons.pop()

    def send(self, topic, msg, faults, windows, frame_ok=True, content=None, key=None, read_after=False):
        """Publish ``msg`` (``faults``: what was done to it) unless its reason is ambiguous (Ambiguous) or it would be
        an intrusion (never sent); returns the reason it is dropped for (None: accepted)."""
        reason = self.decide(topic, _stamp(msg), windows, frame_ok=frame_ok, content=content, key=key,
                             read_after=read_after)
        if reason == CONFLICT:
            raise Ambiguous(reason)          # a different message for an accepted step: an intrusion, not sent
        self.took = reason is None or (read_after and reason == content)
        if self.took:
            ledger = self.ledger.setdefault(topic, {})
            ledger[_stamp(msg) // MS] = key
            if len(ledger) > LEDGER:
                del ledger[next(iter(ledger))]
        if reason is not None:
            self.expected[f'{topic}:{reason}'] += 1
        self.faults.update(f'{topic}:{f}' for f in faults)
        self.multi += len(faults) > 1
        self.probe.pubs[topic].publish(msg)
        self.sent += 1
        return reason

    def bad_stamp(self, rng, topic, lo, hi, copyable=(), realtime=False):
        """(ns, fault): a stamp the gate refuses before the content (negative, off the grid, future, stale: before the
        window and forgotten or never accepted), or that of a step it remembers ('stamp_remembered', among
        ``copyable``: steps whose message the caller can send again)."""
        ledger = self.ledger.get(topic, {})
        while True:
            r = rng.random()
            if r < 0.2:
                sub = int(rng.integers(0, MS)) if rng.random() < 0.3 else 0
                return -int(rng.integers(1, 5000)) * MS - sub, 'stamp_negative'
            if r < 0.35:
                if not self.grid:
                    continue                         # realtime takes any stamp in its window: no grid to miss
                return max(lo + int(rng.integers(-3, 4)), 0) * MS + int(rng.integers(1, MS)), 'stamp_off_grid'
            if r < 0.6:
                if realtime:
                    j = FAR + int(rng.integers(FAR))
                else:
                    j = hi + (1, int(rng.integers(2, AHEAD + 1)), AHEAD + int(rng.integers(10**6)))[rng.integers(3)]
                return j * MS, 'stamp_future'
            if r < 0.8:
                for _ in range(10):
                    j = int(rng.integers(0, lo)) if lo > 0 else -1
                    if j >= 0 and j not in ledger:
                        return j * MS, 'stamp_stale'
                continue
            steps = [j for j in ledger if j in copyable]
            if steps:
                j = steps[-1] if rng.random() < 0.4 else int(rng.choice(steps))     # often the last one again
                return j * MS, 'stamp_remembered'

    def check(self, drops, kinds, reasons):
        """The node's counts are the expected ones, the flood did send every kind of fault of ``kinds``, and every
        reason of ``reasons`` was expected."""
        assert drops == dict(self.expected), f'node {sorted(drops.items())}\nmodel {sorted(self.expected.items())}'
        missing = {k for k in kinds if not self.faults[k]}
        assert not missing, f'never sent: {missing}'
        assert not set(reasons) - set(self.expected), f'never expected: {set(reasons) - set(self.expected)}'
        assert self.multi > 50


def _until(probe, cond, what, led=None, status=None, timeout=30.0):
    """Spin the probe until ``cond()`` (checks the tail of what arrived, not the whole list). On a timeout, the
    counts of the node's last ``status`` (topic, name) against the model's: a message the node took for valid
    when the model did not (or the reverse) stalls a lockstep node."""
    t0 = time.monotonic()
    while not cond():
        if time.monotonic() - t0 > timeout:
            got = probe.received[status[0]] if status else []
            last = _drops(probe.m.status_values(got[-1], status[1])) if got else None
            what = what() if callable(what) else what
            raise AssertionError(f'timed out waiting for {what}; last status counts {last}, '
                                 f'model {dict(led.expected) if led else None}')
        probe.spin(0.0)
        proc = getattr(probe, 'proc', None)
        if proc is not None:
            assert proc.poll() is None, proc.communicate()[1]


def _last_stamp(probe, topic):
    got = probe.received[topic]
    return _stamp(got[-1]) if got else None


def _retry(make, tries=100):
    """``make()`` until a message is sent (not Ambiguous); returns what it returns."""
    for _ in range(tries):
        try:
            return make()
        except Ambiguous:
            pass
    raise AssertionError(f'no unambiguous message in {tries} tries')


# --------------------------------------------------------------------------- message makers
def _joints(rng, fields, corrupt, extra_ok=False):
    """names and per-field values (6 joints, maybe permuted); with ``corrupt``, 1-3 faults that each make
    messages.joint_vector fail: a missing, unknown or repeated joint, a value count that is not the name count,
    a non-finite value. ``extra_ok``: the reader ignores joints it does not know (the controller's joint states), so
    an unknown joint always replaces one (a missing joint) instead of being appended half of the time.
    Returns (names, fields, faults)."""
    names = list(NAMES)
    vals = {f: np.array(v, dtype=float) for f, v in fields.items()}
    if rng.random() < 0.15:                                  # permuted: still valid, the node reorders
        perm = rng.permutation(6)
        names = [names[i] for i in perm]
        vals = {f: v[perm] for f, v in vals.items()}
    faults = []
    if corrupt:
        kinds = ['missing_joint', 'unknown_joint', 'repeated_joint', 'value_count', 'nonfinite']
        faults = sorted(rng.choice(kinds, size=int(rng.integers(1, 4)), replace=False),
                        key=kinds.index)
        for fault in faults:
            if fault == 'missing_joint':
                i = int(rng.integers(len(names)))
                names.pop(i)
                vals = {f: np.delete(v, i) for f, v in vals.items()}
            elif fault == 'unknown_joint':
                if rng.random() < 0.5 or extra_ok:
                    names[int(rng.integers(len(names)))] = 'gripper'
                else:
                    names.append('gripper')
                    vals = {f: np.append(v, 0.0) for f, v in vals.items()}
            elif fault == 'repeated_joint':
                i, j = rng.choice(len(names), size=2, replace=False)
                names[i] = names[j]
            elif fault == 'value_count':
                f = rng.choice(list(vals))
                vals[f] = vals[f][:-1] if rng.random() < 0.5 else np.append(vals[f], 0.0)
            else:
                f = rng.choice(list(vals))
                vals[f][int(rng.integers(len(vals[f])))] = rng.choice(NONFINITE)
    return names, vals, list(faults)


def _pose(m, rng, ns, corrupt, R=R0, p=P0, frame='base_link'):
    """A PoseStamped; with ``corrupt`` 1-2 faults among a non-finite position, a zero, tiny or non-finite
    quaternion (messages.pose_to_arrays: malformed) and a wrong frame. Valid ones may carry a finite absurd
    position or an unnormalised quaternion. Returns (msg, content faults, frame fault)."""
    p = np.array(p, dtype=float)
    content, wrong = [], False
    if corrupt:
        kinds = ['nonfinite_position', 'zero_quaternion', 'tiny_quaternion', 'nonfinite_quaternion', 'wrong_frame']
        picked = list(rng.choice(kinds, size=int(rng.integers(1, 3)), replace=False))
        wrong = 'wrong_frame' in picked
        content = [k for k in picked if k != 'wrong_frame']
    elif rng.random() < 0.03:
        p[int(rng.integers(3))] = rng.choice((1e300, -1e300))
    if 'nonfinite_position' in content:
        p[int(rng.integers(3))] = rng.choice(NONFINITE)
    msg = m.make_pose_stamped(ns, rng.choice(('map', 'camera', '', 'base_link ')) if wrong else frame, R, p)
    o = msg.pose.orientation
    scale = 1.0
    if 'zero_quaternion' in content:
        scale = 0.0
    elif 'tiny_quaternion' in content:
        scale = 1e-10                                        # |q|² = 1e-20: below 1e-18, refused
    elif not corrupt and rng.random() < 0.05:
        scale = rng.choice((1e-8, 1e3))                      # unnormalised, still a rotation
    o.x, o.y, o.z, o.w = (scale * v for v in (o.x, o.y, o.z, o.w))
    if 'nonfinite_quaternion' in content:
        setattr(o, 'xyzw'[int(rng.integers(4))], float(rng.choice(NONFINITE)))
    return msg, content, wrong


# A fixed world in front of the camera at Q0: the anchors and 20 map points (ids 0-19).
WORLD = np.vstack((ANCHORS, P0 + (np.random.default_rng(0).normal(size=(20, 3)) * 0.5 + [0, 0, 2.5]) @ R0.T))
WORLD_IDS = np.r_[100, 101, 102, 103, np.arange(20)]


def _camera_points(rng):
    """A random part of the world as the camera at Q0 sees it (a millimetre of noise), with ids."""
    keep = rng.random(len(WORLD_IDS)) < rng.uniform(0.2, 1.0)
    return WORLD_IDS[keep], (WORLD[keep] - P0) @ R0 + rng.normal(size=(int(keep.sum()), 3)) * 1e-3


# --------------------------------------------------------------------------- simulator_node
@pytest.mark.parametrize('idx', [14])
def test_fuzzed_simulator_drops_exactly_the_corrupt_commands(probe, idx):
    m = probe.m
    topic = '/effort_command'
    probe.start('simulator_node', '-p', 'simulator_node:duration_s:=1000.0')
    probe.wait_for('/joint_states', lambda x: _stamp(x) == 0)
    rng = np.random.default_rng(4)
    gate = Gate(probe)
    applied = {0: np.zeros(6)}     # state k → the torque the simulator must report as applied over step k-1
    taken = {}                     # step → the torque (NAMES order) it was commanded with
    k = 0                          # the step the simulator waits for: its window is [k, k]

    def sync():
        _until(probe, lambda: _last_stamp(probe, '/joint_states') == k * MS, f'/joint_states at step {k}', gate,
               ('/simulator/status', 'vslam_simulator'))

    def valid():
        nonlocal k
        tau = rng.normal(size=6) * 0.5 * TAU_MAX
        if rng.random() < 0.1:
            tau[int(rng.integers(6))] = rng.choice((3.0, -3.0, 1e300, -1e300)) * TAU_MAX[0]
        names, vals, _ = _joints(rng, {'effort': tau}, corrupt=False)
        msg = m.make_joint_state(k * MS, names, effort=vals['effort'])
        assert gate.send(topic, msg, [], [(k, k)], key=tau.tobytes()) is None
        taken[k] = tau
        k += 1
        applied[k] = np.clip(tau, -TAU_MAX, TAU_MAX)

    def corrupt():
        content = rng.random() < 0.6
        names, vals, faults = _joints(rng, {'effort': rng.normal(size=6) * TAU_MAX}, content)
        ns, key = k * MS, None
        if not content or rng.random() < 0.3:
            ns, fault = gate.bad_stamp(rng, topic, k, k, taken)
            faults.append(fault)
            if fault == 'stamp_remembered' and not content:
                # a copy of that step's command, maybe with its joints in another order: the same torque per joint
                tau = taken[ns // MS]
                names, vals, _ = _joints(rng, {'effort': tau}, corrupt=False)
                key = tau.tobytes()
        msg = m.make_joint_state(ns, names, effort=vals['effort'])
        assert gate.send(topic, msg, faults, [(k, k)], content='malformed' if content else None, key=key) is not None

    while gate.sent < N_MESSAGES - 12:
        if rng.random() < 0.45:
            _retry(corrupt)
        else:
            valid()
        if gate.sent % BATCH == 0:
            sync()
    while k % 10:                  # up to the next status (every camera step)
        valid()
    st = probe.wait_for('/simulator/status', lambda x: _stamp(x) == k * MS)
    vals = m.status_values(st, 'vslam_simulator')
    assert N_MESSAGES - 12 <= gate.sent <= N_MESSAGES
    assert k > 3 * LEDGER                               # long enough for the ledger to forget (stale after it)

    gate.check(_drops(vals), [f'{topic}:{f}' for f in ('missing_joint', 'unknown_joint', 'repeated_joint',
                                                         'value_count', 'nonfinite') + STAMP_FAULTS],
               [f'{topic}:{r}' for r in ('malformed',) + STAMP_REASONS])
    assert set(gate.expected) == {f'{topic}:{r}' for r in ('malformed',) + STAMP_REASONS}
    assert vals['intrusions'] == '0'
    sync()
    states = probe.received['/joint_states']
    assert [_stamp(s) // MS for s in states] == list(range(k + 1))        # one state per valid command
    for s in states:
        assert np.array_equal(m.joint_vector(s, 'effort', NAMES), applied[_stamp(s) // MS])   # clipped per joint
        assert np.all(np.isfinite(m.joint_vector(s, 'position', NAMES)))
        assert np.all(np.abs(m.joint_vector(s, 'velocity', NAMES)) <= ROBOT.v_max)


# --------------------------------------------------------------------------- controller_node
def _observer_status(m, rng, ns, corrupt):
    """/vslam/status; with ``corrupt`` 1-3 faults of its content (another status name, a potential or a count
    that is missing, not a number, non-finite or negative): all malformed. Returns (msg, faults)."""
    vals = {'potential': float(abs(rng.normal()) * 1e-7), 'measurements': int(rng.integers(0, 30))}
    if not corrupt and rng.random() < 0.05:
        vals['potential'] = float(rng.choice((0.0, 1e300)))
    name, faults = 'vslam_observer', []
    if corrupt:
        kinds = ['other_status', 'bad_potential', 'bad_measurements']
        faults = list(rng.choice(kinds, size=int(rng.integers(1, 4)), replace=False))
        if 'other_status' in faults:
            name = rng.choice(('vslam_controller', '', 'vslam_observer2'))
        for key in ('potential', 'measurements'):
            if f'bad_{key}' in faults:
                bad = rng.choice(['missing', 'nan', 'inf', '-inf', '-1.0', 'abc', ''])
                if bad == 'missing':
                    del vals[key]
                else:
                    vals[key] = bad
    return m.make_status(ns, name, vals), faults


K0 = 200           # the controller's first step: it joins the run there, no step before it is ever accepted
EARLY = 20         # steps: how far ahead a valid input may be sent (held by the controller until its step)


@pytest.mark.parametrize('idx', [11])
def test_fuzzed_controller_drops_exactly_the_corrupt_inputs_and_keeps_every_torque_in_its_limit(probe, idx):
    m = probe.m
    probe.start('controller_node')
    rng = np.random.default_rng(1)
    gate = Gate(probe)
    js, ps, vs = '/joint_states', '/vslam/pose', '/vslam/status'
    k = K0                         # the first step whose inputs are not all sent: the controller is not beyond it
    known = K0                     # every step before this one is answered: the controller is not before it
    todo: list[str] = []           # the valid inputs step k still needs
    early = {js: set(), ps: set(), vs: set()}     # steps after k whose input was sent ahead (held)
    sent = {js: {}, ps: {}, vs: {}}               # topic → step → (message, key) accepted for it (for copies)

    def required(j):
        return [js, ps] + ([vs] if j % 10 == 0 else [])

    def windows():
        """The windows the controller may be in when it reads a message sent now: at a step in [known, k], each
        holding HOLD_STEPS after it. A message's reason is monotone in that step (future below, stale above, else
        the same), so the two ends decide it."""
        return [(known, known + HOLD_STEPS), (k, k + HOLD_STEPS)]

    def valid(topic, j):
        ns = j * MS
        if topic == js:
            q = np.clip(Q0 + rng.normal(size=6) * 0.05, ROBOT.q_lower, ROBOT.q_upper)
            dq = rng.normal(size=6) * 0.05
            if rng.random() < 0.02:                          # finite, so accepted, however absurd
                (q if rng.random() < 0.5 else dq)[int(rng.integers(6))] = rng.choice((1e300, -1e300))
            names, vals, _ = _joints(rng, {'position': q, 'velocity': dq}, corrupt=False)
            msg = m.make_joint_state(ns, names, vals['position'], vals['velocity'])
        elif topic == ps:
            msg, _, _ = _pose(m, rng, ns, corrupt=False, p=P0 + rng.normal(size=3) * 0.01)
        else:
            msg, _ = _observer_status(m, rng, ns, corrupt=False)
        key = object()
        assert gate.send(topic, msg, ['held'] if j > k else [], windows(), key=key) is None
        sent[topic][j] = (msg, key)

    def corrupt(topic):
        content = rng.random() < 0.6
        key, frame_ok = None, True
        ns = k * MS
        if topic == js:
            q, dq = Q0 + rng.normal(size=6) * 0.05, rng.normal(size=6) * 0.05
            names, vals, faults = _joints(rng, {'position': q, 'velocity': dq}, content, extra_ok=True)
            msg = m.make_joint_state(ns, names, vals['position'], vals['velocity'])
            reason = 'malformed' if faults else None
        elif topic == ps:
            msg, cf, wrong = _pose(m, rng, ns, corrupt=content)
            faults, frame_ok = cf + (['wrong_frame'] if wrong else []), not wrong
            reason = 'malformed' if cf else None
        else:
            msg, faults = _observer_status(m, rng, ns, corrupt=content)
            reason = 'malformed' if faults else None
        if reason and rng.random() < 0.2:
            # inside the hold: the content decides
            m.fill_stamp(msg.header.stamp, (k + int(rng.integers(1, HOLD_STEPS + 1))) * MS)
            faults.append('stamp_held')
        elif not faults or rng.random() < 0.3:
            ns, fault = gate.bad_stamp(rng, topic, known, k + HOLD_STEPS, sent[topic])
            faults.append(fault)
            if fault == 'stamp_remembered' and reason is None and frame_ok:
                msg, key = sent[topic][ns // MS]             # that step's input again
            else:
                m.fill_stamp(msg.header.stamp, ns)
        assert gate.send(topic, msg, faults, windows(), frame_ok, reason, key) is not None

    def next_step():
        nonlocal k
        k += 1
        todo[:] = [t for t in required(k) if k not in early[t]]
        rng.shuffle(todo)
        for t in early:
            early[t].discard(k)

    def sync():
        """Until the controller has answered every step whose inputs are all sent."""
        nonlocal known
        _until(probe, lambda: _last_stamp(probe, '/effort_command') == (k - 1) * MS,
               f'/effort_command at step {k - 1}', gate, ('/controller/status', 'vslam_controller'))
        known = k

    # The first step, clean: before its first joint state the controller takes any step (it joins there).
    todo[:] = required(k)
    while todo:
        valid(todo.pop(), k)
    next_step()
    sync()

    def last_step():
        """The camera step after every input sent ahead: where the clean steps at the end stop."""
        return (max(max(e, default=k) for e in early.values()) // 10 + 1) * 10

    def tail():
        """The valid inputs the clean steps at the end will send."""
        return len(todo) + sum(j not in early[t] for j in range(k + 1, last_step() + 1) for t in required(j))

    # The budget keeps room for the clean steps at the end, whatever path the draws take: an input sent ahead can
    # move the end by up to EARLY steps (at most 43 more inputs to send), so none is sent ahead within 70 messages of
    # N_MESSAGES; from there every iteration adds at most one to sent + tail, which ends at N_MESSAGES - 3.
    while gate.sent + tail() < N_MESSAGES - 3:
        r = rng.random()
        if r < 0.4:
            topic = rng.choice([js] * 6 + [ps] * 3 + [vs])
            _retry(lambda topic=topic: corrupt(topic))
        elif r < 0.45:
            j = k + int(rng.integers(1, EARLY + 1))
            topic = rng.choice(required(j))
            if j not in early[topic] and gate.sent + tail() < N_MESSAGES - 70:
                valid(topic, j)                              # held until step j
                early[topic].add(j)
        else:
            while not todo:
                next_step()
            valid(todo.pop(), k)
            while not todo:
                next_step()
        if gate.sent % BATCH == 0:
            sync()
    # Clean steps up to a camera step after every input sent ahead: each topic's input for it comes after every bad
    # message, so its status accounts for all of them.
    last = last_step()
    while k <= last:
        while todo:
            valid(todo.pop(), k)
        next_step()
    st = probe.wait_for('/controller/status', lambda x: _stamp(x) == last * MS)
    vals = m.status_values(st, 'vslam_controller')
    assert N_MESSAGES - 40 <= gate.sent <= N_MESSAGES

    topics = {js: ('missing_joint', 'unknown_joint', 'repeated_joint', 'value_count', 'nonfinite'),
              ps: ('nonfinite_position', 'zero_quaternion', 'tiny_quaternion', 'nonfinite_quaternion', 'wrong_frame'),
              vs: ('other_status', 'bad_potential', 'bad_measurements')}
    gate.check(_drops(vals), [f'{t}:{f}' for t, kinds in topics.items() for f in kinds + STAMP_FAULTS
                              + ('stamp_held', 'held')],
               [f'{t}:{r}' for t in topics for r in ('malformed',) + STAMP_REASONS] + [f'{ps}:wrong_frame'])
    assert vals['intrusions'] == '0' and vals['safe_mode'] == 'false'
    assert np.array_equal(m.parse_floats(vals['effort_limits']), TAU_MAX)
    _until(probe, lambda: _last_stamp(probe, '/effort_command') == last * MS, 'the last torque')
    cmds = probe.received['/effort_command']
    assert [_stamp(c) // MS for c in cmds] == list(range(K0, last + 1))    # every step answered, once
    efforts = np.array([m.joint_vector(c, 'effort', NAMES) for c in cmds])
    assert all(list(c.name) == NAMES for c in cmds)
    assert np.all(np.isfinite(efforts))
    assert np.all(np.abs(efforts) <= TAU_MAX), np.max(np.abs(efforts) / TAU_MAX, axis=0)   # each joint's own limit


# --------------------------------------------------------------------------- observer_node
def _twist(m, rng, ns, corrupt):
    """/ee_twist; with ``corrupt`` 1-3 faults: a non-finite component (malformed), one beyond 1e3 (implausible),
    a wrong frame. Returns (msg, faults, frame ok, reason of the content checks in the node's order)."""
    z = rng.normal(size=6) * 0.05
    faults = []
    if corrupt:
        faults = list(rng.choice(['nonfinite', 'implausible', 'wrong_frame'], size=int(rng.integers(1, 4)),
                                 replace=False))
        if 'implausible' in faults:
            z[int(rng.integers(6))] = rng.choice((2e3, -5e3, 1e300, -1e300))
        if 'nonfinite' in faults:
            z[int(rng.integers(6))] = rng.choice(NONFINITE)
    frame = rng.choice(('tool0', 'base_link', '')) if 'wrong_frame' in faults else 'camera'
    content = 'malformed' if 'nonfinite' in faults else 'implausible' if 'implausible' in faults else None
    return m.make_twist_stamped(ns, frame, z), faults, 'wrong_frame' not in faults, content


CLOUD_MALFORMED = ('missing_field', 'float32_field', 'id_not_integer', 'big_endian', 'truncated', 'zero_point_step',
                   'repeated_id', 'nonfinite_point')


def _cloud(m, rng, ns, corrupt):
    """/landmarks; with ``corrupt`` 1-3 faults: the malformed ones of messages.point_cloud_to_arrays, a point beyond
    1e4 m (implausible), a wrong frame. Valid ones may be empty or carry uint32 ids.
    Returns (msg, faults, frame ok, reason of the content checks in the node's order)."""
    ids, pts = _camera_points(rng)
    faults = []
    if corrupt:
        kinds = list(CLOUD_MALFORMED) + ['implausible', 'wrong_frame']
        faults = list(rng.choice(kinds, size=int(rng.integers(1, 4)), replace=False))
        if len(ids) < 2:
            ids, pts = np.array([100, 101]), (ANCHORS[:2] - P0) @ R0
    elif rng.random() < 0.05:
        ids, pts = ids[:0], pts[:0]
    pts = np.array(pts)
    if 'implausible' in faults:
        pts[int(rng.integers(len(pts))), int(rng.integers(3))] = rng.choice((2e4, -1e6, 1e300))
    if 'nonfinite_point' in faults:
        pts[int(rng.integers(len(pts))), int(rng.integers(3))] = rng.choice(NONFINITE)
    if 'repeated_id' in faults:
        i, j = rng.choice(len(ids), size=2, replace=False)
        ids = ids.copy()
        ids[i] = ids[j]
    msg = m.make_point_cloud(ns, rng.choice(('base_link', 'tool0', '')) if 'wrong_frame' in faults else 'camera',
                             ids, pts)
    if not corrupt and rng.random() < 0.1:
        msg.fields[3].datatype = 6                           # uint32 ids: accepted
    if 'missing_field' in faults:
        drop = int(rng.integers(4))
        msg.fields = [f for i, f in enumerate(msg.fields) if i != drop]
    if 'float32_field' in faults:
        msg.fields[int(rng.integers(min(3, len(msg.fields))))].datatype = 7
    if 'id_not_integer' in faults:
        for f in msg.fields:
            if f.name == 'id':
                f.datatype = 8
        if not any(f.name == 'id' for f in msg.fields):
            faults.remove('id_not_integer')                  # already without an id field: still malformed
    if 'big_endian' in faults:
        msg.is_bigendian = True
    if 'truncated' in faults:
        msg.data = bytes(msg.data)[: int(rng.integers(0, len(msg.data)))]
    if 'zero_point_step' in faults:
        msg.point_step = 0
    content = 'malformed' if any(f in CLOUD_MALFORMED for f in faults) else \
        'implausible' if 'implausible' in faults else None
    return msg, faults, 'wrong_frame' not in faults, content


@pytest.mark.parametrize('idx', [12])
def test_fuzzed_observer_drops_exactly_the_corrupt_inputs_and_keeps_a_finite_estimate(probe, idx):
    m = probe.m
    # the realtime backlog bound (contract.topics.REALTIME_BACKLOG_S: 10 ms of twists, 200 ms of frames at the
    # nominal rates) would let DDS discard part of the flood unseen; these rates make it deeper than the flood
    probe.start('observer_node', '-p', 'observer_node:mode:=realtime', '-p', 'control_rate_hz:=20000.0',
                '-p', 'camera_rate_hz:=10000.0')
    rng = np.random.default_rng(2)
    gate = Gate(probe)
    dt = 1.0 / 1000.0
    tw, lm = '/ee_twist', '/landmarks'
    # realtime inputs are volatile (contract.topics.REALTIME_BACKLOG_S): a message sent before both sides matched is
    # lost, so step 0 is sent until it is answered; its copies the node counted seed the model
    first = {tw: m.make_twist_stamped(0, 'camera', np.zeros(6)),
             lm: m.make_point_cloud(0, 'camera', np.array([100, 101, 102, 103]), (ANCHORS - P0) @ R0)}
    probe.publish_until(tw, first[tw], '/vslam/pose', lambda x: _stamp(x) == 0)
    answer = probe.publish_until(lm, first[lm], '/vslam/status',
                                 lambda x: probe.m.status_values(x, 'vslam_observer') is not None)
    gate.expected.update(_drops(probe.m.status_values(answer, 'vslam_observer')))
    accepted = {tw: [0], lm: [0]}
    for t in (tw, lm):
        gate.ledger.setdefault(t, {})[0] = object()          # remembered by the node, never copied by the flood
    sent = {tw: {}, lm: {}}            # topic → step → (message, key) accepted for it (for copies)
    t_start = time.monotonic()

    gate.grid = False                  # realtime: stamps on any clock, no step grid
    # frames may come out of order: any stamp within the pose history before the newest is taken
    history = int(round(load_scenario(PARAMS).value('observer_node', 'latency_horizon_s') / dt))

    def window(topic):
        """realtime: after the newest step accepted on the topic (frames: within the history before it), up to the
        wall bound (never below last + NEAR)."""
        last = max(accepted[topic]) // MS if accepted[topic] else -1
        lo = last + 1 if topic == tw or last < 0 else last - history
        return lo, last + NEAR

    def send(topic, corrupt_it):
        maker = _twist if topic == tw else _cloud
        lo, hi = window(topic)
        if topic == lm and accepted[lm]:
            lo = max(accepted[lm]) // MS + 1           # valid frames are new ones
        ns = (lo + int(rng.integers(0, 2))) * MS if accepted[topic] else 0
        msg, faults, frame_ok, content = maker(m, rng, ns, corrupt_it and rng.random() < 0.6)
        key = None if faults else object()
        model_lo = window(topic)[0]
        if corrupt_it and (not faults or rng.random() < 0.3):
            ns, fault = gate.bad_stamp(rng, topic, model_lo, hi, sent[topic], realtime=True)
            faults.append(fault)
            if fault == 'stamp_remembered' and frame_ok and content is None:
                msg, key = sent[topic][ns // MS]             # that step's message again
            else:
                m.fill_stamp(msg.header.stamp, ns)
        reason = gate.send(topic, msg, faults, [(model_lo, hi)], frame_ok, content, key)
        if reason is None:
            assert not faults
            accepted[topic].append(ns)
            sent[topic][ns // MS] = (msg, key)
        else:
            assert faults

    def sync():
        """A valid twist and cloud, and their answers: a pose at the twist's stamp, a status for the frame."""
        send(tw, False)
        send(lm, False)
        t, j = accepted[tw][-1], accepted[lm][-1] // MS     # (both just sent: the newest of each)
        status = ('/vslam/status', 'vslam_observer')
        _until(probe, lambda: _last_stamp(probe, '/vslam/pose') == t, f'/vslam/pose at {t}', gate, status)
        _until(probe, lambda: probe.received['/vslam/status'] and abs(m.parse_float(m.status_values(
            probe.received['/vslam/status'][-1], 'vslam_observer')['frame_stamp_s']) - j * dt) < 1e-9,
            f'status of frame {j}', gate, status)

    sync()                         # a valid start: the wall bound starts at the first message accepted
    while gate.sent < N_MESSAGES - 2:
        topic = tw if rng.random() < 0.75 else lm
        corrupt_it = rng.random() < 0.45
        _retry(lambda topic=topic, corrupt_it=corrupt_it: send(topic, corrupt_it))
        if gate.sent % BATCH == 0:
            sync()
    sync()
    vals = m.status_values(probe.received['/vslam/status'][-1], 'vslam_observer')
    assert gate.sent == N_MESSAGES
    # the model's realtime future: above any bound the node's wall clock reached (its newest step + elapsed + slack)
    newest = max(accepted[tw][-1], accepted[lm][-1]) // MS
    assert newest + (time.monotonic() - t_start) / dt + 250 < FAR

    drops = _drops(vals)
    rejected = drops.pop(f'{lm}:nonfinite_result', 0)         # accepted, then refused by the estimator
    # realtime: no step grid, so no off-grid stamp to send or count
    faults = tuple(f for f in STAMP_FAULTS if f != 'stamp_off_grid')
    reasons = tuple(r for r in STAMP_REASONS if r != 'off_grid')
    gate.check(drops, [f'{tw}:{f}' for f in ('nonfinite', 'implausible', 'wrong_frame') + faults]
               + [f'{lm}:{f}' for f in CLOUD_MALFORMED + ('implausible', 'wrong_frame') + faults],
               [f'{t}:{r}' for t in (tw, lm) for r in ('malformed', 'implausible', 'wrong_frame') + reasons])
    assert vals['intrusions'] == '0'
    statuses = probe.received['/vslam/status']
    assert len(statuses) + rejected == len(accepted[lm])      # one status per frame used
    poses = probe.received['/vslam/pose']
    assert [_stamp(p) for p in poses] == accepted[tw]         # one pose per twist used, at its stamp
    for msg in poses:
        R, p = m.pose_to_arrays(msg.pose)                     # raises on a non-finite pose
        assert np.all(np.isfinite(R)) and np.all(np.abs(p) < 1e6)


# --------------------------------------------------------------------------- landmark_node
K0_POSE = 100      # landmark_node's first pose: no step before it is ever accepted


def _raw(msg):
    """The pose fields landmark_node's ledger digest is taken of."""
    pos, ori = msg.pose.position, msg.pose.orientation
    return pos.x, pos.y, pos.z, ori.x, ori.y, ori.z, ori.w


@pytest.mark.parametrize('idx', [13])
def test_fuzzed_landmark_node_drops_exactly_the_corrupt_poses(probe, landmark_node, idx):
    m = probe.m
    topic = '/ground_truth/ee_pose'
    rng = np.random.default_rng(3)
    gate = Gate(probe)
    frames = []                    # the stamps a frame must be published for
    last = K0_POSE - 1             # the last step the gate took a pose for (before the first: any step goes)
    clean = {}                     # step → the pose taken for it, if it was valid (for copies)

    def window():
        return (last + 1, last + 1) if last >= K0_POSE else (0, UNBOUNDED)

    def send(corrupt):
        """A pose for the awaited step, or (``corrupt``) a bad one. The node's order: frame, stamp, window, content
        (every pose, every step: a malformed one never uses up its step), ledger. A pose is sent again only as an
        exact copy of a valid one."""
        nonlocal last
        k = last + 1
        msg, content, wrong = _pose(m, rng, k * MS, corrupt and rng.random() < 0.6, p=P0 + rng.normal(size=3) * 0.01)
        faults = content + (['wrong_frame'] if wrong else [])
        if corrupt and (not faults or rng.random() < 0.3):
            ns, fault = gate.bad_stamp(rng, topic, *window(), clean)
            faults.append(fault)
            if fault == 'stamp_remembered' and not faults[:-1]:
                msg = clean[ns // MS]                        # that step's pose again
            else:
                m.fill_stamp(msg.header.stamp, ns)
        k = _stamp(msg) // MS
        read = k % 10 == 0 and k >= 0                        # a camera step: the pose is read
        reason = gate.send(topic, msg, faults, [window()], not wrong, 'malformed' if content else None, _raw(msg))
        if gate.took:
            assert k == last + 1
            last = k
            if not content:
                clean[k] = msg
                if read:
                    frames.append(k * MS)
        if corrupt:
            assert faults and reason is not None
        else:
            assert reason is None
        return reason

    def sync():
        """Valid poses up to the next camera step, and its frame."""
        while True:
            send(False)
            if last % 10 == 0:
                break
        _until(probe, lambda: _last_stamp(probe, '/landmarks') == last * MS,
               lambda: f'/landmarks at step {last} (gate counts {dict(landmark_node.gate.drops)})', gate)

    sync()                         # a valid start: before the first pose any step is taken
    while gate.sent < N_MESSAGES - 10:
        corrupt = rng.random() < 0.45
        _retry(lambda corrupt=corrupt: send(corrupt))
        if gate.sent % BATCH == 0:
            sync()
    sync()
    assert N_MESSAGES - 10 <= gate.sent <= N_MESSAGES
    gate.check(dict(landmark_node.gate.drops), [f'{topic}:{f}' for f in (
        'nonfinite_position', 'zero_quaternion', 'tiny_quaternion', 'nonfinite_quaternion', 'wrong_frame')
        + STAMP_FAULTS], [f'{topic}:{r}' for r in ('malformed', 'wrong_frame') + STAMP_REASONS])
    assert not [i for i in landmark_node.guard.intrusions if i.kind == CONFLICT]
    clouds = probe.received['/landmarks']
    assert [_stamp(c) for c in clouds] == frames                     # a frame for each camera pose used, only
    for msg in clouds:
        ids, pts = m.point_cloud_to_arrays(msg)                      # raises on NaN points or repeated ids
        assert msg.header.frame_id == 'camera'
