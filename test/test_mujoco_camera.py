"""MuJoCo's camera (issue 26, item 4): images MuJoCo renders of the same markers with the same camera_info.

MuJoCo's projection is the package's K to a fraction of a pixel; the detector finds in MuJoCo's frame at the start
of config/camera.yaml the markers it finds in the package's, and measures them within millimetres; the closed loop
of config/camera_mujoco.yaml (the MuJoCo plant) converges through MuJoCo's images; where the OpenGL context cannot
start, vslam_sim stops with one line naming MUJOCO_GL. The tests that render skip, with the reason, only where
MuJoCo's offscreen renderer cannot start and CI is unset (.ci/run sets it: there they fail instead).
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from vslam_control.errors import ConfigError
from vslam_control.perception.camera_model import CameraIntrinsics
from vslam_control.perception.detector import DetectorConfig, MarkerDetector
from vslam_control.perception.markers import BLACK, UNIT_CORNERS, WHITE, MarkerLayout
from vslam_control.perception.render import MarkerRenderer
from vslam_control.scenario import components
from vslam_control.scenario.schema import load_scenario

ROOT = Path(__file__).resolve().parents[1]
CAMERA = str(ROOT / 'config' / 'camera.yaml')
CAMERA_MUJOCO = str(ROOT / 'config' / 'camera_mujoco.yaml')
FAMILY = 'apriltag_36h11'
VGA = ['camera.image_width=640', 'camera.image_height=480', 'camera.fx=300', 'camera.fy=300', 'camera.cx=319.5',
       'camera.cy=239.5']
#: an off-centre principal point and unequal focal lengths, so that a wrong sign, origin or axis shows
CAM = CameraIntrinsics(640, 480, 400.0, 420.0, 300.3, 250.7)
#: base ← optical of a camera at the origin looking along base +x
R0 = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


@pytest.fixture(scope='module')
def gl():
    """MuJoCo's offscreen renderer can start here (else: skip with its one-line reason, or fail under CI)."""
    from vslam_control.world.mujoco_camera import MujocoMarkerRenderer

    layout = MarkerLayout.facing(FAMILY, [0], [[2.0, 0.0, 0.0]], 0.3, facing_point=(0.0, 0.0, 0.0))
    try:
        MujocoMarkerRenderer(layout, CameraIntrinsics(64, 48, 40.0, 40.0, 31.5, 23.5)).close()
    except ConfigError as exc:
        if os.environ.get('CI'):
            pytest.fail(f'CI: {exc}')
        pytest.skip(str(exc))
    return MujocoMarkerRenderer


