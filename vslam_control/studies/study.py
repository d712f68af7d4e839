"""Monte-Carlo study of global convergence: estimators × controllers × noise levels on the same seeded draws.

Each run i draws, from ``numpy.random.default_rng((seed, i))`` and so identically in every cell:

* the initial estimate error: attitude uniform on SO(3) (every tenth run within 5° of 180°), position error of
  uniform direction and a length uniform in [0, ``position_error_max_m``];
* the landmark layout (uniform in the box of the scenario's landmarks) and the anchor set (each anchor of the
  scenario moved by N(0, ``anchor_jitter_m``²) per axis; redrawn until the §6 geometry is valid);
* the initial tracking error: the arm starts at q0 + U(±``q0_offset_rad``) per joint, and the reference starts
  at the nominal start pose rolled about the optical axis by U(±``reference_roll_max_deg``) (a roll keeps the
  landmarks in view; large rotations are where the paper's controller picks a wrong equilibrium).

A cell is an estimator (``observer_node.variant``) × a controller (``controller_node.variant``) × a noise level
(``NOISE_LEVELS``). A run *converged* if at the end the true camera pose is within ``threshold_m`` and
``threshold_deg`` of the desired pose; its convergence time is the first time from which both stay below.
With noise the fixed thresholds sit at the noise floor, so every run also records the settle times of its
position and orientation errors on fixed geometric threshold grids (:data:`POSITION_GRID_M`,
:data:`ORIENTATION_GRID_DEG`); :func:`aggregate` picks, for noise levels other than 'none', the grid thresholds at or
just below ``relative_factor`` × the cell's median steady-state RMS (the *relative* criterion).

``starts='critical'`` is the near-critical family (:func:`run_critical`): random draws never come near the
undesired critical points, where the hybrid laws differ from the smooth ones. The observer family starts the
estimate error at X̃ = rotation by π about an eigenvector v_k of Q around the anchor centroid c (spec §6) and the
controller family starts the tracking error at a critical point of the controller potential the law starts in
(spec §7.3 (ii)), both perturbed by a rotation of ε about a seeded axis; the time to converge is then measured
against ε.

Everything here is plain Python (no rclpy): the CLI ``vslam_study`` runs it in worker processes.
"""

from __future__ import annotations

import copy
import math
import time
from dataclasses import asdict, dataclass, field

import numpy as np

from vslam_control.errors import ConfigError
from vslam_control.method.lie import exp_so3, log_so3, random_rotation, rot, rotation_angle
from vslam_control.recording.metrics import error_series, relative_rotation_angles
from vslam_control.scenario.schema import load_scenario

ESTIMATORS = ('hybrid', 'continuous', 'paper', 'inekf')
STARTS = ('random', 'critical')
CONTROLLERS = ('warped', 'auxiliary', 'smooth', 'paper')
# Sensing of config/realistic.yaml without its dropouts and occluder: noise only. With noise U does not go to
# zero, so the start-up hold releases at the noise floor, as in realistic.yaml.
NOISE_LEVELS: dict[str, tuple[str, ...]] = {
    'none': (),
    'realistic': ('controller_node.hold_release_potential=0.001',
                  'simulator_node.twist_noise_angular=0.002', 'simulator_node.twist_noise_linear=0.002',
                  'simulator_node.twist_bias_angular=[0.001, -0.0005, 0.0008]',
                  'simulator_node.twist_bias_linear=[0.001, 0.0005, -0.001]',
                  'landmark_node.range_noise_m=0.002', 'landmark_node.range_noise_rel=0.001',
                  'landmark_node.bearing_noise_rad=0.001'),
}


def _r10(lo_exp: int, hi_exp: int) -> tuple[float, ...]:
    """The R10 preferred numbers 1, 1.25, 1.6, 2, 2.5, 3.15, 4, 5, 6.3, 8 × 10^k from 10^lo_exp to 10^hi_exp: a
    geometric grid (ratio ≈ 1.26) that holds the fixed thresholds 1 mm and 0.05° exactly."""
    mant = (1.0, 1.25, 1.6, 2.0, 2.5, 3.15, 4.0, 5.0, 6.3, 8.0)
    return tuple(float(f'{m}e{e}') for e in range(lo_exp, hi_exp) for m in mant) + (float(f'1e{hi_exp}'),)


#: Thresholds at which every run records the settle time of its position / orientation error (relative criterion).
POSITION_GRID_M = _r10(-5, -1)           # 10 µm … 10 cm
ORIENTATION_GRID_DEG = _r10(-3, 1)       # 0.001° … 10°

