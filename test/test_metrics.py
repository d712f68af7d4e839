"""Metrics and figures on a synthetic run whose every error is known in closed form."""

from __future__ import annotations

import json
import math
import sys
from dataclasses import fields, replace
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a source checkout too

from vslam_control.method.lie import random_rotation, rot, rotation_angle
from vslam_control.recording.metrics import (
    RunLog,
    compute_metrics,
    error_series,
    format_table,
    load_log,
    recovery_metrics,
    relative_rotation_angles,
    rotation_angles,
    save_log,
)

RTOL = 1e-9

N = 1000
DT = 0.01
WINDOW = (1.995, 8.005)  # samples 200..800 inclusive, away from float ties at the edges
I0, I1 = 200, 800
IN_WINDOW = np.arange(I0, I1 + 1)
POS_ERR_IN = (1e-3, 3e-3)  # alternating in the window: rms and max differ from the mean
ROT_ERR_IN_DEG = (0.1, 0.2)
POS_ERR_OUT = 0.05
ROT_ERR_OUT_DEG = 1.0
TAU_MAX = np.array([10.0, 20.0, 5.0])
SATURATED = {10: (1, +1.0), 50: (0, -1.0), 51: (2, 1.0 - 1e-12), 700: (2, -1.0)}  # sample: (joint, fraction)
NOT_SATURATED = {300: (0, 0.999)}
OBS_JUMPS = np.array([1.0, 3.5])
CTRL_JUMPS = np.array([4.2])


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def _errors_per_sample() -> tuple[np.ndarray, np.ndarray]:
    pos = np.full(N, POS_ERR_OUT)
    ang = np.full(N, ROT_ERR_OUT_DEG)
    k = np.arange(IN_WINDOW.size)
    pos[IN_WINDOW] = np.where(k % 2 == 0, POS_ERR_IN[0], POS_ERR_IN[1])
    ang[IN_WINDOW] = np.where(k % 2 == 0, ROT_ERR_IN_DEG[0], ROT_ERR_IN_DEG[1])
    return pos, ang


def _est_pos(t: np.ndarray) -> np.ndarray:
    return 0.1 * np.exp(-t)


def _est_angle(t: np.ndarray) -> np.ndarray:
    return 0.5 * np.exp(-0.5 * t)


def make_log(**overrides) -> RunLog:
    """A run where desired rotates and translates, true = desired ∘ known offset, estimate = true ∘ known offset."""
    t = np.arange(N) * DT
    s = 2.0 * np.pi * t / t[-1]
    p_des = np.stack((0.5 + 0.25 * np.cos(s), 0.25 * np.sin(s), 0.4 + 0.0 * s), axis=1)
    axis_des = _unit(np.array([0.3, -0.2, 1.0]))
    r_des = np.stack([rot(0.3 * ti, axis_des) for ti in t])
    pos_err, ang_err = _errors_per_sample()
    d_pos = _unit(np.array([1.0, 2.0, -0.5]))
    d_rot = _unit(np.array([-0.4, 1.0, 0.7]))
    p_true = p_des + pos_err[:, None] * d_pos
    r_true = np.stack([r_des[i] @ rot(math.radians(ang_err[i]), d_rot) for i in range(N)])
    e_pos = _unit(np.array([0.0, -1.0, 1.0]))
    e_rot = _unit(np.array([1.0, 1.0, 0.0]))
    p_hat = p_true + _est_pos(t)[:, None] * e_pos
    r_hat = np.stack([r_true[i] @ rot(_est_angle(t[i]), e_rot) for i in range(N)])

    tau = 0.5 * TAU_MAX[None, :] * np.sin(np.outer(t, [1.0, 2.0, 3.0]))
    for i, (j, frac) in {**SATURATED, **NOT_SATURATED}.items():
        tau[i, j] = frac * TAU_MAX[j]
    obs_pot = 0.5 * np.exp(-t)
    obs_pot[1::3] = np.nan  # no camera update at these samples
    log = RunLog(
        t=t, p_true=p_true, R_true=r_true, p_des=p_des, R_des=r_des, p_hat=p_hat, R_hat=r_hat,
        tau=tau, tau_max=TAU_MAX.copy(), joint_names=['shoulder', 'elbow', 'wrist'],
        observer_potential=obs_pot, controller_potential=1e-3 + np.exp(-t),
        observer_jump_times=OBS_JUMPS.copy(), controller_jump_times=CTRL_JUMPS.copy(),
        window=WINDOW, scenario='synthetic',
    )
    return replace(log, **overrides)


@pytest.fixture(scope='module')
def log() -> RunLog:
    return make_log()


def _fro_of_angle(theta: float) -> float:
    """‖R − R Rot(θ,u)‖_F = ‖I − Rot(θ,u)‖_F = 2√2 sin(θ/2)."""
    return 2.0 * math.sqrt(2.0) * math.sin(0.5 * theta)


