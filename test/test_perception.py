"""Perception (the camera path): marker geometry, the pinhole + plumb_bob camera model, the renderer (determinism,
noise, culling, occlusion, geometry, occlusion windows, motion blur), the marker detector (accuracy, corner
landmarks, every drop reason, bad images) and the offline camera sensor of config/camera.yaml.

Scenes are built by hand: a camera at the origin looking along base +x (R0), markers placed on rays through chosen
pixels, so every expected value (pixel, camera-frame point, range) is known independently of the code under test.
"""

from pathlib import Path

import cv2
import numpy as np
import pytest

from vslam_control.perception.camera_model import CameraIntrinsics, CameraModelError
from vslam_control.perception.detector import DetectorConfig, ImageError, MarkerDetector
from vslam_control.perception.markers import BLACK, WHITE, MarkerLayout, wall_rotation
from vslam_control.perception.render import MarkerRenderer, SimulatedCamera
from vslam_control.scenario import components
from vslam_control.scenario.schema import load_scenario

ROOT = Path(__file__).resolve().parents[1]
CAMERA_YAML = str(ROOT / 'config' / 'camera.yaml')
FAMILY = 'apriltag_36h11'

#: base ← optical of a camera at the origin looking along base +x (x right = base -y, y down = base -z)
R0 = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
P0 = np.zeros(3)
CAM = CameraIntrinsics(640, 480, 300.0, 300.0, 319.5, 239.5)
CAMD = CameraIntrinsics(640, 480, 300.0, 300.0, 319.5, 239.5, (-0.12, 0.03, 0.0, 0.0, 0.0))
BACKGROUND = 110


# --------------------------------------------------------------------------- helpers
def rot(axis, deg: float) -> np.ndarray:
    a = np.asarray(axis, dtype=float)
    return cv2.Rodrigues(a / np.linalg.norm(a) * np.radians(deg))[0]


def look_at(eye, target, up=(0.0, 0.0, 1.0)):
    """(R, p) base ← optical of a camera at ``eye`` looking at ``target`` with image up = ``up``."""
    eye = np.asarray(eye, dtype=float)
    z = np.asarray(target, dtype=float) - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    return np.column_stack((x, np.cross(z, x), z)), eye