# --------------------------------------------------------------------------- the near-critical family
#: ε of the near-critical starts: the perturbation angle [rad] away from the critical point.
EPSILONS = (1e-1, 1e-2, 1e-4, 1e-6)
#: family → the (estimator, controller) cells compared: the observer family compares the estimators with the
#: recommended controller, the controller family the controllers with the hybrid observer started exact.
CRITICAL_FAMILIES: dict[str, tuple[tuple[str, str], ...]] = {
    'observer': (('hybrid', 'warped'), ('continuous', 'warped')),
    'controller': (('hybrid', 'warped'), ('hybrid', 'smooth')),
}
_FAMILY_CODE = {'observer': 1, 'controller': 2}
#: the controller family's critical rotations Rot(π, v_m) must be about (nearly) the optical axis: a half turn
#: about a camera axis ⊥ the optical axis points the camera backwards, beyond the wrist's joint range.
OPTICAL_AXIS_MIN_COSINE = 0.9


@dataclass(frozen=True)
class StudySpec:
    config: str = 'paper.yaml'
    runs: int = 200
    seed: int = 1
    estimators: tuple[str, ...] = ESTIMATORS
    controllers: tuple[str, ...] = CONTROLLERS
    noise: tuple[str, ...] = ('none', 'realistic')
    noisy_runs: int | None = None             # runs per cell at noise levels other than 'none' (None: ``runs``)
    duration_s: float = 10.0
    square_start_s: float = 6.0
    position_error_max_m: float = 2.0
    anchor_jitter_m: float = 0.2
    q0_offset_rad: float = 0.05
    reference_roll_max_deg: float = 90.0
    threshold_m: float = 1e-3
    threshold_deg: float = 0.05
    steady_window_s: float = 2.0
    overrides: tuple[str, ...] = field(default_factory=tuple)
    # The near-critical family (starts = 'critical'); runs = seeds per (critical point, ε), noisy_runs likewise.
    starts: str = 'random'
    epsilons: tuple[float, ...] = EPSILONS
    observer_duration_s: float = 6.0          # runs of the observer family (duration_s: the controller family)
    relative_factor: float = 3.0              # noisy cells: converged = within this × the cell's steady RMS

    @property
    def critical(self) -> bool:
        return self.starts == 'critical'

    def runs_for(self, noise: str) -> int:
        return self.runs if noise == 'none' or self.noisy_runs is None else self.noisy_runs

    def cells(self) -> list[tuple]:
        """(estimator, controller, noise); near-critical: (family, estimator, controller, noise)."""
        if self.critical:
            return [(f, e, c, n) for n in self.noise for f, pairs in CRITICAL_FAMILIES.items() for e, c in pairs]
        return [(e, c, n) for n in self.noise for e in self.estimators for c in self.controllers]

    def tasks(self) -> list[tuple]:
        """A cell and a run index; near-critical: the run index enumerates (critical point, ε, seed)."""
        if self.critical:
            return [(*cell, i) for cell in self.cells()
                    for i in range(len(critical_axes(self, cell[0], cell[2])) * len(self.epsilons)
                                   * self.runs_for(cell[3]))]
        return [(e, c, n, i) for e, c, n in self.cells() for i in range(self.runs_for(n))]

    def key_fields(self) -> tuple[str, ...]:
        """The fields of a record that name its run (a task is their values, in this order)."""
        return (*(('family',) if self.critical else ()), 'estimator', 'controller', 'noise', 'run')

    def task_key(self, record: dict) -> tuple:
        """The task a finished run record belongs to: the run's identity (cell and run index), which the record log
        keeps each run under exactly once (resume, duplicates)."""
        return tuple(record[k] for k in self.key_fields())

    def duration_for(self, family: str | None) -> float:
        return self.observer_duration_s if family == 'observer' else self.duration_s


def validate_spec(spec: StudySpec) -> None:
    for name, allowed in (('estimators', ESTIMATORS), ('controllers', CONTROLLERS), ('noise', tuple(NOISE_LEVELS))):
        values = getattr(spec, name)
        bad = [v for v in values if v not in allowed]
        if bad or not values:
            raise ConfigError(f'--{name}', f"unknown or empty: {', '.join(bad) or '(none)'} "
                                           f"(choose from {', '.join(allowed)})")
    if spec.starts not in STARTS:
        raise ConfigError('--starts', f"unknown: {spec.starts} (choose from {', '.join(STARTS)})")
    if spec.runs < 1 or (spec.noisy_runs is not None and spec.noisy_runs < 1):
        raise ConfigError('--runs', 'needs at least 1 run per cell')
    if not spec.duration_s > spec.steady_window_s:
        raise ConfigError('--duration', f'must be longer than the steady-state window ({spec.steady_window_s} s)')
    if spec.critical:
        if not spec.observer_duration_s > spec.steady_window_s:
            raise ConfigError('--observer-duration',
                              f'must be longer than the steady-state window ({spec.steady_window_s} s)')
        if not spec.epsilons or not all(0.0 < e < 1.0 for e in spec.epsilons):
            raise ConfigError('--epsilons', 'needs one or more perturbation angles in (0, 1) rad')
    if not spec.relative_factor > 0:
        raise ConfigError('--relative-factor', 'must be > 0')
    load_scenario(spec.config, list(spec.overrides))         # the base scenario itself must be valid


