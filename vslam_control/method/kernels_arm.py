"""Compiled kernels of the arm (kernels_jit says how they are compiled): friction (spec §8, the F term), the camera
kinematics from Pinocchio's frame Jacobian (spec §8), and the plant's RK4 stages around Pinocchio's ABA with the
layout ``P_*`` of their work array. Callers: robot.py, world/plant.py; kernels_control (friction)."""

from __future__ import annotations

import math

from vslam_control.method.kernels_jit import njit
from vslam_control.method.kernels_lie import matvec_into, swap_twist


# --------------------------------------------------------------------------- friction (spec §8, the F term)
@njit
def friction(viscous, coulomb, velocity_scale, v):
    """F(q̇) of one joint: viscous·q̇ + coulomb·tanh(q̇ / velocity_scale) (Coulomb smoothed so that the plant stays
    Lipschitz; robot.Friction)."""
    return viscous * v + coulomb * math.tanh(v / velocity_scale)


@njit
def friction_torque(viscous, coulomb, velocity_scale, dq, out):
    """out = F(q̇), elementwise."""
    for i in range(dq.shape[0]):
        out[i] = friction(viscous[i], coulomb[i], velocity_scale, dq[i])


# --------------------------------------------------------------------------- the plant: RK4 around Pinocchio's ABA
# Rows of the plant's work array (world.plant.ArmSimulator): the state and every RK4 stage live in one (PLANT_ROWS, nv)
# array, so a kernel call passes one array; the rows given to pin.aba are views of it made once.
P_Q, P_DQ, P_TAU, P_QS, P_TAUS, P_DQ2, P_DQ3, P_DQ4, P_A1, P_A2, P_A3 = range(11)
P_VISC, P_COUL, P_TAU_MAX, P_V_MAX, P_Q_LO, P_Q_HI = range(11, 17)
PLANT_ROWS = 17


@njit
def _plant_net_torque(w, dq_row, velocity_scale):
    """Row P_TAUS = τ − F(q̇) at the stage velocity (row ``dq_row``): the right-hand side's torque, paper eq. (13)."""
    for i in range(w.shape[1]):
        v = w[dq_row, i]
        w[P_TAUS, i] = w[P_TAU, i] - friction(w[P_VISC, i], w[P_COUL, i], velocity_scale, v)


@njit
def plant_begin(w, q, dq, tau, limit_scale, velocity_scale):
    """Load the state, make the commanded τ the delivered one, and set up RK4's first stage.

    A non-finite command entry becomes 0 (it never reaches the arm); the torque saturates at limit_scale × the URDF
    effort limit. Returns 1 if it saturated, else 0.
    """
    n = w.shape[1]
    clamped = 0
    for i in range(n):
        w[P_Q, i] = q[i]
        w[P_DQ, i] = dq[i]
        t = tau[i]
        if not math.isfinite(t):
            t = 0.0
        w[P_TAU, i] = t
    for i in range(n):
        lim = w[P_TAU_MAX, i] * limit_scale
        if abs(w[P_TAU, i]) > lim:
            clamped = 1
    if clamped:
        for i in range(n):
            lim = w[P_TAU_MAX, i] * limit_scale
            w[P_TAU, i] = min(max(w[P_TAU, i], -lim), lim)
    _plant_net_torque(w, P_DQ, velocity_scale)
    return clamped


@njit
def plant_stage(w, acc, stage, h, velocity_scale):
    """Classical RK4 on (q, q̇) under a zero-order-hold τ: store the stage's q̈ = ``acc`` (from pin.aba) and form the
    next stage's point (q at row P_QS, q̇ at row P_DQ2/3/4, net torque at P_TAUS). Stages 1, 2, 3:
    q̇₂ = q̇ + h/2·a₁ at q + h/2·q̇;  q̇₃ = q̇ + h/2·a₂ at q + h/2·q̇₂;  q̇₄ = q̇ + h·a₃ at q + h·q̇₃."""
    h2 = 0.5 * h
    if stage == 1:
        a_row, dq_row, step, dq_prev = P_A1, P_DQ2, h2, P_DQ
    elif stage == 2:
        a_row, dq_row, step, dq_prev = P_A2, P_DQ3, h2, P_DQ2
    else:
        a_row, dq_row, step, dq_prev = P_A3, P_DQ4, h, P_DQ3
    for i in range(w.shape[1]):
        a = acc[i]
        w[a_row, i] = a
        w[dq_row, i] = w[P_DQ, i] + step * a
        w[P_QS, i] = w[P_Q, i] + step * w[dq_prev, i]
    _plant_net_torque(w, dq_row, velocity_scale)


@njit
def plant_finish(w, a4, h, q_out, dq_out):
    """q⁺ = q + h/6 (q̇ + q̇₄ + 2(q̇₂ + q̇₃)), q̇⁺ = q̇ + h/6 (a₁ + a₄ + 2(a₂ + a₃)), then the URDF limits as hard stops:
    the velocity saturates; a joint past an end stop is put at the stop with zero velocity.
    Returns 1 (a velocity saturated) + 2 (a joint hit an end stop)."""
    n = w.shape[1]
    h6 = h / 6.0
    flags = 0
    for i in range(n):
        q_out[i] = w[P_Q, i] + h6 * (w[P_DQ, i] + w[P_DQ4, i] + 2.0 * (w[P_DQ2, i] + w[P_DQ3, i]))
        dq_out[i] = w[P_DQ, i] + h6 * (w[P_A1, i] + a4[i] + 2.0 * (w[P_A2, i] + w[P_A3, i]))
    for i in range(n):
        if abs(dq_out[i]) > w[P_V_MAX, i]:
            flags |= 1
    if flags & 1:
        for i in range(n):
            v = w[P_V_MAX, i]
            dq_out[i] = min(max(dq_out[i], -v), v)
    for i in range(n):
        if q_out[i] < w[P_Q_LO, i] or q_out[i] > w[P_Q_HI, i]:
            flags |= 2
    if flags & 2:
        for i in range(n):
            lo, hi = w[P_Q_LO, i], w[P_Q_HI, i]
            if q_out[i] < lo or q_out[i] > hi:
                q_out[i] = min(max(q_out[i], lo), hi)
                dq_out[i] = 0.0
    return flags


# --------------------------------------------------------------------------- camera kinematics (spec §8)
@njit
def camera_kinematics(jac, acc_pin, dq, jdot_dq, z):
    """From Pinocchio's LOCAL frame Jacobian (``jac``, turned into J = S J_LOCAL in place) and spatial acceleration at
    q̈ = 0 ([v; ω]): J̇q̇ = S a, and the body twist z = J q̇ ([ω; v], spec §1, §8)."""
    for c in range(jac.shape[1]):
        for i in range(3):
            jac[i, c], jac[3 + i, c] = jac[3 + i, c], jac[i, c]
    swap_twist(acc_pin, jdot_dq)
    matvec_into(jac, dq, z)