def ray(u: float, v: float, cam: CameraIntrinsics = CAM) -> np.ndarray:
    """Unit base-frame direction of the ray through ideal pixel (u, v) of the camera (R0, P0)."""
    d = R0 @ np.array([(u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, 1.0])
    return d / np.linalg.norm(d)


def to_cam(points, R=R0, p=P0) -> np.ndarray:
    return (np.asarray(points, dtype=float) - p) @ R


def layout(ids, centres, sizes=0.3, normals=None) -> MarkerLayout:
    return MarkerLayout.facing(FAMILY, ids, centres, sizes, normals, facing_point=(0.0, 0.0, 0.0))


def facing_marker(u, v, dist, angle_deg=0.0, axis=(0.0, 0.0, 1.0), cam=CAM):
    """Centre and normal of a marker on the ray through (u, v), ``dist`` away, turned ``angle_deg`` from facing
    the camera about ``axis`` (the viewing angle is ``angle_deg`` when axis ⟂ ray)."""
    d = ray(u, v, cam)
    return d * dist, rot(axis, angle_deg) @ -d if angle_deg else -d


def detector(sizes, **kw) -> MarkerDetector:
    return MarkerDetector(DetectorConfig(family=FAMILY, marker_sizes=sizes, **kw))


def render(lay, cam=CAM, R=R0, p=P0, k=0, **kw) -> np.ndarray:
    return MarkerRenderer(lay, cam, background=BACKGROUND, **kw).render([(R, p)], k)


# --------------------------------------------------------------------------- 1. marker geometry
NORMALS = [(-1.0, 0.0, 0.0), (-1.0, 0.6, 0.0), (0.3, -1.0, 0.0), (-1.0, 0.4, 0.5), (0.5, 0.5, -0.6),
           (0.0, 0.0, 1.0), (0.0, 0.0, -1.0), (0.2, -0.1, 1.0)]


@pytest.mark.parametrize('normal', NORMALS)
@pytest.mark.parametrize('size', [0.3, 0.55])
def test_corners_are_a_square_of_side_size_in_the_marker_plane_in_aruco_order(normal, size):
    centre = np.array([4.0, -0.5, 1.2])
    lay = MarkerLayout.facing(FAMILY, [7], [centre], size, [normal])
    c = lay.corners()[0]
    n = np.asarray(normal) / np.linalg.norm(normal)
    sides = np.linalg.norm(np.roll(c, -1, axis=0) - c, axis=1)
    assert np.allclose(sides, size, atol=1e-12)
    assert np.allclose([np.linalg.norm(c[2] - c[0]), np.linalg.norm(c[3] - c[1])], size * np.sqrt(2), atol=1e-12)
    assert np.allclose(c.mean(axis=0), centre, atol=1e-12)
    assert np.allclose((c - centre) @ n, 0.0, atol=1e-12)
    # Seen from the front (a camera on the normal looking back at the marker, image up = base +z, or base +x for
    # a marker on the floor or ceiling): 0 top-left, 1 top-right, 2 bottom-right, 3 bottom-left.
    up = (1.0, 0.0, 0.0) if abs(n[2]) >= 0.95 else (0.0, 0.0, 1.0)
    R, p = look_at(centre + 2.0 * n, centre, up)
    px = CAM.project(to_cam(c, R, p))
    (u0, v0), (u1, v1), (u2, v2), (u3, v3) = px
    assert u1 - u0 > 10 and u2 - u3 > 10                    # 1 right of 0, 2 right of 3
    assert v3 - v0 > 10 and v2 - v1 > 10                    # image v grows downwards: 3 below 0, 2 below 1
    assert np.allclose([u0 - u3, u1 - u2, v0 - v1, v3 - v2], 0.0, atol=1e-9)     # an upright square
    if abs(n[2]) < 1e-12:                                     # a vertical marker: top = base +z side
        assert np.allclose(c[:, 2], centre[2] + np.array([1, 1, -1, -1]) * size / 2, atol=1e-12)


def test_facing_point_and_landmark_points():
    centres = np.array([[4.0, -1.0, 0.5], [5.0, 1.0, 2.0], [4.5, 0.2, 1.3]])
    lay = MarkerLayout.facing(FAMILY, [3, 10, 0], centres, [0.3, 0.2, 0.4], facing_point=(3.0, 0.0, 1.3))
    towards = np.array([3.0, 0.0, 1.3]) - centres
    assert np.allclose(lay.rotations[:, :, 2], towards / np.linalg.norm(towards, axis=1)[:, None], atol=1e-12)
    ids, pts = lay.landmark_points('corners')
    assert ids.tolist() == [12, 13, 14, 15, 40, 41, 42, 43, 0, 1, 2, 3]          # 4·id + c
    assert np.array_equal(pts, lay.corners().reshape(-1, 3))
    ids, pts = lay.landmark_points('centre')
    assert ids.tolist() == [3, 10, 0] and np.array_equal(pts, centres)
    with pytest.raises(ValueError):
        lay.landmark_points('edges')
    with pytest.raises(ValueError):
        MarkerLayout.facing(FAMILY, [1], [[3.0, 0.0, 1.3]], 0.3, facing_point=(3.0, 0.0, 1.3))


@pytest.mark.parametrize('normal', NORMALS + [(0.31, 0.0, 0.95), (3.0, -4.0, 12.0)])
def test_wall_rotation_is_proper_with_z_along_the_normal(normal):
    R = wall_rotation(np.array(normal))
    n = np.asarray(normal) / np.linalg.norm(normal)
    assert np.allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert abs(np.linalg.det(R) - 1.0) < 1e-12
    assert np.allclose(R[:, 2], n, atol=1e-12)
    # y is "up" projected on the marker plane (so x = y × z is orthogonal to up): base +z on a wall, base +x on
    # the floor or ceiling
    up = 2 if abs(n[2]) < 0.95 else 0
    assert R[up, 1] > 0.0 and abs(R[up, 0]) < 1e-12


# --------------------------------------------------------------------------- 2. camera model
D_CASES = [(0.0, 0.0, 0.0, 0.0, 0.0), (-0.12, 0.03, 0.0, 0.0, 0.0), (-0.3, 0.1, 0.002, -0.001, -0.02),
           (0.05, -0.01, -0.003, 0.004, 0.001)]


def points_in_view(rng, n=400):
    """Camera-frame points whose ideal projection is inside the 640x480 image, 0.3-8 m deep."""
    z = rng.uniform(0.3, 8.0, n)
    return np.column_stack((rng.uniform(-319.5, 320.5, n) / 300 * z, rng.uniform(-239.5, 240.5, n) / 300 * z, z))


@pytest.mark.parametrize('D', D_CASES)
def test_project_matches_cv2_projectPoints(D, rng):
    cam = CameraIntrinsics(640, 480, 310.0, 295.0, 322.0, 236.5, D)
    pts = points_in_view(rng)
    ref = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), cam.K, np.asarray(D, dtype=float))[0].reshape(-1, 2)
    assert np.max(np.abs(cam.project(pts) - ref)) < 1e-9


@pytest.mark.parametrize('D', D_CASES)
def test_ideal_pixels_inverts_the_distortion(D, rng):
    cam = CameraIntrinsics(640, 480, 300.0, 300.0, 319.5, 239.5, D)
    pts = points_in_view(rng)
    ideal = np.column_stack((cam.fx * pts[:, 0] / pts[:, 2] + cam.cx, cam.fy * pts[:, 1] / pts[:, 2] + cam.cy))
    assert np.max(np.abs(cam.ideal_pixels(cam.project(pts)) - ideal)) < 1e-6
    assert cam.distorted == any(D)


