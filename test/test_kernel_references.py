"""Independent references for the per-step kernels (issue 28): dense plain-numpy code written from the math spec's
formulas (/work/shared/design/math-spec.md, cited per test), not from the kernels' source, so that a sign flip in the
observer's innovation or an index slip in the landmark noise fails here even though test_kernels.py (kernel against
its own source run without the JIT) passes. Random inputs, seeded."""

import numpy as np
import pytest

from vslam_control.method import kernels_observer as ko
from vslam_control.method import kernels_sensors as ks
from vslam_control.method.lie import random_rotation


# --------------------------------------------------------------------------- dense helpers (spec §1, §2)
def expm(a: np.ndarray) -> np.ndarray:
    """The matrix exponential by scaling and squaring of a Taylor series (generic; no Lie-group closed form)."""
    s = max(0, int(np.ceil(np.log2(max(np.abs(a).sum(axis=1).max(), 1e-300)))) + 1)
    b = a / 2.0 ** s
    out, term = np.eye(a.shape[0]), np.eye(a.shape[0])
    for k in range(1, 30):
        term = term @ b / k
        out = out + term
    for _ in range(s):
        out = out @ out
    return out


def hat(w):
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def psi(r, p, eta):
    """X = Ψ(R, p, η) = [[R, p, η], [0, 1, 0], [0, 0, I_n]] (spec §2)."""
    n = eta.shape[1]
    x = np.eye(n + 4)
    x[:3, :3], x[:3, 3], x[:3, 4:] = r, p, eta
    return x


def unpsi(x):
    return x[:3, :3], x[:3, 3], x[:3, 4:]


def measurements(n, cols, y, a, b_anchor, k_i, k_a, d, b_dir, k_d):
    """The (r, b, k) of every measurement, (n+4)-vectors (spec §2, the table): map landmark i: r = [0; 1; −e_i],
    b = [y_i; 1; −e_i]; anchor j: r = [a_j; 1; 0], b = [b_j; 1; 0]; direction l: r = [d_l; 0; 0], b = [b_l; 0; 0]."""
    out = []
    for j, c in enumerate(cols):
        e = np.zeros(n)
        e[c] = 1.0
        out.append((np.r_[0, 0, 0, 1.0, -e], np.r_[y[:, j], 1.0, -e], k_i))
    for j in range(a.shape[0]):
        out.append((np.r_[a[j], 1.0, np.zeros(n)], np.r_[b_anchor[j], 1.0, np.zeros(n)], k_a[j]))
    for j in range(d.shape[0]):
        out.append((np.r_[d[j], 0.0, np.zeros(n)], np.r_[b_dir[j], 0.0, np.zeros(n)], k_d[j]))
    return out


def potential(x, meas):
    """U = ½ Σ_k k_k ‖r_k − X̂b_k‖² (spec §3, C3)."""
    return 0.5 * sum(k * float(np.sum((r - x @ b) ** 2)) for r, b, k in meas)


def upsilon(m):
    """Υ(B): keep skew(B₁₁) and B_{1:3, 4:n+4}, zero the rest (spec §2)."""
    out = np.zeros_like(m)
    out[:3, :3] = 0.5 * (m[:3, :3] - m[:3, :3].T)
    out[:3, 3:] = m[:3, 3:]
    return out


def observer_step_dense(x, meas, k_o, h):
    """One correction step X̂ ← expm(−hΔ) X̂, Δ = −k_o Υ(M), M = Σ k (r − X̂b) rᵀ (spec §4, observer_step with the
    twist part taken out: the kernel's flow is the correction only)."""
    m = sum(k * np.outer(r - x @ b, r) for r, b, k in meas)
    delta = -k_o * upsilon(m)
    return expm(-h * delta) @ x


def _scene(rng, n=6, n_vis=4, n_anc=3, n_dir=1):
    r, p = random_rotation(rng), rng.normal(size=3)
    eta = rng.normal(size=(3, n)) * 2.0
    cols = np.sort(rng.choice(n, size=n_vis, replace=False)).astype(np.int64)
    y = rng.normal(size=(3, n_vis))
    a = rng.normal(size=(n_anc, 3)) * 1.5
    b_anchor = rng.normal(size=(n_anc, 3))
    d = rng.normal(size=(n_dir, 3))
    b_dir = rng.normal(size=(n_dir, 3))
    k_i = float(rng.uniform(0.5, 2.0))
    k_a = rng.uniform(0.5, 3.0, size=n_anc)
    k_d = rng.uniform(0.5, 3.0, size=n_dir)
    return r, p, eta, cols, y, k_i, a, b_anchor, k_a, d, b_dir, k_d


