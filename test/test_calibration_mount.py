"""vslam_calibrate mount (issue 27 items 2-3): the camera mount, the anchors and the time offset from one recorded
motion, recovered from short simulated recordings within the issue's numbers (mount 1 mm / 0.1°, anchors 2 mm, time
offset 2 ms); unobservable motions refused with one line; the overlay loads into the scenario; the CLI on a rendered
bag, and its one-line refusals with nothing written."""

from __future__ import annotations

import numpy as np
import pytest

from vslam_control.calibration import hand_eye as he
from vslam_control.calibration import mount_bag as mb
from vslam_control.calibration import mount_simulated as ms
from vslam_control.cli import calibrate_mount
from vslam_control.errors import ConfigError
from vslam_control.method import lie
from vslam_control.scenario.components import build_intrinsics, build_robot
from vslam_control.scenario.schema import SHARED, load_scenario

CONFIG = 'config/camera.yaml'
PERIODS = [3.1, 2.3, 2.7, 2.0, 1.7, 2.9]
WRIST = [0.05, 0.05, 0.05, 0.25, 0.25, 0.35]          # rotations about all three flange axes
ROLL_ONLY = [0.0, 0.0, 0.0, 0.0, 0.0, 0.4]
MOUNT_OFF_M = np.array([0.003, -0.003, 0.0025])       # 4.9 mm
MOUNT_OFF_RAD = np.radians([0.6, -0.5, 0.6])          # 0.99°
ANCHOR_OFF_M = np.array([0.006, -0.006, 0.005])       # 9.9 mm, anchor 101
DELTA_S = 0.040
#: the told mount: the camera 6 cm off the flange (a zero translation would hide a mistake in composing it)
TOLD = ['camera_xyz=[0.03, -0.02, 0.05]']


@pytest.fixture(scope='module')
def world():
    scn = load_scenario(CONFIG, TOLD)
    s = scn.sections[SHARED]
    told_xyz, told_rpy = np.array(s['camera_xyz']), np.array(s['camera_rpy'])
    anchors = he.anchor_model(scn)
    true_c = anchors.centres.copy()
    true_c[1] += ANCHOR_OFF_M
    truth = ms.Truth(told_xyz + MOUNT_OFF_M, pin_rpy_off(told_rpy), true_c, DELTA_S)
    return scn, he.flange_fk(scn), anchors, build_intrinsics(scn), told_xyz, told_rpy, truth


def true_camera(truth):
    """The camera poses of the true world, from the robot model built with the true mount (not through the
    estimator's flange_fk, so that a mistake there is not hidden by the same mistake in the simulated world)."""
    robot = build_robot(load_scenario(CONFIG, [f'camera_xyz={fmt(truth.camera_xyz)}',
                                               f'camera_rpy={fmt(truth.camera_rpy)}']))

    def poses(q):
        out = [robot.camera_pose(qk) for qk in q]
        return np.array([r for r, _ in out]), np.array([p for _, p in out])
    return poses


def fmt(v):
    return '[' + ','.join(repr(float(x)) for x in np.ravel(v)) + ']'


def pin_rpy_off(told_rpy):
    return he.pin_rpy(lie.exp_so3(MOUNT_OFF_RAD) @ lie.rpy_matrix(told_rpy))


def recording(world, amplitudes, truth=None, duration=2.0, rate=25.0, fk=None):
    scn, fk0, anchors, cam, *_ , true = world
    truth = truth or true
    jt, jq = ms.wrist_motion(scn.value('simulator_node', 'q0'), amplitudes, PERIODS, duration, 1000.0)
    camera = None if fk is not None else true_camera(truth)
    return ms.simulate(fk or fk0, cam, anchors, truth, jt, jq, rate, noise_px=0.15, seed=3, camera_fk=camera)


def errors(est, truth):
    rot = np.degrees(lie.rotation_angle(lie.rpy_matrix(truth.camera_rpy).T @ est.rotation))
    return (np.linalg.norm(est.camera_xyz - truth.camera_xyz) * 1e3, rot,
            np.linalg.norm(est.anchor_positions - truth.anchor_positions, axis=1) * 1e3,
            abs(est.time_offset_s - truth.time_offset_s) * 1e3)


