"""The plant's hard limits (simulation.ArmSimulator): torque, velocity and joint limits from the URDF, the injected
actuator fault, and their counters (torque_clamps, velocity_clamps, limit_hits) on /simulator/status.

The expected values come from the URDF read here with ElementTree and from an independent RK4 on a Pinocchio
model built here from the same file (aba with the applied torque minus the URDF friction), not from RobotModel.
"""

import xml.etree.ElementTree as ET

import numpy as np
import pinocchio as pin
import pytest

from vslam_control.scenario.components import build_robot, build_simulator
from vslam_control.scenario.schema import load_scenario

NAMES = ['slew', 'lift', 'tilt', 'wrist_yaw', 'wrist_pitch', 'wrist_roll']
ROLL, PITCH, YAW = NAMES.index('wrist_roll'), NAMES.index('wrist_pitch'), NAMES.index('wrist_yaw')
TAU_MAX = build_robot(load_scenario('paper.yaml')).tau_max


def _scenario(*overrides):
    return load_scenario('paper.yaml', list(overrides))


def _urdf(scn):
    """Per joint (in NAMES order): lower, upper, effort, velocity, damping, friction, straight from the XML."""
    root = ET.parse(scn.resolve(scn.value('/**', 'robot_file'))).getroot()
    rows = {}
    for j in root.iter('joint'):
        lim, dyn = j.find('limit'), j.find('dynamics')
        if lim is not None:
            rows[j.get('name')] = [float(lim.get(k)) for k in ('lower', 'upper', 'effort', 'velocity')] + \
                [float(dyn.get(k)) for k in ('damping', 'friction')]
    return {k: np.array([rows[n][i] for n in NAMES])
            for i, k in enumerate(('lower', 'upper', 'effort', 'velocity', 'damping', 'friction'))}


class Reference:
    """The documented step, computed independently: RK4 of q̈ = aba(q, q̇, τ − F(q̇)) with τ held, then the
    velocity saturated at the URDF limit and a joint beyond its position limit put on it with zero velocity."""

    def __init__(self, scn):
        self.u = _urdf(scn)
        self.model = pin.buildModelFromUrdf(str(scn.resolve(scn.value('/**', 'robot_file'))))
        self.data = self.model.createData()
        self.scale = scn.value('simulator_node', 'friction_velocity_scale')
        self.dt = scn.control_dt

    def friction(self, dq):
        return self.u['damping'] * dq + self.u['friction'] * np.tanh(dq / self.scale)

    def accel(self, q, dq, tau):
        return pin.aba(self.model, self.data, q, dq, tau - self.friction(dq))

    def step(self, q, dq, tau):
        """(q', q̇', velocity clamped?, limit hit?)"""
        h = self.dt
        k1q, k1v = dq, self.accel(q, dq, tau)
        k2q, k2v = dq + h / 2 * k1v, self.accel(q + h / 2 * k1q, dq + h / 2 * k1v, tau)
        k3q, k3v = dq + h / 2 * k2v, self.accel(q + h / 2 * k2q, dq + h / 2 * k2v, tau)
        k4q, k4v = dq + h * k3v, self.accel(q + h * k3q, dq + h * k3v, tau)
        q1 = q + h / 6 * (k1q + 2 * k2q + 2 * k3q + k4q)
        dq1 = dq + h / 6 * (k1v + 2 * k2v + 2 * k3v + k4v)
        vmax = self.u['velocity']
        vel = bool(np.any(np.abs(dq1) > vmax))
        dq1 = np.clip(dq1, -vmax, vmax)
        hit = (q1 < self.u['lower']) | (q1 > self.u['upper'])
        q1 = np.clip(q1, self.u['lower'], self.u['upper'])
        dq1[hit] = 0.0
        return q1, dq1, vel, bool(hit.any())


def _build(*overrides):
    scn = _scenario(*overrides)
    robot = build_robot(scn)
    sim, _ = build_simulator(scn, robot)
    return scn, robot, sim


def _spy(robot):
    """Record every call of the forward dynamics the simulator makes: (q, q̇, τ − F(q̇), q̈)."""
    calls = []
    aba = robot.aba

    def spy(q, dq, tau):
        a = aba(q, dq, tau)
        calls.append((np.array(q), np.array(dq), np.array(tau), np.array(a)))
        return a
    robot.aba = spy
    return calls


