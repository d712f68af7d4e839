"""The simulated arm: rigid-body dynamics with the true friction (spec §8), integrated by RK4
under a zero-order-hold torque."""

from __future__ import annotations

import numpy as np

from vslam_control.method import kernels_arm
from vslam_control.method.robot import Friction, RobotModel


# --------------------------------------------------------------------------- shared by the plants
def torque_command(tau, nv: int) -> np.ndarray:
    """``tau`` as a float vector of ``nv`` values (a ValueError naming the shape otherwise)."""
    tau = np.asarray(tau, dtype=float)
    if tau.shape != (nv,):
        raise ValueError(f'a torque command needs {nv} values, got shape {tau.shape}')
    return tau


def actuator_scale(torque_limit_scale: float, window: tuple[float, float] | None, t: float) -> float:
    """The fraction of the effort limits the actuators deliver at time ``t`` (the injected actuator fault)."""
    if torque_limit_scale < 1.0 and (window is None or window[0] <= t < window[1]):
        return torque_limit_scale
    return 1.0


# --------------------------------------------------------------------------- the plant
class ArmSimulator:
    """Rigid-body dynamics of the arm with true friction, integrated with RK4 under a zero-order-hold torque."""

    def __init__(self, robot: RobotModel, friction: Friction, q0: np.ndarray, dq0: np.ndarray, dt: float,
                 torque_limit_scale: float = 1.0, torque_fault_window: tuple[float, float] | None = None):
        self.robot = robot
        self.torque_limit_scale = torque_limit_scale
        self.torque_fault_window = torque_fault_window
        self.friction = friction
        self.q = np.array(q0, dtype=float)
        self.dq = np.array(dq0, dtype=float)
        self.dt = float(dt)
        self.step_index = 0
        self.torque_clamps = 0
        self.velocity_clamps = 0
        self.limit_hits = 0
        self.tau_applied = np.zeros(robot.nv)        # what the actuators delivered over the last step
        # The work array of the RK4 kernels (kernels_arm.P_*): state, stages and the constant rows (friction, limits).
        w = self._work = np.zeros((kernels_arm.PLANT_ROWS, robot.nv))
        w[kernels_arm.P_VISC], w[kernels_arm.P_COUL] = friction.viscous, friction.coulomb
        w[kernels_arm.P_TAU_MAX], w[kernels_arm.P_V_MAX] = robot.tau_max, robot.v_max
        w[kernels_arm.P_Q_LO], w[kernels_arm.P_Q_HI] = robot.q_lower, robot.q_upper
        self._rows = tuple(w[r] for r in (kernels_arm.P_Q, kernels_arm.P_DQ, kernels_arm.P_TAU, kernels_arm.P_QS,
                                          kernels_arm.P_TAUS, kernels_arm.P_DQ2, kernels_arm.P_DQ3, kernels_arm.P_DQ4))

    @property
    def description(self) -> str:
        """What the simulator status says the plant is."""
        return 'pinocchio RK4'

    @property
    def t(self) -> float:
        return self.step_index * self.dt

    def step(self, tau: np.ndarray, dt: float | None = None) -> None:
        """Advance one period (``dt``: an interval of its own, the realtime rehearsal's jittered updates) with
        classical RK4 on (q, q̇); friction is part of the right-hand side.

        The four forward-dynamics evaluations are Pinocchio's ABA; everything between them (the stage points, the
        friction torque, the RK4 combination, the torque and joint limits) is in kernels_arm.plant_*.
        """
        tau = torque_command(tau, len(self.dq))
        scale = actuator_scale(self.torque_limit_scale, self.torque_fault_window, self.t)
        work, h, vs = self._work, self.dt if dt is None else float(dt), self.friction.velocity_scale
        q, dq, tau_row, q_s, tau_s, dq2, dq3, dq4 = self._rows
        aba = self.robot.aba
        # M q̈ + C q̇ + g + F(q̇) = τ (paper eq. 13): q̈ = ABA(q, q̇, τ − F(q̇)) at each stage
        self.torque_clamps += kernels_arm.plant_begin(work, self.q, self.dq, tau, scale, vs)
        kernels_arm.plant_stage(work, aba(q, dq, tau_s), 1, h, vs)
        kernels_arm.plant_stage(work, aba(q_s, dq2, tau_s), 2, h, vs)
        kernels_arm.plant_stage(work, aba(q_s, dq3, tau_s), 3, h, vs)
        q_new, dq_new = np.empty(len(q)), np.empty(len(q))
        flags = kernels_arm.plant_finish(work, aba(q_s, dq4, tau_s), h, q_new, dq_new)
        if flags:
            self.velocity_clamps += flags & 1
            self.limit_hits += flags >> 1
        self.tau_applied = tau_row.copy()
        self.q, self.dq = q_new, dq_new
        self.step_index += 1