def _walk(x, path=''):
    if isinstance(x, dict):
        for k, v in x.items():
            assert isinstance(k, str), path
            yield from _walk(v, f'{path}.{k}')
    elif isinstance(x, list):
        for i, v in enumerate(x):
            yield from _walk(v, f'{path}[{i}]')
    else:
        yield path, x


def test_metrics_match_analytic_values(log: RunLog) -> None:
    m = compute_metrics(log, wall_time_s=2.5)
    t = log.t
    n_a = (IN_WINDOW.size + 1) // 2  # samples with the first error value
    n_b = IN_WINDOW.size - n_a

    def rms(a: float, b: float) -> float:
        return math.sqrt((n_a * a * a + n_b * b * b) / IN_WINDOW.size)

    expected = {
        'duration_s': (t[-1] - t[0]) + DT,
        'real_time_factor': ((t[-1] - t[0]) + DT) / 2.5,
        'wall_time_s': 2.5,
        'tracking.rms_position_error_m': rms(*POS_ERR_IN),
        'tracking.max_position_error_m': max(POS_ERR_IN),
        'tracking.rms_orientation_error_deg': rms(*ROT_ERR_IN_DEG),
        'tracking.max_orientation_error_deg': max(ROT_ERR_IN_DEG),
        'tracking.final_position_error_m': POS_ERR_OUT,
        'tracking.final_orientation_error_deg': ROT_ERR_OUT_DEG,
        'estimation.window_start_time_s': t[I0],
        'estimation.position_error_at_window_start_m': _est_pos(t[I0]),
        'estimation.rotation_error_at_window_start_fro': _fro_of_angle(_est_angle(t[I0])),
        'estimation.final_position_error_m': _est_pos(t[-1]),
        'estimation.final_rotation_error_fro': _fro_of_angle(_est_angle(t[-1])),
        'torque.max_abs_nm': 20.0,
        'torque.saturated_fraction': len(SATURATED) / N,
    }
    for key, value in expected.items():
        section, _, name = key.rpartition('.')
        got = m[section][name] if section else m[name]
        assert got == pytest.approx(value, rel=RTOL, abs=0.0), key
    assert m['scenario'] == 'synthetic'
    assert m['samples'] == N
    assert m['tracking']['samples_in_window'] == IN_WINDOW.size
    assert m['tracking']['window_s'] == [WINDOW[0], WINDOW[1]]
    assert m['jumps'] == {'observer': 2, 'controller': 1}
    assert m['torque']['max_abs_per_joint_nm']['elbow'] == 20.0
    assert m['startup_hold']['release_time_s'] is None


def test_metrics_are_plain_json(log: RunLog) -> None:
    m = compute_metrics(log)
    assert m['wall_time_s'] is None and m['real_time_factor'] is None
    for path, value in _walk(m):
        assert value is None or type(value) in (int, float, str, bool), (path, type(value))
    assert json.loads(json.dumps(m, allow_nan=False)) == m


def test_hold_release_and_zero_wall_time() -> None:
    m = compute_metrics(make_log(hold_release_time=0.75), wall_time_s=0.0)
    assert m['startup_hold']['release_time_s'] == 0.75
    assert m['real_time_factor'] is None


def test_batched_angles_agree_with_lie() -> None:
    rng = np.random.default_rng(3)
    rs = [random_rotation(rng) for _ in range(50)]
    rs += [rot(th, _unit(rng.normal(size=3))) for th in (0.0, 1e-7, 1.7e-3, 1.0, math.pi - 1e-6, math.pi)]
    rs = np.stack(rs)
    ref = np.array([rotation_angle(r) for r in rs])
    np.testing.assert_allclose(rotation_angles(rs), ref, rtol=0, atol=1e-6)  # arccos is coarse near 0 and π
    np.testing.assert_allclose(rotation_angles(rs[:51]), ref[:51], rtol=1e-9, atol=1e-12)
    # Small angles are exact to rtol 1e-9 (arccos would not be).
    np.testing.assert_allclose(rotation_angles(rs[51:53]), [1e-7, 1.7e-3], rtol=1e-9)
    a = np.stack([random_rotation(rng) for _ in range(5)])
    b = np.stack([random_rotation(rng) for _ in range(5)])
    np.testing.assert_allclose(relative_rotation_angles(a, b), [rotation_angle(x.T @ y) for x, y in zip(a, b)],
                               atol=1e-9)


def test_empty_window_falls_back_to_the_whole_run_and_says_so(log: RunLog) -> None:
    for window in ((20.0, 30.0), (1.001, 1.009)):            # after the run; between two samples
        m = compute_metrics(replace(log, window=window))
        assert m['tracking']['samples_in_window'] == 0
        assert 'contains no samples' in m['notes'][0]
        err = error_series(log)['position_tracking_m']
        assert m['tracking']['max_position_error_m'] == pytest.approx(float(err.max()))
    assert compute_metrics(log)['notes'] == []