def _applied(ref, calls):
    """The torque behind each recorded call: τ − F(q̇) + F(q̇) with the independent friction; one per RK4 step."""
    taus = [tau + ref.friction(dq) for _, dq, tau, _ in calls]
    for (q, dq, _, a), t in zip(calls, taus, strict=True):
        assert np.allclose(a, ref.accel(q, dq, t), rtol=1e-12, atol=1e-12)      # q̈ = aba(τ − F) of pinocchio
    assert len(calls) % 4 == 0
    per_step = [np.array(taus[i:i + 4]) for i in range(0, len(taus), 4)]
    for stages in per_step:                                                     # τ is held over the step
        assert np.allclose(stages, stages[0], rtol=1e-12, atol=1e-9)
    return [s[0] for s in per_step]


def test_the_model_limits_are_the_urdf_limits():
    scn, robot, sim = _build()
    u = _urdf(scn)
    assert robot.joint_names == NAMES
    assert np.array_equal(robot.tau_max, u['effort']) and np.array_equal(robot.v_max, u['velocity'])
    assert np.array_equal(robot.q_lower, u['lower']) and np.array_equal(robot.q_upper, u['upper'])
    assert np.array_equal(sim.friction.viscous, u['damping']) and np.array_equal(sim.friction.coulomb, u['friction'])


def test_an_over_limit_torque_is_applied_as_exactly_the_limit_and_counted_once_per_step():
    scn, robot, sim = _build()
    ref = Reference(scn)
    tau_max = ref.u['effort']
    sign = np.array([1.0, -1.0, 1.0, -1.0, 1.0, -1.0])
    tau = sign * tau_max * np.array([1.5, 3.0, 1.0 + 1e-9, 10.0, 2.0, 1e6])
    calls = _spy(robot)
    q, dq = sim.q.copy(), sim.dq.copy()
    sim.step(tau)
    applied = _applied(ref, calls)
    assert np.array_equal(calls[0][2], sign * tau_max)            # q̇0 = 0: no friction, the clipped τ itself
    assert np.allclose(applied[0], sign * tau_max, rtol=1e-12, atol=1e-9)
    q1, dq1, vel, hit = ref.step(q, dq, sign * tau_max)
    assert np.allclose(sim.q, q1, rtol=0, atol=1e-12) and np.allclose(sim.dq, dq1, rtol=0, atol=1e-9)
    assert sim.torque_clamps == 1                                 # six joints over the limit: one clamp (one step)
    assert (sim.velocity_clamps, sim.limit_hits) == (int(vel), int(hit))

    # Exactly at the limit is not over it: same trajectory bit for bit, no clamp counted.
    _, _, twin = _build()
    twin.step(sign * tau_max)
    assert np.array_equal(twin.q, sim.q) and np.array_equal(twin.dq, sim.dq) and twin.torque_clamps == 0

    for n in range(2, 5):                                         # one more per over-limit step, one joint is enough
        over = np.zeros(6)
        over[NAMES.index('lift')] = -1.01 * tau_max[1]
        sim.step(over)
        assert sim.torque_clamps == n
    calls.clear()
    sim.step(0.5 * sign * tau_max)                                # within the limits: passed through, not counted
    assert sim.torque_clamps == 4
    assert np.allclose(_applied(ref, calls)[0], 0.5 * sign * tau_max, rtol=1e-12, atol=1e-9)


def test_a_non_finite_torque_component_is_applied_as_zero():
    scn, robot, sim = _build()
    ref = Reference(scn)
    half = 0.5 * ref.u['effort']
    tau = np.array([np.nan, half[1], np.inf, -np.inf, np.nan, -half[5]])
    clean = np.array([0.0, half[1], 0.0, 0.0, 0.0, -half[5]])
    calls = _spy(robot)
    sim.step(tau)
    assert np.array_equal(calls[0][2], clean)                     # q̇0 = 0: the applied τ itself
    assert np.allclose(_applied(ref, calls)[0], clean, rtol=1e-12, atol=1e-9)
    assert sim.torque_clamps == 0                                 # ±Inf is zeroed, not clipped to ±τ_max
    assert np.all(np.isfinite(sim.q)) and np.all(np.isfinite(sim.dq))
    _, _, twin = _build()
    twin.step(clean)
    assert np.array_equal(twin.q, sim.q) and np.array_equal(twin.dq, sim.dq)
    sim.step(np.full(6, np.nan))
    twin.step(np.zeros(6))
    assert np.array_equal(twin.q, sim.q) and np.array_equal(twin.dq, sim.dq)