# --------------------------------------------------------------------------- draws
def _rpy_of(r: np.ndarray) -> list[float]:
    import pinocchio as pin

    return [float(x) for x in pin.rpy.matrixToRpy(r)]


def _fmt(v) -> str:
    return '[' + ', '.join(repr(float(x)) for x in np.ravel(v)) + ']'


def draw(spec: StudySpec, run: int) -> tuple[list[str], dict]:
    """The overrides of run ``run`` (the same in every cell) and what was drawn."""
    from vslam_control.world.offline_loop import ClosedLoop

    rng = np.random.default_rng((spec.seed, run))
    base = load_scenario(spec.config, list(spec.overrides))
    if run % 10 == 0:                       # near the antipode, where a smooth observer is slowest
        axis = rng.normal(size=3)
        r_err = rot(math.radians(rng.uniform(175.0, 180.0)), axis / np.linalg.norm(axis))
    else:
        r_err = random_rotation(rng)
    direction = rng.normal(size=3)
    p_err = direction / np.linalg.norm(direction) * rng.uniform(0.0, spec.position_error_max_m)
    lm = np.asarray(base.value('landmark_node', 'landmark_positions'), dtype=float).reshape(-1, 3)
    anchors = np.asarray(base.value('/**', 'anchor_positions'), dtype=float).reshape(-1, 3)
    q0 = np.asarray(base.value('simulator_node', 'q0'), dtype=float)
    nominal = ClosedLoop(base).robot.camera_pose(q0)
    for _attempt in range(20):
        layout = rng.uniform(lm.min(axis=0), lm.max(axis=0), size=lm.shape)
        anchor_set = anchors + rng.normal(scale=spec.anchor_jitter_m, size=anchors.shape)
        dq = rng.uniform(-spec.q0_offset_rad, spec.q0_offset_rad, size=q0.shape)
        roll = math.radians(rng.uniform(-spec.reference_roll_max_deg, spec.reference_roll_max_deg))
        r_ref = nominal[0] @ rot(roll, np.array([0.0, 0.0, 1.0]))
        overrides = [
            'observer_node.initial_relative_to_truth=true', f'observer_node.initial_rpy={_fmt(_rpy_of(r_err))}',
            f'observer_node.initial_position={_fmt(p_err)}', f'landmark_node.landmark_positions={_fmt(layout)}',
            f'/**.anchor_positions={_fmt(anchor_set)}', f'simulator_node.q0={_fmt(q0 + dq)}',
            f'controller_node.reference_xyz={_fmt(nominal[1])}',
            f'controller_node.reference_rpy={_fmt(_rpy_of(r_ref))}',
        ]
        try:
            loop = ClosedLoop(load_scenario(spec.config, [*spec.overrides, *overrides]))
        except ConfigError:
            continue                        # degenerate anchors or joints out of range: draw again
        start = loop.robot.camera_pose(loop.sim.q)
        return overrides, {
            'attitude_error_deg': math.degrees(rotation_angle(r_err)), 'position_error_m': float(np.linalg.norm(p_err)),
            'initial_tracking_error_m': float(np.linalg.norm(start[1] - nominal[1])),
            'initial_tracking_error_deg': math.degrees(rotation_angle(r_ref.T @ start[0])),
        }
    raise ConfigError('study', f'run {run}: no valid layout in 20 draws')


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


# --------------------------------------------------------------------------- cells
#: runs with more observer jumps than this are listed per cell (a sign of chattering on anchor-set changes)
MANY_JUMPS = 3


def grid_index_at_or_below(grid, value: float) -> int | None:
    """Index of the largest grid threshold ≤ ``value`` (None when the value is below the whole grid)."""
    i = int(np.searchsorted(np.asarray(grid), value, side='right')) - 1
    return i if i >= 0 else None