@pytest.mark.parametrize('field, bad', [
    ('p_true', np.zeros((N - 1, 3))),
    ('R_hat', np.zeros((N, 3))),
    ('observer_potential', np.zeros(N + 1)),
    ('tau', np.zeros((N - 1, 3))),
    ('tau_max', np.ones(2)),
    ('joint_names', ['a', 'b']),
    ('window', (5.0, 1.0)),
])
def test_inconsistent_arrays_raise(log: RunLog, field: str, bad) -> None:
    with pytest.raises(ValueError) as exc:
        compute_metrics(replace(log, **{field: bad}))
    assert '\n' not in str(exc.value)


def _assert_logs_equal(a: RunLog, b: RunLog) -> None:
    for f in fields(RunLog):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if isinstance(x, np.ndarray):
            assert isinstance(y, np.ndarray) and x.dtype == y.dtype and x.shape == y.shape, f.name
            assert np.array_equal(x, y, equal_nan=True), f.name
        else:
            assert type(x) is type(y) and x == y, f.name


def test_save_load_round_trip_exact(log: RunLog, tmp_path: Path) -> None:
    path = save_log(log, tmp_path / 'run.npz')
    assert path == tmp_path / 'run.npz' and path.is_file()
    _assert_logs_equal(log, load_log(path))

    rng = np.random.default_rng(0)
    full = replace(log, landmarks=rng.normal(size=(7, 3)), map_estimate=rng.normal(size=(7, 3)),
                   hold_release_time=0.123456789, window=(1.0 / 3.0, 7.0))
    path = save_log(full, tmp_path / 'sub' / 'full.log')  # any suffix: written at exactly this path
    assert path.is_file()
    back = load_log(path)
    _assert_logs_equal(full, back)
    assert compute_metrics(back) == compute_metrics(full)


def test_format_table(log: RunLog) -> None:
    text = format_table(compute_metrics(make_log(hold_release_time=0.5), wall_time_s=1.0))
    lines = text.splitlines()
    assert lines[0].split() == ['key', 'value', 'unit']
    row = next(line for line in lines if line.startswith('tracking.rms_position_error_m '))
    assert row.split()[-1] == 'm'
    assert next(line for line in lines if line.startswith('torque.max_abs_per_joint_nm.elbow')).split()[-2:] == [
        '20', 'N·m']
    assert any(line.startswith('wall_time_s ') and line.endswith(' s') for line in lines)
    # All value columns are right-aligned to the same edge.
    value_ends = {len(line.rstrip()) - len(line.rstrip().split()[-1]) for line in lines[2:]}
    assert len(value_ends) == 1


@pytest.mark.parametrize('with_map', [False, True])
def test_make_figures(log: RunLog, tmp_path: Path, with_map: bool) -> None:
    import matplotlib.pyplot as plt

    from vslam_control.recording.plots import FIGURE_NAMES, make_figures

    if with_map:
        rng = np.random.default_rng(1)
        log = replace(log, landmarks=rng.normal(size=(10, 3)), map_estimate=rng.normal(size=(10, 3)),
                      hold_release_time=0.5)
    before = len(plt.get_fignums())
    paths = make_figures(log, tmp_path / 'figs')
    assert [p.name for p in paths] == list(FIGURE_NAMES)
    assert len(paths) == 5
    for p in paths:
        assert p.parent == tmp_path / 'figs'
        data = p.read_bytes()
        assert len(data) > 1000 and data[:8] == b'\x89PNG\r\n\x1a\n', p
    assert len(plt.get_fignums()) == before  # figures are closed


def test_recovery_metrics_for_instant_windowed_and_whole_run_faults(log: RunLog) -> None:
    """Tracking error 50 mm before t = 2 s, 2 mm after (grid 0.01 s)."""
    err = np.where(log.t < 2.0 - 1e-9, 0.05, 0.002)
    d = _unit(np.array([1.0, 2.0, -0.5]))
    run = replace(log, p_true=log.p_des + err[:, None] * d, R_true=log.R_des.copy())
    instant = recovery_metrics(run, 1.0, None, 0.01)
    assert instant['time_to_recover_s'] == pytest.approx(1.0)
    assert instant['max_position_error_during_m'] == pytest.approx(0.05)
    window = recovery_metrics(run, 0.5, 1.5, 0.01)
    assert window['time_to_recover_s'] == pytest.approx(0.5) and window['fault_end_s'] == 1.5
    whole = recovery_metrics(run, 0.0, math.inf, 0.01)
    assert whole['time_to_recover_s'] == pytest.approx(2.0) and whole['fault_end_s'] == pytest.approx(run.t[-1])
    never_above = recovery_metrics(run, 0.0, math.inf, 0.1)
    assert never_above['time_to_recover_s'] == 0.0
    assert never_above['max_position_error_during_m'] == pytest.approx(0.05)   # over the whole run, not [0, 0]
    assert recovery_metrics(run, 0.0, None, 0.001)['time_to_recover_s'] is None
