"""realtime mode of the simulator node: the arm follows the wall clock, overruns are integrated and counted."""

import numpy as np
import pytest
from conftest import PARAMS, domain_lock

from vslam_control.scenario.components import build_robot, build_simulator
from vslam_control.scenario.schema import load_scenario

pytestmark = pytest.mark.alone          # wall-clock ticks: nothing else of the suite runs meanwhile


@pytest.fixture
def realtime_simulator(monkeypatch):
    import rclpy
    from rclpy.context import Context

    from vslam_control.ros import simulator_node as sn

    with domain_lock() as domain:
        ctx = Context()
        rclpy.init(context=ctx, domain_id=domain)
        node = sn.SimulatorNode(context=ctx, cli_args=['--ros-args', '--params-file', PARAMS, '-p', 'mode:=realtime',
                                                       '-p', 'use_sim_time:=false'])
        node.start()
        wall = [1000.0]
        monkeypatch.setattr(sn.time, 'monotonic', lambda: wall[0])
        node._t0 = wall[0]                   # as when the graph is connected and the timer starts
        try:
            yield node, wall
        finally:
            node.destroy_node()
            rclpy.shutdown(context=ctx)


def test_overrun_periods_are_integrated_counted_and_not_published(realtime_simulator):
    node, wall = realtime_simulator
    dt = node.clock_steps.dt
    tau = np.linspace(-50.0, 50.0, node.robot.nv)
    node.latest_command = (0, tau)
    sent = node.published['/joint_states']

    wall[0] += 1.2 * dt                  # the first tick, on time
    node._on_tick()
    assert node.sim.step_index == 1 and node.deadline_misses == 0
    wall[0] += 3.0 * dt                  # the loop overran: two periods passed without a tick
    node._on_tick()
    assert node.sim.step_index == 4 and node.deadline_misses == 2
    assert node.published['/joint_states'] - sent == 2           # one state per tick, the latest
    assert node.command_age_max == 3      # the last command (state 0) was used through step 3

    # the arm moved through the missed periods with the held torque: four plain steps of the same plant
    ref, _ = build_simulator(load_scenario(PARAMS), build_robot(load_scenario(PARAMS)))
    for _ in range(4):
        ref.step(np.clip(tau, -ref.robot.tau_max, ref.robot.tau_max))
    np.testing.assert_array_equal(node.sim.q, ref.q)
    np.testing.assert_array_equal(node.sim.dq, ref.dq)

    stats = node._tick_percentiles()
    assert stats['ticks'] == 2 and stats['command_age_p50_steps'] >= 0
    assert 0.0 <= stats['tick_late_p50_s'] <= stats['tick_late_p99_s'] < dt


def test_every_wall_clock_period_is_a_step_whatever_the_tick_delays(realtime_simulator):
    """At any speed: after each tick the arm has made one step per period the wall clock made, never more (an early
    tick, which the executor fires when a timer fell behind, steps nothing and is counted), every step is a tick or a
    counted miss, and each tick that steps publishes exactly one state."""
    node, wall = realtime_simulator
    dt = node.clock_steps.dt
    node.latest_command = (0, np.zeros(node.robot.nv))
    rng = np.random.default_rng(3)
    sent = node.published['/joint_states']
    early = 0
    for i in range(400):
        # early (timer jitter), on time, a little late, or an overrun of several periods
        wall[0] += dt * float(rng.choice([0.3, 1.0, 1.02, 1.7, 4.5, 12.25]))
        k_before = node.sim.step_index
        node._on_tick()
        elapsed = int((wall[0] - node._t0) / dt)
        assert node.sim.step_index == max(k_before, elapsed), i          # never ahead of the wall clock
        early += node.sim.step_index == k_before
        assert node.early_ticks == early, i
        assert node.sim.step_index == node.ticks + node.deadline_misses, i
        assert node.published['/joint_states'] - sent == node.ticks == i + 1 - early
    assert early > 20                                                   # the early ticks were exercised
    assert node.deadline_misses > 100 and node.ticks < node.sim.step_index     # the overruns were exercised
    stats = node._tick_percentiles()
    assert stats['ticks'] == 400 - early


def test_wall_bound_lets_fresh_states_through_behind_an_old_first_one():
    """The first message a realtime node gets is often an old one (the transient-local history a late subscriber is
    sent first). For the first 2 s the bound allows 2 s beyond the best lag seen, so the fresh states behind it are
    taken; afterwards the normal 0.25 s slack holds; a stamp hours ahead is refused throughout."""
    from vslam_control.ros.input_gate import WallBound

    dt = 1e-3
    t = [100.0]
    wb = WallBound(dt)
    wb._now = lambda: t[0]
    assert wb.hi() == 2 ** 62                             # nothing seen: the first message is taken on trust
    k_fresh = lambda: int(round((t[0] - 99.5) / dt))     # noqa: E731  the arm's step now (its clock started at 99.5 s)
    wb.seen(0)                                           # step 0, 500 steps old when it arrives
    assert k_fresh() <= wb.hi() and 10 ** 7 > wb.hi()
    t[0] += 0.01
    wb.seen(k_fresh())                                   # fresh: the best lag is now about 0
    t[0] += 2.5                                          # past the start: the normal slack
    assert k_fresh() + 200 <= wb.hi() < k_fresh() + 300
    # with the normal slack from the start, the fresh state behind the old first one would have been refused
    strict = WallBound(dt, start_s=0.0)
    strict._now = lambda: t[0]
    strict.seen(k_fresh() - 500)
    assert k_fresh() > strict.hi()
