"""Intrinsics from the package's own markers (issue 27, item 1): known K and D recovered from short simulated
recordings of the board (the package's renderer and MuJoCo's, a directory of PNGs and a bag), poor views rejected
with their reason, the camera_info YAML and the camera_node overlay, the board printed by vslam_markers, and the
command line's bad input (exit 2, one line, nothing written)."""

import os
import re

import cv2
import numpy as np
import pytest
import yaml
from rosbags.typesys import Stores, get_typestore

from vslam_control.calibration import intrinsics as ci
from vslam_control.calibration.board import MarkerBoard
from vslam_control.calibration.simulated import board_poses, render_views
from vslam_control.cli import calibrate as C
from vslam_control.cli import markers as M
from vslam_control.contract import topics as tp
from vslam_control.errors import ConfigError
from vslam_control.perception.camera_model import CameraIntrinsics
from vslam_control.perception.render import MarkerRenderer
from vslam_control.recording.bag_writer import BagWriter
from vslam_control.scenario.schema import load_scenario

#: config/camera.yaml's camera, its principal point moved off the centre (a centred one would hide a bias to it)
CAM = CameraIntrinsics(1280, 960, 600.0, 604.0, 646.3, 472.8, (-0.12, 0.03, 0.0, 0.0, 0.0))
BOARD = MarkerBoard(6, 8, 0.04, 0.01)
BOARD_ARGS = ['--board', '6x8', '--size-mm', '40', '--gap-mm', '10']
N_VIEWS = 16


def named(images):
    return [(f'view{k:02d}', im, '') for k, im in enumerate(images)]


def assert_recovered(res, cam=CAM, tol_px=0.5):
    K = res.K
    err = np.array([K[0, 0] - cam.fx, K[1, 1] - cam.fy, K[0, 2] - cam.cx, K[1, 2] - cam.cy])
    assert np.all(np.abs(err) < tol_px), err
    assert abs(res.D[0] - cam.D[0]) < 0.005 and abs(res.D[1] - cam.D[1]) < 0.01, res.D
    assert np.all(np.abs(res.D[2:4]) < 1e-3), res.D
    assert 0.0 < res.rms_px < 0.3
    assert np.all(res.std_K > 0.0) and np.all(res.std_K < 0.5)


@pytest.fixture(scope='module')
def package_views():
    renderer = MarkerRenderer(BOARD.layout(), CAM, pixel_noise_std=2.0, seed=7)
    return render_views(renderer, board_poses(BOARD, CAM, N_VIEWS, seed=1))


@pytest.fixture(scope='module')
def package_result(package_views):
    return ci.calibrate_intrinsics(named(package_views), BOARD)


@pytest.fixture(scope='module')
def gl():
    """MuJoCo's offscreen renderer can start here (else: skip with its one-line reason, or fail under CI)."""
    from vslam_control.world.mujoco_camera import MujocoMarkerRenderer

    try:
        MujocoMarkerRenderer(BOARD.layout(), CameraIntrinsics(64, 48, 40.0, 40.0, 31.5, 23.5)).close()
    except ConfigError as exc:
        if os.environ.get('CI'):
            pytest.fail(f'CI: {exc}')
        pytest.skip(str(exc))
    return MujocoMarkerRenderer


# --------------------------------------------------------------------------- recovery

def test_known_intrinsics_from_the_package_renderer(package_result):
    res = package_result
    assert_recovered(res)
    assert res.model == 'plumb_bob' and len(res.D) == 5
    assert len(res.used) >= 12 and len(res.used) + len(res.rejected) == N_VIEWS
    assert res.coverage >= 0.8
    assert res.corners % 4 == 0 and res.corners >= 4 * ci.MIN_MARKERS * len(res.used)


def test_known_intrinsics_from_mujocos_renderer(gl):
    renderer = gl(BOARD.layout(), CAM, pixel_noise_std=2.0, seed=7)
    try:
        images = render_views(renderer, board_poses(BOARD, CAM, 12, seed=2))
    finally:
        renderer.close()
    res = ci.calibrate_intrinsics(named(images), BOARD)
    assert_recovered(res)
    assert len(res.used) >= 9


