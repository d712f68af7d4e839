"""The run of one task of a study and its record: a random run (:func:`run_one`, :class:`RunResult`) or a
near-critical one (:func:`run_critical`, :class:`CriticalResult`), the settle times both record, and
:func:`run_task`, which a worker runs for each entry of :meth:`StudySpec.tasks` (``runs.run_record`` imports it from
here, by name, so a Dask worker finds it in the installed package)."""

from __future__ import annotations

import copy
import time
from dataclasses import dataclass

import numpy as np

from vslam_control.recording.metrics import error_series, relative_rotation_angles
from vslam_control.scenario.schema import load_scenario
from vslam_control.studies.starts import critical_index, critical_start, draw
from vslam_control.studies.study import NOISE_LEVELS, ORIENTATION_GRID_DEG, POSITION_GRID_M, StudySpec


# --------------------------------------------------------------------------- one run
@dataclass
class RunResult:
    estimator: str
    controller: str
    noise: str
    run: int
    attitude_error_deg: float
    position_error_m: float
    initial_tracking_error_m: float
    initial_tracking_error_deg: float
    converged: bool
    estimate_converged: bool
    t_converge_s: float | None
    final_position_error_m: float
    final_orientation_error_deg: float
    steady_rms_position_m: float
    steady_rms_estimation_m: float
    observer_jumps: int
    controller_jumps: int
    cost_us_per_update: float
    wall_s: float
    # the relative criterion (noisy cells): steady orientation RMS and settle times on the threshold grids
    steady_rms_orientation_deg: float
    settle_position_s: list
    settle_orientation_s: list


def settle_time(t: np.ndarray, ok: np.ndarray) -> float | None:
    """First time from which ``ok`` holds to the end (None if it does not hold at the end)."""
    if not len(ok) or not ok[-1]:
        return None
    bad = np.flatnonzero(~ok)
    return float(t[0] if not bad.size else t[bad[-1] + 1])


def settle_times(t: np.ndarray, err: np.ndarray, thresholds) -> list[float | None]:
    """For each threshold, :func:`settle_time` of ``err < threshold`` (rounded to the µs, for the records).

    The first sample from which the error stays below a threshold is the first index at which the running maximum
    of the error *from the end* (non-increasing) drops below it: one pass, then a sorted search per threshold.
    """
    err = np.asarray(err, dtype=float)
    if not len(err):
        return [None] * len(thresholds)
    tail_max = np.maximum.accumulate(err[::-1])[::-1]        # max(err[i:]), non-increasing in i
    idx = np.searchsorted(-tail_max, -np.asarray(thresholds, dtype=float), side='right')
    return [None if i >= len(err) else round(float(t[i]), 6) for i in idx]


def first_time_below(t: np.ndarray, x: np.ndarray, level: float) -> float | None:
    """The first sample time at which ``x < level`` (None if never)."""
    hit = np.flatnonzero(np.asarray(x) < level)
    return round(float(t[hit[0]]), 6) if hit.size else None


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.asarray(x, dtype=float) ** 2)))


