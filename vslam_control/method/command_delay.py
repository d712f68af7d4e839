"""Command-delay compensation for the realtime controller (issue 16).

In realtime the torque that answers the joint state of step k reaches the drive some steps later: the drive keeps
applying its previous torque meanwhile, and the pose estimate used with that state is often older still (the
observer answers the same step in parallel). A stiff computed-torque loop on a heavy arm designed for a 1 ms period
loses its phase margin with a few milliseconds of such delay. Two exact-as-the-model corrections:

* **Estimate transport.** The estimate of step k' < k is carried to k with the camera motion the forward kinematics
  gives between the joint states of k' and k: X̂_k = X̂_k' · X_fk(k')⁻¹ X_fk(k). The estimation error of X̂ (what
  the observer has not yet corrected) is kept; only the arm's known motion is added.
* **Prediction.** The state is predicted to the step at which the torque will act, k + a, with the model's forward
  dynamics under the torque the drive holds meanwhile (the last one sent) minus nominal friction; the estimate is
  transported along, and the reference is sampled at t_{k+a}. a = 0 leaves everything as it was.

The delay a is the age of the state when the torque is ready, in steps, taken from the states' stamps against this
process's monotonic clock: the offset between the two is the smallest (arrival − stamp) seen in a sliding window (a
stamp never arrives before its time; the smallest transport latency is the common part). That is how a node can
time the messages of a drive whose clock it cannot read.

ROS-free: the controller node feeds stamps, arrival times and states.
"""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin

from vslam_control.method.robot import Friction, Kinematics, RobotModel

FloatArray = np.ndarray


class StampClock:
    """Offset between a source's stamps and the local monotonic clock: the minimum of (arrival − stamp) over the
    last one to two windows of ``window`` samples (a block minimum, so a slowly drifting source clock is followed)."""

    def __init__(self, window: int = 500):
        self.window = int(window)
        self._prev = math.inf
        self._cur = math.inf
        self._n = 0

    def note(self, stamp_s: float, arrival_s: float) -> None:
        d = arrival_s - stamp_s
        if d < self._cur:
            self._cur = d
        self._n += 1
        if self._n >= self.window:
            self._prev, self._cur, self._n = self._cur, math.inf, 0

    @property
    def offset_s(self) -> float:
        """arrival − stamp of the fastest recent message (inf before the first)."""
        return min(self._prev, self._cur)

    def age_steps(self, stamp_s: float, now_s: float, dt: float) -> int:
        """Whole steps between ``stamp_s`` and the source's clock at ``now_s`` (0 before the first sample)."""
        off = self.offset_s
        if not math.isfinite(off):
            return 0
        return max(int((now_s - off - stamp_s) / dt), 0)


def transport(R_hat: FloatArray, p_hat: FloatArray, R_from: FloatArray, p_from: FloatArray, R_to: FloatArray,
              p_to: FloatArray) -> tuple[FloatArray, FloatArray]:
    """X̂ · X_from⁻¹ X_to on SE(3): the estimate moved by the camera motion between two kinematic poses."""
    A = R_hat @ R_from.T
    return A @ R_to, p_hat + A @ (p_to - p_from)


class DelayCompensator:
    """The camera poses of the last joint states by step, and the prediction of a state under a held torque."""

    def __init__(self, robot: RobotModel, friction: Friction, dt: float, max_steps: int = 20, history: int = 256):
        self.robot, self.friction, self.dt = robot, friction, float(dt)
        self.max_steps = int(max_steps)
        self._history = int(history)
        self._poses: dict[int, tuple[FloatArray, FloatArray]] = {}
        self.predicted = 0                      # states predicted ahead (a > 0)
        self.transported = 0                    # estimates carried from an older step
        self.last_steps = 0

    def note_pose(self, k: int, R: FloatArray, p: FloatArray) -> None:
        self._poses[k] = (R, p)
        while len(self._poses) > self._history:           # the oldest first (steps come in order)
            del self._poses[next(iter(self._poses))]

    def estimate_at(self, R_hat: FloatArray, p_hat: FloatArray, k_est: int, k: int) -> tuple[FloatArray, FloatArray]:
        """The estimate of step ``k_est`` carried to step ``k`` (unchanged if either pose is not known)."""
        if k_est == k or k_est not in self._poses or k not in self._poses:
            return R_hat, p_hat
        self.transported += 1
        return transport(R_hat, p_hat, *self._poses[k_est], *self._poses[k])

    def ahead(self, q: FloatArray, dq: FloatArray, kin: Kinematics, R_hat: FloatArray, p_hat: FloatArray,
              k_est: int, k: int, tau_held: FloatArray | None, steps: int
              ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, Kinematics, int]:
        """What the controller acts on for the joint state (q, q̇) of step k with kinematics ``kin``, given the
        estimate of step ``k_est``: that estimate carried to k, then the state, the estimate and the kinematics
        predicted ``steps`` periods ahead under ``tau_held`` (none yet, or 0 steps: carried only). Returns
        (q, q̇, R̂, p̂, kinematics, the steps predicted)."""
        R_hat, p_hat = self.estimate_at(R_hat, p_hat, k_est, k)
        if tau_held is None:
            return q, dq, R_hat, p_hat, kin, 0
        q2, dq2, a = self.predict(q, dq, tau_held, steps)
        if a == 0:
            return q, dq, R_hat, p_hat, kin, 0
        kin2 = self.robot.kinematics(q2, dq2)
        R_hat, p_hat = transport(R_hat, p_hat, kin.R, kin.p, kin2.R, kin2.p)
        return q2, dq2, R_hat, p_hat, kin2, a

    def predict(self, q: FloatArray, dq: FloatArray, tau_held: FloatArray, steps: int
                ) -> tuple[FloatArray, FloatArray, int]:
        """(q, q̇) after ``steps`` periods (capped at ``max_steps``) of the arm under ``tau_held``: per period one
        second-order Taylor step of the model's forward dynamics (q += hq̇ + h²q̈/2, q̇ += hq̈), τ − F(q̇) as the
        plant applies it."""
        n = min(max(int(steps), 0), self.max_steps)
        self.last_steps = n
        if n == 0:
            return q, dq, 0
        self.predicted += 1
        model = self.robot.model
        q, dq = np.array(q, dtype=float), np.array(dq, dtype=float)
        h = self.dt
        for _ in range(n):
            ddq = self.robot.aba(q, dq, tau_held - self.friction.torque(dq))
            q = pin.integrate(model, q, h * dq + (0.5 * h * h) * ddq)
            dq = dq + h * ddq
        return q, dq, n