def test_a_velocity_beyond_the_limit_saturates_and_is_counted():
    scn, robot, sim = _build()
    ref = Reference(scn)
    vmax = ref.u['velocity']
    g = pin.computeGeneralizedGravity(ref.model, ref.data, sim.q)
    sim.dq = np.array([1.5 * vmax[0], 0.0, 0.0, -1.2 * vmax[3], 0.0, 0.0])
    q, dq = sim.q.copy(), sim.dq.copy()
    sim.step(g)
    q1, dq1, vel, hit = ref.step(q, dq, g)
    assert vel and not hit
    assert sim.dq[0] == vmax[0] and sim.dq[3] == -vmax[3]         # exactly at the limit, sign kept
    assert np.allclose(sim.dq, dq1, rtol=0, atol=1e-9) and np.allclose(sim.q, q1, rtol=0, atol=1e-12)
    assert sim.velocity_clamps == 1 and sim.limit_hits == 0 and sim.torque_clamps == 0

    # Full torque on the wrist roll: beyond its speed limit within a few steps, then clamped on every step.
    tau = g.copy()
    tau[ROLL] = ref.u['effort'][ROLL]
    sim.dq = np.zeros(6)
    before = sim.velocity_clamps
    over = 0
    for _ in range(40):
        q, dq = sim.q.copy(), sim.dq.copy()
        sim.step(tau)
        q1, dq1, vel, hit = ref.step(q, dq, tau)
        over += vel
        assert np.allclose(sim.dq, dq1, rtol=0, atol=1e-9) and np.allclose(sim.q, q1, rtol=0, atol=1e-12)
        assert np.all(np.abs(sim.dq) <= vmax)
        assert sim.velocity_clamps - before == over
    assert over >= 20 and sim.dq[ROLL] == vmax[ROLL]


def test_a_joint_driven_into_its_limit_stops_there_and_each_step_against_it_counts():
    scn, robot, sim = _build()
    ref = Reference(scn)
    u = ref.u
    q = sim.q.copy()
    q[ROLL], q[YAW] = u['upper'][ROLL] - 2e-4, u['lower'][YAW] + 1e-4
    sim.q = q
    sim.dq = np.array([0.0, 0.0, 0.0, -0.5, 0.0, 1.0])
    tau = pin.computeGeneralizedGravity(ref.model, ref.data, q)
    tau[ROLL], tau[YAW] = u['effort'][ROLL], -u['effort'][YAW]    # pushing into both stops
    steps = 0
    while sim.limit_hits == 0:
        q0, dq0 = sim.q.copy(), sim.dq.copy()
        sim.step(tau)
        q1, dq1, _, _ = ref.step(q0, dq0, tau)
        assert np.allclose(sim.q, q1, rtol=0, atol=1e-12) and np.allclose(sim.dq, dq1, rtol=0, atol=1e-9)
        steps += 1
        assert steps < 10
    assert sim.q[ROLL] == u['upper'][ROLL] and sim.dq[ROLL] == 0.0
    assert sim.limit_hits == 1
    for n in range(2, 7):                                         # still pushing: held at the stop, one hit per step
        sim.step(tau)
        assert sim.q[ROLL] == u['upper'][ROLL] and sim.dq[ROLL] == 0.0
        assert sim.limit_hits == n
    assert sim.q[YAW] == u['lower'][YAW] and sim.dq[YAW] == 0.0   # the second stop was reached on the way
    assert np.all(sim.q >= u['lower']) and np.all(sim.q <= u['upper'])
    # Pulled back: it leaves the stops and nothing more is counted.
    tau[ROLL], tau[YAW] = -u['effort'][ROLL], u['effort'][YAW]
    hits = sim.limit_hits
    for _ in range(5):
        sim.step(tau)
    assert sim.limit_hits == hits and sim.q[ROLL] < u['upper'][ROLL] and sim.q[YAW] > u['lower'][YAW]


def test_the_actuator_fault_scales_the_limit_only_inside_its_window():
    # steps 3, 4, 5 (t = 3..5 ms) lie in [2.5, 5.5) ms
    scn, robot, sim = _build('simulator_node.torque_limit_scale=0.5',
                             'simulator_node.torque_fault_window=[0.0025, 0.0055]')
    ref = Reference(scn)
    tau_max = ref.u['effort']
    tau = 0.8 * tau_max * np.array([1.0, -1.0, 1.0, -1.0, 1.0, -1.0])
    calls = _spy(robot)
    clamps = []
    for _ in range(8):
        sim.step(tau)
        clamps.append(sim.torque_clamps)
    applied = _applied(ref, calls)
    inside = [3, 4, 5]
    for k, a in enumerate(applied):
        expected = np.sign(tau) * 0.5 * tau_max if k in inside else tau
        assert np.allclose(a, expected, rtol=1e-12, atol=1e-9), k
    assert clamps == [0, 0, 0, 1, 2, 3, 3, 3]

    # No window: the fault holds for the whole run.
    scn, robot, sim = _build('simulator_node.torque_limit_scale=0.5')
    calls = _spy(robot)
    for _ in range(3):
        sim.step(tau)
    assert all(np.allclose(a, np.sign(tau) * 0.5 * tau_max, rtol=1e-12, atol=1e-9) for a in _applied(ref, calls))
    assert sim.torque_clamps == 3