def relative_criterion(rs: list[dict], factor: float, rms_keys=('steady_rms_position_m', 'steady_rms_orientation_deg'),
                       settle_keys=('settle_position_s', 'settle_orientation_s')) -> dict | None:
    """The relative criterion of a cell: the grid thresholds at or just below ``factor`` × the cell's median
    steady-state RMS (position, orientation), and each run's settle time under both (None: not within at the end).

    None when the records predate the threshold grids, or a threshold would fall below the grid, or above it (a
    steady error over 10 cm or 10° is no noise floor but a wrong equilibrium: the fixed criterion says so).
    """
    if not rs or any(k not in r for r in rs for k in (*rms_keys, *settle_keys)):
        return None
    limits = [factor * float(np.median([r[k] for r in rs])) for k in rms_keys]
    if limits[0] > POSITION_GRID_M[-1] or limits[1] > ORIENTATION_GRID_DEG[-1]:
        return None
    ip = grid_index_at_or_below(POSITION_GRID_M, limits[0])
    io = grid_index_at_or_below(ORIENTATION_GRID_DEG, limits[1])
    if ip is None or io is None:
        return None
    times = []
    for r in rs:
        tp, to = r[settle_keys[0]][ip], r[settle_keys[1]][io]
        times.append(None if tp is None or to is None else max(tp, to))
    return {'threshold_m': POSITION_GRID_M[ip], 'threshold_deg': ORIENTATION_GRID_DEG[io], 'times': times}


def _time_stats(times: list[float | None]) -> tuple[float, float | None, float | None]:
    """(converged fraction, median, 95th percentile) of the settle times of the runs that converged."""
    done = np.array([x for x in times if x is not None], dtype=float)
    return (len(done) / len(times) if times else 0.0, float(np.median(done)) if done.size else None,
            float(np.percentile(done, 95)) if done.size else None)


def aggregate(spec: StudySpec, results: list[dict]) -> list[dict]:
    """One entry per estimator × controller × noise level, in the order of :meth:`StudySpec.cells`.

    Noise-free cells: converged = within ``threshold_m`` and ``threshold_deg`` at the end. Other noise levels add
    the relative criterion (``relative_*``): within the grid thresholds at or just below ``relative_factor`` × the
    cell's median steady RMS, position and orientation.
    """
    results = [r for r in results if r.get('status') != 'failed']     # runs that raised: in no cell
    if spec.critical:
        return aggregate_critical(spec, results)
    cells = []
    for e, c, n in spec.cells():
        rs = [r for r in results if (r['estimator'], r['controller'], r['noise']) == (e, c, n)]
        if not rs:
            continue
        times = np.array([r['t_converge_s'] for r in rs if r['converged']], dtype=float)

        def med(key: str, rs: list[dict] = rs) -> float:
            return float(np.median([r[key] for r in rs]))
        cell = {
            'estimator': e, 'controller': c, 'noise': n, 'runs': len(rs),
            'converged_fraction': sum(r['converged'] for r in rs) / len(rs),
            'estimate_converged_fraction': sum(r['estimate_converged'] for r in rs) / len(rs),
            't_converge_median_s': float(np.median(times)) if times.size else None,
            't_converge_p95_s': float(np.percentile(times, 95)) if times.size else None,
            'steady_rms_position_m': med('steady_rms_position_m'),
            'steady_rms_estimation_m': med('steady_rms_estimation_m'),
            'final_position_error_median_m': med('final_position_error_m'),
            'jumps_mean': float(np.mean([r['observer_jumps'] + r['controller_jumps'] for r in rs])),
            'observer_jumps_mean': float(np.mean([r['observer_jumps'] for r in rs])),
            'controller_jumps_mean': float(np.mean([r['controller_jumps'] for r in rs])),
            'cost_us_per_update': med('cost_us_per_update'),
            'failed_runs': sorted(r['run'] for r in rs if not r['converged'])[:20],
            'observer_jumps_max': max(r['observer_jumps'] for r in rs),
            'many_jump_runs': sorted(r['run'] for r in rs if r['observer_jumps'] > MANY_JUMPS),
        }
        if 'steady_rms_orientation_deg' in rs[0]:
            cell['steady_rms_orientation_deg'] = med('steady_rms_orientation_deg')
        rel = relative_criterion(rs, spec.relative_factor) if n != 'none' else None
        if rel is not None:
            frac, t50, t95 = _time_stats(rel['times'])
            cell.update(relative_threshold_m=rel['threshold_m'], relative_threshold_deg=rel['threshold_deg'],
                        relative_converged_fraction=frac, relative_t_converge_median_s=t50,
                        relative_t_converge_p95_s=t95)
        cells.append(cell)
    return cells


# --------------------------------------------------------------------------- near-critical starts (spec §6, §7.3)
def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def critical_axis_draw(spec: StudySpec, family: str, axis: int, seed: int) -> np.ndarray:
    """The seeded perturbation axis of (family, critical point, seed): the same for every ε, law and noise level."""
    return _unit(np.random.default_rng((spec.seed, _FAMILY_CODE[family], axis, seed)).normal(size=3))


def critical_index(spec: StudySpec, family: str, controller: str, noise: str, run: int) -> tuple[int, float, int]:
    """(critical point, ε, seed) of run ``run`` of a near-critical cell."""
    axes = critical_axes(spec, family, controller)
    per_axis = len(spec.epsilons) * spec.runs_for(noise)
    a, rest = divmod(run, per_axis)
    e, seed = divmod(rest, spec.runs_for(noise))
    return axes[a], spec.epsilons[e], seed