@pytest.mark.parametrize('args', [
    dict(fx=0.0), dict(fy=0.0), dict(fx=-300.0), dict(fy=-1.0), dict(fx=float('nan')), dict(cy=float('inf')),
    dict(distortion=(0.1, float('nan'), 0.0, 0.0, 0.0)), dict(distortion=(0.1, 0.0, 0.0)),
    dict(distortion=(0.1,) * 6), dict(distortion=(0.0,) * 9), dict(width=0), dict(height=4), dict(width=640.0),
], ids=lambda a: ','.join(f'{k}={v}' for k, v in a.items()))
def test_invalid_intrinsics_raise(args):
    kw = dict(width=640, height=480, fx=300.0, fy=300.0, cx=319.5, cy=239.5, distortion=(0.0,) * 5) | args
    with pytest.raises(CameraModelError):
        CameraIntrinsics(**kw)


def test_from_matrix():
    K = [[300.0, 0.0, 319.5], [0.0, 290.0, 239.5], [0.0, 0.0, 1.0]]
    cam = CameraIntrinsics.from_matrix(640, 480, np.ravel(K), [-0.12, 0.03, 0.0, 0.0, 0.0])
    assert np.array_equal(cam.K, K) and np.array_equal(cam.D, [-0.12, 0.03, 0.0, 0.0, 0.0])
    assert np.array_equal(CameraIntrinsics.from_matrix(640, 480, K, [0.1, 0.2, 0.0, 0.0]).D, [0.1, 0.2, 0, 0, 0])
    for bad in ([[300.0, 0.5, 319.5], [0.0, 290.0, 239.5], [0.0, 0.0, 1.0]],      # skew
                [[300.0, 0.0, 319.5], [1.0, 290.0, 239.5], [0.0, 0.0, 1.0]],      # not upper triangular
                [[300.0, 0.0, 319.5], [0.0, 290.0, 239.5], [0.1, 0.0, 1.0]],
                [[300.0, 0.0, 319.5], [0.0, 290.0, 239.5], [0.0, 0.0, 2.0]],      # K[2,2] != 1
                [[300.0, 0.0, np.nan], [0.0, 290.0, 239.5], [0.0, 0.0, 1.0]],
                [300.0, 0.0, 319.5, 0.0, 290.0, 239.5, 0.0, 0.0]):                 # 8 values
        with pytest.raises(CameraModelError):
            CameraIntrinsics.from_matrix(640, 480, bad)
    with pytest.raises(CameraModelError):
        CameraIntrinsics.from_matrix(640, 480, K, [0.1, 0.2, 0.3])


def test_eight_coefficient_distortion_is_not_silently_truncated(rng):
    D8 = (-0.12, 0.03, 0.001, -0.002, 0.0, 0.01, 0.002, 0.003)
    try:
        cam = CameraIntrinsics(640, 480, 300.0, 300.0, 319.5, 239.5, D8)
    except CameraModelError:
        return                                      # rejecting what it cannot model is a correct answer too
    pts = points_in_view(rng)
    ref = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), cam.K, np.asarray(D8))[0].reshape(-1, 2)
    assert np.max(np.abs(cam.project(pts) - ref)) < 1e-9


# --------------------------------------------------------------------------- 3. rendering
def scene3():
    """Three markers well inside the view of (R0, P0), 1.6-2.6 m away, one of them turned 30 degrees."""
    c = [facing_marker(320, 240, 2.0), facing_marker(150, 120, 2.6, 30.0), facing_marker(480, 330, 1.6)]
    return layout([1, 2, 3], [x[0] for x in c], 0.3, [x[1] for x in c])


@pytest.mark.parametrize('cam', [CAM, CAMD], ids=['pinhole', 'distorted'])
def test_render_is_a_pure_function_of_pose_scene_and_step(cam):
    lay = scene3()
    a = MarkerRenderer(lay, cam, BACKGROUND, pixel_noise_std=2.0, seed=4)
    b = MarkerRenderer(lay, cam, BACKGROUND, pixel_noise_std=2.0, seed=4)
    img = a.render([(R0, P0)], 17)
    assert img.dtype == np.uint8 and img.shape == (480, 640)
    assert (np.abs(img.astype(int) - BACKGROUND) > 60).sum() > 1000           # the markers are in it
    assert img.tobytes() == b.render([(R0, P0)], 17).tobytes()
    assert img.tobytes() == a.render([(R0, P0)], 17).tobytes()               # and again (no hidden state)
    other = a.render([(R0, P0)], 18)
    assert (other != img).mean() > 0.3                                        # new noise every frame
    assert MarkerRenderer(lay, cam, BACKGROUND, 2.0, seed=5).render([(R0, P0)], 17).tobytes() != img.tobytes()
    clean = MarkerRenderer(lay, cam, BACKGROUND, pixel_noise_std=0.0, seed=4)
    assert clean.render([(R0, P0)], 17).tobytes() == clean.render([(R0, P0)], 18).tobytes()


