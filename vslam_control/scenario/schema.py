"""The one configuration schema, shared by the ROS 2 nodes and the offline tools.

A scenario is a ROS 2 parameter file: one ``ros__parameters`` section per node
(``simulator_node``, ``landmark_node``, ``observer_node``, ``controller_node``)
plus a ``/**`` section of parameters every node reads (robot, frames, rates,
anchors). :data:`SCHEMA` declares every parameter once, with type, default,
range and description; nodes declare their ROS parameters from it and the
offline tools validate against it. The file is parsed once, with
``yaml.safe_load``, and every value is checked before anything runs; errors
are :class:`~vslam_control.errors.ConfigError` naming ``section.key``.

The module is over 600 lines because :data:`SCHEMA` is one table of every parameter of every node (about 400
lines of declarations): split by node, the one place a user reads what a key means would become seven.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from vslam_control.contract.topics import COMMAND_INTERFACES, TWIST_SOURCES
from vslam_control.errors import ConfigError
from vslam_control.scenario.files import apply_overlays, read_yaml, resolve_data_file

SHARED = '/**'
NODES = ('simulator_node', 'landmark_node', 'observer_node', 'controller_node', 'camera_node',
         'marker_detector_node', 'command_watchdog_node')
ALIASES = {'shared': SHARED, 'simulator': 'simulator_node', 'landmarks': 'landmark_node',
           'landmark': 'landmark_node', 'observer': 'observer_node', 'controller': 'controller_node',
           'camera': 'camera_node', 'detector': 'marker_detector_node', 'watchdog': 'command_watchdog_node'}
SENSORS = ('ideal', 'camera')
#: marker families (perception/markers.py maps them to OpenCV dictionaries)
MARKER_FAMILIES = ('apriltag_36h11', 'apriltag_25h9', 'apriltag_16h5', 'aruco_4x4_1000', 'aruco_5x5_1000',
                   'aruco_6x6_1000', 'aruco_original')


@dataclass(frozen=True)
class Param:
    """One declared parameter. ``kind`` is one of float, int, bool, str, float[], int[], str[]."""

    name: str
    kind: str
    default: Any
    description: str
    min: float | None = None
    max: float | None = None
    choices: tuple[str, ...] = ()
    length: int | tuple[int, ...] | None = None    # required list length(s); None = any
    multiple_of: int | None = None                 # list length must be a multiple of this


def _p(name, kind, default, description, **kw) -> Param:
    return Param(name, kind, default, description, **kw)


PI = math.pi

SCHEMA: dict[str, tuple[Param, ...]] = {
    SHARED: (
        _p('use_sim_time', 'bool', True, 'all nodes run on the simulator clock (/clock)'),
        _p('robot_file', 'str', 'robots/long_arm.urdf',
           'URDF of the arm; relative paths are looked up beside the scenario file, then in the package share'),
        _p('ee_frame', 'str', 'tool0', 'end-effector (flange) frame of the URDF that carries the camera'),
        # Locked joints (issue 14): pin.buildReducedModel makes them fixed, so q, q0, the torques and the joint
        # states have only the remaining joints (e.g. a gripper's fingers need no values anywhere else).
        _p('locked_joints', 'str[]', [], 'URDF joints held fixed (e.g. gripper fingers): removed from the model, '
           'q0 and every joint vector then have only the other joints'),
        _p('locked_positions', 'float[]', [], 'position of each locked joint [rad or m] (empty: 0 for each, or '
           'the middle of its limits when 0 is outside them)'),
        _p('camera_xyz', 'float[]', [0.0, 0.0, 0.0], 'hand-eye translation of the camera in ee_frame [m]', length=3),
        _p('camera_rpy', 'float[]', [0.0, 0.0, 0.0], 'hand-eye rotation of the camera in ee_frame (URDF rpy) [rad]',
           length=3),
        _p('base_frame', 'str', 'base_link', 'frame_id of base-frame quantities (REP-103)'),
        _p('camera_frame', 'str', 'camera', 'frame_id of camera-frame quantities; added to the model at the mount'),
        _p('control_rate_hz', 'float', 1000.0, 'simulation and control rate', min=10.0, max=20000.0),
        _p('camera_rate_hz', 'float', 100.0, 'camera frame rate; in lockstep and offline runs it must divide the '
           'control rate (realtime: any rate, frames taken by their stamps)',
           min=1.0, max=20000.0),
        _p('anchor_ids', 'int[]', [], 'ids of the anchor landmarks (calibrated fiducials, spec §5.3 F1)'),
        _p('anchor_positions', 'float[]', [], 'calibrated base-frame anchor positions, x y z per anchor [m]',
           multiple_of=3),
        _p('directions', 'float[]', [], 'known base-frame directions measured in the camera frame (e.g. gravity), '
           'x y z per direction', multiple_of=3),
        # Shared because the lockstep observer must know when each frame is due (the landmark node injects it).
        _p('latency_s', 'float', 0.0, 'fault injection: camera frames reach the observer this long after their '
           'stamp [s]', min=0.0, max=0.5),
        _p('latency_jitter_s', 'float', 0.0, 'fault injection: extra latency, uniform in [0, jitter], per frame; '
           'frames stay in order [s]', min=0.0, max=0.5),
        _p('latency_seed', 'int', 3, 'seed of the latency jitter', min=0, max=2**31 - 1),
        # The simulated world's camera clock (issue 27): one meaning in every mode, the frame stamped t shows the world
        # at the arm's time t minus this. realtime: the camera stamps each exposure this far ahead; lockstep and
        # offline: the frame of step k shows the pose of step k − offset/dt (components.camera_offset_steps).
        _p('camera_clock_offset_s', 'float', 0.0, "the simulated camera's true clock minus the arm's: the frame it "
           "stamps t shows the world at the arm's time t minus this (observer_node.camera_time_offset_s is what the "
           'observer is told). realtime: any value; lockstep and offline: a whole number of control steps >= 0 (the '
           'arm before t = 0 is at its start pose) [s]', min=-4e9, max=4e9),
        # The camera path (issue 11): shared because the simulated camera, the detector and the observer (anchor
        # corners) all need the markers' family, sizes and layout rule.
        _p('sensor', 'str', 'ideal', 'ideal: landmark_node measures the true points; camera: camera_node renders '
           'images and marker_detector_node measures the markers in them', choices=SENSORS),
        _p('marker_family', 'str', 'apriltag_36h11', 'fiducial family of every landmark and anchor',
           choices=MARKER_FAMILIES),
        _p('marker_size_m', 'float', 0.3, 'side of the black square of each map-landmark marker [m]',
           min=1e-3, max=10.0),
        _p('anchor_marker_size_m', 'float', 0.3, 'side of the black square of each anchor marker [m]',
           min=1e-3, max=10.0),
        _p('landmarks_per_marker', 'str', 'centre', 'what a marker contributes as landmarks: its centre, or its '
           'four corners (ids 4·id + c)', choices=('centre', 'corners')),
        _p('marker_facing_point', 'float[]', [0.0, 0.0, 1.0], 'markers face this base-frame point unless '
           'marker_normals is given (a board hung to face the robot) [m]', length=3),
        _p('marker_normals', 'float[]', [], 'face normal of each marker, x y z per marker, map landmarks first, '
           'then anchors (empty: face marker_facing_point)', multiple_of=3),
        # Outside participants (issue 13): every node checks who publishes on its inputs (ros/intrusion.py).
        _p('intrusion_detection', 'bool', True, 'treat a publisher on an input topic that is not the topic '
           "table's (or trusted_publishers') node as an intrusion: reported on /diagnostics, safe mode"),
        _p('trusted_publishers', 'str[]', [], "extra allowed publishers, 'TOPIC=NODE' each (fully qualified node "
           "name, e.g. '/camera/image_raw=/my_camera_driver' for a real camera)"),
        # The command interface (issue 15): how the controller's torques reach the arm (contract/topics.py
        # COMMAND_TOPIC).
        _p('command_interface', 'str', 'joint_state', 'joint_state: sensor_msgs/JointState efforts on /effort_command, '
           'stamped with the state they answer; forward_command: std_msgs/Float64MultiArray on '
           "/effort_controller/commands in the order of joints, what ros2_control's forward_command_controller "
           'reads (no stamp)', choices=COMMAND_INTERFACES),
        _p('twist_source', 'str', 'ee_twist', "where the observer takes the camera frame's body twist from: "
           'ee_twist: the velocity sensor on /ee_twist (the simulator has one; its noise and bias apply); '
           'joint_states: J(q)q̇ of /joint_states through the robot model, the code behind the simulator /ee_twist '
           '(a real arm: no /ee_twist needed)', choices=TWIST_SOURCES),
        _p('joints', 'str[]', [], 'the actuated joints in the order of the forward_command array (the joints of the '
           "forward_command_controller in controllers.yaml): every joint of the model exactly once (empty: the "
           "model's order)"),
        # The command watchdog (issue 25, item 4): forward_command_controller has no command timeout.
        _p('command_watchdog', 'bool', False, 'forward_command, realtime: run command_watchdog_node beside the '
           'controller; after command_watchdog_node.command_timeout_s without a command it sends the safe-hold '
           'torque (gravity compensation and damping) on the command topic, as its declared second writer, until '
           'the commands resume (vslam_run starts it; not in lockstep, not --composed)'),
        _p('duplicate_publisher_grace_s', 'float', 5.0, 'a second publisher endpoint with the expected node name '
           '(a restarted node whose old endpoint has not yet timed out) is tolerated this long [s]',
           min=0.0, max=600.0),
        # Realtime processes run as ros2_control's controller_manager runs its loop (ros/realtime_process.py);
        # applied at a realtime node's activation, once per process; what the system refuses is one warning line.
        _p('realtime_priority', 'int', 0, 'realtime mode: SCHED_FIFO priority of the spin thread of each node '
           'process (1-99, controller_manager uses 50; 0: the normal scheduler); its DDS threads run one below, '
           "vslam_run's recorder two below; normal again before the teardown", min=0, max=99),
        _p('realtime_lock_memory', 'bool', False, 'realtime mode: lock the process memory (mlockall), no page '
           'faults inside a cycle'),
        _p('realtime_gc', 'str', 'python', "realtime mode: python: CPython's automatic garbage collection; idle: "
           'frozen after start-up and collected only when the spin loop is idle, never inside a step',
           choices=('python', 'idle')),
        _p('cpu_affinity', 'int[]', [], 'realtime mode: the CPUs each node process may run on (empty: any)'),
    ),
    'simulator_node': (
        _p('q0', 'float[]', [0.0, -0.9, 1.2, 0.0, -0.3, 0.0], 'initial joint positions [rad]'),
        _p('dq0', 'float[]', [], 'initial joint velocities [rad/s] (empty: zero)'),
        _p('duration_s', 'float', 20.0, 'simulated time [s]', min=0.0, max=1e6),
        _p('friction_viscous', 'float[]', [], 'true viscous friction [N m s/rad] (empty: URDF <dynamics damping>)'),
        _p('friction_coulomb', 'float[]', [], 'true Coulomb friction [N m] (empty: URDF <dynamics friction>)'),
        _p('friction_velocity_scale', 'float', 0.05, 'tanh smoothing speed of Coulomb friction [rad/s]',
           min=1e-6, max=10.0),
        _p('twist_noise_angular', 'float', 0.0, 'white noise on the measured angular velocity, std [rad/s]',
           min=0.0, max=10.0),
        _p('twist_noise_linear', 'float', 0.0, 'white noise on the measured linear velocity, std [m/s]',
           min=0.0, max=10.0),
        _p('twist_bias_angular', 'float[]', [0.0, 0.0, 0.0], 'constant bias of the measured angular velocity [rad/s]',
           length=3),
        _p('twist_bias_linear', 'float[]', [0.0, 0.0, 0.0], 'constant bias of the measured linear velocity [m/s]',
           length=3),
        _p('seed', 'int', 1, 'seed of the velocity-sensor noise', min=0, max=2**31 - 1),
        _p('plant', 'str', 'pinocchio', "the simulated arm: pinocchio (RK4 on the controller's own model) or mujoco "
           "(MuJoCo's model of the same URDF, checked against Pinocchio's at load)", choices=('pinocchio', 'mujoco')),
        _p('mujoco_integrator', 'str', 'implicitfast', "plant mujoco: MuJoCo's integrator",
           choices=('implicitfast', 'RK4', 'Euler')),
        # Model error (issue 26): what a real arm has and the controller's model does not, on the MuJoCo plant only.
        _p('mujoco_payload_fraction', 'float', 0.0, 'plant mujoco: a payload on the flange, as a fraction of the '
           'mass the last joint carries (the controller does not know)', min=0.0, max=10.0),
        _p('mujoco_dry_friction', 'bool', False, "plant mujoco: the true Coulomb friction as MuJoCo's frictionloss "
           "(dry friction with stiction) instead of the smooth tanh law the controller models"),
        _p('mujoco_armature', 'float[]', [], 'plant mujoco: reflected rotor inertia per joint [kg m^2], added to '
           "MuJoCo's model only (empty: none)"),
        _p('torque_limit_scale', 'float', 1.0, 'fault injection: the actuators deliver at most this fraction of '
           'the URDF effort limits (the controller does not know)', min=0.0, max=1.0),
        _p('torque_fault_window', 'float[]', [], 'when torque_limit_scale applies [t0 t1] (empty: always) [s]',
           length=(0, 2)),
        # The rehearsal of a real arm (issue 25): what a ros2_control arm sends, in realtime.
        _p('arm_clock', 'str', 'steps', 'realtime stamps of the arm: steps, k·dt from 0 (the simulated clock, '
           "published on /clock); wall: the system clock at each update (epoch ns, what ros2_control's "
           'joint_state_broadcaster stamps), with the update jitter below; no /clock', choices=('steps', 'wall')),
        _p('clock_offset_s', 'float', 0.0, "arm_clock wall: the arm's clock minus this machine's [s]",
           min=-1e6, max=1e6),
        _p('update_jitter_s', 'float', 0.0, 'arm_clock wall: std of the update times about their period [s]',
           min=0.0, max=0.1),
        _p('late_update_fraction', 'float', 0.0, 'arm_clock wall: fraction of updates that come late_update_s late',
           min=0.0, max=1.0),
        _p('late_update_s', 'float', 0.002, 'arm_clock wall: how late those updates come [s]', min=0.0, max=1.0),
        _p('update_seed', 'int', 5, 'seed of the update jitter and of the joint order', min=0, max=2**31 - 1),
        _p('extra_joints', 'str[]', [], '/joint_states also lists these joints (a gripper: position 0, NaN effort)'),
        _p('shuffle_joints', 'bool', False, '/joint_states lists the joints in a seeded order of its own, not the '
           "model's"),
        _p('nan_efforts', 'bool', False, '/joint_states has NaN effort for every joint (no effort state interface)'),
        # The simulated world's truth where it differs from what the nodes are told (issue 27, the calibration
        # rehearsal): the plant, /ground_truth/ee_pose, /ee_twist and the camera's images follow these; the observer
        # and the controller keep /**.camera_xyz and camera_rpy.
        _p('true_camera_xyz', 'float[]', [], "the simulated world's true camera mount translation in ee_frame (empty: "
           '/**.camera_xyz, the told one) [m]', length=(0, 3)),
        _p('true_camera_rpy', 'float[]', [], "the simulated world's true camera mount rotation in ee_frame, URDF rpy "
           '(empty: /**.camera_rpy, the told one) [rad]', length=(0, 3)),
        _p('publish_ee_twist', 'bool', True, 'publish the velocity sensor on /ee_twist (a real arm has none: set '
           'twist_source joint_states)'),
    ),
    'landmark_node': (
        _p('landmark_ids', 'int[]', [], 'ids of the map landmarks (unknown to the observer)'),
        _p('landmark_positions', 'float[]', [], 'true base-frame map landmark positions, x y z per landmark [m]',
           multiple_of=3),
        _p('true_anchor_positions', 'float[]', [], "the simulated world's true base-frame anchor positions, x y z per "
           'anchor, as many as /**.anchor_positions (empty: those, the calibrated ones the observer is told); the '
           'ideal sensor measures them and the camera renders their markers there [m]', multiple_of=3),
        _p('fov_deg', 'float', 90.0, 'full cone angle of the camera field of view about its +z axis [deg]',
           min=1.0, max=360.0),
        _p('min_range_m', 'float', 0.1, 'closest measurable landmark [m]', min=0.0, max=1e3),
        _p('max_range_m', 'float', 10.0, 'farthest measurable landmark [m]', min=0.0, max=1e4),
        _p('range_noise_m', 'float', 0.0, 'range noise std, constant part [m]', min=0.0, max=10.0),
        _p('range_noise_rel', 'float', 0.0, 'range noise std, part proportional to range [-]', min=0.0, max=1.0),
        _p('bearing_noise_rad', 'float', 0.0, 'bearing noise std [rad]', min=0.0, max=1.0),
        _p('dropout_probability', 'float', 0.0, 'probability that one landmark is missing from a frame',
           min=0.0, max=1.0),
        _p('frame_dropout_probability', 'float', 0.0, 'probability that a whole camera frame is lost',
           min=0.0, max=1.0),
        _p('occluder_direction', 'float[]', [0.0, 0.0, 1.0], 'axis of an occluding cone in the camera frame',
           length=3),
        _p('occluder_half_angle_deg', 'float', 0.0, 'half angle of the occluding cone (0: no occluder) [deg]',
           min=0.0, max=180.0),
        _p('occlusion_windows', 'float[]', [], 'time windows [t0 t1 ...] in which every landmark is hidden [s]',
           multiple_of=2),
        _p('seed', 'int', 2, 'seed of the measurement noise and dropouts', min=0, max=2**31 - 1),
    ),
    'camera_node': (
        _p('image_width', 'int', 640, 'image width [px]', min=8, max=16384),
        _p('image_height', 'int', 480, 'image height [px]', min=8, max=16384),
        _p('fx', 'float', 400.0, 'focal length along x [px]', min=1.0, max=1e5),
        _p('fy', 'float', 400.0, 'focal length along y [px]', min=1.0, max=1e5),
        _p('cx', 'float', -1.0, 'principal point x [px] (negative: the image centre)', min=-1.0, max=16384.0),
        _p('cy', 'float', -1.0, 'principal point y [px] (negative: the image centre)', min=-1.0, max=16384.0),
        _p('distortion', 'float[]', [], 'plumb_bob distortion k1 k2 p1 p2 k3 (empty: none)', length=(0, 5)),
        _p('pixel_noise_std', 'float', 0.0, 'white noise on every pixel, std [grey levels]', min=0.0, max=100.0),
        _p('noise_seed', 'int', 4, 'seed of the pixel noise (with the frame step)', min=0, max=2**31 - 1),
        _p('exposure_s', 'float', 0.0, 'exposure time before the stamp: motion blur (0: none) [s]', min=0.0,
           max=0.1),
        _p('blur_samples', 'int', 5, 'poses averaged over the exposure', min=1, max=50),
        _p('background_level', 'float', 110.0, 'grey level of the wall around the markers', min=0.0, max=255.0),
        _p('renderer', 'str', 'auto', "who draws the images: package (perception/render.py), mujoco (MuJoCo's "
           'offscreen renderer, world/mujoco_camera.py: needs MUJOCO_GL=egl or osmesa) or auto (mujoco on '
           'simulator_node.plant mujoco, else package)', choices=('auto', 'package', 'mujoco')),
    ),
    'marker_detector_node': (
        _p('max_reprojection_px', 'float', 1.0, 'drop a marker whose pose reprojects worse than this [px]',
           min=0.0, max=1e3),
        _p('border_margin_px', 'float', 2.0, 'drop a marker with a corner this close to the image border [px]',
           min=0.0, max=1e3),
        _p('max_view_angle_deg', 'float', 75.0, 'drop a marker seen at a grazing angle beyond this [deg]',
           min=0.0, max=90.0),
        _p('debug_image_every', 'int', 0, 'publish /camera/detections every this many frames (0: never)', min=0,
           max=100000),
        _p('input_reliability', 'str', 'reliable', 'QoS reliability of the image subscriptions: best_effort '
           'matches any driver (sensor-data QoS); lockstep needs reliable', choices=('reliable', 'best_effort')),
    ),
    'observer_node': (
        _p('variant', 'str', 'hybrid', 'hybrid (spec §6), continuous (no jumps), paper (eq. 20 as printed) or '
           'inekf (the right-invariant EKF baseline, inekf.py)', choices=('hybrid', 'continuous', 'paper', 'inekf')),
        _p('k_o', 'float', 5.0, 'scalar observer gain k_o (spec §4, C4)', min=0.0, max=1e6),
        _p('k_map', 'float', 20.0, 'total weight of the map landmarks, split over the visible ones (spec §9)',
           min=0.0, max=1e6),
        _p('normalise_map_weights', 'bool', True, 'k_i = k_map / n_visible (true) or k_i = k_map (false)'),
        _p('k_anchor', 'float', 5.0, 'weight of each anchor (spec §9)', min=0.0, max=1e6),
        _p('k_direction', 'float', 1.0, 'weight of each known direction', min=0.0, max=1e6),
        _p('theta_o', 'float', 2 * PI / 3, 'rotation angle of the jump candidates (spec §6)', min=0.0, max=PI),
        _p('delta_fraction', 'float', 0.5, 'jump threshold δ_o as a fraction of the gap bound (spec §6)',
           min=0.0, max=1.0),
        _p('jump_dwell_s', 'float', 0.1, 'after the visible anchor set changes, the observer does not jump until the '
           'set has been unchanged this long (bounds the jumps when anchors flicker at the edge of the view) [s]',
           min=0.0, max=1e3),
        _p('frame_origin', 'str', 'anchor_centroid', 'origin of the frame the correction is computed in',
           choices=('anchor_centroid', 'base')),
        _p('stability_margin', 'float', 1.0, 'bound on h·k_o·ρ per exact step (spec §4)', min=0.0, max=2.0),
        _p('flow_step_target', 'float', 0.5, 'h·k_o·ρ aimed for per flow sub-step', min=0.0, max=2.0),
        _p('max_substeps', 'int', 50, 'most exact flow steps per camera frame', min=1, max=10000),
        _p('latency_compensation', 'bool', True, 'apply a late frame at its stamp and carry the correction to '
           'now (exact, spec §12); false: correct the current estimate (the latency error stays)'),
        _p('camera_time_offset_s', 'float', 0.0, "the camera's clock minus the arm's; a frame stamped t on the "
           "camera's clock was exposed at t minus this on the arm's (a driver stamping the host receive time: its mean "
           'latency; a camera on its boot clock: about minus the epoch; lockstep and offline: >= 0, rounded to the '
           'control step) [s]', min=-4e9, max=4e9),
        _p('latency_horizon_s', 'float', 0.25, 'how far back poses are kept for late frames [s]', min=0.0, max=10.0),
        _p('initial_position', 'float[]', [3.6, 1.0, 0.0], 'initial position estimate p̂(0) [m]', length=3),
        _p('initial_rpy', 'float[]', [0.0, 0.0, 0.0], 'initial attitude estimate R̂(0) (rpy, base frame) [rad]',
           length=3),
        _p('initial_relative_to_truth', 'bool', False,
           'treat initial_position / initial_rpy as an error added to the true start pose'),
        _p('paper_jump_angle', 'float', PI / 2, 'paper variant: θ of the candidates Rot(qθ, ℓ)', min=0.0, max=2 * PI),
        _p('paper_jump_axis', 'float[]', [0.0, 0.0, 1.0], 'paper variant: ℓ', length=3),
        _p('paper_jump_count', 'int', 3, 'paper variant: number of candidates q = 1..N', min=1, max=100),
        _p('paper_delta', 'float', 1.0, 'paper variant: jump threshold δ', min=0.0, max=1e9),
        # inekf_* defaults: the InEKF at its best on the study's seeded draws, docs/study/inekf_sweep.json (page
        # docs/inekf_sweep.md), made by `.venv/bin/python bench/inekf_sweep.py --runs 12 --noisy-runs 15
        # --confirm-runs 40 --confirm-noisy-runs 15` (rule and grids in the record). The initial covariance has no
        # effect (0.1-10 rad x 0.1-10 m: the first anchor update collapses P whatever it was); what matters is
        # trusting the anchors over the self-initialised map (landmark 0.1 m) and forgetting fast (twist 0.5,
        # which also absorbs the unmodelled velocity bias). Noise-free, estimate converged 5 % -> 100 %;
        # realistic, median steady RMS tracking 20.9 -> 1.3 mm (old: twist 0.05, landmark 0.003).
        _p('inekf_twist_noise_angular', 'float', 0.5, 'inekf: assumed std of the measured ω per control sample '
           '[rad/s]', min=0.0, max=10.0),
        _p('inekf_twist_noise_linear', 'float', 0.5, 'inekf: assumed std of the measured v per control sample '
           '[m/s]', min=0.0, max=10.0),
        _p('inekf_landmark_noise_m', 'float', 0.1, 'inekf: assumed std per axis of a landmark measurement [m]',
           min=1e-9, max=10.0),
        _p('inekf_anchor_noise_m', 'float', 0.003, 'inekf: assumed std per axis of an anchor measurement [m]',
           min=1e-9, max=10.0),
        _p('inekf_direction_noise', 'float', 0.01, 'inekf: assumed std per axis of a direction measurement',
           min=1e-9, max=10.0),
        _p('inekf_initial_rotation_std_rad', 'float', 1.0, 'inekf: initial attitude std [rad]', min=1e-9, max=10.0),
        _p('inekf_initial_position_std_m', 'float', 1.0, 'inekf: initial position std [m]', min=1e-9, max=1e3),
    ),
    'command_watchdog_node': (
        _p('command_timeout_s', 'float', 0.1, 'hold the arm when no command has come for this long (wall clock) '
           'once the first has [s]', min=1e-3, max=60.0),
    ),
    'controller_node': (
        _p('variant', 'str', 'warped', 'warped (spec §7.3), auxiliary (§7.4), smooth, or paper (eq. 21-24)',
           choices=('warped', 'auxiliary', 'smooth', 'paper')),
        _p('G', 'float[]', [40.0, 50.0, 60.0, 100.0], 'potential gain G: 4 values (diagonal) or 16 (row-major)',
           length=(4, 16)),
        _p('kd', 'float[]', [20.0] * 6, 'damping K_d: 1 value or the 6 diagonal entries ([ω; v] order)',
           length=(1, 6)),
        _p('feedforward', 'bool', True, 'the feedforward terms of spec §7.2 (C8); the paper has none'),
        _p('axis', 'float[]', [1.0, 1.0, 1.0], 'warping / auxiliary axis u in the eigen-basis of G₁', length=3),
        _p('warp_gains', 'float[]', [0.005, -0.005], 'warped modes k_h (spec §7.3)'),
        _p('delta', 'float', 0.0, 'controller hysteresis δ (0: the variant default: warped 10, auxiliary 8, '
           'paper 0.2·mean eig G₁)', min=0.0, max=1e9),
        _p('aux_angles', 'float[]', [0.0, 2 * PI / 3, -2 * PI / 3], 'auxiliary jump set Θ (spec §7.4)'),
        _p('aux_gamma', 'float', 5.0, 'auxiliary penalty γ', min=0.0, max=1e6),
        _p('aux_k_theta', 'float', 1.0, 'auxiliary flow gain k_θ', min=0.0, max=1e6),
        _p('paper_angles', 'float[]', [-PI / 2, -PI / 3, -PI / 6, 0.0, PI / 6, PI / 3, PI / 2],
           'paper variant: finite θ_h grid in Ξ = [-π/2, π/2]'),
        _p('paper_printed_gradient', 'bool', False, 'paper variant: apply the printed AD^-T factor of eq. 22 (C6)'),
        _p('dls_threshold', 'float', 0.05, 'smallest singular value of J below which damping starts', min=0.0,
           max=1e3),
        _p('dls_lambda_max', 'float', 0.05, 'largest damped-least-squares damping λ', min=0.0, max=1e3),
        # Null-space posture task (spec §8, issue 14): only for arms with more than 6 joints; a 6-joint arm has no
        # null space and its torques do not change (the task is skipped, not multiplied by a zero projector).
        _p('nullspace_stiffness', 'float', 25.0, 'redundant arms: stiffness k_p of the joint posture task '
           'q̈₀ = k_p(q_posture − q) − k_d q̇, projected into the null space of J [1/s²] (0 with damping 0: off)',
           min=0.0, max=1e6),
        _p('nullspace_damping', 'float', -1.0, 'redundant arms: damping k_d of the posture task [1/s] '
           '(negative: 2√nullspace_stiffness, critical damping)', min=-1.0, max=1e6),
        _p('nullspace_posture', 'str', 'start', 'redundant arms: posture target: the joint configuration at the '
           "controller's first step, or the centre of the joint limits", choices=('start', 'centre')),
        _p('nullspace_projector', 'str', 'damped', 'redundant arms: damped: N = I − J⁺J with the damped '
           'least-squares J⁺ (Euclidean); dynamic: N = I − J̄J with the dynamically consistent J̄ = M⁻¹Jᵀ(JM⁻¹Jᵀ)⁻¹ '
           '(the posture then minimises an M-weighted error: unsuitable when joint inertias differ by orders of '
           'magnitude, as on long_arm_7dof; see README)', choices=('damped', 'dynamic')),
        _p('friction_viscous', 'float[]', [], 'nominal viscous friction (empty: the URDF values)'),
        _p('friction_coulomb', 'float[]', [], 'nominal Coulomb friction (empty: the URDF values)'),
        _p('friction_velocity_scale', 'float', 0.05, 'tanh smoothing speed of the nominal Coulomb model [rad/s]',
           min=1e-6, max=10.0),
        _p('startup_hold', 'bool', True, 'hold the start joint pose until the observer has converged'),
        _p('hold_release_potential', 'float', 1e-6, 'release the hold when the observer potential U falls below',
           min=0.0, max=1e9),
        _p('hold_max_s', 'float', 15.0, 'release the hold after this time whatever U is [s]', min=0.0, max=1e6),
        _p('rehold_potential', 'float', 0.1, 'after release, hold again (at the current pose) when the observer '
           'potential U rises above this, e.g. after an observer restart (0: never)', min=0.0, max=1e9),
        _p('hold_bandwidth', 'float', 5.0, 'natural frequency of the joint-space hold [rad/s]', min=0.0, max=1e3),
        _p('estimate_timeout_s', 'float', 0.05, 'safe mode (gravity compensation + joint damping) when the pose '
           'estimate is older than this [s]', min=0.0, max=1e6),
        _p('delay_compensation', 'bool', True, 'realtime: carry an older pose estimate to the step of the joint '
           'state and predict the state to the step at which the torque will act (command_delay.py)'),
        _p('delay_max_steps', 'int', 20, 'realtime: predict the state at most this many control steps ahead',
           min=0, max=1000),
        _p('reference_xyz', 'float[]', [], 'start corner of the square in the base frame (empty: start pose) [m]',
           length=(0, 3)),
        _p('reference_rpy', 'float[]', [], 'orientation of the reference (empty: start orientation) [rad]',
           length=(0, 3)),
        _p('square_side_m', 'float', 0.5, 'side of the square [m]', min=0.0, max=100.0),
        _p('square_axes', 'str', 'yz', 'base-frame axes spanning the square plane, first side along the first',
           choices=('xy', 'yx', 'xz', 'zx', 'yz', 'zy')),
        _p('square_start_s', 'float', 8.0, 'time the square starts [s]', min=0.0, max=1e6),
        _p('side_duration_s', 'float', 2.5, 'time per side; quintic time law, zero velocity at corners [s]',
           min=1e-3, max=1e6),
        # The calibration motion (issue 27): what vslam_calibrate's recordings are made of (config/calibration.yaml).
        _p('trajectory', 'str', 'square', "the reference: square (the paper's task, square_* keys) or calibration "
           '(the camera turned about well-spread axes at its start position, a pose held after each move, '
           'calibration_* keys; method/trajectory.py CalibrationTrajectory)', choices=('square', 'calibration')),
        _p('calibration_poses', 'int', 12, 'trajectory calibration: poses visited before the return to the start '
           '(each camera axis both ways first, then the two- and three-axis diagonals)', min=1, max=26),
        _p('calibration_rotation_deg', 'float', 15.0, 'trajectory calibration: rotation of each pose from the '
           'start [deg]', min=0.0, max=60.0),
        _p('calibration_translation_m', 'float', 0.03, 'trajectory calibration: shift of each pose from the start '
           'in the start camera frame (sideways, vertical, along the optical axis, in turn) [m]', min=0.0,
           max=1.0),
        _p('calibration_start_s', 'float', 8.0, 'trajectory calibration: time the motion starts [s]', min=0.0,
           max=1e6),
        _p('calibration_move_s', 'float', 2.0, 'trajectory calibration: time of each move; quintic time law, at '
           'rest at both ends [s]', min=1e-3, max=1e6),
        _p('calibration_dwell_s', 'float', 1.0, 'trajectory calibration: time each pose is held [s]', min=0.0,
           max=1e6),
    ),
}


#: parameters a node declares from another node's section, under the same names (vslam_run copies them into the
#: node's own section of the parameter file): the simulated camera renders the landmarks of the world, the
#: detector is told which marker ids exist (not where they are).
BORROWED: dict[str, dict[str, tuple[str, ...]]] = {
    'camera_node': {'landmark_node': ('landmark_ids', 'landmark_positions', 'occlusion_windows',
                                      'true_anchor_positions'),
                    # renderer auto follows the plant
                    'simulator_node': ('plant',)},
    'marker_detector_node': {'landmark_node': ('landmark_ids',)},
    # the watchdog holds the arm with the controller's own safe torque
    'command_watchdog_node': {'controller_node': ('hold_bandwidth',)},
}


def _index() -> dict[str, dict[str, Param]]:
    return {section: {p.name: p for p in params} for section, params in SCHEMA.items()}


_PARAMS = _index()


def _check_value(section: str, p: Param, value: Any) -> Any:
    where = f'{section}.{p.name}'
    if p.kind.endswith('[]'):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(where, f'must be a list of {p.kind[:-2]} (got {type(value).__name__} {value!r})')
        item = p.kind[:-2]
        out = [_check_scalar(where, item, v, p) for v in value]
        if p.length is not None:
            allowed = p.length if isinstance(p.length, tuple) else (p.length,)
            if len(out) not in allowed:
                raise ConfigError(where, f"must have {' or '.join(map(str, allowed))} values (got {len(out)})")
        if p.multiple_of and len(out) % p.multiple_of:
            raise ConfigError(where, f'must have a multiple of {p.multiple_of} values (got {len(out)})')
        return out
    return _check_scalar(where, p.kind, value, p)


_FLOAT_RE = re.compile(r'[-+]?(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?')


def _check_scalar(where: str, kind: str, value: Any, p: Param) -> Any:
    if kind == 'bool':
        if not isinstance(value, bool):
            raise ConfigError(where, f'must be true or false (got {value!r})')
        return value
    if kind == 'str':
        if not isinstance(value, str):
            raise ConfigError(where, f'must be a string (got {value!r})')
        if p.choices and value not in p.choices:
            raise ConfigError(where, f"unknown value '{value}' (choose one of {', '.join(p.choices)})")
        return value
    if isinstance(value, str) and _FLOAT_RE.fullmatch(value.strip()):
        value = float(value)        # PyYAML (YAML 1.1) reads 1e-4 as a string; ROS reads it as a double
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(where, f'must be a number (got {value!r})')
    if kind == 'int':
        if isinstance(value, float) and not value.is_integer():
            raise ConfigError(where, f'must be an integer (got {value!r})')
        value = int(value)
    else:
        value = float(value)
        if not math.isfinite(value):
            raise ConfigError(where, f'must be finite (got {value!r})')
    if not p.kind.endswith('[]'):
        if p.min is not None and value < p.min:
            raise ConfigError(where, f'must be >= {p.min} (got {value})')
        if p.max is not None and value > p.max:
            raise ConfigError(where, f'must be <= {p.max} (got {value})')
    return value


def validate_section(section: str, values: dict[str, Any]) -> dict[str, Any]:
    """Fill defaults and check types/ranges of one section; unknown keys are errors (they are usually typos)."""
    params = _PARAMS[section]
    out: dict[str, Any] = {}
    for key in values:
        if key not in params:
            raise ConfigError(f'{section}.{key}', f"unknown parameter (known: {', '.join(sorted(params))})")
    for name, p in params.items():
        out[name] = _check_value(section, p, values[name]) if name in values else copy_value(p.default)
    return out


def copy_value(value: Any) -> Any:
    """A list copied (a default never shared; yaml writes a copy out, never an alias, which rcl refuses)."""
    return list(value) if isinstance(value, list) else value


@dataclass
class Scenario:
    """A parsed and validated scenario: one dict per section, plus where it came from."""

    name: str
    path: Path | None
    sections: dict[str, dict[str, Any]] = field(default_factory=dict)

    def get(self, node: str) -> dict[str, Any]:
        """A node's parameters: the shared ones plus its own."""
        return {**self.sections[SHARED], **self.sections[node]}

    def value(self, section: str, key: str) -> Any:
        return self.sections[section][key]

    @property
    def control_dt(self) -> float:
        return 1.0 / self.sections[SHARED]['control_rate_hz']

    @property
    def camera_divides(self) -> bool:
        """Whether the camera rate divides the control rate into whole steps (the grid of lockstep and offline
        runs; realtime takes frames at any rate, by their stamps)."""
        s = self.sections[SHARED]
        ratio = s['control_rate_hz'] / s['camera_rate_hz']
        return abs(ratio - round(ratio)) <= 1e-9 and round(ratio) >= 1

    @property
    def camera_every(self) -> int:
        """Control steps per camera frame: the step grid of lockstep and offline runs (ConfigError if the camera
        rate does not divide the control rate)."""
        s = self.sections[SHARED]
        if not self.camera_divides:
            raise ConfigError(f'{SHARED}.camera_rate_hz',
                              f"{s['camera_rate_hz']:g} Hz must divide control_rate_hz ({s['control_rate_hz']:g}) "
                              'into whole steps in lockstep and offline runs (realtime takes any camera rate)')
        return int(round(s['control_rate_hz'] / s['camera_rate_hz']))

    @property
    def camera_steps_nominal(self) -> int:
        """Control steps per camera frame, rounded (at least 1): the grid's value where the rate divides."""
        s = self.sections[SHARED]
        return max(1, int(round(s['control_rate_hz'] / s['camera_rate_hz'])))

    def resolve(self, relative: str) -> Path:
        return resolve_data_file(relative, self.path.parent if self.path else None)

    def to_ros_params(self) -> dict[str, Any]:
        """The scenario as a ROS 2 parameter file dictionary (what the nodes load)."""
        return {section: {'ros__parameters': dict(values)} for section, values in self.sections.items()}


