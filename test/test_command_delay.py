"""Realtime delay compensation (command_delay.py): the estimate carried by the forward kinematics, the state predicted
under the held torque, and the delay timed from the stamps."""

from __future__ import annotations

import numpy as np
import pytest

from vslam_control.method.command_delay import DelayCompensator, StampClock, transport
from vslam_control.method.lie import random_rotation
from vslam_control.scenario.components import build_nominal_friction, build_robot, build_simulator
from vslam_control.scenario.schema import load_scenario

PARAMS = 'paper.yaml'


@pytest.fixture(scope='module')
def arm():
    scn = load_scenario(PARAMS)
    robot = build_robot(scn)
    return scn, robot


def test_transport_keeps_the_estimation_error_and_adds_the_known_motion(rng):
    """X̂_to = X̂_from X_from⁻¹ X_to: the error X̂ X⁻¹ is the same at both ends (what the observer has not corrected
    is kept), and a perfect estimate stays perfect."""
    R_from, R_to, E = random_rotation(rng), random_rotation(rng), random_rotation(rng)
    p_from, p_to, e = rng.normal(size=(3, 3))
    R_hat, p_hat = E @ R_from, E @ p_from + e            # X̂ = (E, e) X_from
    R2, p2 = transport(R_hat, p_hat, R_from, p_from, R_to, p_to)
    np.testing.assert_allclose(R2, E @ R_to, atol=1e-14)
    np.testing.assert_allclose(p2, E @ p_to + e, atol=1e-14)
    R3, p3 = transport(R_from, p_from, R_from, p_from, R_to, p_to)
    np.testing.assert_allclose(R3, R_to, atol=1e-14)
    np.testing.assert_allclose(p3, p_to, atol=1e-14)


def test_estimate_at_uses_the_poses_of_both_steps_and_nothing_else(arm, rng):
    scn, robot = arm
    comp = DelayCompensator(robot, build_nominal_friction(scn, robot), scn.control_dt, history=4)
    R_a, R_b = random_rotation(rng), random_rotation(rng)
    p_a, p_b = rng.normal(size=(2, 3))
    comp.note_pose(10, R_a, p_a)
    comp.note_pose(12, R_b, p_b)
    R_hat, p_hat = R_a, p_a + 0.01
    R2, p2 = comp.estimate_at(R_hat, p_hat, 10, 12)
    np.testing.assert_allclose(R2, R_b, atol=1e-14)
    np.testing.assert_allclose(p2, p_b + 0.01, atol=1e-14)
    assert comp.transported == 1
    # a step whose pose is not known (or the same step): the estimate as it is
    assert comp.estimate_at(R_hat, p_hat, 9, 12)[1] is p_hat and comp.estimate_at(R_hat, p_hat, 12, 12)[1] is p_hat
    for k in range(13, 17):                               # the history keeps the newest four
        comp.note_pose(k, R_b, p_b)
    assert comp.estimate_at(R_hat, p_hat, 10, 16)[1] is p_hat and comp.transported == 1


def test_prediction_follows_the_plant_under_the_held_torque(arm):
    """Predicting a steps ahead under the torque the drive holds lands where the simulated arm goes under that torque
    (the plant integrates RK4, the prediction a second-order Taylor step per period: 8 nm of camera position after
    one step, 2.3 µm after 20 here), a small fraction of what not predicting would be off by."""
    scn, robot = arm
    sim, _ = build_simulator(scn, robot)
    comp = DelayCompensator(robot, build_nominal_friction(scn, robot), scn.control_dt, max_steps=20)
    q0 = np.array(sim.q)
    # a torque that moves the arm: gravity compensation plus a push on every joint
    tau = robot.gravity(q0) + 0.05 * robot.tau_max
    for _ in range(5):                                    # moving, not at rest
        sim.step(tau)
    q, dq = np.array(sim.q), np.array(sim.dq)
    for a in (1, 5, 20):
        sim2, _ = build_simulator(scn, robot)
        sim2.q, sim2.dq = q.copy(), dq.copy()
        for _ in range(a):
            sim2.step(tau)
        qp, dqp, n = comp.predict(q, dq, tau, a)
        assert n == a
        p_true = robot.camera_pose(sim2.q)[1]
        p_pred, p_stay = robot.camera_pose(qp)[1], robot.camera_pose(q)[1]
        err, stay = np.linalg.norm(p_pred - p_true), np.linalg.norm(p_stay - p_true)
        assert err < 5e-6 and err < 0.003 * stay, (a, err, stay)
    assert comp.predict(q, dq, tau, 0)[0] is q                 # no delay: the state as it is
    assert comp.predict(q, dq, tau, 50)[2] == 20               # capped at max_steps