def test_recovers_mount_anchors_and_time_offset(world):
    _, fk, anchors, _, told_xyz, told_rpy, truth = world
    data = recording(world, WRIST)
    est = he.estimate_mount(data, anchors, fk, told_xyz, told_rpy, estimate_anchors=True, estimate_time_offset=True)
    d_xyz, d_rot, d_anchor, d_t = errors(est, truth)
    assert d_xyz < 1.0 and d_rot < 0.1 and np.all(d_anchor < 2.0) and d_t < 2.0, (d_xyz, d_rot, d_anchor, d_t)
    # the told values were off by the amounts: the fit moved them (not a fit that stayed at the seed)
    assert np.linalg.norm(told_xyz - truth.camera_xyz) * 1e3 > 4.5
    assert np.all(est.anchors_estimated) and est.time_offset_estimated
    # the 1σ are in the units they claim: the errors are within 5σ, and the σ are not absurdly large
    assert np.all(np.abs(est.camera_xyz - truth.camera_xyz) * 1e3 < 5 * est.sigma_xyz_mm + 0.05)
    assert np.all(est.sigma_xyz_mm < 1.0) and np.all(est.sigma_anchor_mm < 2.0) and est.sigma_time_offset_ms < 1.0
    assert 0.1 < est.rms_px < 0.4 and est.condition < 1e3 and est.images_used >= 40


def test_mount_only_keeps_the_told_anchors(world):
    _, fk, anchors, _, told_xyz, told_rpy, truth = world
    exact = ms.Truth(truth.camera_xyz, truth.camera_rpy, anchors.centres, DELTA_S)
    est = he.estimate_mount(recording(world, WRIST, exact), anchors, fk, told_xyz, told_rpy,
                            estimate_time_offset=True)
    d_xyz, d_rot, d_anchor, d_t = errors(est, exact)
    assert d_xyz < 1.0 and d_rot < 0.1 and d_t < 2.0, (d_xyz, d_rot, d_t)
    assert not np.any(est.anchors_estimated) and np.array_equal(est.anchor_positions, anchors.centres)


def one_line(exc) -> str:
    text = str(exc.value)
    assert '\n' not in text
    return text


def test_refuses_rotation_about_one_axis(world):
    _, fk, anchors, _, told_xyz, told_rpy, _ = world
    with pytest.raises(ConfigError) as exc:
        he.estimate_mount(recording(world, ROLL_ONLY), anchors, fk, told_xyz, told_rpy, estimate_anchors=True,
                          estimate_time_offset=True)
    text = one_line(exc)
    assert 'rotations about one axis only' in text and 'not both observable' in text, text


def test_refuses_pure_translation(world):
    scn, fk, anchors, _, told_xyz, told_rpy, _ = world
    q0 = np.asarray(scn.value('simulator_node', 'q0'))

    def translating(q):                    # the flange keeps its start orientation and moves 0.3 m per rad of q
        R0, p0 = fk(np.tile(q0, (len(q), 1)))
        return R0, p0 + 0.3 * (np.asarray(q) - q0)[:, :3]

    with pytest.raises(ConfigError) as exc:
        he.estimate_mount(recording(world, [0.3, 0.2, 0.25, 0, 0, 0], fk=translating), anchors, translating,
                          told_xyz, told_rpy, estimate_anchors=True)
    assert 'no rotation' in one_line(exc)


def test_refuses_time_offset_without_motion(world):
    _, fk, anchors, _, told_xyz, told_rpy, _ = world
    with pytest.raises(ConfigError) as exc:
        he.estimate_mount(recording(world, [0.0] * 6), anchors, fk, told_xyz, told_rpy, estimate_time_offset=True)
    assert 'time offset needs the camera moving' in one_line(exc)