@pytest.mark.parametrize('std', [2.0, 6.0])
def test_pixel_noise_has_the_configured_std(std):
    lay = layout([1], [ray(320, 300) * 2.0])
    clean = render(lay).astype(float)
    noisy = [render(lay, k=k, pixel_noise_std=std, seed=9).astype(float) for k in (3, 4)]
    flat = np.s_[:200, :]                                                    # wall only, far from the marker
    assert np.all(clean[flat] == BACKGROUND) and np.any(clean != BACKGROUND)
    d = [(n - clean)[flat].ravel() for n in noisy]
    for x in d:
        assert abs(x.std() / std - 1.0) < 0.10
        assert abs(x.mean()) < 0.05 * std
    assert abs(np.corrcoef(d[0], d[1])[0, 1]) < 0.02                          # independent between frames


def test_nothing_behind_the_camera_or_back_facing_is_drawn():
    cases = {
        'behind the camera': layout([1, 2], [[-2.0, 0.0, 0.0], [-1.0, 0.5, 0.3]], 0.3),
        'behind the camera, facing away': layout([1], [[-2.0, 0.0, 0.0]], 0.3, [[-1.0, 0.0, 0.0]]),
        # a floor marker 1.75 m wide just below the camera: its near corners are behind the near plane
        'straddling the near plane': layout([1], [[0.5, 0.0, -0.5]], 1.5, [[0.0, 0.0, 1.0]]),
        'back face': layout([1], [[2.0, 0.0, 0.0]], 0.3, [[1.0, 0.0, 0.0]]),
        'back face, oblique': layout([1], [ray(200, 150) * 2.0], 0.3, [[0.2, 1.0, 0.0]]),
    }
    for name, lay in cases.items():
        for cam in (CAM, CAMD):
            img = render(lay, cam)
            assert np.all(img == BACKGROUND), f'{name}: {np.count_nonzero(img != BACKGROUND)} pixels drawn'
    # control: turned towards the camera, the back-facing markers are drawn
    for lay in (layout([1], [[2.0, 0.0, 0.0]], 0.3), layout([1], [ray(200, 150) * 2.0], 0.3, [[-0.2, -1.0, 0.0]])):
        assert np.count_nonzero(render(lay) != BACKGROUND) > 500


def full_cover(lay, cam=CAM):
    """Pixels of the image that marker layout ``lay`` covers completely (same grey on any background)."""
    a = MarkerRenderer(lay, cam, background=0.0).render([(R0, P0)], 0)
    b = MarkerRenderer(lay, cam, background=255.0).render([(R0, P0)], 0)
    return a == b


@pytest.mark.parametrize('near_size,far_size', [(0.2, 0.6), (0.6, 0.2)], ids=['near smaller', 'near bigger'])
@pytest.mark.parametrize('near_first', [True, False], ids=['near first', 'far first'])
def test_the_nearer_marker_occludes_the_farther_one(near_size, far_size, near_first):
    d = ray(330, 235)
    near = (5, d * 1.5, near_size)
    far = (6, d * 3.0, far_size)
    order = [near, far] if near_first else [far, near]
    both = layout([m[0] for m in order], [m[1] for m in order], [m[2] for m in order])
    near_only = layout([5], [near[1]], near_size)
    img, img_near = render(both), render(near_only)
    mask = full_cover(near_only)
    assert mask.sum() > 300
    assert np.array_equal(img[mask], img_near[mask])               # the near marker's pixels, untouched
    assert np.any(img[~mask] != img_near[~mask]) == (far_size > near_size)    # the far one shows around it
    det = detector({5: near_size, 6: far_size}).detect(img, CAM)
    assert 5 in det.marker_ids
    j = det.marker_ids.tolist().index(5)
    assert np.linalg.norm(det.points[j] - to_cam(near[1])) < 0.02 * 1.5
    if near_size > far_size:                                         # completely hidden
        assert np.array_equal(img, img_near) and det.marker_ids.tolist() == [5]


def projected_edge_offsets(img, cam, corners, fracs=(0.25, 0.5, 0.75)):
    """Signed distances [px] from the projected edges of the black square to where the rendered grey level
    crosses halfway between black and white, at ``fracs`` along each side (noise-free image, camera R0, P0)."""
    img = img.astype(np.float32)
    half = 0.5 * (BLACK + WHITE)
    centre_px = cam.project(to_cam(corners.mean(axis=0)))[0]
    s = np.arange(-1.5, 1.5 + 1e-9, 0.02)
    out = []
    for i in range(4):
        a, b = corners[i], corners[(i + 1) % 4]
        for f in fracs:
            e0, e1 = cam.project(to_cam([a + f * (b - a), a + (f + 0.01) * (b - a)]))
            t = (e1 - e0) / np.linalg.norm(e1 - e0)
            nrm = np.array([t[1], -t[0]])
            nrm *= np.sign(nrm @ (e0 - centre_px))                        # outwards: black → white
            pts = (e0 + s[:, None] * nrm).astype(np.float32)
            prof = cv2.remap(img, pts[None, :, 0], pts[None, :, 1], cv2.INTER_LINEAR).ravel()
            j = int(np.argmax(prof >= half))
            assert 0 < j and prof[0] < half - 50 and prof[-1] > half + 50
            out.append(s[j - 1] + (half - prof[j - 1]) / (prof[j] - prof[j - 1]) * (s[j] - s[j - 1]))
    return np.array(out)


