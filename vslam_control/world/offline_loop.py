"""The closed loop without ROS: arm dynamics, sensors, observer and controller stepped in one process.

The ROS nodes build the very same objects through the ``build_*`` functions of
:mod:`vslam_control.scenario.components`, and call the same ``step`` methods in the same order, which is why a
lockstep ROS run reproduces this loop sample for sample.

Order of one control step k (time t_k = k·dt):
1. the simulator exposes q_k, q̇_k, the measured twist z_k and, on camera steps, the landmarks seen at X_k;
2. the observer corrects with that frame (camera steps), giving the estimate X̂_k;
3. the controller computes τ_k from X̂_k, q_k, q̇_k and the reference at t_k;
4. the observer propagates X̂ with z_k and the simulator integrates the dynamics with τ_k over dt.
"""

from __future__ import annotations

import math
import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from vslam_control.recording.metrics import RunLog
from vslam_control.scenario.components import (
    build_controller,
    build_delayed_correction,
    build_direction_sensor,
    build_landmark_sensor,
    build_measurement_delay,
    build_observer,
    build_robot,
    build_simulator,
    build_world_robot,
    camera_offset_steps,
    told_camera_offset_steps,
)
from vslam_control.scenario.schema import SHARED, Scenario
from vslam_control.world.sensors import CameraClockDelay


# --------------------------------------------------------------------------- the offline loop
@dataclass
class RunResult:
    log: RunLog
    wall_time_s: float
    extra: dict = field(default_factory=dict)


class ClosedLoop:
    """All parts of one run, built (and so validated) before anything is written or simulated."""

    def __init__(self, scn: Scenario):
        self.scn = scn
        self.robot = build_robot(scn)                        # the told model: the controller's
        self.world_robot = build_world_robot(scn, self.robot)  # the simulated world's (the true camera mount)
        self.sim, self.twist_sensor = build_simulator(scn, self.world_robot)
        self.camera = build_landmark_sensor(scn)
        self.clock_delay = CameraClockDelay(camera_offset_steps(scn))   # the camera's true clock offset
        self.directions = build_direction_sensor(scn)
        self.observer = build_observer(scn, self.world_robot.camera_pose(self.sim.q))
        self.fusion = build_delayed_correction(scn, self.observer)
        self.delay = build_measurement_delay(scn)
        self.controller = build_controller(scn, self.robot, self.sim.q)

    def run(self, progress=None) -> RunResult:
        return _run(self, progress)


def run_closed_loop(scn: Scenario, progress=None) -> RunResult:
    """Run the scenario for ``simulator_node.duration_s`` and return the sampled log."""
    return ClosedLoop(scn).run(progress)


def compile_kernels() -> float:
    """Call every compiled kernel of the per-step path once, so that it is compiled (an empty cache) or loaded from
    numba's cache before anything time-critical runs: a few steps of the offline loop on paper.yaml (the law from the
    first step, the observer's jump), realistic.yaml (sensor noise) and with the paper observer and the invariant EKF.
    Returns the seconds it took (a warm cache: about a second, most of it loading; an empty one: tens of seconds)."""
    from vslam_control.scenario.schema import load_scenario

    t0 = time.perf_counter()
    short = ['simulator_node.duration_s=0.012', 'controller_node.startup_hold=false']
    for name, extra in (('paper.yaml', []), ('realistic.yaml', []), ('paper.yaml', ['observer_node.variant=paper']),
                        ('paper.yaml', ['observer_node.variant=inekf'])):
        run_closed_loop(load_scenario(name, short + extra))
    return time.perf_counter() - t0