def test_stamp_clock_times_the_age_from_the_fastest_message():
    """The offset is the smallest arrival − stamp: a message that came late does not move it, so the age of a late
    state is how much later than the fastest it came, in whole periods."""
    dt = 1e-3
    clock = StampClock(window=1000)
    assert clock.age_steps(0.0, 5.0, dt) == 0                   # nothing seen yet
    t0 = 100.0
    for k, lag in enumerate([0.0004, 0.0002, 0.0031, 0.0002, 0.0007]):
        clock.note(k * dt, t0 + k * dt + lag)
    assert clock.offset_s == pytest.approx(t0 + 0.0002)
    # state 4 handled 2.5 periods after the fastest delivery would have had it: age 2
    assert clock.age_steps(4 * dt, t0 + 4 * dt + 0.0002 + 0.0025, dt) == 2
    assert clock.age_steps(4 * dt, t0 + 4 * dt + 0.0002 + 0.0009, dt) == 0


def test_stamp_clock_follows_a_drifting_source_within_two_windows():
    dt = 1e-3
    clock = StampClock(window=100)
    for k in range(300):
        clock.note(k * dt, 10.0 + k * dt + 0.001)
    for k in range(300, 600):                                    # the source's clock now runs 5 ms later
        clock.note(k * dt, 10.0 + k * dt + 0.006)
    assert clock.offset_s == pytest.approx(10.006)


def test_ahead_keeps_a_perfect_estimate_perfect_and_predicts_only_with_a_torque(arm):
    """The composition the controller acts on: an estimate that equals the kinematics at its step is carried and
    predicted to exactly the kinematic pose of the predicted state; with no torque sent yet, or 0 steps, nothing is
    predicted and only the carrying applies."""
    scn, robot = arm
    sim, _ = build_simulator(scn, robot)
    comp = DelayCompensator(robot, build_nominal_friction(scn, robot), scn.control_dt)
    tau = robot.gravity(np.array(sim.q)) + 0.05 * robot.tau_max
    states = []
    for _ in range(4):
        sim.step(tau)
        states.append((np.array(sim.q), np.array(sim.dq)))
    for k, (q, dq) in enumerate(states):
        kin = robot.kinematics(q, dq)
        comp.note_pose(k, kin.R, kin.p)
    q, dq = states[-1]
    kin = robot.kinematics(q, dq)
    R_est, p_est = robot.camera_pose(states[0][0])           # a perfect estimate of step 0
    q2, dq2, R2, p2, kin2, a = comp.ahead(q, dq, kin, R_est, p_est, 0, 3, tau, 5)
    assert a == 5 and not np.allclose(q2, q)
    R_fk, p_fk = robot.camera_pose(q2)
    np.testing.assert_allclose(R2, R_fk, atol=1e-12)
    np.testing.assert_allclose(p2, p_fk, atol=1e-12)
    np.testing.assert_allclose(kin2.p, p_fk, atol=1e-12)
    for held, steps in ((None, 5), (tau, 0)):
        q3, _, R3, p3, kin3, a3 = comp.ahead(q, dq, kin, R_est, p_est, 0, 3, held, steps)
        assert a3 == 0 and q3 is q and kin3 is kin
        np.testing.assert_allclose(p3, kin.p, atol=1e-12)      # carried to step 3 only
