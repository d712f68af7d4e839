"""Anchors and map markers of different printed sizes (issue 28): every shipped camera config prints both at 0.3 m,
so a detector told the wrong size for one kind would pass every other test. Here config/camera.yaml's anchors are
printed at 0.24 m and its map markers at 0.36 m; the detector's measured points of each kind, at the start pose,
must be at the true range (measured: anchors 0.82 % worst of 4, map markers 0.21 % of 13; a pose from the wrong side scales the range
by the size ratio, 50 % off)."""

import numpy as np
import pytest

from vslam_control.scenario import components
from vslam_control.scenario.schema import load_scenario

ANCHOR_SIZE, MAP_SIZE = 0.24, 0.36


@pytest.fixture(scope='module')
def seen():
    scn = load_scenario('camera.yaml', [f'anchor_marker_size_m={ANCHOR_SIZE}', f'marker_size_m={MAP_SIZE}'])
    camera = components.build_simulated_camera(scn)
    robot = components.build_robot(scn, world=True)
    r, p = robot.camera_pose(np.asarray(scn.value('simulator_node', 'q0'), dtype=float))
    det = components.build_marker_detector(scn).detect(camera.renderer.render([(r, p)], 0), camera.renderer.cam)
    truth = {int(i): r.T @ (c - p) for i, c in zip(camera.renderer.layout.ids, camera.renderer.layout.centres)}
    sizes = dict(zip((int(i) for i in camera.renderer.layout.ids), camera.renderer.layout.sizes))
    return scn, det, truth, sizes


def _ranges(det, truth, ids):
    got = [(float(np.linalg.norm(y)), float(np.linalg.norm(truth[int(i)]))) for i, y in zip(det.ids, det.points)
           if int(i) in ids]
    return np.array(got).reshape(-1, 2)


def test_the_scene_prints_anchors_and_map_markers_at_their_own_sizes(seen):
    scn, _, _, sizes = seen
    anchors = set(scn.value('/**', 'anchor_ids'))
    assert {s for i, s in sizes.items() if i in anchors} == {ANCHOR_SIZE}
    assert {s for i, s in sizes.items() if i not in anchors} == {MAP_SIZE}


def test_measured_anchor_points_are_at_the_true_range(seen):
    scn, det, truth, _ = seen
    got = _ranges(det, truth, set(scn.value('/**', 'anchor_ids')))
    assert len(got) >= 3, det.ids                                           # the anchors are in view at the start
    rel = np.abs(got[:, 0] / got[:, 1] - 1.0)
    assert rel.max() < 0.01, got


def test_measured_map_points_are_at_the_true_range(seen):
    scn, det, truth, _ = seen
    got = _ranges(det, truth, set(scn.value('landmark_node', 'landmark_ids')))
    assert len(got) >= 3, det.ids
    rel = np.abs(got[:, 0] / got[:, 1] - 1.0)
    assert rel.max() < 0.01, got
