"""A calibration motion read from a ``vslam_run`` bag, and the params overlay the mount estimate is written as.

The bag gives everything: ``params.yaml`` (the scenario the run used: robot file, told mount, anchors, marker sizes,
intrinsics), ``/joint_states`` (q by name, in the robot model's order), ``/camera/image_raw`` (mono8 or colour,
decoded by contract.messages) and ``/camera/camera_info`` (K and D; the scenario's intrinsics without it). The
markers are found by the package's detector (the scenario's marker_detector_node settings); the anchor markers'
corners are then refined and undistorted exactly as the detector does for its poses
(perception.detector.refine_corners_twice), so the estimator works in ideal pixels.

The overlay (:func:`overlay_yaml`) is a ROS 2 parameter file: ``/**: ros__parameters: camera_xyz, camera_rpy``
(and ``anchor_positions`` with the anchors estimated), and with the time offset
``observer_node: ros__parameters: camera_time_offset_s`` (the camera's clock minus the arm's, which the observer
uses in realtime runs; lockstep runs stamp every frame on the step grid and read no offset). Nodes take it after
the scenario (``--params-file SCENARIO --params-file OVERLAY``), ``vslam_run`` / ``vslam_sim`` with
``--overlay OVERLAY``, the loader as ``load_scenario(SCENARIO, overlays=[OVERLAY])``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import yaml

from vslam_control.calibration.hand_eye import MountData, MountEstimate
from vslam_control.errors import ConfigError, first_line

JOINT_STATES = '/joint_states'
IMAGES = '/camera/image_raw'
CAMERA_INFO = '/camera/camera_info'
OVERLAY_NAME = 'calibration_overlay.yaml'


def scenario_of_bag(bag: Path, shown: str):
    """The scenario of the run from the bag's params.yaml (the node-only keys, e.g. ``mode``, and the parameters a
    node borrows from another section, dropped: each is in its own section too)."""
    from vslam_control.scenario.schema import SCHEMA, build_scenario

    path = bag / 'params.yaml'
    try:
        raw = yaml.safe_load(path.read_text())
    except FileNotFoundError:
        raise ConfigError('bag', f'{shown} has no params.yaml (the scenario of the run): give it with --config') \
            from None
    except (OSError, yaml.YAMLError, UnicodeDecodeError) as exc:
        raise ConfigError('bag', f'{shown}/params.yaml: cannot read it: {first_line(exc)}') from None
    if not isinstance(raw, dict):
        raise ConfigError('bag', f'{shown}/params.yaml is not a parameter file')
    known = {s: {p.name for p in params} for s, params in SCHEMA.items()}
    clean = {}
    for section, body in raw.items():
        values = (body or {}).get('ros__parameters') if isinstance(body, dict) else None
        if section in known and isinstance(values, dict):
            clean[section] = {'ros__parameters': {k: v for k, v in values.items() if k in known[section]}}
    return build_scenario(clean, f'{bag.name}', path)


def read_mount_bag(bag: Path, scn, shown: str | None = None, max_images: int = 300,
                   progress=None) -> tuple[MountData, dict]:
    """The joint states and the anchor markers' corners of a bag (MountData) and facts about it
    (images in the bag, used, with anchors, the intrinsics' source)."""
    from vslam_control.calibration.hand_eye import anchor_model
    from vslam_control.contract import messages as m
    from vslam_control.perception.detector import ImageError, refine_corners_twice
    from vslam_control.recording.bag_reader import open_reader
    from vslam_control.scenario.components import build_intrinsics, build_marker_detector, build_robot

    shown = str(bag) if shown is None else shown
    names = list(build_robot(scn).joint_names)
    anchors = anchor_model(scn)
    reader = open_reader(bag, shown)
    try:
        conns = {c.topic: c for c in reader.connections}
        for topic, what in ((JOINT_STATES, 'the joint states'), (IMAGES, 'the images')):
            if topic not in conns or conns[topic].msgcount == 0:
                raise ConfigError('bag', f'{shown} has no {topic} ({what} of the motion; has: '
                                  f'{", ".join(sorted(conns)) or "nothing"})')
        jt, jq = [], []
        for conn, _, raw in reader.messages(connections=[conns[JOINT_STATES]]):
            msg = reader.deserialize(raw, conn.msgtype)
            try:
                q, _ = m.joint_state_arrays(msg, names)
            except m.MessageError:
                continue
            jt.append(m.ns_from_stamp(msg.header.stamp) * 1e-9)
            jq.append(q)
        if len(jt) < 2:
            raise ConfigError('bag', f'{shown}: fewer than two usable {JOINT_STATES} messages')
        jt_a, jq_a = np.asarray(jt), np.asarray(jq)
        order = np.argsort(jt_a, kind='stable')
        jt_a, jq_a = jt_a[order], jq_a[order]
        uniq = np.r_[True, np.diff(jt_a) > 0]
        jt_a, jq_a = jt_a[uniq], jq_a[uniq]

        cam, cam_from = build_intrinsics(scn), 'scenario'
        if CAMERA_INFO in conns and conns[CAMERA_INFO].msgcount:
            for conn, _, raw in reader.messages(connections=[conns[CAMERA_INFO]]):
                try:
                    cam, cam_from = m.camera_info_to_intrinsics(reader.deserialize(raw, conn.msgtype)), CAMERA_INFO
                except m.MessageError as exc:
                    raise ConfigError('bag', f'{shown}: {CAMERA_INFO}: {exc}') from None
                break
        n_total = int(conns[IMAGES].msgcount)
        stride = max(1, int(np.ceil(n_total / max_images)))
        detector = build_marker_detector(scn)
        image_t, obs_image, obs_marker, obs_corners = [], [], [], []
        bad = 0
        for k, (conn, _, raw) in enumerate(reader.messages(connections=[conns[IMAGES]])):
            if k % stride:
                continue
            msg = reader.deserialize(raw, conn.msgtype)
            try:
                img = m.image_to_array(msg)
                det = detector.detect(img, cam)
            except (m.MessageError, ImageError):
                bad += 1
                continue
            sel = np.isin(det.marker_ids, anchors.ids)
            i = len(image_t)
            image_t.append(m.ns_from_stamp(msg.header.stamp) * 1e-9)
            if np.any(sel):
                ideal, good = refine_corners_twice(img.astype(np.float32), det.corners_px[sel], cam)
                for mid, c in zip(det.marker_ids[sel][good], ideal[good]):
                    obs_image.append(i)
                    obs_marker.append(int(mid))
                    obs_corners.append(c)
            if progress is not None:
                progress(k + 1, n_total)
    finally:
        reader.close()
    data = MountData(jt_a, jq_a, np.asarray(image_t), np.asarray(obs_image, dtype=np.int64),
                     np.asarray(obs_marker, dtype=np.int64), np.asarray(obs_corners, dtype=float).reshape(-1, 4, 2),
                     cam.K)
    facts = {'images_in_bag': n_total, 'images_read': len(image_t), 'images_unusable': bad,
             'images_with_anchors': len(np.unique(data.obs_image)), 'intrinsics_from': cam_from,
             'joint_states': len(jt_a)}
    return data, facts


def _floats(values) -> list[float]:
    return [float(f'{v:.9g}') for v in np.asarray(values, dtype=float).reshape(-1)]


def overlay_params(est: MountEstimate) -> dict:
    """The estimate as a ROS 2 parameter mapping (what :func:`overlay_yaml` writes)."""
    shared = {'camera_xyz': _floats(est.camera_xyz), 'camera_rpy': _floats(est.camera_rpy)}
    if np.any(est.anchors_estimated):
        shared['anchor_positions'] = _floats(est.anchor_positions)
    out = {'/**': {'ros__parameters': shared}}
    if est.time_offset_estimated:
        out['observer_node'] = {'ros__parameters': {'camera_time_offset_s': float(f'{est.time_offset_s:.9g}')}}
    return out


def overlay_yaml(est: MountEstimate, source: str) -> str:
    lines = [f'# vslam_calibrate mount {source}: the camera mount on the flange'
             + (', the anchors' if np.any(est.anchors_estimated) else '')
             + (', the time offset' if est.time_offset_estimated else ''),
             '# A params overlay: load it after the scenario (vslam_run --config SCENARIO --overlay THIS,',
             '# a node: --params-file SCENARIO --params-file THIS).',
             f'# images {est.images_used}, corners {est.corners_used}, reprojection RMS {est.rms_px:.3f} px, '
             f'condition number {est.condition:.3g}']
    lines += [f'#   {line}' for line in summary_lines(est)]
    return '\n'.join(lines) + '\n' + yaml.safe_dump(overlay_params(est), sort_keys=False, default_flow_style=None)


def summary_lines(est: MountEstimate) -> list[str]:
    """Each estimate ± 1σ, one line each."""
    x, s = est.camera_xyz * 1e3, est.sigma_xyz_mm
    out = [f'camera_xyz [mm]: {x[0]:.2f} ± {s[0]:.2f}, {x[1]:.2f} ± {s[1]:.2f}, {x[2]:.2f} ± {s[2]:.2f}',
           f'camera_rpy [deg]: {", ".join(f"{v:.3f}" for v in np.degrees(est.camera_rpy))} (1σ about the flange '
           f'axes: {", ".join(f"{v:.3f}" for v in est.sigma_rot_deg)})']
    for i, c, e, sg in zip(est.anchor_ids, est.anchor_positions * 1e3, est.anchors_estimated, est.sigma_anchor_mm):
        if e:
            out.append(f'anchor {int(i)} [mm]: ' + ', '.join(f'{v:.2f} ± {d:.2f}' for v, d in zip(c, sg)))
    if est.time_offset_estimated:
        out.append(f'camera_time_offset [ms]: {est.time_offset_s * 1e3:.3f} ± {est.sigma_time_offset_ms:.3f}')
    return out


def write_overlay(out_dir: Path, est: MountEstimate, source: str) -> Path:
    path = out_dir / OVERLAY_NAME
    tmp = path.with_suffix('.yaml.tmp')
    tmp.write_text(overlay_yaml(est, source))
    tmp.replace(path)
    return path
