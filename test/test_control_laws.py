"""Closed-loop checks of the hybrid task-space laws (spec §7, numbers of §10 "Controller").

The plant is a free rigid body, a kinematic double integrator on SE(3): Ẋ = Xẑ, ż = a_cmd, stepped
at dt = 1e-3 with the exact SE(3) exponential (semi-implicit: z first, then X with the new z, so the
discrete V keeps the monotonicity of the continuous one, which explicit Euler would not at z = 0).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from vslam_control.errors import ConfigError
from vslam_control.method import lie
from vslam_control.method.control_laws import TaskSpaceLaw
from vslam_control.method.law_config import LawConfig, law_config_for
from vslam_control.method.law_design import design_report, validate_law_config
from vslam_control.method.law_potentials import (
    auxiliary_gradient,
    auxiliary_potential,
    gradient_se3,
    paper_gradient,
    paper_potential,
    potential_se3,
    warped_gradient,
    warped_potential,
)

DT = 1e-3
E = np.eye(3)


def dense_phi(g: np.ndarray, r: np.ndarray, p: np.ndarray) -> float:
    """Φ(Z) = ½tr((I−Z)G(I−Z)ᵀ) with dense 4×4 matrices (spec §7.3), independent of the module."""
    d = np.eye(4) - lie.se3_matrix(r, p)
    return 0.5 * float(np.trace(d @ g @ d.T))


def fd_rate(f, r: np.ndarray, p: np.ndarray, z: np.ndarray, h: float = 1e-6) -> float:
    """d/dt f(X exp(t z)) at t = 0 by central differences."""
    rp, pp = lie.se3_compose(r, p, *lie.se3_exp(h * z))
    rm, pm = lie.se3_compose(r, p, *lie.se3_exp(-h * z))
    return (f(rp, pp) - f(rm, pm)) / (2 * h)


def random_spd_g(rng) -> np.ndarray:
    a = rng.normal(size=(4, 4))
    return a @ a.T + 4 * np.eye(4)


def simulate(law: TaskSpaceLaw, r0, p0, z0, t_end, ref=None, record=None):
    """Run the closed loop; ``ref(k) -> (R_d, p_d, z_d, zd_dot)`` (default: identity, at rest).

    ``record`` collects per step (V after the jump test, V of the previous mode at this state, output).
    """
    r, p, z = r0.copy(), p0.copy(), z0.copy()
    zero = np.zeros(6)
    n = int(round(t_end / DT))
    out = None
    for k in range(n):
        r_d, p_d, z_d, zd_dot = ref(k) if ref else (E, np.zeros(3), zero, zero)
        out = law.step(r, p, z, r_d, p_d, z_d, zd_dot, DT)
        if record is not None:
            record.append(out)
        z = z + DT * out.a_cmd
        r, p = lie.se3_compose(r, p, *lie.se3_exp(DT * z))
    return r, p, z, out


def kinetic(out) -> float:
    return 0.5 * float(out.error_z @ out.error_z)


# --------------------------------------------------------------------------- gradients (spec §7.3, §7.4, C6)
@pytest.mark.parametrize('general', [False, True])
def test_phi_matches_dense_form_and_its_gradient_matches_fd(rng, general):
    g = random_spd_g(rng) if general else np.diag([40.0, 50.0, 60.0, 100.0])
    for _ in range(5):
        r, p, z = lie.random_rotation(rng), rng.normal(size=3), rng.normal(size=6)
        assert abs(potential_se3(g, r, p) - dense_phi(g, r, p)) < 1e-10 * max(1.0, dense_phi(g, r, p))
        fd = fd_rate(lambda a, b: dense_phi(g, a, b), r, p, z)
        assert abs(gradient_se3(g, r, p) @ z - fd) < 1e-6 * max(1.0, abs(fd))
    assert potential_se3(tuple(np.diag(g)) if not general else tuple(g.ravel()), r, p) == pytest.approx(
        dense_phi(g, r, p)
    )


@pytest.mark.parametrize('general', [False, True])
def test_warped_gradient_matches_fd(rng, general):
    g = random_spd_g(rng) if general else np.diag([40.0, 50.0, 60.0, 100.0])
    u = np.ones(3) / math.sqrt(3)
    for k_h in (0.005, -0.005):
        for _ in range(5):
            r, p, z = lie.random_rotation(rng), rng.normal(size=3), rng.normal(size=6)
            fd = fd_rate(lambda a, b, k_h=k_h: warped_potential(g, u, k_h, a, b), r, p, z)
            assert abs(warped_gradient(g, u, k_h, r, p) @ z - fd) < 1e-6 * max(1.0, abs(fd))
    # U_h(I) = 0 for every mode (spec §7.3)
    assert warped_potential(g, u, 0.005, E, np.zeros(3)) == pytest.approx(0.0, abs=1e-12)


@pytest.mark.parametrize('general', [False, True])
def test_auxiliary_gradients_match_fd(rng, general):
    g = random_spd_g(rng) if general else np.diag([40.0, 50.0, 60.0, 100.0])
    u = rng.normal(size=3)
    u /= np.linalg.norm(u)
    for _ in range(5):
        r, p, z, th = lie.random_rotation(rng), rng.normal(size=3), rng.normal(size=6), rng.uniform(-2, 2)
        gz, gth = auxiliary_gradient(g, u, 5.0, th, r, p)
        fd = fd_rate(lambda a, b, th=th: auxiliary_potential(g, u, 5.0, th, a, b), r, p, z)
        assert abs(gz @ z - fd) < 1e-6 * max(1.0, abs(fd))
        h = 1e-6
        fd_th = (auxiliary_potential(g, u, 5.0, th + h, r, p) - auxiliary_potential(g, u, 5.0, th - h, r, p)) / (2 * h)
        assert abs(gth - fd_th) < 1e-6 * max(1.0, abs(fd_th))


def test_paper_exact_gradient_matches_fd_and_printed_factor_does_not(rng):
    """C6: the AD_{X_h}^{-T} factor of eq. (22) belongs to Φ(X X_h), not to the printed Φ(X_h X)."""
    g = 200.0 * np.eye(4)
    u = np.array([0.0, 0.0, 1.0])
    worst_printed = 0.0
    for th in (math.pi / 3, -math.pi / 2, math.pi / 6):
        r, p, z = lie.random_rotation(rng), rng.normal(size=3), rng.normal(size=6)
        fd = fd_rate(lambda a, b, th=th: paper_potential(g, u, th, a, b), r, p, z)
        assert abs(paper_gradient(g, u, th, r, p) @ z - fd) < 1e-6 * max(1.0, abs(fd))
        printed = paper_gradient(g, u, th, r, p, printed=True) @ z
        worst_printed = max(worst_printed, abs(printed - fd) / max(1.0, abs(fd)))
    assert worst_printed > 0.1


# --------------------------------------------------------------------------- design numbers (spec §7.3, §7.4)
def test_design_numbers_match_spec():
    rep = design_report(LawConfig())
    assert rep['condition_i_min'] == pytest.approx(0.50, abs=0.01)
    assert rep['condition_i_bound_min'] > 0.0
    assert rep['min_gap'] == pytest.approx(23.2, abs=0.05)
    for cp in rep['critical_points']:
        assert cp['grad_norm'] < 1e-10  # they really are critical points of U_h
        assert cp['best_mode'] != cp['mode']
    worst = min((cp for cp in rep['critical_points'] if cp['mode'] == 0), key=lambda cp: cp['gap'])
    assert worst['angle_deg'] == pytest.approx(152.0, abs=0.05)
    assert worst['U'] == pytest.approx(180.0)
    aux = design_report(law_config_for('auxiliary'))
    assert sorted(aux['gaps'], reverse=True) == pytest.approx([59.0, 39.0, 19.0], abs=0.05)
    for cp in aux['critical_points']:  # closed form (1 − cos θ')β_m − ½γθ'² of spec §7.4
        th = cp['best_angle']
        assert cp['gap'] == pytest.approx((1 - math.cos(th)) * cp['beta'] - 2.5 * th * th, abs=1e-9)


# --------------------------------------------------------------------------- warped closed loop
def check_v_monotone(rec, law: TaskSpaceLaw, cfg: LawConfig):
    """V = U_h + ½‖z_e‖² non-increasing on flows; every jump lowers U by at least δ."""
    g = np.diag(cfg.G) if len(cfg.G) == 4 else np.reshape(cfg.G, (4, 4))
    jumps = 0
    for prev, cur in zip(rec[:-1], rec[1:]):
        if cur.jumped:
            jumps += 1
            u_old = warped_potential(g, law.axis, cfg.warp_gains[prev.mode], cur.error_R, cur.error_p)
            assert u_old - cur.potential >= cfg.delta
            v_before = u_old + kinetic(cur)
        else:
            v_before = cur.potential + kinetic(cur)
        assert v_before <= prev.potential + kinetic(prev) + 1e-9
    return jumps


@pytest.mark.parametrize('axis', [0, 1, 2])
def test_warped_converges_from_180_degrees(axis):
    cfg = LawConfig()
    law = TaskSpaceLaw(cfg)
    rec = []
    r, p, _, _ = simulate(law, lie.rot(math.pi, E[axis]), np.full(3, 0.6 / math.sqrt(3)), np.zeros(6), 6.0, record=rec)
    assert math.degrees(lie.rotation_angle(r)) < 1e-3
    assert np.linalg.norm(p) < 1e-5
    check_v_monotone(rec, law, cfg)


def test_warped_escapes_its_undesired_critical_point_smooth_does_not():
    cfg = LawConfig()
    rep = design_report(cfg)
    for cp in [c for c in rep['critical_points'] if c['mode'] == 0]:
        law = TaskSpaceLaw(cfg)
        rec = []
        r, p, _, _ = simulate(law, cp['R'], cp['p'], np.zeros(6), 6.0, record=rec)
        assert sum(o.jumped for o in rec) == 1
        assert rec[0].jumped  # the jump test runs first, at the critical point itself
        assert math.degrees(lie.rotation_angle(r)) < 1e-3 and np.linalg.norm(p) < 1e-5
        check_v_monotone(rec, law, cfg)
    # the single smooth potential Φ is stuck at its own critical point Rot(π, e₁) (spec §10)
    smooth = TaskSpaceLaw(LawConfig(variant='smooth'))
    r, _, _, _ = simulate(smooth, np.diag([1.0, -1.0, -1.0]), np.zeros(3), np.zeros(6), 3.0)
    assert math.degrees(lie.rotation_angle(r)) > 100.0


# --------------------------------------------------------------------------- paper law (C5, C9)
def test_paper_law_settles_at_a_wrong_pose():
    u = (0.0, 0.0, 1.0)
    cfg = law_config_for('paper', G=(200.0,) * 4, kd=(5.0,), feedforward=False, axis=u)
    law = TaskSpaceLaw(cfg)
    rec = []
    r, p, z, out = simulate(law, lie.rot(math.radians(170), np.array(u)), np.zeros(3), np.zeros(6), 10.0, record=rec)
    angle = math.degrees(lie.rotation_angle(r))
    assert angle > 1.0
    # its own potential is at its minimum there: X_e = X_h⁻¹ (C5)
    assert out.potential < 1e-6
    assert np.linalg.norm(paper_gradient(np.eye(4) * 200, u, law.theta, r, p)) < 1e-3
    assert angle == pytest.approx(abs(math.degrees(law.theta)), abs=1e-3)


# --------------------------------------------------------------------------- feedforward (C8)
def make_reference(t_end: float):
    """A discrete reference generated by the plant's own integrator, driven by a sinusoidal ż_d."""
    n = int(round(t_end / DT))
    amp = np.array([0.8, -0.5, 0.6, 0.3, 0.2, -0.4])
    freq = np.array([1.1, 0.7, 1.3, 0.9, 1.7, 0.5])
    zd_dot = [amp * np.cos(freq * k * DT) * freq for k in range(n)]
    r, p, z = lie.rot(0.4, E[0]), np.array([0.3, 0.1, 0.5]), np.array([0.1, 0.0, -0.2, 0.05, 0.0, 0.1])
    refs = []
    for k in range(n):
        refs.append((r, p, z, zd_dot[k]))
        z = z + DT * zd_dot[k]
        r, p = lie.se3_compose(r, p, *lie.se3_exp(DT * z))
    return refs