def wall(cam: CameraIntrinsics, pixels, dist: float = 2.0) -> MarkerLayout:
    """0.3 m markers facing the camera (R0 at the origin), their centres on the rays through ``pixels``."""
    rays = np.array([R0 @ np.array([(u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, 1.0]) for u, v in pixels])
    centres = dist * rays / np.linalg.norm(rays, axis=1, keepdims=True)
    return MarkerLayout.facing(FAMILY, np.arange(len(pixels)), centres, 0.3, facing_point=(0.0, 0.0, 0.0))


def rotvec(w) -> np.ndarray:
    return cv2.Rodrigues(np.asarray(w, dtype=float))[0]


# --------------------------------------------------------------------------- the projection is K
def test_projection_matches_K(gl):
    """Marker corners found by cv2.aruco in MuJoCo's images against cv2.projectPoints of the true corners with K:
    no mean offset (principal point), no scale error across the image (focal lengths), sub-pixel per corner."""
    layout = wall(CAM, [(130, 120), (510, 120), (300, 250), (130, 370), (520, 370)])
    renderer = gl(layout, CAM)
    detector = MarkerDetector(DetectorConfig(FAMILY, {int(i): 0.3 for i in layout.ids}))
    rng = np.random.default_rng(3)
    corners = layout.corners()
    errors = []
    for i in range(6):
        R = R0 @ rotvec(rng.normal(0.0, 0.02, 3)) if i else R0
        p = rng.normal(0.0, 0.03, 3) if i else np.zeros(3)
        det = detector.detect(renderer.render([(R, p)], i), CAM)
        assert sorted(det.marker_ids.tolist()) == layout.ids.tolist(), i
        for mid, found in zip(det.marker_ids, det.corners_px):
            rvec = cv2.Rodrigues(R.T)[0]
            proj, _ = cv2.projectPoints(corners[mid], rvec, -R.T @ p, CAM.K, None)
            errors.append(found - proj.reshape(4, 2))
    errors = np.array(errors)                                  # (markers x poses, 4, 2) [px]
    assert np.abs(errors.mean(axis=(0, 1))).max() < 0.05, errors.mean(axis=(0, 1))
    assert np.abs(errors.mean(axis=1)).max() < 0.2              # each marker's centre
    assert np.abs(errors).max() < 0.5


def test_blur_noise_and_blank_are_the_package_step(gl):
    """Motion blur is the mean of the canvases at the exposure's poses; noise, quantisation and the covered view are
    the package's (the same seed and step give the same noise); a frame is a pure function of poses and step."""
    layout = wall(CAM, [(300, 250)])
    renderer = gl(layout, CAM, 110.0, 2.0, 7)
    package = MarkerRenderer(layout, CAM, 110.0, 2.0, 7)
    poses = [(R0, np.zeros(3)), (R0 @ rotvec([0.0, 0.01, 0.0]), np.array([0.0, 0.02, 0.0]))]
    blurred = renderer.render(poses, 5)
    mean = 0.5 * (renderer.canvas(*poses[0]) + renderer.canvas(*poses[1]))
    assert np.array_equal(blurred, package.finish(mean, 5))
    assert np.array_equal(renderer.render(poses, 5), blurred)
    assert not np.array_equal(renderer.render(poses, 6), blurred)            # the noise of another step
    assert np.array_equal(renderer.blank(5), package.blank(5))


# --------------------------------------------------------------------------- config/camera.yaml's start frame
def test_start_frame_detects_what_the_package_renderer_shows(gl):
    """At the start pose of config/camera.yaml (1280x960, plumb_bob, noise): MuJoCo's frame shows the same grey levels
    (background, BLACK, WHITE), the detector finds the same markers as in the package's frame and measures them
    within a few mm of the truth."""
    found = {}
    for name in ('package', 'mujoco'):
        scn = load_scenario(CAMERA, [f'camera_node.renderer={name}'])
        robot = components.build_robot(scn)
        q0 = np.asarray(scn.value('simulator_node', 'q0'), dtype=float)
        sensor = components.build_camera_sensor(scn)
        R, p = robot.camera_pose(q0)
        ids, pts = sensor.measure(R, p, 0.0)
        index = {int(i): j for j, i in enumerate(sensor.ids)}
        truth = (sensor.positions[[index[int(i)] for i in ids]] - p) @ R
        found[name] = (ids, np.linalg.norm(pts - truth, axis=1), sensor)
    ids_mj, err_mj, sensor = found['mujoco']
    assert type(sensor.camera.renderer).__name__ == 'MujocoMarkerRenderer'
    assert len(ids_mj) >= 15 and ids_mj.tolist() == found['package'][0].tolist()
    assert np.median(err_mj) < 2e-3 and err_mj.max() < 10e-3, 1e3 * err_mj
    canvas = sensor.camera.renderer.canvas(*robot.camera_pose(q0))
    levels = np.bincount(np.rint(canvas).astype(np.int64).ravel(), minlength=256)
    assert int(np.argmax(levels)) == 110                                   # the wall
    assert abs(np.percentile(canvas, 0.5) - BLACK) <= 2 and abs(np.percentile(canvas, 99.5) - WHITE) <= 2


# --------------------------------------------------------------------------- the closed loop
def test_closed_loop_on_the_mujoco_plant_through_mujocos_camera(gl):
    """1.5 s of config/camera_mujoco.yaml at 640x480 (same lens): the MuJoCo plant and MuJoCo's images; the estimate
    starts 0.86 m off and comes within 2 cm of the true camera position, every frame detected."""
    from vslam_control.world.mujoco_plant import MujocoArmSimulator
    from vslam_control.world.offline_loop import ClosedLoop

    loop = ClosedLoop(load_scenario(CAMERA_MUJOCO, VGA + ['simulator_node.duration_s=1.5']))
    assert isinstance(loop.sim, MujocoArmSimulator)
    assert type(loop.camera.camera.renderer).__name__ == 'MujocoMarkerRenderer'
    result = loop.run()
    err = np.linalg.norm(result.log.p_hat - result.log.p_true, axis=1)
    assert err[0] > 0.5 and err[-1] < 0.02, (err[0], err[-1])
    assert result.extra['camera']['frames'] == 75
    assert loop.camera.camera.renderer.renders == 75


# --------------------------------------------------------------------------- selection, config, the error
def test_renderer_selection_and_the_mujoco_config():
    """auto: MuJoCo's camera on the MuJoCo plant, the package's on Pinocchio's; camera_mujoco.yaml is camera.yaml
    but for the plant, its integrator and the renderer."""
    assert components.camera_renderer(load_scenario(CAMERA)) == 'package'
    assert components.camera_renderer(load_scenario(CAMERA, ['simulator_node.plant=mujoco'])) == 'mujoco'
    assert components.camera_renderer(load_scenario(CAMERA_MUJOCO)) == 'mujoco'
    assert components.camera_renderer(load_scenario(CAMERA_MUJOCO, ['camera_node.renderer=package'])) == 'package'
    with pytest.raises(ConfigError, match='camera_node.renderer'):
        load_scenario(CAMERA, ['camera_node.renderer=blender'])

    def flat(path):
        raw = yaml.safe_load(Path(path).read_text())
        return {(s, k): v for s, body in raw.items() for k, v in body['ros__parameters'].items()}

    a, b = flat(CAMERA), flat(CAMERA_MUJOCO)
    differ = {key for key in a.keys() | b.keys() if a.get(key, None) != b.get(key, None)}
    assert differ == {('simulator_node', 'plant'), ('simulator_node', 'mujoco_integrator'),
                      ('camera_node', 'renderer')}
    assert (b[('simulator_node', 'plant')], b[('simulator_node', 'mujoco_integrator')],
            b[('camera_node', 'renderer')]) == ('mujoco', 'implicitfast', 'mujoco')


def test_no_gl_context_is_one_line_and_exit_2(tmp_path):
    """MUJOCO_GL=glfw without a display: vslam_sim stops before writing anything, with one line naming MUJOCO_GL and
    exit code 2 (the package's renderer is never put in its place)."""
    env = {k: v for k, v in os.environ.items() if k not in ('DISPLAY', 'WAYLAND_DISPLAY')}
    env.update(MUJOCO_GL='glfw', PYTHONPATH=str(ROOT) + os.pathsep + env.get('PYTHONPATH', ''))
    out = tmp_path / 'out'
    proc = subprocess.run([sys.executable, '-m', 'vslam_control.cli.sim', '--config', CAMERA_MUJOCO, '--set',
                           'simulator_node.duration_s=0.1', '--out', str(out), '--quiet'],
                          capture_output=True, text=True, env=env, cwd=tmp_path, timeout=600)
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2, proc.stderr
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith('vslam_sim: error: camera_node.renderer: ') and 'MUJOCO_GL=glfw' in lines[0], lines
    assert not out.exists()


def test_unit_corners_order_is_the_planes_texture_order(gl):
    """A marker turned 90 deg in its plane is still found with its corners where its layout puts them (the texture
    is not mirrored or turned on the plane geom)."""
    base = wall(CAM, [(300, 250)])
    turn = rotvec(base.rotations[0][:, 2] * np.pi / 2)
    layout = MarkerLayout(FAMILY, base.ids, base.centres, (turn @ base.rotations[0])[None], base.sizes)
    det = MarkerDetector(DetectorConfig(FAMILY, {0: 0.3})).detect(gl(layout, CAM).render([(R0, np.zeros(3))], 0), CAM)
    corners = layout.centres[0] + (UNIT_CORNERS * 0.3) @ layout.rotations[0].T
    proj, _ = cv2.projectPoints(corners, cv2.Rodrigues(R0.T)[0], np.zeros(3), CAM.K, None)
    assert det.marker_ids.tolist() == [0]
    assert np.abs(det.corners_px[0] - proj.reshape(4, 2)).max() < 0.5


@pytest.mark.alone
def test_lockstep_nodes_through_mujocos_camera_reproduce_the_offline_loop(gl, tmp_path):
    """vslam_run in lockstep (separate processes) on config/camera_mujoco.yaml: camera_node renders through MuJoCo's
    renderer in its own process (renderer auto, from the plant it borrows), and the run equals the offline loop
    through the same images to 1e-9 (640x480, 0.4 s)."""
    import json

    from test_pipeline import vslam_run

    from vslam_control.recording.bag_replay import read_run_log
    from vslam_control.world.offline_loop import run_closed_loop

    overrides = [*VGA, 'simulator_node.duration_s=0.4', 'camera_node.renderer=auto']
    bag = tmp_path / 'camera_mujoco'
    proc = vslam_run('--config', CAMERA_MUJOCO, '--bag', str(bag), '--no-metrics',
                     *[a for o in overrides for a in ('--set', o)], timeout=900)
    assert proc.returncode == 0, proc.stderr
    log, info = read_run_log(bag)
    off = run_closed_loop(load_scenario(CAMERA_MUJOCO, overrides)).log
    assert len(log.t) == len(off.t) == 400
    for f in ('p_true', 'R_true', 'p_hat', 'R_hat', 'p_des', 'R_des', 'tau'):
        diff = float(np.max(np.abs(getattr(log, f) - getattr(off, f))))
        assert diff <= 1e-9, f'{f} differs by {diff}'
    assert info['message_counts']['/camera/image_raw'] == info['message_counts']['/landmarks'] == 20
    # the estimate moved toward the truth through MuJoCo's images (it starts 0.86 m off)
    err = np.linalg.norm(log.p_hat - log.p_true, axis=1)
    assert err[-1] < 0.5 * err[0]
    assert json.loads((bag / 'vslam_run_report.json').read_text())['lost'] == {}
