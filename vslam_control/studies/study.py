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
:data:`ORIENTATION_GRID_DEG`); :func:`cells.aggregate` picks, for noise levels other than 'none', the grid thresholds
at or just below ``relative_factor`` × the cell's median steady-state RMS (the *relative* criterion).

``starts='critical'`` is the near-critical family (:func:`task.run_critical`): random draws never come near the
undesired critical points, where the hybrid laws differ from the smooth ones. The observer family starts the
estimate error at X̃ = rotation by π about an eigenvector v_k of Q around the anchor centroid c (spec §6) and the
controller family starts the tracking error at a critical point of the controller potential the law starts in
(spec §7.3 (ii)), both perturbed by a rotation of ε about a seeded axis; the time to converge is then measured
against ε.

Everything here is plain Python (no rclpy): the CLI ``vslam_study`` runs it in worker processes.

The study is cut in four modules: this one is the spec (:class:`StudySpec`: the cells and the tasks, which for a
near-critical cell depend on its critical points, here too), starts.py where each run starts (the seeded draws, the
near-critical starts), task.py the run of one task and its record (:func:`task.run_task`, what a worker runs), and
cells.py the aggregation of the records into cells.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import numpy as np

from vslam_control.errors import ConfigError
from vslam_control.method.lie import rot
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


# --------------------------------------------------------------------------- near-critical cells: their critical points
def _base(spec: StudySpec, *extra: str):
    return load_scenario(spec.config, [*spec.overrides, *extra])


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
    wrist can make while keeping the landmarks in view (see :func:`starts.controller_reachability`)."""
    if family == 'observer':
        return (0, 1, 2)
    axes = []
    for cp in controller_critical_points(_law_cfg(spec, controller)):
        if abs(cp['v'][2]) >= OPTICAL_AXIS_MIN_COSINE and cp['axis'] not in axes:
            axes.append(cp['axis'])
    return tuple(axes)


# --------------------------------------------------------------------------- the spec as a record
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
