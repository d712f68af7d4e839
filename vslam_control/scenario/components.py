"""From a scenario to typed components: the robot, the plant and its sensors, the camera path, the observer and
the controller. The one place that does it: the offline loop, the nodes and the study all build their parts here,
so a lockstep ROS run and the offline loop are made of the very same objects.
"""

from __future__ import annotations

import math

import numpy as np

from vslam_control.contract.topics import topics_for
from vslam_control.errors import ConfigError, first_line
from vslam_control.method.control_laws import TaskSpaceLaw
from vslam_control.method.controller import ControllerConfig, TaskSpaceController
from vslam_control.method.inekf import InekfConfig, InvariantEKF
from vslam_control.method.law_config import law_config_for
from vslam_control.method.lie import rpy_matrix
from vslam_control.method.observer import ObserverConfig, VslamObserver
from vslam_control.method.robot import Friction, RobotModel
from vslam_control.method.trajectory import CalibrationTrajectory, SquareTrajectory
from vslam_control.scenario.schema import SHARED, Scenario, xyz_rows
from vslam_control.world.arm_clock import JointStateLayout, UpdateSchedule
from vslam_control.world.latency import DelayedCorrection
from vslam_control.world.plant import ArmSimulator
from vslam_control.world.sensors import (
    DirectionSensor,
    LandmarkSensor,
    LandmarkSensorConfig,
    MeasurementDelay,
    TwistSensor,
    TwistSensorConfig,
)


def command_watchdog_on(scn: Scenario, mode: str) -> bool:
    """Does the pipeline of ``scn`` in ``mode`` run the command watchdog? /**.command_watchdog, in realtime only: a
    lockstep simulator waits for the answer to each step, and a hold sent after a timeout would be taken as one."""
    return bool(scn.sections[SHARED]['command_watchdog']) and mode == 'realtime'


def pipeline_topics(scn: Scenario, mode: str):
    """The topic table (contract/topics.py: topics_for) of the pipeline of ``scn`` in ``mode``."""
    shared = scn.sections[SHARED]
    return topics_for(shared['sensor'], shared['command_interface'], shared['twist_source'],
                      command_watchdog_on(scn, mode))


# --------------------------------------------------------------------------- the simulated world's truth
def _whole_steps(scn: Scenario, param: str, offset: float) -> int:
    steps = offset / scn.control_dt
    if offset < 0 or abs(steps - round(steps)) > 1e-6:
        raise ConfigError(param, f'{offset:g} s must be a whole number of control steps ({scn.control_dt:g} s) >= 0 '
                          'in lockstep and offline runs (a frame cannot show the future; realtime takes any value)')
    return int(round(steps))


def camera_offset_steps(scn: Scenario) -> int:
    """/**.camera_clock_offset_s in control steps: the lockstep and offline camera's frame of step k shows the
    pose of step k minus this (ConfigError unless it is a whole number of steps >= 0)."""
    return _whole_steps(scn, f'{SHARED}.camera_clock_offset_s', scn.sections[SHARED]['camera_clock_offset_s'])


def told_camera_offset_steps(scn: Scenario) -> int:
    """observer_node.camera_time_offset_s in control steps (what the observer is told of the camera's clock, e.g.
    by vslam_calibrate mount): in lockstep and offline runs the frame stamped at step k is applied as the exposure
    of step k minus this. A calibrated offset is rounded to the nearest step (frames are applied at steps); one that
    rounds below 0 (a frame from the future) is a ConfigError."""
    offset = scn.sections['observer_node']['camera_time_offset_s']
    steps = int(round(offset / scn.control_dt))
    if steps < 0:
        raise ConfigError('observer_node.camera_time_offset_s', f'{offset:g} s: lockstep and offline runs take '
                          'offsets >= 0 (a frame stamped t cannot show the world after t; realtime takes any value)')
    return steps


def true_mount(scn: Scenario) -> tuple[list[float], list[float]]:
    """The simulated world's camera mount (xyz, rpy): simulator_node.true_camera_xyz/rpy, or the told one."""
    s, v = scn.sections[SHARED], scn.sections['simulator_node']
    return (list(v['true_camera_xyz'] or s['camera_xyz']), list(v['true_camera_rpy'] or s['camera_rpy']))


def mount_error(scn: Scenario) -> bool:
    """Whether the simulated world's camera mount differs from the told one."""
    s = scn.sections[SHARED]
    return true_mount(scn) != (list(s['camera_xyz']), list(s['camera_rpy']))