def _meas(sc):
    r, p, eta, cols, y, k_i, a, b_anchor, k_a, d, b_dir, k_d = sc
    return measurements(eta.shape[1], cols, y, a, b_anchor, k_i, k_a, d, b_dir, k_d)


# --------------------------------------------------------------------------- the observer (spec §3, §4, §6)
@pytest.mark.parametrize('n_anc, n_dir, n_vis', [(3, 1, 4), (0, 0, 5), (4, 0, 0), (2, 2, 6)])
def test_observer_flow_equals_the_dense_correction_step_of_spec_section_4(n_anc, n_dir, n_vis):
    """observer_flow (n_sub steps) against n_sub dense steps X̂ ← expm(−hΔ)X̂, Δ = −k_o Υ(M) (spec §4): R̂, p̂ and
    every column of η̂ (the seen ones get the map innovation ξ_Δ,i = k_o k_i ε_i, all of them the rotation)."""
    rng = np.random.default_rng(28)
    for _ in range(20):
        sc = _scene(rng, n=6, n_vis=n_vis, n_anc=n_anc, n_dir=n_dir)
        r, p, eta = sc[0].copy(), sc[1].copy(), sc[2].copy()
        meas = _meas(sc)
        h, k_o, n_sub = float(rng.uniform(1e-3, 0.05)), float(rng.uniform(0.5, 3.0)), 3
        x = psi(r, p, eta)
        for _ in range(n_sub):
            x = observer_step_dense(x, meas, k_o, h)
        ko.observer_flow(r, p, eta, *sc[3:], h, k_o, n_sub)
        r_ref, p_ref, eta_ref = unpsi(x)
        assert float(np.abs(r - sc[0]).max()) > 1e-6 or n_anc + n_dir == 0       # the step does move the state
        np.testing.assert_allclose(r, r_ref, atol=1e-10)
        np.testing.assert_allclose(p, p_ref, atol=1e-10)
        np.testing.assert_allclose(eta, eta_ref, atol=1e-10)


def test_the_flow_decreases_the_measured_potential_as_spec_section_4_says():
    """U̇ = −k_o‖Υ(M)‖² ≤ 0 (spec §4): a small step lowers U by about h k_o ‖Υ(M)‖²_F (a sign flip raises it)."""
    rng = np.random.default_rng(5)
    for _ in range(20):
        sc = _scene(rng)
        r, p, eta = sc[0].copy(), sc[1].copy(), sc[2].copy()
        meas = _meas(sc)
        x0 = psi(r, p, eta)
        m = sum(k * np.outer(rr - x0 @ b, rr) for rr, b, k in meas)
        h, k_o = 1e-5, 1.0
        ko.observer_flow(r, p, eta, *sc[3:], h, k_o, 1)
        drop = potential(x0, meas) - potential(psi(r, p, eta), meas)
        expected = h * k_o * float(np.sum(upsilon(m) ** 2))
        assert drop == pytest.approx(expected, rel=1e-3)


def test_measurement_potential_equals_the_dense_sum_of_spec_section_3():
    rng = np.random.default_rng(6)
    for _ in range(30):
        sc = _scene(rng, n_anc=int(rng.integers(0, 4)), n_dir=int(rng.integers(0, 3)), n_vis=int(rng.integers(0, 6)))
        u = ko.measurement_potential(*sc)
        assert u == pytest.approx(potential(psi(*sc[:3]), _meas(sc)), rel=1e-12, abs=1e-12)


def test_jump_potentials_equal_the_dense_potential_of_each_candidate_of_spec_section_6():
    """U_meas(X_j⁻¹X̂), X_j = Ψ(R_j, t_j, t_j1ᵀ), t_j = (I − R_j)c (spec §6) = the map part + the candidate's part."""
    rng = np.random.default_rng(8)
    for _ in range(20):
        sc = _scene(rng)
        n = sc[2].shape[1]
        c = rng.normal(size=3)
        cand_r = np.stack([random_rotation(rng) for _ in range(3)])
        cand_t = np.stack([(np.eye(3) - rj) @ c for rj in cand_r])
        u_out = np.empty(3)
        u_map = ko.jump_potentials(*sc, cand_r, cand_t, u_out)
        x = psi(*sc[:3])
        meas = _meas(sc)
        for j in range(3):
            xj = psi(cand_r[j], cand_t[j], np.outer(cand_t[j], np.ones(n)))
            assert u_map + u_out[j] == pytest.approx(potential(np.linalg.solve(xj, x), meas), rel=1e-12)
        eta_j = np.empty_like(sc[2])                      # the map part of X_j⁻¹X̂: R_jᵀ(η̂_i − t_j)
        ko.rigid_inverse_apply_map(cand_r[2], cand_t[2], sc[2], eta_j)
        np.testing.assert_allclose(eta_j, unpsi(np.linalg.solve(xj, x))[2], atol=1e-12)