# --------------------------------------------------------------------------- through the node
def _stamp(msg):
    return msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec


def _status(probe, pred, timeout=20.0):
    msg = probe.wait_for('/simulator/status', lambda x: pred(probe.m.status_values(x, 'vslam_simulator')), timeout)
    return probe.m.status_values(msg, 'vslam_simulator')


def _start_realtime(probe, command):
    """simulator_node alone in realtime, sent one command that it holds from the tick after it arrives.

    Returns k0, the last state seen before sending (no step before it used the command), and k1, the first state
    whose /joint_states reports the command as the torque applied over the step before it."""
    m = probe.m
    probe.start('simulator_node', '-p', 'simulator_node:mode:=realtime', '-p', 'simulator_node:duration_s:=1000.0')
    probe.wait_for('/joint_states')
    clipped = np.clip(command, -TAU_MAX, TAU_MAX)
    k0 = sent = None
    for _ in range(100):
        # The subscription is latest-only and volatile: a command sent before it matched is lost, so it is sent
        # again (a newer stamp each time) until a state reports it.
        k = _stamp(probe.received['/joint_states'][-1]) // 10**6
        if sent is not None and k <= sent:
            probe.wait_for('/joint_states', lambda x, after=sent: _stamp(x) > after * 10**6)
            continue
        k0 = k if k0 is None else k0
        probe.pubs['/effort_command'].publish(m.make_joint_state(k * 10**6, NAMES, effort=command))
        sent = k
        try:
            js = probe.wait_for('/joint_states', lambda x: np.array_equal(m.joint_vector(x, 'effort', NAMES), clipped),
                                timeout=0.3)
            return k0, _stamp(js) // 10**6
        except AssertionError:
            if probe.proc.poll() is not None:
                raise
    raise AssertionError('the simulator never applied the command')


@pytest.mark.parametrize('idx', [31])
def test_simulator_node_reports_velocity_clamps_and_joint_limit_hits(probe, idx):
    m = probe.m
    u = _urdf(_scenario())
    command = np.zeros(6)
    command[PITCH] = -3.0 * u['effort'][PITCH]                   # 3x the limit, down into the pitch stop at -2 rad
    _, k1 = _start_realtime(probe, command)
    st = _status(probe, lambda v: int(v['step']) > k1 + 20)
    assert int(st['velocity_clamps']) > 0                         # 300 N m on the light wrist: 1.5 rad/s in ms
    assert int(st['joint_limit_hits']) == 0                       # 1.7 rad from the stop: > 1 s away
    _status(probe, lambda v: int(v['joint_limit_hits']) > 0)
    at_stop = probe.wait_for('/joint_states',
                             lambda x: m.joint_vector(x, 'position', NAMES)[PITCH] == u['lower'][PITCH])
    assert m.joint_vector(at_stop, 'velocity', NAMES)[PITCH] == 0.0
    for msg in probe.received['/joint_states']:
        assert np.all(np.abs(m.joint_vector(msg, 'velocity', NAMES)) <= u['velocity'])
        assert np.all(np.abs(m.joint_vector(msg, 'effort', NAMES)) <= u['effort'])
        q = m.joint_vector(msg, 'position', NAMES)
        assert np.all(q >= u['lower']) and np.all(q <= u['upper'])


@pytest.mark.parametrize('idx', [32])
def test_simulator_node_reports_torque_clamps(probe, idx):
    u = _urdf(_scenario())
    command = np.zeros(6)
    command[PITCH] = -3.0 * u['effort'][PITCH]
    command[NAMES.index('lift')] = -2.0 * u['effort'][1]
    k0, k1 = _start_realtime(probe, command)
    st = _status(probe, lambda v: int(v['step']) > k1)
    # Every step from k1 - 1 on ran with the over-limit command (deadline misses are integrated too), none before k0.
    s = int(st['step'])
    assert s - (k1 - 1) <= int(st['torque_clamps']) <= s - k0
