"""The closed loop without ROS: arm dynamics, sensors, observer and controller stepped in one process.

The ROS nodes build the very same objects through the ``build_*`` functions
below, and call the same ``step`` methods in the same order, which is why a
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

from . import kernels
from .config import SHARED, Scenario, xyz_rows
from .control_laws import TaskSpaceLaw, law_config_for
from .controller import ControllerConfig, TaskSpaceController
from .errors import ConfigError
from .inekf import InekfConfig, InvariantEKF
from .latency import DelayedCorrection
from .lie import rpy_matrix
from .metrics import RunLog
from .observer import ObserverConfig, VslamObserver
from .robot import Friction, RobotModel
from .sensors import (
    DirectionSensor,
    LandmarkSensor,
    LandmarkSensorConfig,
    MeasurementDelay,
    TwistSensor,
    TwistSensorConfig,
)
from .trajectory import SquareTrajectory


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
        # The work array of the RK4 kernels (kernels.P_*): state, stages and the constant rows (friction, limits).
        w = self._work = np.zeros((kernels.PLANT_ROWS, robot.nv))
        w[kernels.P_VISC], w[kernels.P_COUL] = friction.viscous, friction.coulomb
        w[kernels.P_TAU_MAX], w[kernels.P_V_MAX] = robot.tau_max, robot.v_max
        w[kernels.P_Q_LO], w[kernels.P_Q_HI] = robot.q_lower, robot.q_upper
        self._rows = tuple(w[r] for r in (kernels.P_Q, kernels.P_DQ, kernels.P_TAU, kernels.P_QS, kernels.P_TAUS,
                                          kernels.P_DQ2, kernels.P_DQ3, kernels.P_DQ4))

    @property
    def t(self) -> float:
        return self.step_index * self.dt

    def step(self, tau: np.ndarray) -> None:
        """Advance one period with classical RK4 on (q, q̇); friction is part of the right-hand side.

        The four forward-dynamics evaluations are Pinocchio's ABA; everything between them (the stage points, the
        friction torque, the RK4 combination, the torque and joint limits) is in kernels.plant_*.
        """
        tau = np.asarray(tau, dtype=float)
        if tau.shape != self.dq.shape:
            raise ValueError(f'a torque command needs {len(self.dq)} values, got shape {tau.shape}')
        scale = 1.0
        w = self.torque_fault_window
        if self.torque_limit_scale < 1.0 and (w is None or w[0] <= self.t < w[1]):
            scale = self.torque_limit_scale                    # injected actuator fault
        work, h, vs = self._work, self.dt, self.friction.velocity_scale
        q, dq, tau_row, q_s, tau_s, dq2, dq3, dq4 = self._rows
        aba = self.robot.aba
        # M q̈ + C q̇ + g + F(q̇) = τ (paper eq. 13): q̈ = ABA(q, q̇, τ − F(q̇)) at each stage
        self.torque_clamps += kernels.plant_begin(work, self.q, self.dq, tau, scale, vs)
        kernels.plant_stage(work, aba(q, dq, tau_s), 1, h, vs)
        kernels.plant_stage(work, aba(q_s, dq2, tau_s), 2, h, vs)
        kernels.plant_stage(work, aba(q_s, dq3, tau_s), 3, h, vs)
        q_new, dq_new = np.empty(len(q)), np.empty(len(q))
        flags = kernels.plant_finish(work, aba(q_s, dq4, tau_s), h, q_new, dq_new)
        if flags:
            self.velocity_clamps += flags & 1
            self.limit_hits += flags >> 1
        self.tau_applied = tau_row.copy()
        self.q, self.dq = q_new, dq_new
        self.step_index += 1


# --------------------------------------------------------------------------- builders (shared with the nodes)
def build_robot(scn: Scenario) -> RobotModel:
    """The robot model of the scenario, with ``/**.joints`` checked against it (command_joints)."""
    s = scn.sections[SHARED]
    path = scn.resolve(s['robot_file'])
    try:
        robot = RobotModel(path, s['ee_frame'], s['camera_xyz'], s['camera_rpy'], s['camera_frame'],
                           velocity_scale=scn.value('simulator_node', 'friction_velocity_scale'),
                           locked_joints=s['locked_joints'], locked_positions=s['locked_positions'],
                           base_frame=s['base_frame'])
    except ConfigError as exc:
        raise ConfigError(f'{SHARED}.{exc.param}', exc.message) from None
    command_joints(scn, robot)
    return robot


def command_joints(scn: Scenario, robot: RobotModel) -> list[str]:
    """The joints of a forward_command array in their order: ``/**.joints`` (what the arm's
    forward_command_controller lists), which must name every actuated joint of the model exactly once, or the
    model's order when it is empty. Checked for either command interface, so a wrong list fails at once."""
    given = [str(n) for n in scn.sections[SHARED]['joints']]
    model = list(robot.joint_names)
    if not given:
        return model
    where = f'{SHARED}.joints'
    actuated = f"(the model's actuated joints: {', '.join(model)})"
    locked = set(scn.sections[SHARED]['locked_joints'])
    seen: set[str] = set()
    for name in given:
        if name in seen:
            raise ConfigError(where, f"joint '{name}' is listed twice {actuated}")
        seen.add(name)
        if name in locked:
            raise ConfigError(where, f"joint '{name}' is locked (locked_joints): it is not actuated, so it has no "
                              f'command {actuated}')
        if name not in model:
            raise ConfigError(where, f"unknown joint '{name}' {actuated}")
    missing = [n for n in model if n not in seen]
    if missing:
        raise ConfigError(where, f"joint{'s' if len(missing) > 1 else ''} {', '.join(repr(n) for n in missing)} "
                          f"{'are' if len(missing) > 1 else 'is'} missing: every actuated joint must be listed "
                          f'exactly once {actuated}')
    return given


def command_order(scn: Scenario, robot: RobotModel) -> np.ndarray:
    """``order[i]``: the model index of the i-th joint of a forward_command array (command_joints)."""
    model = list(robot.joint_names)
    return np.array([model.index(n) for n in command_joints(scn, robot)], dtype=np.intp)


def _friction(robot: RobotModel, section: str, values: dict) -> Friction:
    nv = robot.nv
    out = []
    for key, urdf in (('friction_viscous', robot.friction.viscous), ('friction_coulomb', robot.friction.coulomb)):
        v = values[key]
        if v and len(v) != nv:
            raise ConfigError(f'{section}.{key}', f'needs {nv} values, one per joint (got {len(v)})')
        if v and min(v) < 0:
            raise ConfigError(f'{section}.{key}', 'friction coefficients must be >= 0')
        out.append(np.asarray(v, dtype=float) if v else urdf.copy())
    return Friction(out[0], out[1], values['friction_velocity_scale'])


def _joint_vector(robot: RobotModel, section: str, key: str, values: list, default: float | None = None):
    if not values and default is not None:
        return np.full(robot.nv, default)
    if len(values) != robot.nv:
        locked = f' (locked, not part of q: {list(robot.locked)})' if robot.locked else ''
        raise ConfigError(f'{section}.{key}', f'needs {robot.nv} values for joints {robot.joint_names}{locked} '
                          f'(got {len(values)})')
    return np.asarray(values, dtype=float)


def build_simulator(scn: Scenario, robot: RobotModel) -> tuple[ArmSimulator, TwistSensor]:
    v = scn.sections['simulator_node']
    q0 = _joint_vector(robot, 'simulator_node', 'q0', v['q0'])
    if np.any(q0 < robot.q_lower) or np.any(q0 > robot.q_upper):
        raise ConfigError('simulator_node.q0', f'outside the joint limits [{robot.q_lower}, {robot.q_upper}]')
    dq0 = _joint_vector(robot, 'simulator_node', 'dq0', v['dq0'], default=0.0)
    window = tuple(v['torque_fault_window']) if v['torque_fault_window'] else None
    sim = ArmSimulator(robot, _friction(robot, 'simulator_node', v), q0, dq0, scn.control_dt,
                       v['torque_limit_scale'], window)
    sensor = TwistSensor(TwistSensorConfig(v['twist_noise_angular'], v['twist_noise_linear'],
                                           tuple(v['twist_bias_angular']), tuple(v['twist_bias_linear']), v['seed']))
    return sim, sensor


def build_landmark_sensor(scn: Scenario):
    """The landmark sensor of ``/**.sensor``: the ideal one (true points) or the camera (render + detect)."""
    if scn.value(SHARED, 'sensor') == 'camera':
        return build_camera_sensor(scn)
    v = scn.sections['landmark_node']
    s = scn.sections[SHARED]
    ids = np.r_[np.asarray(v['landmark_ids'], dtype=np.int64), np.asarray(s['anchor_ids'], dtype=np.int64)]
    pos = np.vstack((world_landmarks(scn), xyz_rows(s['anchor_positions'])))
    if np.linalg.norm(v['occluder_direction']) == 0:
        raise ConfigError('landmark_node.occluder_direction', 'must be a non-zero vector')
    cfg = LandmarkSensorConfig(
        fov_deg=v['fov_deg'], min_range_m=v['min_range_m'], max_range_m=v['max_range_m'],
        range_noise_m=v['range_noise_m'], range_noise_rel=v['range_noise_rel'],
        bearing_noise_rad=v['bearing_noise_rad'], dropout_probability=v['dropout_probability'],
        frame_dropout_probability=v['frame_dropout_probability'],
        occluder_direction=tuple(v['occluder_direction']), occluder_half_angle_deg=v['occluder_half_angle_deg'],
        occlusion_windows=tuple(v['occlusion_windows']), seed=v['seed'])
    return LandmarkSensor(cfg, ids, pos)


def world_landmarks(scn: Scenario) -> np.ndarray:
    """The true map-landmark positions (n,3), for the nodes that simulate the world."""
    v = scn.sections['landmark_node']
    if len(v['landmark_positions']) != 3 * len(v['landmark_ids']):
        raise ConfigError('landmark_node.landmark_positions',
                          f"needs 3 values per landmark id ({len(v['landmark_ids'])} ids)")
    return xyz_rows(v['landmark_positions'])


# --------------------------------------------------------------------------- the camera path (perception/)
def build_marker_layout(scn: Scenario):
    """Every map landmark and anchor as a square marker: centre = its position, facing marker_facing_point
    (or along marker_normals); map landmarks first, then anchors."""
    from .perception.markers import MarkerLayout, family_size

    s, v = scn.sections[SHARED], scn.sections['landmark_node']
    ids = np.r_[np.asarray(v['landmark_ids'], dtype=np.int64), np.asarray(s['anchor_ids'], dtype=np.int64)]
    n_family = family_size(s['marker_family'])
    bad = [int(i) for i in ids if not 0 <= i < n_family]
    if bad:
        raise ConfigError('landmark_node.landmark_ids', f"ids {bad} are not in {s['marker_family']} "
                          f'(0..{n_family - 1}): every landmark is a marker on the camera path')
    centres = np.vstack((world_landmarks(scn), xyz_rows(s['anchor_positions'])))
    sizes = np.r_[np.full(len(v['landmark_ids']), s['marker_size_m']),
                  np.full(len(s['anchor_ids']), s['anchor_marker_size_m'])]
    normals = xyz_rows(s['marker_normals']) if s['marker_normals'] else None
    try:
        return MarkerLayout.facing(s['marker_family'], ids, centres, sizes, normals, s['marker_facing_point'])
    except ValueError as exc:
        raise ConfigError(f'{SHARED}.marker_facing_point', str(exc)) from None


def marker_sizes(scn: Scenario) -> dict[int, float]:
    """Marker id → printed side: what the detector is told (not where the markers are)."""
    s, v = scn.sections[SHARED], scn.sections['landmark_node']
    sizes = {int(i): float(s['marker_size_m']) for i in v['landmark_ids']}
    sizes.update({int(i): float(s['anchor_marker_size_m']) for i in s['anchor_ids']})
    return sizes


def anchor_landmarks(scn: Scenario) -> tuple[tuple[int, ...], np.ndarray]:
    """The observer's anchors: the calibrated anchor points, or, with landmarks_per_marker = corners on the
    camera path, the four corners of each anchor marker (ids 4·id + c), computed from the calibrated pose."""
    s = scn.sections[SHARED]
    if s['sensor'] == 'camera' and s['landmarks_per_marker'] == 'corners':
        layout = build_marker_layout(scn)
        n_map = len(scn.value('landmark_node', 'landmark_ids'))
        from .perception.markers import corner_ids

        anchors = slice(n_map, None)
        return (tuple(int(i) for i in corner_ids(layout.ids[anchors]).reshape(-1)),
                layout.corners()[anchors].reshape(-1, 3))
    return tuple(s['anchor_ids']), xyz_rows(s['anchor_positions'])


def build_intrinsics(scn: Scenario):
    from .perception.camera_model import CameraIntrinsics, CameraModelError

    c = scn.sections['camera_node']
    w, h = c['image_width'], c['image_height']
    cx = c['cx'] if c['cx'] >= 0 else (w - 1) / 2.0
    cy = c['cy'] if c['cy'] >= 0 else (h - 1) / 2.0
    try:
        return CameraIntrinsics(w, h, c['fx'], c['fy'], cx, cy, tuple(c['distortion']))
    except CameraModelError as exc:
        raise ConfigError('camera_node.fx', str(exc)) from None


def build_simulated_camera(scn: Scenario):
    """The rendering camera (reads the true marker layout): camera_node and the offline loop."""
    from .perception.render import MarkerRenderer, SimulatedCamera

    c = scn.sections['camera_node']
    renderer = MarkerRenderer(build_marker_layout(scn), build_intrinsics(scn), c['background_level'],
                              c['pixel_noise_std'], c['noise_seed'])
    exposure_steps = int(round(c['exposure_s'] / scn.control_dt))
    return SimulatedCamera(renderer, scn.control_dt, exposure_steps, c['blur_samples'],
                           tuple(scn.value('landmark_node', 'occlusion_windows')))


def build_marker_detector(scn: Scenario):
    """The front end (marker_detector_node and the offline loop): ids and sizes, never positions."""
    from .perception.detector import DetectorConfig, MarkerDetector

    d, s = scn.sections['marker_detector_node'], scn.sections[SHARED]
    return MarkerDetector(DetectorConfig(
        family=s['marker_family'], marker_sizes=marker_sizes(scn), landmarks_per_marker=s['landmarks_per_marker'],
        max_reprojection_px=d['max_reprojection_px'], border_margin_px=d['border_margin_px'],
        max_view_angle_deg=d['max_view_angle_deg']))


def build_camera_sensor(scn: Scenario):
    from .perception.camera_sensor import CameraLandmarkSensor

    camera = build_simulated_camera(scn)
    ids, pts = camera.renderer.layout.landmark_points(scn.value(SHARED, 'landmarks_per_marker'))
    return CameraLandmarkSensor(camera, build_marker_detector(scn), camera.renderer.cam, ids, pts)


def build_measurement_delay(scn: Scenario) -> MeasurementDelay:
    """The camera-link latency schedule (fault injection; zero by default)."""
    s = scn.sections[SHARED]
    return MeasurementDelay(s['latency_s'], s['latency_jitter_s'], s['latency_seed'], scn.control_dt,
                            scn.camera_every)


def build_direction_sensor(scn: Scenario) -> DirectionSensor | None:
    """Known directions measured in the camera frame, if the scenario has any (e.g. gravity from an IMU)."""
    d = xyz_rows(scn.sections[SHARED]['directions'])
    if not len(d):
        return None
    if np.any(np.linalg.norm(d, axis=1) == 0):
        raise ConfigError(f'{SHARED}.directions', 'directions must be non-zero vectors')
    v = scn.sections['landmark_node']
    return DirectionSensor(d, v['bearing_noise_rad'], v['seed'] + 1)


def observer_config(scn: Scenario) -> ObserverConfig:
    v = scn.sections['observer_node']
    s = scn.sections[SHARED]
    anchor_ids, anchor_positions = anchor_landmarks(scn)
    return ObserverConfig(
        variant=v['variant'], k_o=v['k_o'], k_map=v['k_map'], normalise_map_weights=v['normalise_map_weights'],
        k_anchor=v['k_anchor'], k_direction=v['k_direction'], anchor_ids=anchor_ids,
        anchor_positions=anchor_positions, directions=_unit_rows(xyz_rows(s['directions'])),
        theta_o=v['theta_o'], delta_fraction=v['delta_fraction'], jump_dwell_s=v['jump_dwell_s'],
        stability_margin=v['stability_margin'],
        flow_step_target=v['flow_step_target'], max_substeps=v['max_substeps'], frame_origin=v['frame_origin'],
        camera_period=1.0 / s['camera_rate_hz'], paper_jump_angle=v['paper_jump_angle'],
        paper_jump_axis=tuple(v['paper_jump_axis']), paper_jump_count=v['paper_jump_count'],
        paper_delta=v['paper_delta'])


def inekf_config(scn: Scenario) -> InekfConfig:
    v = scn.sections['observer_node']
    s = scn.sections[SHARED]
    anchor_ids, anchor_positions = anchor_landmarks(scn)
    return InekfConfig(
        anchor_ids=anchor_ids, anchor_positions=anchor_positions,
        directions=_unit_rows(xyz_rows(s['directions'])), twist_noise_angular=v['inekf_twist_noise_angular'],
        twist_noise_linear=v['inekf_twist_noise_linear'], landmark_noise_m=v['inekf_landmark_noise_m'],
        anchor_noise_m=v['inekf_anchor_noise_m'], direction_noise=v['inekf_direction_noise'],
        initial_rotation_std_rad=v['inekf_initial_rotation_std_rad'],
        initial_position_std_m=v['inekf_initial_position_std_m'], k_map=v['k_map'],
        normalise_map_weights=v['normalise_map_weights'], k_anchor=v['k_anchor'], k_direction=v['k_direction'])


def estimator_config(scn: Scenario) -> ObserverConfig | InekfConfig:
    """The configuration of the estimator ``observer_node.variant`` selects."""
    return inekf_config(scn) if scn.value('observer_node', 'variant') == 'inekf' else observer_config(scn)


def _unit_rows(d: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(d, axis=1, keepdims=True)
    return d / np.where(n > 0, n, 1.0)


def build_observer(scn: Scenario, true_start: tuple[np.ndarray, np.ndarray] | None = None
                   ) -> VslamObserver | InvariantEKF:
    """The estimator ``observer_node.variant`` selects, started at the configured initial estimate (optionally
    relative to the true start pose): the observer of spec §4-§6, or the invariant EKF baseline."""
    v = scn.sections['observer_node']
    r0 = rpy_matrix(v['initial_rpy'])
    p0 = np.asarray(v['initial_position'], dtype=float)
    if v['initial_relative_to_truth']:
        if true_start is None:
            raise ConfigError('observer_node.initial_relative_to_truth', 'needs the true start pose')
        r0, p0 = r0 @ true_start[0], true_start[1] + p0
    if v['variant'] == 'inekf':
        return InvariantEKF(inekf_config(scn), r0, p0)
    return VslamObserver(observer_config(scn), r0, p0)


def build_delayed_correction(scn: Scenario, observer) -> DelayedCorrection:
    """The observer with the pose history that applies late frames at their stamp (spec §12)."""
    v = scn.sections['observer_node']
    return DelayedCorrection(observer, int(math.ceil(v['latency_horizon_s'] / scn.control_dt)),
                             enabled=v['latency_compensation'])


def law_config(scn: Scenario):
    v = scn.sections['controller_node']
    kw = dict(G=tuple(v['G']), kd=tuple(v['kd']), feedforward=v['feedforward'],
              axis=tuple(np.asarray(v['axis']) / np.linalg.norm(v['axis'])), warp_gains=tuple(v['warp_gains']),
              aux_angles=tuple(v['aux_angles']), aux_gamma=v['aux_gamma'], aux_k_theta=v['aux_k_theta'],
              paper_angles=tuple(v['paper_angles']), paper_printed_gradient=v['paper_printed_gradient'])
    if v['delta'] > 0:
        kw['delta'] = v['delta']
    return law_config_for(v['variant'], **kw)


def build_nominal_friction(scn: Scenario, robot: RobotModel) -> Friction:
    """The controller's nominal friction model (its parameters, or the URDF's)."""
    return _friction(robot, 'controller_node', scn.sections['controller_node'])


def build_controller(scn: Scenario, robot: RobotModel, q_start: np.ndarray) -> TaskSpaceController:
    """The controller; the reference starts at the camera pose of ``q_start`` unless reference_xyz/rpy are set."""
    v = scn.sections['controller_node']
    law = TaskSpaceLaw(law_config(scn))
    r0, p0 = robot.camera_pose(q_start)
    if v['reference_xyz']:
        p0 = np.asarray(v['reference_xyz'], dtype=float)
    if v['reference_rpy']:
        r0 = rpy_matrix(v['reference_rpy'])
    traj = SquareTrajectory(r0, p0, v['square_side_m'], v['square_axes'], v['square_start_s'],
                            v['side_duration_s'])
    cfg = ControllerConfig(law=law.cfg, dls_threshold=v['dls_threshold'], dls_lambda_max=v['dls_lambda_max'],
                           startup_hold=v['startup_hold'], hold_release_potential=v['hold_release_potential'],
                           hold_max_s=v['hold_max_s'], hold_bandwidth=v['hold_bandwidth'],
                           estimate_timeout_s=v['estimate_timeout_s'], rehold_potential=v['rehold_potential'],
                           nullspace_stiffness=v['nullspace_stiffness'], nullspace_damping=v['nullspace_damping'],
                           nullspace_posture=v['nullspace_posture'], nullspace_projector=v['nullspace_projector'])
    return TaskSpaceController(robot, law, traj, cfg, build_nominal_friction(scn, robot))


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
        self.robot = build_robot(scn)
        self.sim, self.twist_sensor = build_simulator(scn, self.robot)
        self.camera = build_landmark_sensor(scn)
        self.directions = build_direction_sensor(scn)
        self.observer = build_observer(scn, self.robot.camera_pose(self.sim.q))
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
    from .config import load_scenario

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
    fusion.start(0)
    wall0 = time.perf_counter()
    for k in range(n):
        t = k * dt
        kin = robot.kinematics(sim.q, sim.dq)
        z_meas = twist_sensor.measure(kin.z)
        if every_pose:
            cam.observe(k, kin.R, kin.p)
        if k % every == 0:
            ids, pts = cam.measure(kin.R, kin.p, t)
            dirs = loop.directions.measure(kin.R) if loop.directions is not None else None
            in_flight.append((delay.arrival(k), (k, ids, pts, dirs)))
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
        p_true[k], r_true[k] = kin.p, kin.R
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