def _base(spec: StudySpec, *extra: str):
    return load_scenario(spec.config, [*spec.overrides, *extra])


def observer_critical_geometry(scn, loop=None) -> dict:
    """The anchor potential of the anchors seen from the start pose (spec §6): centroid c, eigen-pairs of Q and
    the critical values U_k = 2(tr Q − λ_k), in the base frame.

    Uses :func:`observer.anchor_geometry` for c and the eigenvalues (its candidates are about c, as here); the
    eigenvectors come from the same Q = A₁ − bbᵀ/d.
    """
    from vslam_control.method.observer import anchor_geometry
    from vslam_control.world.offline_loop import ClosedLoop

    loop = loop or ClosedLoop(scn)
    r0, p0 = loop.robot.camera_pose(loop.sim.q)
    ids, _ = copy.deepcopy(loop.camera).measure(r0, p0, 0.0)
    anchor_ids = [int(i) for i in scn.value('/**', 'anchor_ids')]
    anchors = np.asarray(scn.value('/**', 'anchor_positions'), dtype=float).reshape(-1, 3)
    seen = [j for j, i in enumerate(anchor_ids) if i in {int(x) for x in ids}]
    a = anchors[seen]
    d = np.asarray(scn.value('/**', 'directions'), dtype=float).reshape(-1, 3)
    d = d / np.linalg.norm(d, axis=1, keepdims=True) if len(d) else d
    k_a = np.full(len(a), float(scn.value('observer_node', 'k_anchor')))
    k_d = np.full(len(d), float(scn.value('observer_node', 'k_direction')))
    geom = anchor_geometry(a, k_a, d, k_d, float(scn.value('observer_node', 'theta_o')),
                           float(scn.value('observer_node', 'delta_fraction')))
    b, dsum = k_a @ a, float(np.sum(k_a))
    q = (a.T * k_a) @ a + (d.T * k_d) @ d - np.outer(b, b) / dsum
    lam, vecs = np.linalg.eigh(q)
    if not np.allclose(lam, geom.eigenvalues, rtol=1e-9, atol=1e-12):
        raise ConfigError('study', 'eigenvalues of Q disagree with observer.anchor_geometry')
    return {'c': geom.c, 'eigenvalues': lam, 'axes': vecs.T, 'critical_values': 2.0 * (np.trace(q) - lam),
            'anchors_seen': len(a), 'start': (r0, p0)}


def controller_critical_points(law_cfg) -> list[dict]:
    """Undesired critical points of the potential the controller starts in (mode 0): for ``warped``
    R_e = Rot(−k_h s, u)Rot(π, v_m) with s the fixed point of spec §7.3 (ii) (``law_design.design_report``), for
    ``smooth`` Rot(π, v_m) (v_m eigenvectors of G₁); ``axis`` = m (ascending eigenvalues)."""
    from vslam_control.method.law_config import _g_matrix
    from vslam_control.method.law_design import _critical_axes, _schur_g1, design_report
    from vslam_control.method.law_potentials import potential_se3

    if law_cfg.variant == 'warped':
        return [{'axis': cp['eig_index'], 'v': cp['v'], 'R': cp['R'], 'p': cp['p'], 'U': cp['U']}
                for cp in design_report(law_cfg)['critical_points'] if cp['mode'] == 0]
    if law_cfg.variant == 'smooth':
        g = _g_matrix(law_cfg.G)
        out = []
        for m, v in _critical_axes(_schur_g1(g)):
            r = rot(math.pi, v)
            p = (np.eye(3) - r) @ g[0:3, 3] / g[3, 3]
            out.append({'axis': m, 'v': v, 'R': r, 'p': p, 'U': potential_se3(g, r, p)})
        return out
    raise ConfigError('study', f'no near-critical starts for controller {law_cfg.variant}')


def _law_cfg(spec: StudySpec, controller: str):
    from vslam_control.scenario.components import law_config

    return law_config(_base(spec, f'controller_node.variant={controller}'))


def critical_axes(spec: StudySpec, family: str, controller: str) -> tuple[int, ...]:
    """The critical points of a family: every eigenvector of Q (observer); for the controller the ones whose
    half-turn axis v_m is the optical axis (|v_m·e_z| ≥ OPTICAL_AXIS_MIN_COSINE), the only half turn the arm's
    wrist can make while keeping the landmarks in view (see :func:`controller_reachability`)."""
    if family == 'observer':
        return (0, 1, 2)
    axes = []
    for cp in controller_critical_points(_law_cfg(spec, controller)):
        if abs(cp['v'][2]) >= OPTICAL_AXIS_MIN_COSINE and cp['axis'] not in axes:
            axes.append(cp['axis'])
    return tuple(axes)