def parse_override(text: str) -> tuple[str, str, Any]:
    """``section.key=value`` (value in YAML syntax); a key without section is a shared parameter."""
    if '=' not in text:
        raise ConfigError('--set', f"expected section.key=value (got '{text}')")
    lhs, rhs = text.split('=', 1)
    if '.' in lhs:
        section, key = lhs.split('.', 1)
        section = ALIASES.get(section, section)
    else:
        section, key = SHARED, lhs
    if section not in SCHEMA:
        raise ConfigError('--set', f"unknown section '{section}' in '{text}' (known: {', '.join(SCHEMA)})")
    try:
        value = yaml.safe_load(rhs) if rhs.strip() else ''
    except yaml.YAMLError as exc:
        raise ConfigError(f'{section}.{key}', f'cannot parse value {rhs!r}: {exc.__class__.__name__}') from exc
    return section, key, value


def load_scenario(path: str | Path | None = None, overrides: list[str] | tuple[str, ...] = (),
                  overlays: list[str | Path] | tuple[str | Path, ...] = ()) -> Scenario:
    """Parse and validate a scenario file (default: the package's paper.yaml) with ``--set`` overrides.

    ``overlays``: parameter files whose keys replace the scenario's, section by section, in order, before the
    overrides (a calibration's output, e.g. vslam_calibrate mount's calibration_overlay.yaml), as a node's second
    ``--params-file`` does."""
    path = resolve_data_file(path or 'paper.yaml')
    if not path.is_file():
        raise ConfigError('--config', f'no such scenario file: {path}')
    raw = read_yaml(path, '--config', 'a scenario')
    raw = apply_overlays(raw, overlays)
    return build_scenario(raw, path.stem, path, overrides)