@pytest.mark.parametrize('cam', [CAM, CAMD], ids=['pinhole', 'distorted'])
def test_the_marker_is_where_the_projection_says(cam):
    """Noise-free single markers, detected in corners mode: the detected corners, projected, are within 0.5 px
    of the projection of the true corners (measured: 0.32 px worst over this grid); the rendered edges are within
    0.4 px of the projected edges (measured: 0.34 px worst). The cv2.aruco corners reported in ``corners_px``
    (distorted pixels, used for the debug image) are cruder: 1.34 px worst (oblique, distorted), bound 2 px."""
    worst = worst_edge = worst_aruco = 0.0
    for dist in (1.5, 2.5):
        for angle in (0.0, 30.0):
            for u, v in ((320, 240), (200, 150), (440, 150), (200, 330), (440, 330)):
                centre, normal = facing_marker(u, v, dist, angle, cam=cam)
                lay = layout([5], [centre], 0.3, [normal])
                img = render(lay, cam)
                truth = cam.project(to_cam(lay.corners()[0]))
                det = detector({5: 0.3}, landmarks_per_marker='corners').detect(img, cam)
                assert det.ids.tolist() == [20, 21, 22, 23]
                worst = max(worst, np.max(np.abs(cam.project(det.points) - truth)))
                worst_aruco = max(worst_aruco, np.max(np.abs(det.corners_px[0] - truth)))
                worst_edge = max(worst_edge, np.max(np.abs(projected_edge_offsets(img, cam, lay.corners()[0]))))
    assert worst < 0.5
    assert worst_edge < 0.4
    assert worst_aruco < 2.0


def test_rendered_edges_are_on_their_projection_to_a_tenth_of_a_pixel():
    worst = 0.0
    for cam in (CAM, CAMD):
        for dist in (0.8, 1.5, 2.5):
            for u, v in ((320, 240), (200, 150), (440, 330), (130, 110)):
                centre, normal = facing_marker(u, v, dist, 30.0, cam=cam)
                lay = layout([5], [centre], 0.3, [normal])
                worst = max(worst, np.max(np.abs(projected_edge_offsets(render(lay, cam), cam, lay.corners()[0]))))
    assert worst < 0.15


def test_occlusion_windows_give_a_background_only_image():
    lay = scene3()
    for std in (0.0, 2.0):
        r = MarkerRenderer(lay, CAM, BACKGROUND, pixel_noise_std=std, seed=2)
        cam = SimulatedCamera(r, dt=0.02, occlusion_windows=(0.1, 0.3, 1.0, 1.1))
        for k in (4, 5, 10, 14, 15, 50, 54, 55):                     # frames in order, as the loop renders them
            cam.observe(k, R0, P0)
            img = cam.image(k)
            if k in (5, 10, 14, 50, 54):                              # t in [0.1, 0.3) or [1.0, 1.1)
                assert cam.occluded(k * 0.02)
                assert img.tobytes() == r.blank(k).tobytes()
                if std == 0.0:
                    assert np.all(img == BACKGROUND)
                else:
                    assert abs(img.astype(float).std() - std) < 0.1 * std
            else:
                assert not cam.occluded(k * 0.02)
                assert img.tobytes() == r.render([(R0, P0)], k).tobytes()
                assert np.count_nonzero(np.abs(img.astype(int) - BACKGROUND) > 60) > 1000
    with pytest.raises(ImageError) as exc:
        detector({1: 0.3}).detect(SimulatedCamera(MarkerRenderer(lay, CAM, BACKGROUND), 0.02, 0, 1, (0.0, 1.0))
                                  .image(3), CAM)
    assert exc.value.reason == 'blank_image'


