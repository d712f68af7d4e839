"""The observer of spec §3-§6: exactness against the dense formulas, monotone U, hybrid jump, gauge limitation."""

import math

import numpy as np
import pytest
from conftest import expm_dense

from vslam_control.errors import ConfigError
from vslam_control.method import lie
from vslam_control.method.dense_observer import measurement_vectors, observer_step
from vslam_control.method.observer import ObserverConfig, VslamObserver, anchor_geometry

ANCHORS = np.array([[5.0, -1.2, 0.4], [5.2, 1.1, 0.6], [4.8, 0.2, 2.4], [4.4, -0.6, 1.8]])
ANCHOR_IDS = (100, 101, 102, 103)


def make_cfg(**kw):
    base = dict(variant='hybrid', k_o=5.0, k_map=20.0, k_anchor=5.0, anchor_ids=ANCHOR_IDS,
                anchor_positions=ANCHORS, camera_period=0.02)
    base.update(kw)
    return ObserverConfig(**base)


def landmarks(rng, n=8):
    return np.column_stack((rng.uniform(4.5, 5.5, n), rng.uniform(-1.5, 1.5, n), rng.uniform(0.0, 2.5, n)))


def measure(r, p, positions):
    return (positions - p) @ r    # rows of Rᵀ(η − p)


def frame(r, p, lm, anchors=ANCHORS, anchor_ids=ANCHOR_IDS):
    ids = np.r_[np.arange(len(lm)), np.array(anchor_ids)]
    pts = measure(r, p, np.vstack((lm, anchors)))
    return ids, pts


def true_error(obs, r, p):
    """X̃ = X X̂⁻¹ pose block: rotation angle (deg) and ‖p̃‖."""
    rh, ph = obs.pose
    rt = r @ rh.T
    return math.degrees(lie.rotation_angle(rt)), float(np.linalg.norm(p - rt @ ph))


def test_one_correction_equals_the_dense_formula(rng):
    """Component form of §4 == expm(−dtΔ) X̂ with Δ = −k_o Υ(Σ k (r − X̂b) rᵀ) on dense matrices."""
    lm = landmarks(rng, 5)
    d_true = np.array([[0.0, 0.0, -1.0]])
    r_true, p_true = lie.random_rotation(rng), np.array([2.5, 0.1, 1.3])
    cfg = make_cfg(variant='continuous', directions=d_true, k_direction=1.5, frame_origin='base', k_o=0.5)
    obs = VslamObserver(cfg, lie.rot(0.4, np.array([0, 1.0, 0])) @ r_true, p_true + 0.2)
    ids, pts = frame(r_true, p_true, lm)
    dirs = d_true @ r_true
    obs.correct(0.0, ids, pts, dirs)                           # initialises the map
    obs.state.eta += rng.normal(scale=0.1, size=obs.state.eta.shape)  # give the map residuals
    x0 = obs.state.copy()
    n = x0.n
    xh = x0.matrix()
    k_i = cfg.k_map / n
    r_cols, b_cols = measurement_vectors(n, np.arange(n), pts[:n], ANCHORS, pts[n:], d_true, dirs)
    k = np.r_[np.full(n, k_i), np.full(len(ANCHORS), cfg.k_anchor), cfg.k_direction]
    m = ((r_cols - xh @ b_cols) * k) @ r_cols.T
    dt = 0.001          # one exact step (h·k_o·ρ below flow_step_target)
    expected, u = observer_step(xh, r_cols, b_cols, k, cfg.k_o, dt)      # the dense reference
    rep = obs.correct(dt, ids, pts, dirs)
    assert rep.substeps == 1
    assert rep.potential == pytest.approx(u, rel=1e-12)
    assert np.allclose(obs.state.matrix(), expected, atol=1e-12)
    # (19a): M computed from measurements equals (I − X̃⁻¹)A
    x_true = lie.SlamState(r_true, p_true, lm.T).matrix()
    x_tilde = x_true @ np.linalg.inv(xh)
    a_mat = np.zeros_like(m)
    for i in range(n):
        r = np.zeros(n + 4); r[3] = 1; r[4 + i] = -1; a_mat += k_i * np.outer(r, r)
    for a in ANCHORS:
        r = np.zeros(n + 4); r[0:3] = a; r[3] = 1; a_mat += cfg.k_anchor * np.outer(r, r)
    r = np.zeros(n + 4); r[0:3] = d_true[0]; a_mat += cfg.k_direction * np.outer(r, r)
    assert np.allclose(m, (np.eye(n + 4) - np.linalg.inv(x_tilde)) @ a_mat, atol=1e-10)
    i_x = np.eye(n + 4) - x_tilde
    assert u == pytest.approx(0.5 * np.trace(i_x @ a_mat @ i_x.T), rel=1e-10)   # C3: ½, not 1