def test_observer_propagate_equals_the_dense_exponential_of_spec_section_2():
    """X̂ ← X̂ exp(dt V(ω, v, 0)) (spec §2 kinematics, §4), exp by a generic matrix exponential."""
    rng = np.random.default_rng(9)
    for _ in range(30):
        r, p, z, dt = random_rotation(rng), rng.normal(size=3), rng.normal(size=6) * 2.0, float(rng.uniform(0, 0.5))
        v = np.zeros((4, 4))
        v[:3, :3], v[:3, 3] = hat(z[:3]), z[3:]
        x = psi(r, p, np.zeros((3, 0))) @ expm(dt * v)
        r_out, p_out = np.empty((3, 3)), np.empty(3)
        ko.observer_propagate(r, p, z, dt, r_out, p_out)
        np.testing.assert_allclose(r_out, x[:3, :3], atol=1e-12)
        np.testing.assert_allclose(p_out, x[:3, 3], atol=1e-12)


# --------------------------------------------------------------------------- the landmark sensor (spec §2)
def rot(theta, u):
    """Rot(θ, u) = I + sinθ u^ + (1 − cosθ) u^², ‖u‖ = 1 (spec §1)."""
    uh = hat(u)
    return np.eye(3) + np.sin(theta) * uh + (1 - np.cos(theta)) * uh @ uh


def test_landmark_view_equals_the_camera_frame_points_of_spec_section_2():
    """y_i = Rᵀ(η_i − p) (spec §2, the measurement table), its range, and the view test written out per point."""
    rng = np.random.default_rng(10)
    for _ in range(20):
        pos, r, p = rng.normal(size=(15, 3)) * 3.0, random_rotation(rng), rng.normal(size=3)
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        y, ranges, visible = np.empty((15, 3)), np.empty(15), np.empty(15, dtype=np.bool_)
        ks.landmark_view(pos, r, p, np.cos(0.6), 0.5, 4.0, True, axis, np.cos(0.3), y, ranges, visible)
        for i in range(15):
            yi = r.T @ (pos[i] - p)
            ri = np.linalg.norm(yi)
            np.testing.assert_allclose(y[i], yi, atol=1e-12)
            assert ranges[i] == pytest.approx(ri, rel=1e-14)
            ang, ang_occ = np.arccos(yi[2] / ri), np.arccos(yi @ axis / ri)
            assert visible[i] == (0.5 <= ri <= 4.0 and ang <= 0.6 and ang_occ > 0.3)


@pytest.mark.parametrize('bearing', [0.0, 0.02])
def test_landmark_noise_equals_range_times_bearing_noise_per_point(bearing):
    """Point j: bearing u_j = y_j/r_j turned by Rot(bearing·‖u_j × w_j‖, axis u_j × w_j) (spec §1's Rot), range
    r_j + (σ + σ_rel r_j)·dr_j, out_j = u_j·range: each point uses its own draws (an index slip fails)."""
    rng = np.random.default_rng(12)
    for _ in range(20):
        k = 7
        y = rng.normal(size=(k, 3)) * 2.0
        ranges = np.linalg.norm(y, axis=1)
        dr, db = rng.normal(size=k), rng.normal(size=(k, 3))
        out = np.empty((k, 3))
        ks.landmark_noise(y, ranges, dr, db, bearing, 0.01, 0.05, out)
        for j in range(k):
            u = y[j] / np.linalg.norm(y[j])
            if bearing > 0:
                axis = np.cross(u, db[j])
                u = rot(bearing * np.linalg.norm(axis), axis / np.linalg.norm(axis)) @ u
            np.testing.assert_allclose(out[j], u * (ranges[j] + (0.01 + 0.05 * ranges[j]) * dr[j]), atol=1e-13)


