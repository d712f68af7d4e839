"""Where each run of a study starts: the seeded draws of a random run (:func:`draw`, the same in every cell) and the
near-critical starts (:func:`critical_start`: the observer family's estimate error and the controller family's
tracking error at a critical point, perturbed by ε; spec §6, §7.3). study.py describes both."""

from __future__ import annotations

import copy
import math

import numpy as np

from vslam_control.errors import ConfigError
from vslam_control.method.lie import exp_so3, log_so3, random_rotation, rot, rotation_angle
from vslam_control.scenario.schema import load_scenario
from vslam_control.studies.study import (
    _FAMILY_CODE,
    StudySpec,
    _base,
    _law_cfg,
    controller_critical_points,
    critical_axes,
)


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