def test_gradient_identity_by_finite_differences(rng):
    """d/dt U(X̃ exp(tΔ)) = ⟨Υ((I − X̃⁻¹)A), Δ⟩_F (spec §3, paper (17))."""
    n = 4
    xt = lie.SlamState(lie.random_rotation(rng), rng.normal(size=3), rng.normal(size=(3, n))).matrix()
    rs = [np.r_[np.zeros(3), 1, -np.eye(n)[i]] for i in range(n)] + [np.r_[a, 1, np.zeros(n)] for a in ANCHORS]
    a_mat = sum(np.outer(r, r) for r in rs)

    def u_of(x):
        e = np.eye(n + 4) - x
        return 0.5 * np.trace(e @ a_mat @ e.T)

    delta = lie.algebra_matrix(rng.normal(size=3), rng.normal(size=3), rng.normal(size=(3, n)))
    h = 1e-6
    fd = (u_of(xt @ expm_dense(h * delta)) - u_of(xt @ expm_dense(-h * delta))) / (2 * h)
    w, v, xi = lie.upsilon((np.eye(n + 4) - np.linalg.inv(xt)) @ a_mat)
    assert fd == pytest.approx(np.sum(lie.algebra_matrix(w, v, xi) * delta), rel=1e-6)


@pytest.mark.parametrize('variant', ['hybrid', 'continuous'])
def test_potential_never_increases_along_the_flow_and_converges(rng, variant):
    lm = landmarks(rng, 10)
    r_true, p_true = np.eye(3), np.array([2.8, 0.0, 1.2])
    r0 = lie.rot(math.radians(100), np.array([0.3, 0.8, -0.5]) / np.linalg.norm([0.3, 0.8, -0.5]))
    obs = VslamObserver(make_cfg(variant=variant), r0, np.array([3.6, 1.0, 0.0]))
    z = np.array([0.05, -0.1, 0.08, 0.1, 0.05, -0.05])
    dt, u_prev, max_increase = 0.001, None, -np.inf
    for k in range(15000):
        if k % 20 == 0:
            rep = obs.correct(k * dt, *frame(r_true, p_true, lm))
            if u_prev is not None and not rep.jumped:
                max_increase = max(max_increase, rep.potential - u_prev)
            u_prev = rep.potential
        obs.propagate(z, dt)
        dr, dp = lie.se3_exp(dt * z)
        p_true, r_true = p_true + r_true @ dp, r_true @ dr
    assert max_increase <= 1e-12
    ang, pos = true_error(obs, r_true, p_true)
    assert ang < 1e-4 and pos < 1e-6


def test_hybrid_jumps_from_the_saddle_where_continuous_stalls(rng):
    """§6: start at X̃* = rotation by π about v₃ around the anchor centroid."""
    lm = landmarks(rng, 8)
    r_true, p_true = np.eye(3), np.array([2.8, 0.0, 1.2])
    cfg = make_cfg(k_o=1.0)
    geom = anchor_geometry(ANCHORS - ANCHORS.mean(0), np.full(4, cfg.k_anchor), np.zeros((0, 3)), np.zeros(0),
                           cfg.theta_o, cfg.delta_fraction)
    v3 = np.linalg.eigh((ANCHORS.T @ ANCHORS) - np.outer(ANCHORS.sum(0), ANCHORS.sum(0)) / 4)[1][:, 2]
    rs = lie.rot(math.pi, v3)
    ps = (np.eye(3) - rs) @ ANCHORS.mean(0)
    # X̂ = X̃*⁻¹ X  ⇒  R̂ = R*ᵀR, p̂ = R*ᵀ(p − p*)
    results = {}
    for variant in ('hybrid', 'continuous'):
        obs = VslamObserver(make_cfg(k_o=1.0, variant=variant), rs.T @ r_true, rs.T @ (p_true - ps))
        u0 = None
        for k in range(100 if variant == 'continuous' else 300):
            rep = obs.correct(k * 0.02, *frame(r_true, p_true, lm))
            u0 = rep.potential_before_jump if u0 is None else u0
        results[variant] = (obs.jumps, true_error(obs, r_true, p_true), u0)
    jumps_h, (ang_h, pos_h), u_star = results['hybrid']
    jumps_c, (ang_c, _), _ = results['continuous']
    assert jumps_h >= 1 and ang_h < 1e-4 and pos_h < 1e-5
    assert jumps_c == 0 and ang_c > 170.0        # 2 s at the saddle: still there
    lam = geom.eigenvalues
    assert u_star == pytest.approx(2 * (lam.sum() - lam[2]), rel=1e-6)  # U* = 2(trQ − λ₃), spec §5.3