def build_scenario(raw: dict, name: str, path: Path | None = None, overrides=()) -> Scenario:
    if not isinstance(raw, dict):
        raise ConfigError('--config', 'a scenario must be a mapping of node sections')
    values: dict[str, dict[str, Any]] = {s: {} for s in SCHEMA}
    for section, body in raw.items():
        if section not in SCHEMA:
            raise ConfigError(str(section), f"unknown section (known: {', '.join(SCHEMA)})")
        if not isinstance(body, dict) or set(body) - {'ros__parameters'}:
            raise ConfigError(str(section), 'a section must hold exactly one ros__parameters mapping')
        params = body.get('ros__parameters') or {}
        if not isinstance(params, dict):
            raise ConfigError(f'{section}.ros__parameters', 'must be a mapping')
        values[section].update(params)
    for text in overrides:
        section, key, value = parse_override(text)
        values[section][key] = value
    sections = {s: validate_section(s, v) for s, v in values.items()}
    scn = Scenario(name=name, path=path, sections=sections)
    _cross_checks(scn)
    return scn


def _cross_checks(scn: Scenario) -> None:
    shared = scn.sections[SHARED]
    if len(shared['anchor_positions']) != 3 * len(shared['anchor_ids']):
        raise ConfigError(f'{SHARED}.anchor_positions',
                          f"needs 3 values per anchor id ({len(shared['anchor_ids'])} ids)")
    lm = scn.sections['landmark_node']
    if lm['true_anchor_positions'] and len(lm['true_anchor_positions']) != len(shared['anchor_positions']):
        raise ConfigError('landmark_node.true_anchor_positions',
                          f"needs as many values as /**.anchor_positions ({len(shared['anchor_positions'])}; got "
                          f"{len(lm['true_anchor_positions'])})")
    # Empty positions with ids: a node that knows which markers exist, not where (marker_detector_node).
    if lm['landmark_positions'] and len(lm['landmark_positions']) != 3 * len(lm['landmark_ids']):
        raise ConfigError('landmark_node.landmark_positions',
                          f"needs 3 values per landmark id ({len(lm['landmark_ids'])} ids)")
    all_ids = list(lm['landmark_ids']) + list(shared['anchor_ids'])
    if len(set(all_ids)) != len(all_ids):
        raise ConfigError('landmark_node.landmark_ids', 'ids must be unique across landmarks and anchors')
    if lm['max_range_m'] <= lm['min_range_m']:
        raise ConfigError('landmark_node.max_range_m', 'must be larger than min_range_m')
    windows = lm['occlusion_windows']
    for t0, t1 in zip(windows[0::2], windows[1::2]):
        if t1 < t0:
            raise ConfigError('landmark_node.occlusion_windows', f'window [{t0}, {t1}] ends before it starts')
    late = shared['latency_s'] + shared['latency_jitter_s']
    obs = scn.sections['observer_node']
    if obs['latency_compensation'] and late > obs['latency_horizon_s']:
        raise ConfigError('observer_node.latency_horizon_s', f'{obs["latency_horizon_s"]} s does not cover '
                          f'latency_s + latency_jitter_s = {late} s')
    n_markers = len(lm['landmark_ids']) + len(shared['anchor_ids'])
    normals = shared['marker_normals']
    if normals and len(normals) != 3 * n_markers:
        raise ConfigError(f'{SHARED}.marker_normals', f'needs 3 values per marker ({n_markers} markers: landmarks, '
                          f'then anchors; got {len(normals)} values)')
    if np.any(np.linalg.norm(xyz_rows(normals), axis=1) == 0):
        raise ConfigError(f'{SHARED}.marker_normals', 'normals must be non-zero vectors')
    if np.linalg.norm(scn.sections['controller_node']['axis']) == 0:
        raise ConfigError('controller_node.axis', 'must be a non-zero vector')
    trusted_publishers(scn)
    if shared['command_watchdog'] and shared['command_interface'] != 'forward_command':
        raise ConfigError(f'{SHARED}.command_watchdog', 'needs command_interface forward_command (the stamped '
                          'joint_state commands carry their own age)')


def trusted_publishers(scn: Scenario) -> dict[str, frozenset[str]]:
    """/**.trusted_publishers as topic → fully qualified node names ('TOPIC=NODE' entries, validated)."""
    out: dict[str, set[str]] = {}
    for entry in scn.sections[SHARED]['trusted_publishers']:
        topic, eq, node = str(entry).partition('=')
        topic, node = topic.strip(), node.strip()
        if not (eq and topic.startswith('/') and node.strip('/')):
            raise ConfigError(f'{SHARED}.trusted_publishers', f"expected 'TOPIC=NODE' with an absolute topic, e.g. "
                              f"'/camera/image_raw=/my_camera_driver' (got {entry!r})")
        out.setdefault(topic, set()).add(node if node.startswith('/') else '/' + node)
    return {t: frozenset(v) for t, v in out.items()}


def xyz_rows(flat: list[float]) -> np.ndarray:
    """A flat [x y z x y z ...] parameter as an (n,3) array."""
    return np.asarray(flat, dtype=float).reshape(-1, 3)