# --------------------------------------------------------------------------- the plant and the torque (spec §8)
def test_plant_rk4_stages_equal_textbook_rk4_with_friction():
    """The plant kernels (plant_begin, plant_stage ×3, plant_finish), with q̈ = f(q, τ − F(q̇)) a stand-in linear
    dynamics in place of pin.aba, against the classical RK4 on (q, q̇) under a held τ written out here, with
    F(q̇) = viscous·q̇ + coulomb·tanh(q̇/v_s) (spec §8, the F term); limits far away (no stop, no saturation)."""
    from vslam_control.method import kernels_arm as ka

    rng = np.random.default_rng(13)
    n, vs = 6, 0.05
    for _ in range(20):
        a_q, a_t = rng.normal(size=(n, n)), rng.normal(size=(n, n))
        visc, coul = rng.uniform(0, 2, size=n), rng.uniform(0, 1, size=n)
        q, dq, tau, h = rng.normal(size=n), rng.normal(size=n) * 0.3, rng.normal(size=n), 1e-2

        def f(qq, vv, a_q=a_q, a_t=a_t, tau=tau, visc=visc, coul=coul):
            return a_q @ qq + a_t @ (tau - (visc * vv + coul * np.tanh(vv / vs)))

        k1q, k1v = dq, f(q, dq)
        k2q, k2v = dq + h / 2 * k1v, f(q + h / 2 * k1q, dq + h / 2 * k1v)
        k3q, k3v = dq + h / 2 * k2v, f(q + h / 2 * k2q, dq + h / 2 * k2v)
        k4q, k4v = dq + h * k3v, f(q + h * k3q, dq + h * k3v)
        q_ref = q + h / 6 * (k1q + 2 * k2q + 2 * k3q + k4q)
        dq_ref = dq + h / 6 * (k1v + 2 * k2v + 2 * k3v + k4v)

        w = np.zeros((ka.PLANT_ROWS, n))
        w[ka.P_VISC], w[ka.P_COUL], w[ka.P_TAU_MAX], w[ka.P_V_MAX] = visc, coul, 1e9, 1e9
        w[ka.P_Q_LO], w[ka.P_Q_HI] = -1e9, 1e9
        assert ka.plant_begin(w, q, dq, tau, 1.0, vs) == 0
        acc = a_q @ w[ka.P_Q] + a_t @ w[ka.P_TAUS]
        for stage in (1, 2, 3):
            ka.plant_stage(w, acc, stage, h, vs)
            acc = a_q @ w[ka.P_QS] + a_t @ w[ka.P_TAUS]
        q_out, dq_out = np.empty(n), np.empty(n)
        assert ka.plant_finish(w, acc, h, q_out, dq_out) == 0
        np.testing.assert_allclose(q_out, q_ref, atol=1e-12)
        np.testing.assert_allclose(dq_out, dq_ref, atol=1e-12)


def test_computed_torque_adds_the_friction_of_each_joint():
    """τ = τ_rnea + F̂(q̇) joint by joint (spec §8), and the limit flag is |τ_i| ≤ τ_max,i."""
    from vslam_control.method import kernels_control as kc

    rng = np.random.default_rng(14)
    for _ in range(30):
        tau, dq = rng.normal(size=6) * 5, rng.normal(size=6)
        fc = np.stack([rng.uniform(0, 2, 6), rng.uniform(0, 1, 6), rng.uniform(3, 9, 6)])
        out = np.empty(6)
        ok = kc.computed_torque(tau, dq, fc, 0.05, out)
        ref = tau + fc[0] * dq + fc[1] * np.tanh(dq / 0.05)
        np.testing.assert_allclose(out, ref, atol=1e-13)
        assert ok == bool(np.all(np.abs(ref) <= fc[2]))


def test_camera_kinematics_equal_finite_differences_of_the_camera_pose():
    """z = J q̇ = [ω; v] with ω^ = RᵀṘ, v = Rᵀṗ (spec §1, body twist [ω; v]), and J̇q̇ = d/dt (J(q) q̇) at q̈ = 0
    (spec §8: the spatial acceleration, not the classical one), by central differences of the pose alone."""
    from vslam_control.scenario.components import build_robot
    from vslam_control.scenario.schema import load_scenario

    robot = build_robot(load_scenario('paper.yaml'))
    rng = np.random.default_rng(15)

    def body_twist(q, dq, e=1e-6):
        (r0, p0), (r1, p1) = robot.camera_pose(q - e * dq), robot.camera_pose(q + e * dq)
        r = robot.camera_pose(q)[0]
        w = r.T @ (r1 - r0) / (2 * e)
        return np.r_[0.5 * (w[2, 1] - w[1, 2]), 0.5 * (w[0, 2] - w[2, 0]), 0.5 * (w[1, 0] - w[0, 1]),
                     r.T @ (p1 - p0) / (2 * e)]

    def jacobian(q):
        return np.stack([body_twist(q, np.eye(robot.nv)[k]) for k in range(robot.nv)], axis=1)

    for _ in range(5):
        q = rng.uniform(robot.q_lower, robot.q_upper)
        dq = rng.normal(size=robot.nv)
        kin = robot.kinematics(q, dq)
        np.testing.assert_allclose(kin.z, body_twist(q, dq), atol=1e-7)
        np.testing.assert_allclose(kin.z, kin.J @ dq, atol=1e-12)
        e = 1e-5
        jdot_dq = (jacobian(q + e * dq) - jacobian(q - e * dq)) @ dq / (2 * e)
        np.testing.assert_allclose(kin.jdot_dq, jdot_dq, atol=1e-4)      # FD error: 1.3e-5
