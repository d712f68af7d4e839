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
Everything here is plain Python (no rclpy): the CLI ``vslam_study`` runs it in worker processes.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field

import numpy as np

from .config import load_scenario
from .errors import ConfigError
from .lie import random_rotation, rot, rotation_angle
from .metrics import error_series, relative_rotation_angles

ESTIMATORS = ('hybrid', 'continuous', 'paper', 'inekf')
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

    def runs_for(self, noise: str) -> int:
        return self.runs if noise == 'none' or self.noisy_runs is None else self.noisy_runs

    def cells(self) -> list[tuple[str, str, str]]:
        return [(e, c, n) for n in self.noise for e in self.estimators for c in self.controllers]

    def tasks(self) -> list[tuple[str, str, str, int]]:
        return [(e, c, n, i) for e, c, n in self.cells() for i in range(self.runs_for(n))]


def validate_spec(spec: StudySpec) -> None:
    for name, allowed in (('estimators', ESTIMATORS), ('controllers', CONTROLLERS), ('noise', tuple(NOISE_LEVELS))):
        values = getattr(spec, name)
        bad = [v for v in values if v not in allowed]
        if bad or not values:
            raise ConfigError(f'--{name}', f"unknown or empty: {', '.join(bad) or '(none)'} "
                                           f"(choose from {', '.join(allowed)})")
    if spec.runs < 1 or (spec.noisy_runs is not None and spec.noisy_runs < 1):
        raise ConfigError('--runs', 'needs at least 1 run per cell')
    if not spec.duration_s > spec.steady_window_s:
        raise ConfigError('--duration', f'must be longer than the steady-state window ({spec.steady_window_s} s)')
    load_scenario(spec.config, list(spec.overrides))         # the base scenario itself must be valid


# --------------------------------------------------------------------------- draws
def _rpy_of(r: np.ndarray) -> list[float]:
    import pinocchio as pin

    return [float(x) for x in pin.rpy.matrixToRpy(r)]


def _fmt(v) -> str:
    return '[' + ', '.join(repr(float(x)) for x in np.ravel(v)) + ']'


def draw(spec: StudySpec, run: int) -> tuple[list[str], dict]:
    """The overrides of run ``run`` (the same in every cell) and what was drawn."""
    from .simulation import ClosedLoop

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


def settle_time(t: np.ndarray, ok: np.ndarray) -> float | None:
    """First time from which ``ok`` holds to the end (None if it does not hold at the end)."""
    if not len(ok) or not ok[-1]:
        return None
    bad = np.flatnonzero(~ok)
    return float(t[0] if not bad.size else t[bad[-1] + 1])


def run_one(spec: StudySpec, estimator: str, controller: str, noise: str, run: int) -> RunResult:
    from .simulation import ClosedLoop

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
        cost_us_per_update=float(res.extra['estimator_us_per_update']), wall_s=wall)


# --------------------------------------------------------------------------- cells
def aggregate(spec: StudySpec, results: list[dict]) -> list[dict]:
    """One entry per estimator × controller × noise level, in the order of :meth:`StudySpec.cells`."""
    cells = []
    for e, c, n in spec.cells():
        rs = [r for r in results if (r['estimator'], r['controller'], r['noise']) == (e, c, n)]
        if not rs:
            continue
        times = np.array([r['t_converge_s'] for r in rs if r['converged']], dtype=float)

        def med(key: str, rs: list[dict] = rs) -> float:
            return float(np.median([r[key] for r in rs]))
        cells.append({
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
        })
    return cells


def spec_dict(spec: StudySpec) -> dict:
    d = asdict(spec)
    for k, v in d.items():
        if isinstance(v, tuple):
            d[k] = list(v)
    return d


def spec_from_dict(d: dict) -> StudySpec:
    kw = {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}
    return StudySpec(**kw)