def test_paper_observer_keeps_the_rotation_error_constant(rng):
    """C1/§5.2: landmark-only innovation has no rotational part, R̃ stays R̃(0); no jump ever fires."""
    lm = np.vstack((landmarks(rng, 8), ANCHORS))
    r_true, p_true = np.eye(3), np.array([2.8, 0.0, 1.2])
    r0 = lie.rot(math.radians(100), np.array([0.0, 0.6, 0.8]))
    obs = VslamObserver(make_cfg(variant='paper'), r0, np.array([3.6, 1.0, 0.0]))
    ang0, _ = true_error(obs, r_true, p_true)
    z = np.array([0.05, -0.1, 0.08, 0.1, 0.05, -0.05])
    ids = np.arange(len(lm))
    for k in range(5000):
        if k % 20 == 0:
            rep = obs.correct(k * 1e-3, ids, measure(r_true, p_true, lm))
        obs.propagate(z, 1e-3)
        dr, dp = lie.se3_exp(1e-3 * z)
        p_true, r_true = p_true + r_true @ dp, r_true @ dr
    ang, pos = true_error(obs, r_true, p_true)
    assert ang == pytest.approx(ang0, abs=1e-9)
    assert obs.jumps == 0 and pos > 0.1
    # ... while the relative (observable) quantities converge: ŷ_i → y_i
    assert rep.potential < 1e-8


def test_landmarks_come_and_go_and_new_ones_start_from_the_estimate(rng):
    lm = landmarks(rng, 6)
    obs = VslamObserver(make_cfg(), np.eye(3), np.array([2.8, 0.0, 1.2]))
    r, p = np.eye(3), np.array([2.8, 0.0, 1.2])
    ids, pts = frame(r, p, lm[:3])
    obs.correct(0.0, ids, pts)
    assert obs.landmark_ids == [0, 1, 2]
    ids2 = np.r_[np.array([4, 5]), np.array(ANCHOR_IDS)]
    pts2 = measure(r, p, np.vstack((lm[4:6], ANCHORS)))
    rep = obs.correct(0.02, ids2, pts2)
    assert rep.new_landmarks == 2 and rep.visible_map == 2 and obs.landmark_ids == [0, 1, 2, 4, 5]
    assert np.allclose(obs.map_positions(), np.vstack((lm[:3], lm[4:6])), atol=1e-12)


def test_stability_bound_is_enforced_at_build_and_at_run_time():
    with pytest.raises(ConfigError, match='observer_node.k_o'):
        VslamObserver(make_cfg(k_o=1e4), np.eye(3), np.zeros(3))
    obs = VslamObserver(make_cfg(), np.eye(3), np.array([2.8, 0, 1.2]))
    ids, pts = frame(np.eye(3), np.array([2.8, 0, 1.2]), np.zeros((0, 3)))
    obs.correct(0.0, ids, pts)
    rep = obs.correct(0.1, ids, pts)      # a long gap: more sub-steps, each within the bound
    assert rep.substeps > 1 and rep.gain_scale == 1.0
    rep = obs.correct(100.0, ids, pts)    # longer than max_substeps can cover: the gain is clamped
    assert rep.substeps == obs.cfg.max_substeps and rep.gain_scale < 1.0 and obs.gain_clamps == 1


@pytest.mark.parametrize('anchors,match', [
    (ANCHORS[:2], 'collinear'),
    (np.array([[5.0, 0, 0], [5.0, 1, 0], [5.0, 2, 0]]), 'collinear'),
])
def test_too_few_or_collinear_anchors_are_rejected(anchors, match):
    with pytest.raises(ConfigError, match=match):
        VslamObserver(make_cfg(anchor_ids=tuple(range(len(anchors))), anchor_positions=anchors),
                      np.eye(3), np.zeros(3))


def test_correction_frame_origin_changes_the_metric_not_the_potential(rng):
    """U from measurements is the same whichever origin the correction uses; both converge."""
    lm = landmarks(rng, 6)
    r_true, p_true = np.eye(3), np.array([2.8, 0.0, 1.2])
    r0 = lie.rot(0.5, np.array([0, 0, 1.0]))
    a = VslamObserver(make_cfg(), r0, np.array([3.0, 0.5, 1.0]))
    b = VslamObserver(make_cfg(frame_origin='base'), r0, np.array([3.0, 0.5, 1.0]))
    ra = a.correct(0.0, *frame(r_true, p_true, lm))
    rb = b.correct(0.0, *frame(r_true, p_true, lm))
    assert ra.potential == pytest.approx(rb.potential, rel=1e-12)
    for k in range(1, 500):
        ra = a.correct(k * 0.02, *frame(r_true, p_true, lm))
        rb = b.correct(k * 0.02, *frame(r_true, p_true, lm))
    err_a, err_b = true_error(a, r_true, p_true)[1], true_error(b, r_true, p_true)[1]
    assert err_a < 1e-6 and err_a < err_b < 0.1
    assert rb.substeps > ra.substeps      # the base-origin metric is stiffer (ρ grows with ‖c‖²)