def _run(loop: ClosedLoop, progress) -> RunResult:
    scn, robot, sim, twist_sensor = loop.scn, loop.robot, loop.sim, loop.twist_sensor
    cam, observer, controller = loop.camera, loop.observer, loop.controller
    dt = scn.control_dt
    every = scn.camera_every
    n = int(round(scn.value('simulator_node', 'duration_s') / dt))
    nj = robot.nv

    p_true, r_true = np.empty((n, 3)), np.empty((n, 3, 3))
    p_des, r_des = np.empty((n, 3)), np.empty((n, 3, 3))
    p_hat, r_hat = np.empty((n, 3)), np.empty((n, 3, 3))
    tau_log, q_log = np.empty((n, nj)), np.empty((n, nj))
    u_obs, u_ctl = np.full(n, np.nan), np.empty(n)
    obs_jumps, ctl_jumps = [], []
    fusion, delay = loop.fusion, loop.delay
    in_flight: deque = deque()             # camera frames taken, not yet delivered (latency)
    every_pose = getattr(cam, 'needs_every_pose', False)
    # /**.twist_source joint_states: the observer's twist is J(q)q̇ of the encoders' q, q̇ (what observer_node
    # computes from /joint_states), not the velocity sensor's reading
    twist_from_joints = scn.value(SHARED, 'twist_source') == 'joint_states'
    world_robot = loop.world_robot
    clock = loop.clock_delay
    told = told_camera_offset_steps(scn)   # the observer applies the frame stamped k at step k − told
    fusion.start(0)
    wall0 = time.perf_counter()
    for k in range(n):
        t = k * dt
        kin = robot.kinematics(sim.q, sim.dq)          # the controller's (told mount)
        # the simulated world's camera (what simulator_node publishes as the truth and its velocity sensor reads)
        r_w, p_w, z_w = (kin.R, kin.p, kin.z) if world_robot is robot else world_robot.camera_state(sim.q, sim.dq)
        z_meas = kin.z if twist_from_joints else twist_sensor.measure(z_w)
        clock.push(k, r_w, p_w)
        r_c, p_c = clock.pose(k)                        # what the frame stamped k shows (the camera's clock)
        if every_pose:
            cam.observe(k, r_c, p_c)
        if k % every == 0:
            ids, pts = cam.measure(r_c, p_c, t)
            dirs = loop.directions.measure(r_c) if loop.directions is not None else None
            in_flight.append((delay.arrival(k), (max(k - told, 0), ids, pts, dirs)))
        if in_flight and in_flight[0][0] <= k:
            due = []
            while in_flight and in_flight[0][0] <= k:
                due.append(in_flight.popleft()[1])
            got = fusion.correct_frames(due, dt)
            if got is not None and got.report is not None:
                # One report per delivery step, the latest frame's: what the observer node publishes.
                controller.note_observer_report(got.report.potential, got.measurements)
                u_obs[k] = got.report.potential
                if got.jumped:
                    obs_jumps.append(t)
        rh, ph = observer.pose
        out = controller.step(t, sim.q, sim.dq, rh, ph, dt, kin)
        if out.jumped:
            ctl_jumps.append(t)
        p_true[k], r_true[k] = p_w, r_w
        p_des[k], r_des[k] = out.reference_p, out.reference_R
        p_hat[k], r_hat[k] = ph, rh
        tau_log[k], q_log[k] = out.tau, sim.q
        u_ctl[k] = out.potential
        fusion.propagate(z_meas, dt, k + 1)
        sim.step(out.tau)
        if progress is not None and k % 1000 == 0:
            progress(t)
    wall = time.perf_counter() - wall0
    t_log = np.arange(n) * dt              # k·dt, the t of every step
    traj = controller.trajectory
    log = RunLog(
        t=t_log, p_true=p_true, R_true=r_true, p_des=p_des, R_des=r_des, p_hat=p_hat, R_hat=r_hat,
        tau=tau_log, tau_max=robot.tau_max.copy(), joint_names=list(robot.joint_names),
        observer_potential=u_obs, controller_potential=u_ctl,
        observer_jump_times=np.asarray(obs_jumps), controller_jump_times=np.asarray(ctl_jumps),
        window=traj.window, scenario=scn.name, landmarks=cam.positions.copy(),
        map_estimate=(observer.map_positions()[np.argsort(observer.landmark_ids, kind='stable')]
                      if observer.landmark_ids else None),
        hold_release_time=controller.hold_release_time)
    extra = {'nonfinite_torques': controller.nonfinite_count, 'raw_nonfinite_torques': controller.raw_nonfinite_count,
             'observer_gain_clamps': observer.gain_clamps,
             'late_frames_compensated': fusion.compensated, 'late_frames_uncompensated': fusion.uncompensated,
             'frames_rejected': fusion.rejected,
             'estimator_us_per_update': 1e6 * fusion.correct_seconds / max(fusion.corrections, 1),
             'q_final': q_log[-1].tolist() if n else [], 'hold_released': controller.hold_release_time is not None}
    if hasattr(cam, 'drops'):
        extra['camera'] = {'frames': cam.frames, 'detector_drops': dict(sorted(cam.drops.items()))}
    if controller.hold_release_time is not None and controller.hold_release_time > traj.window[0]:
        extra['warning'] = (f'start-up hold released at {controller.hold_release_time:.2f} s, after the square '
                            f'started at {traj.window[0]:.2f} s')
    if not math.isfinite(float(np.sum(tau_log))):
        raise RuntimeError('non-finite torque in the log')   # cannot happen: the controller filters them
    return RunResult(log, wall, extra)