def run_one(spec: StudySpec, estimator: str, controller: str, noise: str, run: int) -> RunResult:
    from vslam_control.world.offline_loop import ClosedLoop

    overrides, drawn = draw(spec, run)
    scn = load_scenario(spec.config, [
        *spec.overrides, *overrides, *NOISE_LEVELS[noise], f'observer_node.variant={estimator}',
        f'controller_node.variant={controller}', f'simulator_node.duration_s={spec.duration_s}',
        f'controller_node.square_start_s={spec.square_start_s}'])
    wall0 = time.perf_counter()
    res = ClosedLoop(scn).run()
    wall = time.perf_counter() - wall0
    log = res.log
    err = error_series(log)
    t = np.asarray(log.t)
    ok = (err['position_tracking_m'] < spec.threshold_m) & (err['orientation_tracking_deg'] < spec.threshold_deg)
    est_deg = np.degrees(relative_rotation_angles(np.asarray(log.R_true), np.asarray(log.R_hat)))
    est_ok = (err['position_estimation_m'] < spec.threshold_m) & (est_deg < spec.threshold_deg)
    steady = t >= t[-1] - spec.steady_window_s
    return RunResult(
        estimator=estimator, controller=controller, noise=noise, run=run, **drawn,
        converged=bool(ok[-1]), estimate_converged=bool(est_ok[-1]), t_converge_s=settle_time(t, ok),
        final_position_error_m=float(err['position_tracking_m'][-1]),
        final_orientation_error_deg=float(err['orientation_tracking_deg'][-1]),
        steady_rms_position_m=float(np.sqrt(np.mean(err['position_tracking_m'][steady] ** 2))),
        steady_rms_estimation_m=float(np.sqrt(np.mean(err['position_estimation_m'][steady] ** 2))),
        observer_jumps=len(log.observer_jump_times), controller_jumps=len(log.controller_jump_times),
        cost_us_per_update=float(res.extra['estimator_us_per_update']), wall_s=wall,
        steady_rms_orientation_deg=_rms(err['orientation_tracking_deg'][steady]),
        settle_position_s=settle_times(t, err['position_tracking_m'], POSITION_GRID_M),
        settle_orientation_s=settle_times(t, err['orientation_tracking_deg'], ORIENTATION_GRID_DEG))


# --------------------------------------------------------------------------- one near-critical run
@dataclass
class CriticalResult:
    family: str
    estimator: str
    controller: str
    noise: str
    run: int
    axis: int
    epsilon: float
    seed: int
    start_angle_deg: float
    potential_critical: float        # U at the exact critical point (spec §6: 2(tr Q − λ_k); §7.3: U_h)
    potential_0: float               # U measured at t = 0 (observer: from the first frame, before any jump)
    eigenvalue: float | None
    anchors_seen: int | None
    duration_s: float
    converged: bool                  # the family's error (estimate / tracking) within 1 mm, 0.05° at the end
    t_converge_s: float | None       # ... from then on
    t_escape_s: float | None         # first time the family's attitude error is below 90° (left the critical point)
    final_position_error_m: float
    final_orientation_error_deg: float
    steady_rms_position_m: float     # of the family's error
    steady_rms_orientation_deg: float
    settle_position_s: list          # of the family's error, on POSITION_GRID_M / ORIENTATION_GRID_DEG
    settle_orientation_s: list
    tracking_converged: bool
    t_tracking_s: float | None
    estimate_converged: bool
    t_estimate_s: float | None
    observer_jumps: int
    controller_jumps: int
    observer_jump_times_s: list
    controller_jump_times_s: list
    joint_limit_steps: int
    velocity_clamp_steps: int
    wall_s: float


def _initial_potential(loop, family: str) -> float:
    """U at t = 0 as the run sees it: the observer's from the first frame before any jump (on copies, so the run
    itself is untouched), the controller's U_h of the mode it starts in from the estimate and the reference."""
    from vslam_control.method.law_potentials import potential_se3, warped_potential

    r0, p0 = loop.robot.camera_pose(loop.sim.q)
    if family == 'observer':
        cam, obs, dirs = copy.deepcopy((loop.camera, loop.observer, loop.directions))
        ids, pts = cam.measure(r0, p0, 0.0)
        return float(obs.correct(0.0, ids, pts, dirs.measure(r0) if dirs is not None else None)
                     .potential_before_jump)
    law = loop.controller.law
    ref = loop.controller.trajectory.sample(0.0)
    rh, ph = loop.observer.pose
    r_e, p_e = ref.R.T @ rh, ref.R.T @ (ph - ref.p)
    cfg = law.cfg
    if cfg.variant == 'warped':
        return float(warped_potential(cfg.G, law.axis, cfg.warp_gains[law.mode], r_e, p_e))
    return float(potential_se3(cfg.G, r_e, p_e))