def _rigid_travel(law_cfg, r_e: np.ndarray, p_e: np.ndarray, t_max: float, dt: float = 0.002) -> np.ndarray:
    """∫ω dt of the camera (body frame) while the law brings X_e to I, for an ideal rigid body (ż = a_cmd, which
    computed torque realises): which way, and how far, the camera turns."""
    from vslam_control.method.control_laws import TaskSpaceLaw

    law = TaskSpaceLaw(law_cfg)
    r, p, z, zero6, eye, zero3 = r_e.copy(), p_e.copy(), np.zeros(6), np.zeros(6), np.eye(3), np.zeros(3)
    total = np.zeros(3)
    for k in range(int(t_max / dt)):
        out = law.step(r, p, z, eye, zero3, zero6, zero6, dt)
        z = z + dt * out.a_cmd
        total += dt * z[0:3]
        r = r @ exp_so3(dt * z[0:3])
        p = p + r @ (dt * z[3:6])
        if k % 50 == 0 and rotation_angle(r) < 1e-3 and np.linalg.norm(z) < 1e-4:
            break
    return total


def _ik(robot, q_seed: np.ndarray, r_t: np.ndarray, p_t: np.ndarray, iters: int = 200) -> tuple[np.ndarray, float]:
    """Joint angles with camera pose (r_t, p_t), by Newton steps on the body-frame error from ``q_seed``."""
    q = np.array(q_seed, dtype=float)
    zero = np.zeros(robot.nv)
    res = math.inf
    for _ in range(iters):
        r, p = robot.camera_pose(q)
        err = np.r_[log_so3(r.T @ r_t), r.T @ (p_t - p)]
        res = float(np.linalg.norm(err))
        if res < 1e-13:
            break
        dq = np.linalg.lstsq(robot.kinematics(q, zero).J, err, rcond=None)[0]
        q = q + dq * min(1.0, 0.3 / max(float(np.abs(dq).max()), 1e-300))
    return q, res


def _joint_margin(robot, q: np.ndarray) -> float:
    """Smallest distance of q to a joint limit [rad] (negative: beyond)."""
    return float(min(np.min(q - robot.q_lower), np.min(robot.q_upper - q)))


def controller_start(spec: StudySpec, controller: str, r_e: np.ndarray, p_e: np.ndarray) -> dict:
    """Start and reference configurations with tracking error X_e = X_d⁻¹X = (r_e, p_e).

    The reference is the camera pose of q_ref = q0 turned by half the travel about the optical axis, the start the
    configuration at X_d·X_e that the arm turns back from: the wrist roll then travels symmetrically about its
    range (a half turn from q0 itself would end 2° beyond the ±178° roll limit). The travel's direction and length
    come from the law on an ideal rigid body (:func:`_rigid_travel`).
    """
    from vslam_control.world.offline_loop import ClosedLoop

    base = _base(spec, f'controller_node.variant={controller}')
    loop = ClosedLoop(base)
    robot, q0 = loop.robot, np.array(loop.sim.q)
    travel = _rigid_travel(_law_cfg(spec, controller), r_e, p_e, spec.duration_s)
    zero = np.zeros(robot.nv)
    roll = np.zeros(6)
    roll[2] = 0.5 * travel[2]
    q_ref = q0 + np.linalg.lstsq(robot.kinematics(q0, zero).J, roll, rcond=None)[0]
    r_d, p_d = robot.camera_pose(q_ref)
    r_t, p_t = r_d @ r_e, p_d + r_d @ p_e
    turn = np.r_[travel, np.zeros(3)]
    seed = q_ref - np.linalg.lstsq(robot.kinematics(q_ref, zero).J, turn, rcond=None)[0]
    q_start, residual = _ik(robot, seed, r_t, p_t)
    return {'q_ref': q_ref, 'q_start': q_start, 'reference': (r_d, p_d), 'residual': residual,
            'margin_rad': min(_joint_margin(robot, q_start), _joint_margin(robot, q_ref)), 'travel': travel,
            'robot': robot}


def controller_reachability(spec: StudySpec, controller: str) -> list[dict]:
    """For every critical point of the controller potential: whether a start at it exists within the joint limits
    (the IK residual and the smallest joint margin), and whether the family uses it."""
    used = critical_axes(spec, 'controller', controller)
    out = []
    for cp in controller_critical_points(_law_cfg(spec, controller)):
        st = controller_start(spec, controller, cp['R'], cp['p'])
        out.append({'controller': controller, 'axis': cp['axis'], 'v': [float(x) for x in cp['v']],
                    'angle_deg': math.degrees(rotation_angle(cp['R'])), 'U': float(cp['U']),
                    'ik_residual': st['residual'], 'joint_margin_rad': st['margin_rad'],
                    'used': cp['axis'] in used})
    return out