def tracking_error(feedforward: bool, refs) -> float:
    law = TaskSpaceLaw(LawConfig(feedforward=feedforward))
    r_d, p_d, z_d, _ = refs[0]
    worst = 0.0
    rec = []
    simulate(law, r_d, p_d, z_d, len(refs) * DT, ref=lambda k: refs[k], record=rec)
    for out in rec[len(rec) // 2 :]:  # after the transient: the persistent part
        worst = max(worst, lie.rotation_angle(out.error_R), float(np.linalg.norm(out.error_p)))
    return worst


def test_feedforward_keeps_a_moving_reference_exactly():
    refs = make_reference(4.0)
    with_ff = tracking_error(True, refs)
    without = tracking_error(False, refs)
    assert with_ff < 1e-6
    assert without > 100.0 * max(with_ff, 1e-9)
    assert without > 1e-4


# --------------------------------------------------------------------------- auxiliary (spec §7.4)
def test_auxiliary_jumps_and_converges_slowly_from_180_degrees():
    cfg = law_config_for('auxiliary')
    law = TaskSpaceLaw(cfg)
    g = np.diag(cfg.G)
    rec = []
    r, p, _, _ = simulate(law, lie.rot(math.pi, E[0]), np.full(3, 0.6 / math.sqrt(3)), np.zeros(6), 30.0, record=rec)
    assert rec[0].jumped and sum(o.jumped for o in rec) == 1
    for prev, cur in zip(rec[:-1], rec[1:]):
        if cur.jumped:
            continue
        assert cur.potential + kinetic(cur) <= prev.potential + kinetic(prev) + 1e-9
    # the jump drop is ≥ δ
    u_before = auxiliary_potential(g, law.axis, cfg.aux_gamma, 0.0, rec[0].error_R, rec[0].error_p)
    assert u_before - rec[0].potential >= cfg.delta
    assert math.degrees(lie.rotation_angle(r)) < 0.5  # spec §10: 0.17° at 30 s
    assert np.linalg.norm(p) < 1e-4


# --------------------------------------------------------------------------- validation
@pytest.mark.parametrize(
    'kwargs, key',
    [
        ({'G': (1.0, 1.0, -1.0, 1.0)}, 'G'),
        ({'G': tuple(np.arange(16.0))}, 'G'),
        ({'kd': (20.0, 20.0, -1.0, 20.0, 20.0, 20.0)}, 'kd'),
        ({'kd': (0.0,)}, 'kd'),
        ({'variant': 'pid'}, 'variant'),
        ({'delta': 30.0}, 'delta'),
        ({'delta': 0.0}, 'delta'),
        ({'axis': (0.0, 0.0, 0.0)}, 'axis'),
        ({'warp_gains': (0.005, 0.005)}, 'delta'),  # no synergy: both modes equal
        ({'warp_gains': (0.02, -0.02)}, 'warp_gains'),  # condition (i) violated
        ({'variant': 'auxiliary', 'delta': 20.0}, 'delta'),
    ],
)
def test_validate_rejects(kwargs, key):
    with pytest.raises(ConfigError) as exc:
        validate_law_config(LawConfig(**kwargs))
    assert exc.value.param == f'controller_node.{key}'
    assert key in str(exc.value)
    assert '\n' not in str(exc.value)


def test_validate_accepts_defaults_and_general_g(rng):
    validate_law_config(LawConfig())
    validate_law_config(law_config_for('auxiliary'))
    validate_law_config(law_config_for('paper', G=(200.0,) * 4, kd=(5.0,), feedforward=False))
    g = np.diag([40.0, 50.0, 60.0, 100.0])
    g[0, 3] = g[3, 0] = 5.0
    g[1, 2] = g[2, 1] = 3.0
    rep = validate_law_config(LawConfig(G=tuple(g.ravel())))
    assert all(cp['grad_norm'] < 1e-9 for cp in rep['critical_points'])


def test_general_g_warped_converges():
    g = np.diag([40.0, 50.0, 60.0, 100.0])
    g[0, 3] = g[3, 0] = 5.0
    g[1, 2] = g[2, 1] = 3.0
    law = TaskSpaceLaw(LawConfig(G=tuple(g.ravel())))
    r, p, _, _ = simulate(law, lie.rot(2.5, np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])),
                          np.array([0.2, -0.3, 0.4]), np.zeros(6), 6.0)
    assert math.degrees(lie.rotation_angle(r)) < 1e-3 and np.linalg.norm(p) < 1e-5