def test_landmark_column_lookup_is_vectorised_and_survives_restore(rng):
    from vslam_control.method.estimator import column_index

    lm = landmarks(rng, 6)
    obs = VslamObserver(make_cfg(), np.eye(3), np.zeros(3))
    ids = np.array([7, 3, 11])
    obs.correct(0.0, ids, lm[:3])
    assert obs.landmark_ids == [7, 3, 11]
    np.testing.assert_array_equal(obs._lookup(np.array([11, 5, 7, 3])), [2, -1, 0, 1])
    snap = obs.snapshot()
    obs.correct(0.01, np.array([5]), lm[3:4])                  # a new landmark takes column 3
    assert obs._lookup(np.array([5]))[0] == 3
    obs.restore(snap)                                          # ... and is forgotten with the restore
    assert obs._lookup(np.array([5]))[0] == -1
    obs.correct(0.02, np.array([9]), lm[4:5])                  # same length as before the restore, other id
    np.testing.assert_array_equal(obs._lookup(np.array([9, 5])), [3, -1])
    with pytest.raises(ValueError):
        obs.correct(0.03, np.array([20, 20]), lm[:2])
    assert column_index(np.array([2, 3, 4])) == slice(2, 5)
    assert isinstance(column_index(np.array([2, 4, 5])), np.ndarray) and len(column_index(np.array([], int))) == 0


@pytest.mark.parametrize('n_anchors', [1, 2])
def test_one_or_two_anchors_never_enable_the_jump(n_anchors):
    """§6 needs λ₂ > 0: one anchor gives Q = 0, two give rank 1. Judged against tr Q, rounding noise in a zero Q
    passed the rank test (for about a quarter of random single anchors) and δ_o came out ~1e-15: the observer
    jumped on every frame (issue 14)."""
    rng = np.random.default_rng(0)
    enabled = [anchor_geometry(rng.uniform(-2, 2, size=(n_anchors, 3)), np.full(n_anchors, 5.0), np.zeros((0, 3)),
                               np.zeros(0), 2 * math.pi / 3, 0.5).jump_enabled for _ in range(100)]
    assert not any(enabled)
    three = anchor_geometry(ANCHORS[:3] - ANCHORS.mean(0), np.full(3, 5.0), np.zeros((0, 3)), np.zeros(0),
                            2 * math.pi / 3, 0.5)
    assert three.jump_enabled and three.gap > three.delta_o > 0


def _saddle_of(anchors):
    q = anchors.T @ anchors - np.outer(anchors.sum(0), anchors.sum(0)) / len(anchors)
    rs = lie.rot(math.pi, np.linalg.eigh(q)[1][:, 2])
    return rs, (np.eye(3) - rs) @ anchors.mean(0)


@pytest.mark.parametrize('dwell', [0.0, 0.1])
def test_no_jump_until_a_new_anchor_set_has_dwelt(rng, dwell):
    """After the visible anchor set changes, the jump test waits jump_dwell_s: the estimate is put at the saddle of
    the new set (three anchors) right after the change; the jump comes at the first frame at least dwell later."""
    lm = landmarks(rng, 8)
    r_true, p_true = np.eye(3), np.array([2.8, 0.0, 1.2])
    obs = VslamObserver(make_cfg(k_o=1.0, jump_dwell_s=dwell), r_true, p_true)
    obs.correct(0.0, *frame(r_true, p_true, lm))                         # all four anchors: the first set
    rs, ps = _saddle_of(ANCHORS[:3])
    obs.state.R, obs.state.p = rs.T @ r_true, rs.T @ (p_true - ps)        # X̃ at the saddle of the 3-anchor set
    obs.state.eta = rs.T @ (obs.state.eta - ps[:, None])
    jumps_at = []
    for k in range(1, 20):
        rep = obs.correct(k * 0.02, *frame(r_true, p_true, lm, ANCHORS[:3], ANCHOR_IDS[:3]))
        if rep.jumped:
            jumps_at.append(k * 0.02)
    assert jumps_at and jumps_at[0] == pytest.approx(0.02 + (0.0 if dwell == 0 else 0.1))
    assert len(jumps_at) == 1


def test_the_study_run_that_lost_its_estimate_keeps_it():
    """Run 28 of the committed study (hybrid observer, printed controller): the arm turns until one anchor is left in
    view; the observer jumped on every frame there (19 jumps with this code before the fix, 68 in the record) and
    lost the estimate. Now: one jump (at the start) and the estimate converged."""
    from vslam_control.studies.study import StudySpec
    from vslam_control.studies.task import run_one

    r = run_one(StudySpec(), 'hybrid', 'paper', 'none', 28)
    assert r.observer_jumps <= 3 and r.estimate_converged and r.steady_rms_estimation_m < 1e-3