def critical_start(spec: StudySpec, family: str, controller: str, axis: int, eps: float, seed: int
                   ) -> tuple[list[str], dict]:
    """The overrides of a near-critical start and what it is. Observer family: the estimate error
    X̃ = X X̂⁻¹ = (Rot(ε, w)Rot(π, v_k), (I − R̃)c), a rotation about the anchor centroid c (spec §6, §3);
    controller family: X_e = X_d⁻¹X = (Rot(π, v_m)-type critical R_e · Rot(ε, w), p_e), estimate exact."""
    import pinocchio as pin

    w = critical_axis_draw(spec, family, axis, seed)
    if family == 'observer':
        geo = observer_critical_geometry(_base(spec))
        r0, p0 = geo['start']
        r_err = rot(eps, w) @ rot(math.pi, geo['axes'][axis])
        p_err = (np.eye(3) - r_err) @ geo['c']
        # build_observer: R̂ = R_init R, p̂ = p + p_init; so R̃ = R R̂ᵀ = R_initᵀ and p̃ = p − R̃p̂
        r_init = r_err.T
        p_init = r_err.T @ (p0 - p_err) - p0
        overrides = ['observer_node.initial_relative_to_truth=true',
                     f'observer_node.initial_rpy={_fmt(pin.rpy.matrixToRpy(r_init))}',
                     f'observer_node.initial_position={_fmt(p_init)}']
        return overrides, {'axis': axis, 'epsilon': eps, 'seed': seed,
                           'start_angle_deg': math.degrees(rotation_angle(r_err)),
                           'potential_critical': float(geo['critical_values'][axis]),
                           'eigenvalue': float(geo['eigenvalues'][axis]), 'anchors_seen': geo['anchors_seen']}
    cp = next(c for c in controller_critical_points(_law_cfg(spec, controller)) if c['axis'] == axis)
    r_e = cp['R'] @ rot(eps, w)
    st = controller_start(spec, controller, r_e, cp['p'])
    if st['residual'] > 1e-9 or st['margin_rad'] < 0.0:
        raise ConfigError('study', f'controller {controller}, critical point {axis}: no start within the joint '
                                   f"limits (IK residual {st['residual']:.2g}, margin {st['margin_rad']:.2g} rad)")
    r_d, p_d = st['reference']
    overrides = ['observer_node.initial_relative_to_truth=true', 'observer_node.initial_rpy=[0.0, 0.0, 0.0]',
                 'observer_node.initial_position=[0.0, 0.0, 0.0]', f"simulator_node.q0={_fmt(st['q_start'])}",
                 f'controller_node.reference_xyz={_fmt(p_d)}',
                 f'controller_node.reference_rpy={_fmt(pin.rpy.matrixToRpy(r_d))}',
                 'controller_node.startup_hold=false']
    return overrides, {'axis': axis, 'epsilon': eps, 'seed': seed,
                       'start_angle_deg': math.degrees(rotation_angle(r_e)), 'potential_critical': float(cp['U']),
                       'eigenvalue': None, 'anchors_seen': None}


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
    """One near-critical run: the start of :func:`critical_start`, then the family's time to converge."""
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


def _fit_slope(eps: list[float], times: list[float]) -> float | None:
    """Least-squares slope of t against log10(1/ε) [s per decade] (None with fewer than two distinct ε)."""
    x = np.log10(1.0 / np.asarray(eps, dtype=float))
    if len(set(x.tolist())) < 2:
        return None
    return float(np.polyfit(x, np.asarray(times, dtype=float), 1)[0])


def critical_times(spec: StudySpec, results: list[dict]) -> tuple[dict, dict]:
    """Each near-critical run's time to converge under its cell's criterion, keyed by (family, estimator,
    controller, noise, run), and each cell's thresholds: noise-free the fixed ones, with noise the relative
    criterion of the cell (pooled over ε and critical points). None: not converged within the run (censored)."""
    times, thresholds = {}, {}
    for f, e, c, n in spec.cells():
        rs = [r for r in results if (r['family'], r['estimator'], r['controller'], r['noise']) == (f, e, c, n)]
        if not rs:
            continue
        if n == 'none':
            ts = [r['t_converge_s'] if r['converged'] else None for r in rs]
            thresholds[(f, e, c, n)] = (spec.threshold_m, spec.threshold_deg)
        else:
            rel = relative_criterion(rs, spec.relative_factor)
            ts = rel['times'] if rel else [None] * len(rs)
            thresholds[(f, e, c, n)] = (rel['threshold_m'], rel['threshold_deg']) if rel else (None, None)
        times.update({(f, e, c, n, r['run']): x for r, x in zip(rs, ts)})
    return times, thresholds