# --------------------------------------------------------------------------- the step against the spec formula
@pytest.mark.parametrize('variant', ['warped', 'smooth', 'auxiliary', 'paper'])
@pytest.mark.parametrize('feedforward', [True, False])
def test_step_is_the_spec_7_2_formula(rng, variant, feedforward):
    """a_cmd = Ad_{X_e⁻¹}ż_d + ad_{z_r}z_e − ∇U_h(X_e) − K_d z_e, rebuilt from lie and the pure functions."""
    g = np.diag([40.0, 50.0, 60.0, 100.0])
    g[0, 3] = g[3, 0] = 4.0
    kd = (20.0, 21.0, 22.0, 23.0, 24.0, 25.0)
    law = TaskSpaceLaw(law_config_for(variant, G=tuple(g.ravel()), kd=kd, feedforward=feedforward), validate=False)
    for _ in range(4):
        r, r_d = lie.random_rotation(rng), lie.random_rotation(rng)
        p, p_d, z, z_d, zdd = rng.normal(size=3), rng.normal(size=3), rng.normal(size=6), rng.normal(size=6), rng.normal(size=6)
        mode, theta = law.mode, law.theta
        out = law.step(r, p, z, r_d, p_d, z_d, zdd, DT)
        r_e, p_e = lie.se3_compose(*lie.se3_inverse(r_d, p_d), r, p)
        assert np.allclose(out.error_R, r_e) and np.allclose(out.error_p, p_e)
        z_r = lie.adjoint_inverse_apply(r_e, p_e, z_d)
        z_e = z - z_r
        u = law.axis
        if variant == 'warped':
            assert not out.jumped or out.mode != mode
            grad = warped_gradient(g, u, law.cfg.warp_gains[out.mode], r_e, p_e)
            assert out.potential == pytest.approx(warped_potential(g, u, law.cfg.warp_gains[out.mode], r_e, p_e))
        elif variant == 'smooth':
            grad = gradient_se3(g, r_e, p_e)
            assert out.potential == pytest.approx(potential_se3(g, r_e, p_e))
        elif variant == 'auxiliary':
            th = law.cfg.aux_angles[out.mode] if out.jumped else theta
            grad, dth = auxiliary_gradient(g, u, law.cfg.aux_gamma, th, r_e, p_e)
            assert law.theta == pytest.approx(th - DT * law.cfg.aux_k_theta * dth)
        else:
            grad = paper_gradient(g, u, law.cfg.paper_angles[out.mode], r_e, p_e)
        expected = -grad - np.asarray(kd) * z_e
        if feedforward:
            expected += lie.adjoint_inverse_apply(r_e, p_e, zdd) + lie.ad_apply(z_r, z_e)
        assert np.allclose(out.a_cmd, expected, rtol=1e-12, atol=1e-10)
        assert np.allclose(out.error_z, z_e)


