"""Identities of spec §1-§3 and §10 ("Group/identities"), checked against dense matrices."""

import numpy as np
from conftest import expm_dense

from vslam_control.method import lie


def random_state(rng, n):
    return lie.SlamState(lie.random_rotation(rng), rng.normal(size=3), rng.normal(size=(3, n)))


def test_swap_twist_is_an_involution_on_vectors_and_jacobians(rng):
    z = rng.normal(size=6)
    assert np.allclose(lie.swap_twist(z), np.r_[z[3:], z[:3]])
    j = rng.normal(size=(6, 4))
    assert np.array_equal(lie.swap_twist(lie.swap_twist(j)), j)


def test_hat_vex_and_rot(rng):
    w = rng.normal(size=3)
    x = rng.normal(size=3)
    assert np.allclose(lie.hat(w) @ x, np.cross(w, x))
    assert np.allclose(lie.vex(lie.hat(w)), w)
    u = w / np.linalg.norm(w)
    th = 0.7
    r_ref = np.eye(3) + np.sin(th) * lie.hat(u) + (1 - np.cos(th)) * lie.hat(u) @ lie.hat(u)
    assert np.allclose(lie.rot(th, u), r_ref, atol=1e-14)
    assert abs(lie.rotation_angle(lie.rot(th, u)) - th) < 1e-12


def test_left_jacobian_closed_form(rng):
    w = rng.normal(size=3)
    th = np.linalg.norm(w)
    wh = lie.hat(w)
    jl = np.eye(3) + (1 - np.cos(th)) / th**2 * wh + (th - np.sin(th)) / th**3 * wh @ wh
    assert np.allclose(lie.left_jacobian_so3(w), jl, atol=1e-14)


def test_se3_exp_log_adjoint_and_bracket(rng):
    z = rng.normal(size=6) * 0.5
    r, p = lie.se3_exp(z)
    assert np.allclose(lie.se3_matrix(r, p), expm_dense(lie.twist_matrix(z)), atol=1e-12)
    assert np.allclose(lie.se3_log(r, p), z, atol=1e-12)
    # Ad_X ẑ = X ẑ X⁻¹ (spec §1) and the matrix-free inverse action
    y = rng.normal(size=6)
    x = lie.se3_matrix(r, p)
    lhs = lie.twist_matrix(lie.adjoint(r, p) @ y)
    assert np.allclose(lhs, x @ lie.twist_matrix(y) @ np.linalg.inv(x), atol=1e-12)
    ri, pi = lie.se3_inverse(r, p)
    assert np.allclose(lie.adjoint_inverse_apply(r, p, y), lie.adjoint(ri, pi) @ y, atol=1e-12)
    # ad_z y = [ẑ, ŷ]
    br = lie.twist_matrix(z) @ lie.twist_matrix(y) - lie.twist_matrix(y) @ lie.twist_matrix(z)
    assert np.allclose(lie.twist_matrix(lie.ad(z) @ y), br, atol=1e-12)
    assert np.allclose(lie.ad_apply(z, y), lie.ad(z) @ y, atol=1e-14)
    assert np.allclose(lie.cross3(z[:3], y[:3]), np.cross(z[:3], y[:3]), atol=1e-15)


def test_frobenius_metric_is_twice_phi_bar(rng):
    b = rng.normal(size=(4, 4))
    z = rng.normal(size=6)
    assert np.isclose(np.sum(b * lie.twist_matrix(z)), 2 * lie.phi_bar(b) @ z)


def test_slam_group_closure_inverse_exp_and_adjoint(rng):
    n = 5
    x1, x2 = random_state(rng, n), random_state(rng, n)
    assert np.allclose(x1.compose(x2).matrix(), x1.matrix() @ x2.matrix(), atol=1e-12)
    assert np.allclose(x1.inverse().matrix(), np.linalg.inv(x1.matrix()), atol=1e-12)
    w, v, xi = rng.normal(size=3), rng.normal(size=3), rng.normal(size=(3, n))
    e = lie.slam_exp(w, v, xi)
    assert np.allclose(e.matrix(), expm_dense(lie.algebra_matrix(w, v, xi)), atol=1e-11)
    aw, av, axi = lie.slam_adjoint_apply(x1, w, v, xi)
    dense = x1.matrix() @ lie.algebra_matrix(w, v, xi) @ np.linalg.inv(x1.matrix())
    assert np.allclose(lie.algebra_matrix(aw, av, axi), dense, atol=1e-11)


def test_upsilon_is_the_frobenius_projection(rng):
    n = 3
    b = rng.normal(size=(n + 4, n + 4))
    w, v, xi = lie.upsilon(b)
    proj = lie.algebra_matrix(w, v, xi)
    # residual is orthogonal to every algebra element
    for _ in range(5):
        y = lie.algebra_matrix(rng.normal(size=3), rng.normal(size=3), rng.normal(size=(3, n)))
        assert abs(np.sum((b - proj) * y)) < 1e-12


def test_quaternion_from_a_row_major_matrix_does_not_leak():
    """eigenpy's Quaternion(Matrix3) leaked 80 bytes per call for a C-order array (the observer's estimate): 16 MB
    over these 200,000 calls before lie.quaternion_from_matrix passed it column-major (issue 13's soak)."""
    import resource

    import pinocchio as pin

    from vslam_control.method.lie import quaternion_from_matrix

    R = np.ascontiguousarray(pin.exp3(np.array([0.3, -0.2, 0.5])) @ np.eye(3))
    for _ in range(10_000):                      # warm-up: allocator pools reach their size
        quaternion_from_matrix(R)
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    for _ in range(200_000):
        quaternion_from_matrix(R)
    grown_kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before
    assert grown_kb < 2000, f'{grown_kb} kB over 200,000 calls'