# --------------------------------------------------------------------------- builders (shared with the nodes)
def build_robot(scn: Scenario, world: bool = False) -> RobotModel:
    """The robot model of the scenario, with ``/**.joints`` checked against it (command_joints). ``world``: the
    simulated world's, its camera frame at the true mount (simulator_node.true_camera_xyz/rpy); otherwise the told
    mount (/**.camera_xyz/rpy), what the observer and the controller know. The mount is a frame, not a body: the
    dynamics of the two are the same."""
    s = scn.sections[SHARED]
    path = scn.resolve(s['robot_file'])
    xyz, rpy = true_mount(scn) if world else (s['camera_xyz'], s['camera_rpy'])
    where = 'simulator_node.true_camera_rpy' if world and mount_error(scn) else f'{SHARED}.camera_rpy'
    try:
        robot = RobotModel(path, s['ee_frame'], xyz, rpy, s['camera_frame'],
                           velocity_scale=scn.value('simulator_node', 'friction_velocity_scale'),
                           locked_joints=s['locked_joints'], locked_positions=s['locked_positions'],
                           base_frame=s['base_frame'])
    except ConfigError as exc:
        param = where if exc.param in ('camera_xyz', 'camera_rpy') else f'{SHARED}.{exc.param}'
        raise ConfigError(param, exc.message) from None
    command_joints(scn, robot)
    return robot


def build_world_robot(scn: Scenario, told: RobotModel) -> RobotModel:
    """The simulated world's robot model (build_robot with ``world``): ``told`` itself when the true mount is the
    told one (the very same object, so nothing changes), else a model with the camera frame at the true mount."""
    return build_robot(scn, world=True) if mount_error(scn) else told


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
    """The plant of ``simulator_node.plant`` (Pinocchio's RK4 or MuJoCo, checked at load) and the velocity sensor.
    ``robot``: the simulated world's (build_world_robot): MuJoCo's camera site is put at the true mount."""
    v = scn.sections['simulator_node']
    q0 = _joint_vector(robot, 'simulator_node', 'q0', v['q0'])
    if np.any(q0 < robot.q_lower) or np.any(q0 > robot.q_upper):
        raise ConfigError('simulator_node.q0', f'outside the joint limits [{robot.q_lower}, {robot.q_upper}]')
    dq0 = _joint_vector(robot, 'simulator_node', 'dq0', v['dq0'], default=0.0)
    window = tuple(v['torque_fault_window']) if v['torque_fault_window'] else None
    friction = _friction(robot, 'simulator_node', v)
    mismatch_keys = ('mujoco_payload_fraction', 'mujoco_dry_friction', 'mujoco_armature')
    if v['plant'] == 'mujoco':
        # imported here: mujoco loads its OpenGL backend (MUJOCO_GL) on import, which the Pinocchio plant never needs
        mujoco_plant = import_mujoco('simulator_node.plant', 'vslam_control.world.mujoco_plant')
        s = scn.sections[SHARED]
        mismatch = mujoco_plant.ModelMismatch(v['mujoco_payload_fraction'], v['mujoco_dry_friction'],
                                              tuple(v['mujoco_armature']))
        sim = mujoco_plant.MujocoArmSimulator(
            robot, friction, q0, dq0, scn.control_dt, v['torque_limit_scale'], window,
            urdf_path=scn.resolve(s['robot_file']), integrator=v['mujoco_integrator'], ee_frame=s['ee_frame'],
            camera_xyz=true_mount(scn)[0], camera_rpy=true_mount(scn)[1], mismatch=mismatch)
    else:
        if any(v[k] for k in mismatch_keys):
            key = next(k for k in mismatch_keys if v[k])
            raise ConfigError(f'simulator_node.{key}', 'a model mismatch of the MuJoCo plant: set '
                              'simulator_node.plant to mujoco')
        sim = ArmSimulator(robot, friction, q0, dq0, scn.control_dt, v['torque_limit_scale'], window)
    sensor = TwistSensor(TwistSensorConfig(v['twist_noise_angular'], v['twist_noise_linear'],
                                           tuple(v['twist_bias_angular']), tuple(v['twist_bias_linear']), v['seed']))
    return sim, sensor


def import_mujoco(param: str, module: str):
    """``module`` (one of the MuJoCo modules of world/), or a one-line ConfigError naming ``param`` and MUJOCO_GL:
    mujoco fails on import when MUJOCO_GL names a backend it does not have."""
    import importlib
    import os

    try:
        return importlib.import_module(module)
    except Exception as exc:
        raise ConfigError(param, f"mujoco cannot be imported (MUJOCO_GL={os.environ.get('MUJOCO_GL', '')!r}: "
                          f'{first_line(exc)}); set MUJOCO_GL=egl (Mesa EGL) or osmesa, or unset it') from None