def run_critical(spec: StudySpec, family: str, estimator: str, controller: str, noise: str, run: int
                 ) -> CriticalResult:
    """One near-critical run: the start of :func:`starts.critical_start`, then the family's time to converge."""
    from vslam_control.world.offline_loop import ClosedLoop

    axis, eps, seed = critical_index(spec, family, controller, noise, run)
    overrides, drawn = critical_start(spec, family, controller, axis, eps, seed)
    duration = spec.duration_for(family)
    scn = load_scenario(spec.config, [
        *spec.overrides, *overrides, *NOISE_LEVELS[noise], f'observer_node.variant={estimator}',
        f'controller_node.variant={controller}', f'simulator_node.duration_s={duration}',
        f'controller_node.square_start_s={duration + 1.0}'])          # a fixed reference: no square
    loop = ClosedLoop(scn)
    u0 = _initial_potential(loop, family)
    wall0 = time.perf_counter()
    res = loop.run()
    wall = time.perf_counter() - wall0
    log = res.log
    err = error_series(log)
    t = np.asarray(log.t)
    est_deg = np.degrees(relative_rotation_angles(np.asarray(log.R_true), np.asarray(log.R_hat)))
    track = (err['position_tracking_m'], err['orientation_tracking_deg'])
    est = (err['position_estimation_m'], est_deg)
    pos, ori = est if family == 'observer' else track
    steady = t >= t[-1] - spec.steady_window_s

    def settle(p_err, o_err):
        ok = (p_err < spec.threshold_m) & (o_err < spec.threshold_deg)
        return bool(ok[-1]), settle_time(t, ok)
    conv, t_conv = settle(pos, ori)
    t_ok, t_track = settle(*track)
    e_ok, t_est = settle(*est)
    return CriticalResult(
        family=family, estimator=estimator, controller=controller, noise=noise, run=run, **drawn,
        potential_0=u0, duration_s=duration, converged=conv, t_converge_s=t_conv,
        t_escape_s=first_time_below(t, ori, 90.0), final_position_error_m=float(pos[-1]),
        final_orientation_error_deg=float(ori[-1]), steady_rms_position_m=_rms(pos[steady]),
        steady_rms_orientation_deg=_rms(ori[steady]), settle_position_s=settle_times(t, pos, POSITION_GRID_M),
        settle_orientation_s=settle_times(t, ori, ORIENTATION_GRID_DEG), tracking_converged=t_ok,
        t_tracking_s=t_track, estimate_converged=e_ok, t_estimate_s=t_est,
        observer_jumps=len(log.observer_jump_times), controller_jumps=len(log.controller_jump_times),
        observer_jump_times_s=[round(float(x), 6) for x in log.observer_jump_times[:20]],
        controller_jump_times_s=[round(float(x), 6) for x in log.controller_jump_times[:20]],
        joint_limit_steps=int(loop.sim.limit_hits), velocity_clamp_steps=int(loop.sim.velocity_clamps), wall_s=wall)


# --------------------------------------------------------------------------- the task
def run_task(spec: StudySpec, *task) -> RunResult | CriticalResult:
    """The run of one entry of :meth:`StudySpec.tasks`."""
    return run_critical(spec, *task) if spec.critical else run_one(spec, *task)


#: Record fields that are wall-clock measurements of the machine that ran the run, not results of the run: they differ
#: between any two executions, even on one machine. Everything else in a record (and in a cell of ``study.json``)
#: depends only on (spec, cell, run) and is bit-identical wherever the run is made (test_study_cluster.py).
TIMING_FIELDS = ('wall_s', 'cost_us_per_update')


def without_timing(record: dict) -> dict:
    """A record or cell without its :data:`TIMING_FIELDS` (for comparing executions)."""
    return {k: v for k, v in record.items() if k not in TIMING_FIELDS}