def test_rational_model(package_views):
    res = ci.calibrate_intrinsics(named(package_views), BOARD, model='rational')
    assert res.distortion_model == 'rational_polynomial' and len(res.D) == 8 and len(res.std_D) == 8
    K = res.K
    err = np.array([K[0, 0] - CAM.fx, K[1, 1] - CAM.fy, K[0, 2] - CAM.cx, K[1, 2] - CAM.cy])
    assert np.all(np.abs(err) < 0.5), err
    # Its 8 coefficients are not unique (numerator and denominator trade off): the distortion they describe is
    # compared, over a grid of the image (up to 40 px from the border).
    u, v = np.meshgrid(np.linspace(40, 1240, 13), np.linspace(40, 920, 9))
    px = np.column_stack((u.ravel(), v.ravel()))
    ray = (CAM.ideal_pixels(px) - (CAM.cx, CAM.cy)) / (CAM.fx, CAM.fy)
    again = res.camera.project(np.column_stack((ray, np.ones(len(ray)))))
    assert np.abs(again - px).max() < 0.5
    assert 0.0 < res.rms_px < 0.3
    with pytest.raises(ConfigError, match='plumb_bob'):
        ci.camera_node_params(res)


def test_poor_views_are_rejected_with_their_reason(package_views):
    one = MarkerBoard(1, 2, 0.04, 0.01, first_id=BOARD.first_id)     # a board of markers 200, 201
    lone = MarkerRenderer(one.layout(), CAM, pixel_noise_std=2.0).render([board_poses(BOARD, CAM, 1)[0]], 0)
    blank = MarkerRenderer(BOARD.layout(), CAM, pixel_noise_std=2.0).blank(0)
    far_pose = board_poses(BOARD, CAM, 1, near_m=1.5, far_m=1.5)[0]
    far = MarkerRenderer(BOARD.layout(), CAM, pixel_noise_std=0.0).render([far_pose], 0)
    small = cv2.resize(package_views[0], (640, 480))
    extra = [('lone', lone, ''), ('blank', blank, ''), ('far', far, ''), ('small', small, ''),
             ('broken', None, 'not a readable image')]
    res = ci.calibrate_intrinsics(named(package_views[:10]) + extra, BOARD)
    why = {r.name: r.reason for r in res.rejected}
    assert why['lone'].startswith('2 markers of the board found (at least 4)'), why
    assert why['blank'].startswith('0 markers'), why
    assert re.match(r'the board spans [0-9]+ % of the image \(at least 20 %\)', why['far']), why
    assert why['small'] == '640x480 px, not the 1280x960 of the first view'
    assert why['broken'] == 'not a readable image'
    assert not set(why) & set(res.used)
    assert_recovered(res)


def test_a_view_of_another_board_is_rejected_as_an_outlier(package_views):
    """A view of a board with the same ids but a 3 % larger pitch: its corners fit no pose of the board."""
    other = MarkerBoard(6, 8, 0.04, 0.0115)
    pose = board_poses(BOARD, CAM, 3, seed=1)[2]
    odd = MarkerRenderer(other.layout(), CAM, pixel_noise_std=2.0).render([pose], 0)
    res = ci.calibrate_intrinsics(named(package_views[:12]) + [('other', odd, '')], BOARD)
    why = {r.name: r.reason for r in res.rejected}
    assert re.match(r'reprojection RMS [0-9.]+ px, over [0-9.]+ px \(3x the median view\)', why['other']), why
    assert 'other' not in res.used
    assert_recovered(res)


def test_the_board_geometry_is_opencvs_and_the_rendered_layouts():
    """The corners the calibration uses are OpenCV's GridBoard's, and the layout both renderers draw puts the
    same corners at the board's pose."""
    np.testing.assert_allclose(BOARD.object_corners(), np.array(BOARD.cv_board().getObjPoints()), atol=1e-7)
    np.testing.assert_array_equal(BOARD.cv_board().getIds().ravel(), np.arange(200, 248))
    R, p = cv2.Rodrigues(np.array([0.3, -0.2, 0.5]))[0], np.array([1.0, 2.0, 3.0])
    np.testing.assert_allclose(BOARD.layout(R, p).corners(), BOARD.object_corners() @ R.T + p, atol=1e-12)
    assert BOARD.object_corners()[1, 0, 0] == pytest.approx(0.05) and BOARD.object_corners()[8, 0, 1] == \
        pytest.approx(0.05)


# --------------------------------------------------------------------------- files