def test_motion_blur_averages_the_exposure_and_needs_the_frame_pose():
    lay = scene3()
    r = MarkerRenderer(lay, CAMD, BACKGROUND)
    cam = SimulatedCamera(r, dt=0.001, exposure_steps=10, blur_samples=5)
    poses = {k: (rot((0, 0, 1), 0.1 * k) @ R0, np.array([0.0, 0.003 * k, 0.0])) for k in range(11)}
    for k, (R, p) in poses.items():
        cam.observe(k, R, p)
    exposure = cam.exposure(10)
    assert len(exposure) == 5
    for (R, p), k in zip(exposure, (0, 2, 5, 8, 10)):
        assert np.array_equal(R, poses[k][0]) and np.array_equal(p, poses[k][1])
    blurred = cam.image(10)
    sharp = r.render([poses[10]], 10)
    assert blurred.tobytes() == r.render([poses[k] for k in (0, 2, 5, 8, 10)], 10).tobytes()
    assert np.count_nonzero(blurred != sharp) > 500
    assert np.count_nonzero(np.abs(blurred.astype(int) - sharp) > 30) > 100
    # blur smooths the edges: less gradient energy than the sharp image
    def grad(img):
        img = img.astype(float)
        return np.abs(np.diff(img, axis=0)).sum() + np.abs(np.diff(img, axis=1)).sum()

    assert grad(blurred) < 0.9 * grad(sharp)                        # measured: 0.84
    # a camera that does not move: blurred == sharp (the exposure is a mean, not a sum)
    still = SimulatedCamera(r, dt=0.001, exposure_steps=10, blur_samples=5)
    for k in range(11):
        still.observe(k, *poses[10])
    assert np.max(np.abs(still.image(10).astype(int) - sharp)) <= 1
    # the frame's own pose must have been observed
    late = SimulatedCamera(r, dt=0.001, exposure_steps=10, blur_samples=5)
    for k in range(10):
        late.observe(k, *poses[k])
    with pytest.raises(ValueError):
        late.exposure(10)
    with pytest.raises(ValueError):
        late.image(10)
    with pytest.raises(ValueError):
        SimulatedCamera(r, dt=0.001).exposure(0)


# --------------------------------------------------------------------------- 4. detector
GRID_PIXELS = ((320, 240), (130, 110), (510, 110), (130, 370), (510, 370))


@pytest.mark.parametrize('cam', [CAM, CAMD], ids=['pinhole', 'distorted'])
def test_detector_accuracy(cam):
    """0.3 m markers at 1.5-3 m, viewed at 0-45 degrees, in the centre and the corners of a 640x480 fx=300 image
    with 2 grey levels of pixel noise. Measured worst centre error: 0.50 % of the distance (pinhole), 0.65 %
    (distorted); bound 2 %."""
    ids = [10, 11, 12, 13, 14]
    worst = 0.0
    frame = 0
    for dist in (1.5, 2.0, 2.5, 3.0):
        for angle in (0.0, 15.0, 30.0, 45.0):
            for axis in ((0.0, 0.0, 1.0), (0.0, 1.0, 0.0)):
                markers = [facing_marker(u, v, dist, angle, axis, cam) for u, v in GRID_PIXELS]
                lay = layout(ids, [m[0] for m in markers], 0.3, [m[1] for m in markers])
                frame += 1
                img = render(lay, cam, k=frame, pixel_noise_std=2.0, seed=3)
                det = detector({i: 0.3 for i in ids}).detect(img, cam)
                assert det.marker_ids.tolist() == ids and det.ids.tolist() == ids, (dist, angle, axis, det.drops)
                assert np.all(np.isfinite(det.points)) and np.all(np.isfinite(det.reprojection_px))
                assert np.all(det.reprojection_px <= 1.0)
                err = np.linalg.norm(det.points - to_cam(lay.centres), axis=1)
                worst = max(worst, np.max(err) / dist)
    assert worst < 0.02


def test_corners_mode_returns_the_four_corners_in_order():
    markers = [facing_marker(200, 160, 1.8), facing_marker(450, 300, 2.4, 35.0), facing_marker(330, 120, 2.9, 20.0,
                                                                                               (0, 1, 0))]
    lay = layout([2, 9, 31], [m[0] for m in markers], [0.3, 0.25, 0.35], [m[1] for m in markers])
    sizes = {2: 0.3, 9: 0.25, 31: 0.35}
    img = render(lay, CAMD, pixel_noise_std=2.0, seed=1)
    centre = detector(sizes).detect(img, CAMD)
    corners = detector(sizes, landmarks_per_marker='corners').detect(img, CAMD)
    assert centre.ids.tolist() == [2, 9, 31]
    assert corners.ids.tolist() == [8, 9, 10, 11, 36, 37, 38, 39, 124, 125, 126, 127]
    assert corners.points.shape == (12, 3) and corners.marker_ids.tolist() == [2, 9, 31]
    assert np.allclose(corners.points.reshape(3, 4, 3).mean(axis=1), centre.points, atol=1e-9)
    true_ids, true_pts = lay.landmark_points('corners')
    truth = dict(zip(true_ids.tolist(), to_cam(true_pts)))
    for lid, q in zip(corners.ids.tolist(), corners.points):
        assert np.linalg.norm(q - truth[lid]) < 0.02 * np.linalg.norm(truth[lid]), lid
    sides = np.linalg.norm(np.diff(corners.points.reshape(3, 4, 3), axis=1, append=corners.points.reshape(
        3, 4, 3)[:, :1]), axis=2)
    assert np.allclose(sides, np.array([0.3, 0.25, 0.35])[:, None], atol=1e-9)     # the model square, posed


def test_drop_unknown_id():
    lay = layout([1, 2], [ray(220, 240) * 2.0, ray(420, 240) * 2.0])
    det = detector({1: 0.3}).detect(render(lay), CAM)
    assert det.candidates == 2 and det.drops == {'unknown_id': 1}
    assert det.marker_ids.tolist() == [1]