def build_arm_clock(scn: Scenario, robot: RobotModel) -> tuple[UpdateSchedule, JointStateLayout]:
    """The rehearsed ros2_control arm's update times and joint-state layout (simulator_node, arm_clock wall)."""
    v = scn.sections['simulator_node']
    schedule = UpdateSchedule(scn.control_dt, v['update_jitter_s'], v['late_update_fraction'], v['late_update_s'],
                              v['update_seed'])
    try:
        layout = JointStateLayout(robot.joint_names, v['extra_joints'], v['shuffle_joints'], v['nan_efforts'],
                                  v['update_seed'])
    except ValueError as exc:
        raise ConfigError('simulator_node.extra_joints', str(exc)) from None
    return schedule, layout


def build_landmark_sensor(scn: Scenario):
    """The landmark sensor of ``/**.sensor``: the ideal one (true points) or the camera (render + detect)."""
    if scn.value(SHARED, 'sensor') == 'camera':
        return build_camera_sensor(scn)
    v = scn.sections['landmark_node']
    s = scn.sections[SHARED]
    ids = np.r_[np.asarray(v['landmark_ids'], dtype=np.int64), np.asarray(s['anchor_ids'], dtype=np.int64)]
    pos = np.vstack((world_landmarks(scn), world_anchors(scn)))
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


def world_anchors(scn: Scenario) -> np.ndarray:
    """The simulated world's anchor positions (n,3): landmark_node.true_anchor_positions, or the told ones."""
    v, s = scn.sections['landmark_node'], scn.sections[SHARED]
    return xyz_rows(v['true_anchor_positions'] or s['anchor_positions'])


# --------------------------------------------------------------------------- the camera path (perception/)
def build_marker_layout(scn: Scenario, world: bool = False):
    """Every map landmark and anchor as a square marker: centre = its position, facing marker_facing_point
    (or along marker_normals); map landmarks first, then anchors. ``world``: the anchors where the simulated
    world has them (true_anchor_positions: what the camera renders), else where the observer is told they are."""
    from vslam_control.perception.markers import MarkerLayout, family_size

    s, v = scn.sections[SHARED], scn.sections['landmark_node']
    ids = np.r_[np.asarray(v['landmark_ids'], dtype=np.int64), np.asarray(s['anchor_ids'], dtype=np.int64)]
    n_family = family_size(s['marker_family'])
    bad = [int(i) for i in ids if not 0 <= i < n_family]
    if bad:
        raise ConfigError('landmark_node.landmark_ids', f"ids {bad} are not in {s['marker_family']} "
                          f'(0..{n_family - 1}): every landmark is a marker on the camera path')
    centres = np.vstack((world_landmarks(scn), world_anchors(scn) if world else xyz_rows(s['anchor_positions'])))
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
        from vslam_control.perception.markers import corner_ids

        anchors = slice(n_map, None)
        return (tuple(int(i) for i in corner_ids(layout.ids[anchors]).reshape(-1)),
                layout.corners()[anchors].reshape(-1, 3))
    return tuple(s['anchor_ids']), xyz_rows(s['anchor_positions'])


def build_intrinsics(scn: Scenario):
    from vslam_control.perception.camera_model import CameraIntrinsics, CameraModelError

    c = scn.sections['camera_node']
    w, h = c['image_width'], c['image_height']
    cx = c['cx'] if c['cx'] >= 0 else (w - 1) / 2.0
    cy = c['cy'] if c['cy'] >= 0 else (h - 1) / 2.0
    try:
        return CameraIntrinsics(w, h, c['fx'], c['fy'], cx, cy, tuple(c['distortion']))
    except CameraModelError as exc:
        raise ConfigError('camera_node.fx', str(exc)) from None


def camera_renderer(scn: Scenario) -> str:
    """``camera_node.renderer`` resolved: package or mujoco (auto: mujoco on the MuJoCo plant)."""
    name = scn.value('camera_node', 'renderer')
    if name == 'auto':
        return 'mujoco' if scn.value('simulator_node', 'plant') == 'mujoco' else 'package'
    return name


def build_simulated_camera(scn: Scenario):
    """The rendering camera (reads the true marker layout): camera_node and the offline loop. The images are drawn
    by the package's renderer or by MuJoCo's (camera_renderer), behind the same interface."""
    from vslam_control.perception.render import MarkerRenderer, SimulatedCamera

    c = scn.sections['camera_node']
    kind = MarkerRenderer
    if camera_renderer(scn) == 'mujoco':
        kind = import_mujoco('camera_node.renderer', 'vslam_control.world.mujoco_camera').MujocoMarkerRenderer
    renderer = kind(build_marker_layout(scn, world=True), build_intrinsics(scn), c['background_level'],
                    c['pixel_noise_std'], c['noise_seed'])
    exposure_steps = int(round(c['exposure_s'] / scn.control_dt))
    return SimulatedCamera(renderer, scn.control_dt, exposure_steps, c['blur_samples'],
                           tuple(scn.value('landmark_node', 'occlusion_windows')))