def test_camera_info_round_trips_and_the_overlay_loads_into_the_scenario(package_result, tmp_path):
    res = package_result
    text = ci.camera_info_yaml(res, 'my_cam')
    data = yaml.safe_load(text)
    assert set(data) == {'image_width', 'image_height', 'camera_name', 'camera_matrix', 'distortion_model',
                         'distortion_coefficients', 'rectification_matrix', 'projection_matrix'}
    assert data['camera_name'] == 'my_cam' and data['distortion_model'] == 'plumb_bob'
    assert (data['camera_matrix']['rows'], data['camera_matrix']['cols']) == (3, 3)
    assert (data['projection_matrix']['rows'], data['projection_matrix']['cols']) == (3, 4)
    assert data['distortion_coefficients'] == {'rows': 1, 'cols': 5, 'data': [float(v) for v in res.D]}
    back = ci.read_camera_info(text)
    assert (back.width, back.height) == (1280, 960)
    np.testing.assert_array_equal(back.K, res.K)
    np.testing.assert_array_equal(back.D, res.D)
    np.testing.assert_array_equal(np.reshape(data['projection_matrix']['data'], (3, 4))[:, :3], res.K)
    overlay = tmp_path / 'camera_overlay.yaml'
    overlay.write_text(ci.overlay_yaml(res))
    scn = load_scenario('camera.yaml', [], [overlay])
    cam = scn.sections['camera_node']
    assert (cam['fx'], cam['fy'], cam['cx'], cam['cy']) == (res.K[0, 0], res.K[1, 1], res.K[0, 2], res.K[1, 2])
    assert cam['distortion'] == [float(v) for v in res.D]
    assert scn.sections['camera_node']['pixel_noise_std'] == 2.0          # the rest of the scenario is kept


# --------------------------------------------------------------------------- the command line

def run(capsys, tool, *argv):
    rc = tool.main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return rc, out.strip().splitlines(), err.strip().splitlines()


@pytest.fixture(scope='module')
def png_dir(package_views, tmp_path_factory):
    d = tmp_path_factory.mktemp('views')
    for k, im in enumerate(package_views):
        cv2.imwrite(str(d / f'view{k:02d}.png'), im)
    return d


def test_cli_on_a_directory_of_pngs(png_dir, tmp_path, capsys):
    rc, out, err = run(capsys, C, 'intrinsics', png_dir, *BOARD_ARGS, '--out', tmp_path / 'calib')
    assert rc == 0, err
    back = ci.read_camera_info((tmp_path / 'calib' / 'camera_info.yaml').read_text())
    assert abs(back.fx - CAM.fx) < 0.5 and abs(back.cy - CAM.cy) < 0.5
    assert (tmp_path / 'calib' / 'camera_overlay.yaml').is_file()
    text = '\n'.join(out)
    assert re.search(r'reprojection RMS 0\.[0-9]+ px', text) and 'coverage: ' in text and ' ± ' in text
    assert re.search(r'views: [0-9]+ used, [0-9]+ rejected', text)


def image_cdr(ts, ns, image):
    T = ts.types
    sec, nsec = divmod(ns, 1_000_000_000)
    msg = T['sensor_msgs/msg/Image'](
        header=T['std_msgs/msg/Header'](stamp=T['builtin_interfaces/msg/Time'](sec=sec, nanosec=nsec),
                                        frame_id='camera'),
        height=image.shape[0], width=image.shape[1], encoding='mono8', is_bigendian=0, step=image.shape[1],
        data=np.ascontiguousarray(image).reshape(-1))
    return ts.serialize_cdr(msg, 'sensor_msgs/msg/Image')


def test_cli_on_a_bag(package_views, tmp_path, capsys):
    ts = get_typestore(Stores.ROS2_JAZZY)
    image_topic = next(t for t in tp.CAMERA_TOPICS if t.name == '/camera/image_raw')
    with BagWriter(tmp_path / 'bag', [image_topic], compress=True) as bw:
        for k, im in enumerate(package_views):
            bw.write('/camera/image_raw', (k + 1) * 20_000_000, image_cdr(ts, (k + 1) * 20_000_000, im))
    rc, out, err = run(capsys, C, 'intrinsics', tmp_path / 'bag', *BOARD_ARGS, '--out', tmp_path / 'calib')
    assert rc == 0, err
    back = ci.read_camera_info((tmp_path / 'calib' / 'camera_info.yaml').read_text())
    assert np.all(np.abs(np.array([back.fx, back.fy, back.cx, back.cy]) - [CAM.fx, CAM.fy, CAM.cx, CAM.cy]) < 0.5)
    rc, out, err = run(capsys, C, 'intrinsics', tmp_path / 'bag', *BOARD_ARGS, '--topic', '/other',
                       '--out', tmp_path / 'none')
    assert rc == 2 and len(err) == 1 and '/other is not in the bag' in err[0] and '/camera/image_raw' in err[0]
    assert not (tmp_path / 'none').exists()


def _bad_bag(path):
    path.mkdir()
    (path / 'metadata.yaml').write_text('rosbag2_bagfile_information: {version: 9, storage_identifier: mcap}\n')
    return path