def test_drop_duplicate_id_drops_both():
    lay = layout([4, 4, 6], [ray(160, 240) * 2.0, ray(320, 240) * 2.0, ray(480, 240) * 2.0])
    det = detector({4: 0.3, 6: 0.3}).detect(render(lay), CAM)
    assert det.candidates == 3 and det.drops == {'duplicate_id': 2}
    assert det.marker_ids.tolist() == [6]


def test_drop_cut_by_border():
    # marker 4's black square starts 20 px from the left border; marker 5 is in the middle
    half = 0.15 * 300 / 2.0
    lay = layout([4, 5], [[2.0, -((20 + half) - 319.5) / 150, 0.0], [2.0, 0.0, 0.0]], 0.3, [[-1, 0, 0]] * 2)
    img = render(lay)
    kept = detector({4: 0.3, 5: 0.3}).detect(img, CAM)
    assert kept.marker_ids.tolist() == [4, 5] and kept.drops == {}
    assert 19 < kept.corners_px[0][:, 0].min() < 21
    det = detector({4: 0.3, 5: 0.3}, border_margin_px=25.0).detect(img, CAM)
    assert det.candidates == 2 and det.drops == {'cut_by_border': 1}
    assert det.marker_ids.tolist() == [5]
    # a marker partly outside the image is never measured (cv2.aruco itself does not report it)
    for shift in (-30, -10, -4):
        lay = layout([4], [[2.0, -((shift + half) - 319.5) / 150, 0.0]], 0.3, [[-1, 0, 0]])
        assert len(detector({4: 0.3}).detect(render(lay), CAM).marker_ids) == 0


def test_a_fully_visible_marker_near_the_border_is_measured_or_counted():
    half = 0.15 * 300 / 2.0                         # 22.5 px: half the black square; the quiet zone is 5.6 px
    lost = []
    for s in (8, 10, 12):                           # black square s px from the border: all of it in view
        for side, centre in (('left', [2.0, -((s + half) - 319.5) / 150, 0.0]),
                             ('top', [2.0, 0.0, -((s + half) - 239.5) / 150])):
            det = detector({4: 0.3}).detect(render(layout([4], [centre], 0.3, [[-1, 0, 0]])), CAM)
            if det.marker_ids.tolist() != [4] and not det.drops:
                lost.append((side, s))
    assert not lost


def test_drop_grazing_angle():
    lay = layout([1, 2], [ray(200, 240) * 2.0, ray(440, 240) * 2.0], 0.3,
                 [-ray(200, 240), rot((0, 0, 1), 40.0) @ -ray(440, 240)])
    img = render(lay)
    assert detector({1: 0.3, 2: 0.3}).detect(img, CAM).marker_ids.tolist() == [1, 2]
    det = detector({1: 0.3, 2: 0.3}, max_view_angle_deg=10.0).detect(img, CAM)
    assert det.candidates == 2 and det.drops == {'grazing_angle': 1}
    assert det.marker_ids.tolist() == [1]
    assert detector({1: 0.3, 2: 0.3}, max_view_angle_deg=45.0).detect(img, CAM).marker_ids.tolist() == [1, 2]


def test_drop_reprojection():
    img = render(scene3(), pixel_noise_std=2.0, seed=7)
    sizes = {1: 0.3, 2: 0.3, 3: 0.3}
    ok = detector(sizes).detect(img, CAM)
    assert ok.marker_ids.tolist() == [1, 2, 3] and np.all(ok.reprojection_px > 1e-6)
    det = detector(sizes, max_reprojection_px=1e-6).detect(img, CAM)
    assert det.candidates == 3 and det.drops == {'reprojection': 3}
    assert len(det.ids) == 0 and det.points.shape == (0, 3)


@pytest.mark.parametrize('image,reason', [
    (np.full((480, 640), 120.0, dtype=np.float32), 'bad_image'),
    (np.full((480, 640, 3), 120, dtype=np.uint8), 'bad_image'),
    (np.full((480, 640), 120, dtype=np.uint16), 'bad_image'),
    (np.full((480, 640), 120, dtype=np.int8), 'bad_image'),
    ([[0, 255]] * 480, 'bad_image'),
    (np.zeros((240, 320), dtype=np.uint8), 'wrong_size'),
    (np.zeros((640, 480), dtype=np.uint8), 'wrong_size'),
    (np.zeros((480, 640), dtype=np.uint8), 'blank_image'),
    (np.full((480, 640), 255, dtype=np.uint8), 'blank_image'),
    ((110 + np.arange(480 * 640) % 7).astype(np.uint8).reshape(480, 640), 'blank_image'),
], ids=['float32', 'bgr8', 'uint16', 'int8', 'list', 'half size', 'transposed', 'black', 'saturated', 'flat'])
def test_bad_images_raise_image_error(image, reason):
    with pytest.raises(ImageError) as exc:
        detector({1: 0.3}).detect(image, CAM)
    assert exc.value.reason == reason