def build_marker_detector(scn: Scenario):
    """The front end (marker_detector_node and the offline loop): ids and sizes, never positions."""
    from vslam_control.perception.detector import DetectorConfig, MarkerDetector

    d, s = scn.sections['marker_detector_node'], scn.sections[SHARED]
    return MarkerDetector(DetectorConfig(
        family=s['marker_family'], marker_sizes=marker_sizes(scn), landmarks_per_marker=s['landmarks_per_marker'],
        max_reprojection_px=d['max_reprojection_px'], border_margin_px=d['border_margin_px'],
        max_view_angle_deg=d['max_view_angle_deg']))


def build_camera_sensor(scn: Scenario):
    from vslam_control.perception.camera_sensor import CameraLandmarkSensor

    camera = build_simulated_camera(scn)
    ids, pts = camera.renderer.layout.landmark_points(scn.value(SHARED, 'landmarks_per_marker'))
    return CameraLandmarkSensor(camera, build_marker_detector(scn), camera.renderer.cam, ids, pts)


def build_measurement_delay(scn: Scenario) -> MeasurementDelay:
    """The camera-link latency schedule (fault injection; zero by default)."""
    s = scn.sections[SHARED]
    return MeasurementDelay(s['latency_s'], s['latency_jitter_s'], s['latency_seed'], scn.control_dt,
                            scn.camera_steps_nominal)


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


def build_delayed_correction(scn: Scenario, observer, tick_s: float | None = None) -> DelayedCorrection:
    """The observer with the pose history that applies late frames at their stamp (spec §12); stamps in control
    steps, or (``tick_s``: realtime, 1e-9) in that many seconds each."""
    v = scn.sections['observer_node']
    horizon = int(math.ceil(v['latency_horizon_s'] / scn.control_dt))
    if tick_s is None:             # lockstep and offline: a frame told m steps older is m steps later
        horizon += told_camera_offset_steps(scn)
    return DelayedCorrection(observer, horizon, enabled=v['latency_compensation'],
                             tick_s=scn.control_dt if tick_s is None else tick_s)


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


def build_trajectory(scn: Scenario, r0: np.ndarray, p0: np.ndarray):
    """The reference of ``controller_node.trajectory`` from the pose (r0, p0): the square or the calibration motion."""
    v = scn.sections['controller_node']
    if v['trajectory'] == 'calibration':
        return CalibrationTrajectory(r0, p0, v['calibration_poses'], math.radians(v['calibration_rotation_deg']),
                                     v['calibration_translation_m'], v['calibration_start_s'],
                                     v['calibration_move_s'], v['calibration_dwell_s'])
    return SquareTrajectory(r0, p0, v['square_side_m'], v['square_axes'], v['square_start_s'], v['side_duration_s'])


def build_controller(scn: Scenario, robot: RobotModel, q_start: np.ndarray) -> TaskSpaceController:
    """The controller; the reference starts at the camera pose of ``q_start`` unless reference_xyz/rpy are set."""
    v = scn.sections['controller_node']
    law = TaskSpaceLaw(law_config(scn))
    r0, p0 = robot.camera_pose(q_start)
    if v['reference_xyz']:
        p0 = np.asarray(v['reference_xyz'], dtype=float)
    if v['reference_rpy']:
        r0 = rpy_matrix(v['reference_rpy'])
    traj = build_trajectory(scn, r0, p0)
    cfg = ControllerConfig(law=law.cfg, dls_threshold=v['dls_threshold'], dls_lambda_max=v['dls_lambda_max'],
                           startup_hold=v['startup_hold'], hold_release_potential=v['hold_release_potential'],
                           hold_max_s=v['hold_max_s'], hold_bandwidth=v['hold_bandwidth'],
                           estimate_timeout_s=v['estimate_timeout_s'], rehold_potential=v['rehold_potential'],
                           nullspace_stiffness=v['nullspace_stiffness'], nullspace_damping=v['nullspace_damping'],
                           nullspace_posture=v['nullspace_posture'], nullspace_projector=v['nullspace_projector'])
    return TaskSpaceController(robot, law, traj, cfg, build_nominal_friction(scn, robot))