def aggregate_critical(spec: StudySpec, results: list[dict]) -> list[dict]:
    """One entry per family × estimator × controller × noise, with per-ε and per-(critical point, ε) statistics.

    The time to converge is the family's (estimate or tracking), by :func:`critical_times`. A run that did not
    converge within its duration is *censored*: it counts as ≥ duration (a median above the censoring level is
    reported as None).
    """
    all_times, thresholds = critical_times(spec, results)
    cells = []
    for f, e, c, n in spec.cells():
        rs = [dict(r, _t=all_times[(f, e, c, n, r['run'])]) for r in
              sorted((r for r in results if (r['family'], r['estimator'], r['controller'], r['noise'])
                      == (f, e, c, n)), key=lambda r: r['run'])]
        if not rs:
            continue
        thr = thresholds[(f, e, c, n)]
        duration = rs[0]['duration_s']

        def stats(sub: list[dict], f: str = f) -> dict:
            ts = np.array([math.inf if r['_t'] is None else r['_t'] for r in sub])
            med = float(np.median(ts))
            esc = np.array([math.inf if r['t_escape_s'] is None else r['t_escape_s'] for r in sub])
            return {'runs': len(sub), 'converged': int(np.isfinite(ts).sum()),
                    'censored': int((~np.isfinite(ts)).sum()),
                    't_median_s': med if math.isfinite(med) else None,
                    't_max_s': float(ts.max()) if np.isfinite(ts).all() else None,
                    't_min_s': float(ts.min()) if np.isfinite(ts.min()) else None,
                    't_escape_median_s': float(np.median(esc)) if math.isfinite(float(np.median(esc))) else None,
                    'observer_jumps_mean': float(np.mean([r['observer_jumps'] for r in sub])),
                    'observer_jumps_max': max(r['observer_jumps'] for r in sub),
                    'controller_jumps_mean': float(np.mean([r['controller_jumps'] for r in sub])),
                    'first_jump_at_start': sum(bool((r['observer_jump_times_s'] if f == 'observer' else
                                                     r['controller_jump_times_s'])[:1] == [0.0]) for r in sub),
                    'joint_limit_runs': sum(r['joint_limit_steps'] > 0 for r in sub),
                    'potential_rel_dev_max': max(abs(r['potential_0'] - r['potential_critical'])
                                                 / r['potential_critical'] for r in sub)}
        by_eps = [{'epsilon': eps, **stats([r for r in rs if r['epsilon'] == eps])} for eps in spec.epsilons
                  if any(r['epsilon'] == eps for r in rs)]
        by_axis = []
        for a in sorted({r['axis'] for r in rs}):
            ra = [r for r in rs if r['axis'] == a]
            nearest = min(ra, key=lambda r: r['epsilon'])
            by_axis.append({'axis': a, 'potential_critical': ra[0]['potential_critical'],
                            'eigenvalue': ra[0].get('eigenvalue'), 'start_angle_deg': nearest['start_angle_deg'],
                            'by_epsilon': [{'epsilon': eps, **stats([r for r in ra if r['epsilon'] == eps])}
                                           for eps in spec.epsilons if any(r['epsilon'] == eps for r in ra)]})
        done = [r for r in rs if r['_t'] is not None]
        cells.append({
            'family': f, 'estimator': e, 'controller': c, 'noise': n, 'law': e if f == 'observer' else c,
            'runs': len(rs), 'duration_s': duration, 'threshold_m': thr[0], 'threshold_deg': thr[1],
            **{k: v for k, v in stats(rs).items() if k != 'runs'},
            'slope_s_per_decade': _fit_slope([r['epsilon'] for r in done], [r['_t'] for r in done]),
            'steady_rms_position_m': float(np.median([r['steady_rms_position_m'] for r in rs])),
            'steady_rms_orientation_deg': float(np.median([r['steady_rms_orientation_deg'] for r in rs])),
            'many_jump_runs': [r['run'] for r in rs if r['observer_jumps'] > MANY_JUMPS],
            'by_epsilon': by_eps, 'by_axis': by_axis,
        })
    return cells


#: fields of the near-critical family: left out of a random study's spec, whose records stay as they were
_CRITICAL_FIELDS = ('starts', 'epsilons', 'observer_duration_s')


def spec_dict(spec: StudySpec) -> dict:
    d = asdict(spec)
    for k, v in d.items():
        if isinstance(v, tuple):
            d[k] = list(v)
    if not spec.critical:
        for k in _CRITICAL_FIELDS:
            del d[k]
    if spec.relative_factor == StudySpec.relative_factor:
        del d['relative_factor']
    return d


def spec_from_dict(d: dict) -> StudySpec:
    kw = {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}
    return StudySpec(**kw)
