"""The compiled numeric kernels of the per-step path (issue 16): how they are compiled, and where they are.

Every kernel is written in scalar loops over numpy arrays and ``math`` functions only (no numpy calls inside,
no BLAS: numba has none without SciPy), so the source is its own reference implementation: with
``NUMBA_DISABLE_JIT=1`` :func:`njit` returns each function unchanged and the very same lines run as Python, with the
same IEEE operations in the same order (no ``fastmath``: no reassociation and no fused multiply-adds), and the same
libm calls (``math.tanh``, ``math.sin``, ...) as the compiled code makes. Both paths give the same bits
(``test_kernels.py``). There is no second copy of any formula: the callers (robot.py, world/plant.py, controller.py,
control_laws.py, law_potentials.py, trajectory.py, observer.py, estimator.py, lie.py, world/sensors.py) call these
functions and keep only the Pinocchio calls and the bookkeeping in Python.

The kernels live in one module per thing they serve, each importing the jitted functions it calls from the
others (numba compiles a call into another module's kernel like one within the module):

* ``kernels_lie``: SO(3)/SE(3) maths (Exp, J_l, the SE(3) exponential, Ad, ad), the twist ordering, small products;
* ``kernels_arm``: the arm: friction, the camera kinematics, the plant's RK4 stages around Pinocchio's ABA;
* ``kernels_control``: the task-space law (spec §7), its reference, the computed torque (spec §8);
* ``kernels_observer``: the observer's flow, jumps and potentials (spec §3, §4, §6) and its frame bookkeeping;
* ``kernels_sensors``: the simulated landmark sensor (spec §2).

Flat modules beside their callers rather than a ``kernels/`` subpackage: a caller imports the one module it needs
(``from vslam_control.method import kernels_observer``), and no package ``__init__`` has to re-export every kernel
under a second name. The layout constants of the work arrays a caller packs (``kernels_arm.P_*``,
``kernels_control.L_*``, ``S_*``) stay with the kernels that read them: numba freezes a global at compile time, so a
kernel and the indices it uses belong to one file.

Compiled code is cached on disk (``cache=True``): in ``$NUMBA_CACHE_DIR`` if it is set; else next to each module in
``__pycache__`` when the package directory is writable; else (a read-only install) in numba's per-user cache
directory (``$XDG_CACHE_HOME/numba``, by default ``~/.cache/numba``); with no writable location at all, in memory
(see :func:`njit`, and the README, Performance). A process compiles or loads a kernel the first time it calls it
(lazily), so a node pays only for the kernels it uses; ``world.offline_loop.compile_kernels`` calls every per-step
kernel. Numba checks a cached kernel against its own source file only: a kernel's machine code includes the kernels
it calls from other modules, so after editing a kernel in one module (``kernels_lie.so3_exp``, say) the cached
callers in the other modules (``kernels_observer.observer_flow``) are stale until the cache is cleared (delete the
``*.nbi``/``*.nbc`` files, or use a fresh ``$NUMBA_CACHE_DIR``, as ``.ci/run`` always does).

Conventions: twists are [ω; v] (spec §1); Pinocchio's [v; ω] is converted only by ``kernels_lie.swap_twist``.
Outputs are written into arrays the caller passes (returning a new array from compiled code costs more than the
arithmetic).
"""

from __future__ import annotations

import numba

_OPTIONS = {'fastmath': False, 'error_model': 'numpy', 'boundscheck': True, 'nogil': True}


def njit(fn):
    """The one decorator of the package's compiled code: ``numba.njit(cache=True, fastmath=False,
    error_model='numpy', boundscheck=True, nogil=True)``. IEEE semantics (fastmath off: no reassociation, no fused
    multiply-add); numpy's division semantics (x / 0 gives inf or nan, as the numpy code it replaced did, instead of
    raising); an index out of range raises IndexError, as the same source does as Python, instead of reading or
    writing past an array (measured: no cost beyond the noise, the kernels' time is their dispatch).

    Cached on disk; where numba finds no writable cache location at all (numba raises at decoration: neither
    $NUMBA_CACHE_DIR, nor the package's __pycache__, nor the user cache directory), the kernel compiles in memory
    in every process instead of failing the import. With NUMBA_DISABLE_JIT=1 numba returns ``fn`` unchanged.
    """
    try:
        return numba.njit(cache=True, **_OPTIONS)(fn)
    except RuntimeError:            # "cannot cache function ...: no locator available for file ..."
        return numba.njit(cache=False, **_OPTIONS)(fn)