@pytest.mark.parametrize('case', ['empty_dir', 'missing', 'bad_bag', 'never_seen', 'bad_board', 'gap'])
def test_cli_bad_input_is_one_line_and_exit_2(case, png_dir, tmp_path, capsys):
    args = ['intrinsics', None, *BOARD_ARGS, '--out', tmp_path / 'calib']
    words = {'empty_dir': 'holds no images', 'missing': 'does not exist', 'bad_bag': 'cannot open',
             'never_seen': '0 of 16 views show the board', 'bad_board': "'6by8' is not ROWSxCOLS",
             'gap': '--gap-mm: the gap must hold the quiet zones'}[case]
    if case == 'empty_dir':
        (tmp_path / 'empty').mkdir()
        args[1] = tmp_path / 'empty'
    elif case == 'missing':
        args[1] = tmp_path / 'nowhere'
    elif case == 'bad_bag':
        args[1] = _bad_bag(tmp_path / 'bag')
    else:
        args[1] = png_dir
    if case == 'never_seen':
        args += ['--first-id', '300']                   # the printed board has ids 200-247
    if case == 'bad_board':
        args[3] = '6by8'
    if case == 'gap':
        args[7] = '1'
    rc, out, err = run(capsys, C, *args)
    assert rc == 2 and len(err) == 1, err
    assert err[0].startswith('vslam_calibrate: error: ') and words in err[0], err
    assert not (tmp_path / 'calib').exists()


# --------------------------------------------------------------------------- the printed board

def test_vslam_markers_prints_the_board(tmp_path, capsys):
    dpi = 300
    rc, out, err = run(capsys, M, '--board', '3x4', '--size-mm', '24', '--gap-mm', '6', '--first-id', '210',
                       '--dpi', dpi, '--out', tmp_path / 'board.png')
    assert rc == 0, err
    gray = cv2.imread(str(tmp_path / 'board.png'), cv2.IMREAD_GRAYSCALE)
    board = MarkerBoard(3, 4, 0.024, 0.006, first_id=210)
    ids, corners = ci.BoardDetector(board).detect(gray)
    assert sorted(ids) == list(range(210, 222))
    order = np.argsort(ids)
    tl = corners[order][:, 0, :].reshape(3, 4, 2)           # top-left corners, row by row
    pitch_px = (24 + 6) / 25.4 * dpi
    np.testing.assert_allclose(np.diff(tl[:, :, 0], axis=1), pitch_px, atol=1.0)
    np.testing.assert_allclose(np.diff(tl[:, :, 1], axis=0), pitch_px, atol=1.0)
    side = np.linalg.norm(corners[:, 1] - corners[:, 0], axis=1)
    np.testing.assert_allclose(side, round(24 / 25.4 * dpi / 8) * 8, atol=1.0)     # whole pixels per cell
    rc, out, err = run(capsys, M, '--board', '3x4', '--size-mm', '24', '--gap-mm', '6', '--page', 'fit',
                       '--out', tmp_path / 'board.pdf')
    assert rc == 0, err
    data = (tmp_path / 'board.pdf').read_bytes()
    assert data.startswith(b'%PDF-') and len(re.findall(rb'/Type\s*/Page(?![A-Za-z])', data)) == 1
    box = [float(v) for v in re.search(rb'/MediaBox\s*\[([^\]]*)\]', data)[1].split()]
    w_mm, h_mm = box[2] / 72 * 25.4, box[3] / 72 * 25.4
    assert w_mm >= 4 * 30 - 6 + 6 + 20 and h_mm >= 3 * 30 - 6 + 6 + 20
    assert '3 x 4 board (rows x cols), apriltag_36h11 ids 200-211' in out[0]


@pytest.mark.parametrize('argv, words', [
    (['--board', '6x8', '--size-mm', '40', '--out', 'b.pdf'], '--gap-mm: a board needs the gap'),
    (['--board', '6x8', '--size-mm', '40', '--gap-mm', '10', '--out', 'b.pdf'], 'does not fit on a4'),
    (['--board', '6x8', '--size-mm', '40', '--gap-mm', '10', '--first-id', '560', '--out', 'b.pdf'],
     'are not all in apriltag_36h11'),
    (['--ids', '1', '--board', '2x2', '--size-mm', '40', '--gap-mm', '10', '--out', 'b.pdf'], 'give either'),
])
def test_vslam_markers_board_bad_input(argv, words, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    rc, out, err = run(capsys, M, *argv)
    assert rc == 2 and len(err) == 1 and words in err[0], err
    assert not list(tmp_path.iterdir())
