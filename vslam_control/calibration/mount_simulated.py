"""A simulated calibration motion for the mount estimator: the robot model's forward kinematics along a joint
trajectory, a true mount, true anchors and a true time offset, and the anchor corners as a camera with the
scenario's intrinsics (distortion included) would measure them, with pixel noise, undistorted again as the
detector does. Used by the tests and the documented recovery numbers (docs/calibration.md)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vslam_control.calibration.hand_eye import AnchorModel, MountData
from vslam_control.method import lie
from vslam_control.perception.markers import UNIT_CORNERS


@dataclass(frozen=True)
class Truth:
    camera_xyz: np.ndarray
    camera_rpy: np.ndarray
    anchor_positions: np.ndarray        # (na,3)
    time_offset_s: float


def wrist_motion(q0, amplitudes, periods_s, duration_s: float, rate_hz: float) -> tuple[np.ndarray, np.ndarray]:
    """Joint states (t, q) of q0 + a_j sin(2π t / T_j) per joint, at ``rate_hz``."""
    t = np.arange(0.0, duration_s + 1e-12, 1.0 / rate_hz)
    q0, a, T = (np.asarray(v, dtype=float) for v in (q0, amplitudes, periods_s))
    return t, q0 + a * np.sin(2 * np.pi * t[:, None] / T)


def simulate(fk, cam, anchors: AnchorModel, truth: Truth, joint_t: np.ndarray, joint_q: np.ndarray,
             camera_rate_hz: float, noise_px: float, seed: int = 0, border_px: float = 2.0,
             camera_fk=None) -> MountData:
    """The anchor corners of every frame (stamp t_i on the camera's clock, the world at t_i − δ) as MountData.
    The camera is ``fk`` (the flange) times the true mount, or ``camera_fk(q)`` (the camera poses of a robot model
    built with the true mount) when given."""
    rng = np.random.default_rng(seed)
    delta = truth.time_offset_s
    image_t = np.arange(joint_t[0] + max(delta, 0.0), joint_t[-1] + min(delta, 0.0) + 1e-12, 1.0 / camera_rate_hz)
    from vslam_control.calibration.hand_eye import interpolate_q

    q = interpolate_q(joint_t, joint_q, image_t - delta)
    if camera_fk is not None:
        Rc, pc = camera_fk(q)
    else:
        Rf, pf = fk(q)
        Rc, pc = Rf @ lie.rpy_matrix(truth.camera_rpy), pf + Rf @ np.asarray(truth.camera_xyz)
    C = np.asarray(truth.anchor_positions, dtype=float)
    corners = C[:, None, :] + np.einsum('nij,ncj->nci', anchors.rotations(C),
                                        UNIT_CORNERS[None] * anchors.sizes[:, None, None])
    obs_image, obs_marker, obs_corners = [], [], []
    for i in range(len(image_t)):
        for a, mid in enumerate(anchors.ids):
            Xc = (corners[a] - pc[i]) @ Rc[i]
            if np.any(Xc[:, 2] < 0.1):
                continue
            uv = cam.project(Xc) + rng.normal(0.0, noise_px, (4, 2))
            if np.any(uv < border_px) or np.any(uv[:, 0] > cam.width - 1 - border_px) \
                    or np.any(uv[:, 1] > cam.height - 1 - border_px):
                continue
            obs_image.append(i)
            obs_marker.append(int(mid))
            obs_corners.append(cam.ideal_pixels(uv))
    return MountData(joint_t, joint_q, image_t, np.asarray(obs_image, dtype=np.int64),
                     np.asarray(obs_marker, dtype=np.int64), np.asarray(obs_corners).reshape(-1, 4, 2), cam.K)


def write_bag(path, told_scn, true_scn, truth: Truth, joint_t: np.ndarray, joint_q: np.ndarray,
              camera_rate_hz: float, joint_names: list[str], with_joint_states: bool = True) -> int:
    """A rosbag2 bag as ``vslam_run`` leaves it for ``vslam_calibrate mount``: /joint_states (q of every joint
    state), /camera/image_raw (mono8 rendered by the package's renderer from ``true_scn``'s marker layout at the
    true mount and the world at t − δ, with its pixel noise and distortion), /camera/camera_info and params.yaml
    (the told scenario, with the node-only ``mode`` keys a run writes). ``truth`` gives δ; the mount and the anchors
    are ``true_scn``'s. Returns the number of images."""
    from pathlib import Path

    import yaml

    from vslam_control.calibration.hand_eye import interpolate_q
    from vslam_control.contract import topics as tp
    from vslam_control.perception.render import MarkerRenderer
    from vslam_control.recording.bag_writer import BagWriter, typestore
    from vslam_control.scenario.components import build_intrinsics, build_marker_layout, build_robot

    ts = typestore()
    T = ts.types
    c = true_scn.sections['camera_node']
    cam = build_intrinsics(true_scn)
    renderer = MarkerRenderer(build_marker_layout(true_scn), cam, c['background_level'], c['pixel_noise_std'],
                              c['noise_seed'])
    robot = build_robot(true_scn)            # the world's camera: the robot model built with the true mount
    delta = truth.time_offset_s
    image_t = np.arange(joint_t[0] + max(delta, 0.0), joint_t[-1] + min(delta, 0.0) + 1e-12, 1.0 / camera_rate_hz)
    camera = [robot.camera_pose(q) for q in interpolate_q(joint_t, joint_q, image_t - delta)]

    def header(t: float, frame: str):
        sec, nsec = divmod(int(round(t * 1e9)), 1_000_000_000)
        return T['std_msgs/msg/Header'](stamp=T['builtin_interfaces/msg/Time'](sec=sec, nanosec=nsec), frame_id=frame)

    topics = [tp.BY_NAME[n] for n in ('/joint_states', '/camera/image_raw', '/camera/camera_info')
              if with_joint_states or n != '/joint_states']
    path = Path(path)
    with BagWriter(path, topics, {'scenario': told_scn.name, 'mode': 'lockstep'}) as bag:
        if with_joint_states:
            for t, q in zip(joint_t, joint_q):
                msg = T['sensor_msgs/msg/JointState'](header=header(t, ''), name=list(joint_names),
                                                      position=np.asarray(q, dtype=float),
                                                      velocity=np.zeros(len(q)), effort=np.zeros(0))
                bag.write('/joint_states', int(round(t * 1e9)),
                          ts.serialize_cdr(msg, 'sensor_msgs/msg/JointState'))
        for k, t in enumerate(image_t):
            img = renderer.render([camera[k]], k)
            ns = int(round(t * 1e9))
            msg = T['sensor_msgs/msg/Image'](header=header(t, 'camera'), height=img.shape[0], width=img.shape[1],
                                             encoding='mono8', is_bigendian=0, step=img.shape[1],
                                             data=img.reshape(-1))
            bag.write('/camera/image_raw', ns, ts.serialize_cdr(msg, 'sensor_msgs/msg/Image'))
            info = T['sensor_msgs/msg/CameraInfo'](
                header=header(t, 'camera'), height=cam.height, width=cam.width, distortion_model='plumb_bob',
                d=np.asarray(cam.D, dtype=float), k=cam.K.reshape(-1), r=np.eye(3).reshape(-1),
                p=np.hstack((cam.K, np.zeros((3, 1)))).reshape(-1), binning_x=0, binning_y=0,
                roi=T['sensor_msgs/msg/RegionOfInterest'](x_offset=0, y_offset=0, height=0, width=0,
                                                          do_rectify=False))
            bag.write('/camera/camera_info', ns, ts.serialize_cdr(info, 'sensor_msgs/msg/CameraInfo'))
    params = told_scn.to_ros_params()
    for section, body in params.items():
        if section != '/**':
            body['ros__parameters']['mode'] = 'lockstep'
    (path / 'params.yaml').write_text(yaml.safe_dump(params, sort_keys=False))
    return len(image_t)