def test_never_a_non_finite_point(rng):
    sizes = {i: 0.3 for i in range(8)}
    dets = [detector(sizes), detector(sizes, landmarks_per_marker='corners', max_view_angle_deg=89.0,
                                      max_reprojection_px=50.0, border_margin_px=0.0)]
    seen = 0
    for k in range(24):
        d = rng.normal(size=(8, 3)) * [0.3, 1.0, 0.8] + [1.0, 0.0, 0.0]
        d /= np.linalg.norm(d, axis=1)[:, None]
        centres = d * rng.uniform(0.25, 4.0, (8, 1))
        normals = np.array([rot(rng.normal(size=3), rng.uniform(0, 88)) @ -x for x in d])
        lay = layout(range(8), centres, rng.uniform(0.1, 0.5, 8), normals)
        img = render(lay, CAMD, k=k, pixel_noise_std=rng.uniform(0, 6), seed=k)
        if k % 6 == 5:                                                 # salt and pepper, stripes
            img = img.copy()
            img[rng.random(img.shape) < 0.05] = 255
            img[:, ::17] = 0
        for det in dets:
            det_k = det.detect(img, CAMD)
            assert np.all(np.isfinite(det_k.points)) and np.all(np.isfinite(det_k.reprojection_px))
            assert len(det_k.ids) == len(det_k.points) == (1 if det.cfg.landmarks_per_marker == 'centre' else 4) \
                * len(det_k.marker_ids)
            assert set(det_k.marker_ids.tolist()) <= set(sizes) and np.all(det_k.points[:, 2] > 0)
            seen += len(det_k.marker_ids)
    for _ in range(4):
        noise = rng.integers(0, 256, (480, 640), dtype=np.uint8)
        det_k = dets[1].detect(noise, CAMD)
        assert np.all(np.isfinite(det_k.points))
    assert seen > 50


# --------------------------------------------------------------------------- 5. the offline camera sensor
def truth_of(sensor, ids, R, p):
    index = {int(i): j for j, i in enumerate(sensor.ids)}
    return to_cam(sensor.positions[[index[int(i)] for i in ids]], R, p)


@pytest.mark.parametrize('per_marker', ['centre', 'corners'])
def test_camera_sensor_at_the_start_pose(per_marker):
    scn = load_scenario(CAMERA_YAML, [f'/**.landmarks_per_marker={per_marker}'])
    sensor = components.build_camera_sensor(scn)
    R, p = components.build_robot(scn).camera_pose(np.array(scn.value('simulator_node', 'q0')))
    assert np.allclose(R[:, 2], [1.0, 0.0, 0.0], atol=1e-9)          # looking along base +x, at the wall
    ids, pts = sensor.measure(R, p, 0.0)
    markers = set((ids if per_marker == 'centre' else ids // 4).tolist())
    assert len(markers) >= 12 and len(markers & {100, 101, 102, 103}) >= 3, (markers, sensor.drops)
    if per_marker == 'corners':
        assert np.array_equal(ids, (4 * np.repeat(sorted(markers), 4) + np.tile(np.arange(4), len(markers))))
    truth = truth_of(sensor, ids, R, p)
    assert np.all(np.isfinite(pts)) and pts.shape == truth.shape
    rel = np.linalg.norm(pts - truth, axis=1) / np.linalg.norm(truth, axis=1)
    assert np.max(rel) < 0.05, dict(zip(ids.tolist(), rel.round(4).tolist()))
    assert sensor.frames == 1 and sensor.last is not None and sensor.last.candidates >= len(markers)


def test_anchor_landmarks_with_corners():
    scn = load_scenario(CAMERA_YAML, ['/**.landmarks_per_marker=corners'])
    ids, pts = components.anchor_landmarks(scn)
    anchors = np.array(scn.value('/**', 'anchor_positions')).reshape(-1, 3)
    assert ids == tuple(4 * a + c for a in (100, 101, 102, 103) for c in range(4))
    assert pts.shape == (16, 3)
    assert np.allclose(pts.reshape(4, 4, 3).mean(axis=1), anchors, atol=1e-12)
    sides = np.linalg.norm(pts.reshape(4, 4, 3) - np.roll(pts.reshape(4, 4, 3), -1, axis=1), axis=2)
    assert np.allclose(sides, scn.value('/**', 'anchor_marker_size_m'), atol=1e-12)
    # the corners face the marker_facing_point
    facing = np.array(scn.value('/**', 'marker_facing_point'))
    for a, c in zip(anchors, pts.reshape(4, 4, 3)):
        n = np.cross(c[1] - c[0], c[0] - c[3])                         # x × y = z, out of the face
        assert n @ (facing - a) > 0.99 * np.linalg.norm(n) * np.linalg.norm(facing - a)
    ids_c, pts_c = components.anchor_landmarks(load_scenario(CAMERA_YAML))
    assert ids_c == (100, 101, 102, 103) and np.allclose(pts_c, anchors)
