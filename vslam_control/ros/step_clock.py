"""The control-step grid the pipeline's stamps lie on: step index ↔ stamp, and which steps are camera steps."""

from __future__ import annotations

from vslam_control.scenario.schema import Scenario


class StepClock:
    """Step index k ↔ stamp in integer nanoseconds (t_k = k·dt, exact for the rates the schema allows)."""

    def __init__(self, scn: Scenario):
        self.dt = scn.control_dt
        self.dt_ns = int(round(self.dt * 1e9))
        self.every = scn.camera_steps_nominal     # lockstep nodes checked scn.camera_every at configure

    def ns(self, k: int) -> int:
        return k * self.dt_ns

    def step(self, ns: int) -> int:
        return int(round(ns / self.dt_ns))

    def is_camera_step(self, k: int) -> bool:
        return k % self.every == 0