def test_overlay_loads_into_the_scenario(world, tmp_path):
    _, fk, anchors, _, told_xyz, told_rpy, truth = world
    est = he.estimate_mount(recording(world, WRIST, rate=12.5), anchors, fk, told_xyz, told_rpy,
                            estimate_anchors=True, estimate_time_offset=True)
    path = mb.write_overlay(tmp_path, est, 'test')
    scn = load_scenario(CONFIG, overlays=[path])     # (a --set would beat the overlay)
    s = scn.sections[SHARED]
    assert np.allclose(s['camera_xyz'], est.camera_xyz, atol=1e-8)
    assert np.allclose(lie.rpy_matrix(s['camera_rpy']), est.rotation, atol=1e-8)
    assert np.allclose(np.reshape(s['anchor_positions'], (-1, 3)), truth.anchor_positions, atol=2e-3)
    assert scn.value('observer_node', 'camera_time_offset_s') == pytest.approx(DELTA_S, abs=2e-3)
    # the rest of the scenario is the base's, and the overlay's mount makes the robot's camera frame
    assert s['anchor_ids'] == load_scenario(CONFIG).value(SHARED, 'anchor_ids')
    assert np.allclose(he.anchor_model(scn).centres, est.anchor_positions, atol=1e-8)


@pytest.fixture(scope='module')
def calib_bag(world, tmp_path_factory):
    """A rendered calibration bag: 2 s, 20 Hz images of the true world (mount, anchor 101, 40 ms offset)."""
    scn, fk, _, _, _, _, truth = world
    true_scn = load_scenario(CONFIG, [*TOLD, f'camera_xyz={fmt(truth.camera_xyz)}', f'camera_rpy={fmt(truth.camera_rpy)}',
                                      f'anchor_positions={fmt(truth.anchor_positions)}'])
    jt, jq = ms.wrist_motion(scn.value('simulator_node', 'q0'), WRIST, PERIODS, 2.0, 1000.0)
    bag = tmp_path_factory.mktemp('bags') / 'calib'
    ms.write_bag(bag, scn, true_scn, truth, jt, jq, 20.0, fk.joint_names)
    return bag


def test_cli_on_a_rendered_bag(world, calib_bag, tmp_path, capsys):
    truth = world[-1]
    out = tmp_path / 'out'
    assert calibrate_mount.main([str(calib_bag), '--anchors', '--time-offset', '--out', str(out)]) == 0
    text = capsys.readouterr().out
    assert 'camera_xyz [mm]' in text and 'reprojection RMS' in text and 'condition number' in text
    scn = load_scenario(CONFIG, overlays=[out / mb.OVERLAY_NAME])
    s = scn.sections[SHARED]
    assert np.linalg.norm(np.subtract(s['camera_xyz'], truth.camera_xyz)) < 1e-3
    rot = lie.rotation_angle(lie.rpy_matrix(s['camera_rpy']).T @ lie.rpy_matrix(truth.camera_rpy))
    assert np.degrees(rot) < 0.1
    assert np.all(np.linalg.norm(np.reshape(s['anchor_positions'], (-1, 3)) - truth.anchor_positions, axis=1) < 2e-3)
    assert scn.value('observer_node', 'camera_time_offset_s') == pytest.approx(DELTA_S, abs=2e-3)


def refused(capsys, argv, out):
    assert calibrate_mount.main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith('vslam_calibrate: error: ') and '\n' not in err, err
    assert not out.exists()                                  # nothing written
    return err


def test_cli_refusals_write_nothing(world, tmp_path, capsys):
    scn, fk, _, _, _, _, truth = world
    out = tmp_path / 'out'
    assert 'does not exist' in refused(capsys, [str(tmp_path / 'nope'), '--out', str(out)], out)
    jt, jq = ms.wrist_motion(scn.value('simulator_node', 'q0'), ROLL_ONLY, PERIODS, 1.0, 1000.0)
    bare = tmp_path / 'no_joints'
    ms.write_bag(bare, scn, scn, truth, jt, jq, 4.0, fk.joint_names, with_joint_states=False)
    assert 'has no /joint_states' in refused(capsys, [str(bare), '--out', str(out)], out)
    roll = tmp_path / 'roll'
    ms.write_bag(roll, scn, scn, truth, jt, jq, 12.0, fk.joint_names)
    err = refused(capsys, [str(roll), '--anchors', '--time-offset', '--out', str(out)], out)
    assert 'rotations about one axis only' in err, err