def test_reset_restores_the_initial_hybrid_state():
    law = TaskSpaceLaw(law_config_for('auxiliary'))
    law.step(lie.rot(math.pi, E[0]), np.zeros(3), np.zeros(6), E, np.zeros(3), np.zeros(6), np.zeros(6), DT)
    assert law.mode != 0 and law.theta != 0.0
    law.reset()
    assert law.mode == 0 and law.theta == 0.0
    paper = TaskSpaceLaw(law_config_for('paper'))
    assert paper.cfg.paper_angles[paper.mode] == pytest.approx(0.0)


def test_scalar_warped_gradient_equals_the_array_formula(rng):
    # The compiled warped gradient (kernels_control.law_warped_gradient) against ψ(T) + k_h(ψ(T)·Ad_{X_e⁻¹}[u;0])[ψ_R(R_e); 0]
    # composed from ψ and Ad_{X_e⁻¹}[u;0] for block-diagonal G.
    from vslam_control.method import kernels_control
    from vslam_control.method.law_config import _g_matrix
    from vslam_control.method.law_potentials import _RotatedPhi, _warped_gradient
    from vslam_control.method.lie import random_rotation

    ev = _RotatedPhi(_g_matrix((40.0, 50.0, 60.0, 100.0)), np.array([1.0, 1.0, 1.0]) / np.sqrt(3.0))
    assert not ev.coupled
    for _ in range(50):
        st = ev.load(random_rotation(rng), rng.normal(size=3))
        k_h, th = rng.normal() * 0.01, rng.uniform(-np.pi, np.pi)
        psi_t = ev.psi(st, np.sin(th), np.cos(th))
        expected = psi_t + k_h * float(psi_t @ ev.u_body(st)) * np.r_[st[kernels_control.S_B:kernels_control.S_B + 3], np.zeros(3)]
        np.testing.assert_allclose(_warped_gradient(ev, st, k_h, th), expected, rtol=1e-13, atol=1e-12)
