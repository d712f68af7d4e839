"""The compiled kernels (vslam_control/method/kernels_*.py) are their own reference: with NUMBA_DISABLE_JIT=1 the same source
runs as Python and gives the same bits, and the kernels are as accurate as the Pinocchio calls they replaced."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from vslam_control.method import kernels_arm, kernels_control, kernels_lie
from vslam_control.method.control_laws import TaskSpaceLaw
from vslam_control.method.law_config import law_config_for
from vslam_control.method.lie import random_rotation

ROOT = Path(__file__).resolve().parents[1]
#: the tests that compare compiled code with its Python source need compiled code (not NUMBA_DISABLE_JIT=1 here)
compiled = pytest.mark.skipif(not hasattr(kernels_control.law_step, 'py_func'), reason='NUMBA_DISABLE_JIT=1: nothing compiled')

# Short closed loops that reach most kernels: the law from the first step (no start-up hold), the observer's jump at
# the 120° start, and the camera's noise (realistic.yaml: range, bearing and twist noise, dropouts, the occluder).
RUNS = {
    'paper': ('paper.yaml', ['simulator.duration_s=0.25', 'controller.startup_hold=false']),
    'realistic': ('realistic.yaml', ['simulator.duration_s=0.25', 'controller.startup_hold=false']),
}
_LOG_KEYS = ('t', 'p_true', 'R_true', 'p_des', 'R_des', 'p_hat', 'R_hat', 'tau', 'observer_potential',
             'controller_potential', 'observer_jump_times')
_CHILD = '''
import json, sys
import numpy as np
from vslam_control.scenario.schema import load_scenario
from vslam_control.world.offline_loop import run_closed_loop
cfg, overrides, keys, out = json.loads(sys.argv[1])
log = run_closed_loop(load_scenario(cfg, overrides)).log
np.savez(out, **{k: getattr(log, k) for k in keys})
'''


def _run_child(name: str, out: Path, disable_jit: bool) -> None:
    env = dict(os.environ, NUMBA_DISABLE_JIT='1' if disable_jit else '0')
    cfg, overrides = RUNS[name]
    proc = subprocess.run([sys.executable, '-c', _CHILD, json.dumps([cfg, overrides, _LOG_KEYS, str(out)])],
                          cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr


@compiled
@pytest.mark.parametrize('name', sorted(RUNS))
def test_the_closed_loop_without_jit_is_bit_identical_to_the_compiled_one(name, tmp_path):
    """NUMBA_DISABLE_JIT=1 runs kernels_*.py as plain Python: every logged sample equals the compiled run's exactly
    (the kernels use only scalar IEEE operations, in source order, and the same libm functions)."""
    from vslam_control.scenario.schema import load_scenario
    from vslam_control.world.offline_loop import run_closed_loop

    _run_child(name, tmp_path / 'python.npz', disable_jit=True)
    python = np.load(tmp_path / 'python.npz')
    log = run_closed_loop(load_scenario(*RUNS[name])).log            # this process: compiled
    for key in _LOG_KEYS:
        np.testing.assert_array_equal(getattr(log, key), python[key], err_msg=key)
    assert len(log.observer_jump_times) or name == 'realistic'      # the paper start jumps in the first frames


def _law_inputs(rng):
    return (random_rotation(rng), rng.normal(size=3), rng.normal(size=6), random_rotation(rng), rng.normal(size=3),
            rng.normal(size=6), rng.normal(size=6))


@compiled
@pytest.mark.parametrize('variant, kw', [('warped', {}), ('smooth', {}), ('auxiliary', {}), ('paper', {}),
                                         ('paper', {'paper_printed_gradient': True}),
                                         ('warped', {'G': (40.0, 0, 0, 2.0, 0, 50.0, 0, 1.0, 0, 0, 60.0, -3.0,
                                                           2.0, 1.0, -3.0, 100.0)}),
                                         ('auxiliary', {'feedforward': False})])
def test_each_law_variant_compiled_equals_its_python_source(variant, kw):
    """The compiled law step against the same function run as Python (py_func), every branch: the variants, the
    printed gradient, a coupled G, no feedforward."""
    rng = np.random.default_rng(7)
    law = TaskSpaceLaw(law_config_for(variant, **kw), validate=False)
    for _ in range(50):
        args = _law_inputs(rng)
        outs = []
        for fn in (kernels_control.law_step, kernels_control.law_step.py_func):
            a, r_e, p_e, z_e = np.empty(6), np.empty((3, 3)), np.empty(3), np.empty(6)
            ret = fn(law._c, np.empty(kernels_control.LOADED_SIZE), *args, 1e-3, 1, 0.3, a, r_e, p_e, z_e)
            outs.append((ret, a, r_e, p_e, z_e))
        (ret_c, *arr_c), (ret_p, *arr_p) = outs
        assert ret_c == ret_p
        for x, y in zip(arr_c, arr_p):
            np.testing.assert_array_equal(x, y)


@compiled
def test_the_solver_and_exp_kernels_compiled_equal_their_python_source():
    rng = np.random.default_rng(3)
    for _ in range(50):
        j, b = rng.normal(size=(6, 6)), rng.normal(size=6)
        x1, x2 = np.empty(6), np.empty(6)
        assert kernels_control.inverse_solve(j, b, x1) == kernels_control.inverse_solve.py_func(j, b, x2)
        np.testing.assert_array_equal(x1, x2)
        np.testing.assert_allclose(x1, np.linalg.solve(j, b), rtol=1e-9, atol=1e-12)
        w = rng.normal(size=3) * 10.0 ** rng.uniform(-9, 0.5)
        for fn in (kernels_lie.so3_exp, kernels_lie.so3_left_jacobian):
            r1, r2 = np.empty((3, 3)), np.empty((3, 3))
            fn(w, r1)
            fn.py_func(w, r2)
            np.testing.assert_array_equal(r1, r2)
    assert kernels_control.inverse_solve(np.zeros((6, 6)), np.ones(6), np.empty(6)) == np.inf          # singular
    assert np.isnan(kernels_control.inverse_solve(np.full((6, 6), np.nan), np.ones(6), np.empty(6)))   # not finite


@pytest.mark.parametrize('scale', [1e-9, 1e-4, 1e-3, 0.05, 0.0999, 0.1001, 0.7, 3.0])
def test_exp_and_left_jacobian_are_as_accurate_as_pinocchio(scale):
    """Against a long-double series: Exp within 1e-15 as pin.exp3; J_l within 1e-15 at every angle, where Pinocchio's
    Jexp3 loses digits to cancellation at small angles (7.8e-15 at 1e-3 rad)."""
    rng = np.random.default_rng(11)
    ld = np.longdouble
    for _ in range(200):
        w = rng.normal(size=3)
        w *= scale / np.linalg.norm(w)
        wl = w.astype(ld)
        t2 = np.sum(wl * wl)
        a = b = c = ld(0)
        ta, tb, tc = ld(1), ld(1) / 2, ld(1) / 6
        for k in range(1, 25):
            a, b, c = a + ta, b + tb, c + tc
            ta *= -t2 / ((2 * k) * (2 * k + 1))
            tb *= -t2 / ((2 * k + 1) * (2 * k + 2))
            tc *= -t2 / ((2 * k + 2) * (2 * k + 3))
        hat = np.array([[0, -wl[2], wl[1]], [wl[2], 0, -wl[0]], [-wl[1], wl[0], 0]], dtype=ld)
        r_ref, jl_ref = np.eye(3, dtype=ld) + a * hat + b * hat @ hat, np.eye(3, dtype=ld) + b * hat + c * hat @ hat
        r, jl = np.empty((3, 3)), np.empty((3, 3))
        kernels_lie.so3_exp(w, r)
        kernels_lie.so3_left_jacobian(w, jl)
        assert float(np.abs(r - r_ref).max()) <= max(1e-15, 1.5 * float(np.abs(pin.exp3(w) - r_ref).max()))
        assert float(np.abs(jl - jl_ref).max()) <= 1e-15


def test_without_a_writable_cache_location_the_kernels_compile_in_memory():
    """A read-only install with a read-only home (numba finds no cache location and raises at decoration): the import
    works and the kernels compile in memory (kernels_jit.njit's fallback)."""
    code = ('import numba.core.caching as c\n'
            'def unwritable(self):\n'
            '    raise OSError("read-only file system")\n'
            'c._CacheLocator.ensure_cache_path = unwritable\n'
            'import numpy as np\n'
            'from vslam_control.method import kernels_lie, lie\n'
            'r = lie.exp_so3(np.array([0.1, 0.2, 0.3]))\n'
            'print(type(kernels_lie.so3_exp._cache).__name__, repr(float(r[0, 0])))\n')
    proc = subprocess.run([sys.executable, '-c', code], cwd=ROOT, capture_output=True, text=True, timeout=300,
                          env=dict(os.environ, NUMBA_DISABLE_JIT='0'))
    assert proc.returncode == 0, proc.stderr
    kind, value = proc.stdout.split()
    r = np.empty((3, 3))
    kernels_lie.so3_exp(np.array([0.1, 0.2, 0.3]), r)
    assert kind == 'NullCache' and float(value) == r[0, 0]


def test_a_wrong_length_raises_instead_of_reading_past_an_array():
    """The kernels check their indices (boundscheck, as their source does as Python) and the plant checks the
    command's length: a wrong-length input raises, as the numpy code before did, and never reads past an array."""
    from vslam_control.scenario.components import build_robot, build_simulator
    from vslam_control.scenario.schema import load_scenario

    with pytest.raises(IndexError):
        kernels_arm.friction_torque(np.ones(6), np.ones(6), 0.05, np.zeros(7), np.empty(7))
    sim, _ = build_simulator(load_scenario('paper.yaml'), build_robot(load_scenario('paper.yaml')))
    with pytest.raises(ValueError, match='needs 6 values'):
        sim.step(np.zeros(5))
