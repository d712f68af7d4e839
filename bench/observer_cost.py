"""Observer update cost against the number of landmarks: structured O(n) observer, dense (n+4)×(n+4) reference,
invariant EKF, measured in one run.

    python bench/observer_cost.py [--sizes 10 100 1000] [--repeats 20]

One *update* is one camera frame: ``correct()`` with every landmark and the four anchors of paper.yaml visible,
after the map is initialised (the first frame is not timed). The dense reference integrates the same flow with the
same number of exact sub-steps (dense_observer.observer_step), so the ratio is the cost of the same equations.
A benchmark, not a test: it prints numbers and returns them to bench/run_all.py.
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np


def _scene(n: int, seed: int = 0):
    from vslam_control.method.lie import rot
    from vslam_control.scenario.schema import load_scenario

    scn = load_scenario('paper.yaml')
    rng = np.random.default_rng(seed)
    anchors = np.asarray(scn.value('/**', 'anchor_positions'), dtype=float).reshape(-1, 3)
    lm = rng.uniform([4.6, -1.6, 0.35], [6.2, 1.4, 2.75], size=(n, 3))
    r_true, p_true = rot(-0.3, np.array([0.0, 1.0, 0.0])), np.array([2.9, -0.1, 1.3])
    ids = np.r_[np.arange(n), np.asarray(scn.value('/**', 'anchor_ids'))]
    pts = (np.vstack((lm, anchors)) - p_true) @ r_true
    return scn, r_true, p_true, ids, pts


def _median_us(fn, repeats: int, *args, setup=None) -> float:
    """Median wall time of ``fn(*args)``; ``setup()`` runs before each call, untimed."""
    times = []
    for _ in range(repeats):
        if setup is not None:
            setup()
        t0 = time.perf_counter()
        fn(*args)
        times.append(time.perf_counter() - t0)
    return 1e6 * float(np.median(times))


def _frame_timer(est, ids, pts):
    """(timed call, untimed setup) for one update from the state after the first frame. The estimators change
    their state in place, so every repeat starts from a fresh copy of the snapshot."""
    import copy

    snap = est.snapshot()
    return (lambda: est.correct(0.01, ids, pts)), (lambda: est.restore(copy.deepcopy(snap)))


def _dense_frame(x_mat, r_cols, b_cols, k, k_o: float, h: float, substeps: int) -> None:
    from vslam_control.method.dense_observer import observer_step

    x = x_mat
    for _ in range(substeps):
        x, _u = observer_step(x, r_cols, b_cols, k, k_o, h)


def measure(sizes=(10, 100, 1000), repeats: int = 20, dense_max: int = 300) -> dict:
    from vslam_control.method.dense_observer import measurement_vectors
    from vslam_control.method.inekf import InvariantEKF
    from vslam_control.method.lie import rot
    from vslam_control.method.observer import VslamObserver
    from vslam_control.scenario.components import inekf_config, observer_config

    out: dict[str, dict[int, float]] = {'structured': {}, 'dense': {}, 'inekf': {}}
    substeps: dict[int, int] = {}
    for n in sizes:
        scn, r_true, p_true, ids, pts = _scene(n)
        r0, p0 = rot(0.2, np.array([0.0, 0.0, 1.0])) @ r_true, p_true + 0.1
        obs = VslamObserver(observer_config(scn), r0, p0)
        obs.correct(0.0, ids, pts)
        snap = obs.snapshot()
        timed, setup = _frame_timer(obs, ids, pts)
        out['structured'][n] = _median_us(timed, repeats, setup=setup)
        substeps[n] = obs.last_report.substeps
        ekf = InvariantEKF(inekf_config(scn), r0, p0)
        ekf.correct(0.0, ids, pts)
        timed, setup = _frame_timer(ekf, ids, pts)
        out['inekf'][n] = _median_us(timed, max(1, repeats // (1 + n // 100)), setup=setup)
        if n <= dense_max:
            cfg = obs.cfg
            obs.restore(snap)
            origin = obs._origin
            xh = obs.state.copy()
            xh.p, xh.eta = xh.p - origin, xh.eta - origin[:, None]    # the correction frame (observer.correct)
            anchors = np.asarray(cfg.anchor_positions).reshape(-1, 3) - origin
            r_cols, b_cols = measurement_vectors(n, np.arange(n), pts[:n], anchors, pts[n:], np.zeros((0, 3)),
                                                 np.zeros((0, 3)))
            k = np.r_[np.full(n, cfg.k_map / n), np.full(len(anchors), cfg.k_anchor)]
            out['dense'][n] = _median_us(_dense_frame, max(1, repeats // (1 + n // 50)), xh.matrix(), r_cols,
                                         b_cols, k, cfg.k_o, 0.01 / substeps[n], substeps[n])
    return {'us_per_update': out, 'substeps': substeps}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument('--sizes', type=int, nargs='*', default=[10, 100, 1000])
    ap.add_argument('--repeats', type=int, default=20)
    args = ap.parse_args()
    res = measure(tuple(args.sizes), args.repeats)
    us = res['us_per_update']
    print(f'{"landmarks":>9} {"sub-steps":>9} {"structured µs":>14} {"dense µs":>12} {"InEKF µs":>12} '
          f'{"dense/struct":>13}')
    for n in args.sizes:
        d, st = us['dense'].get(n), us['structured'][n]
        dense, ratio = ('-', '-') if d is None else (f'{d:.0f}', f'{d / st:.1f}')
        print(f'{n:>9} {res["substeps"][n]:>9} {st:>14.0f} {dense:>12} {us["inekf"][n]:>12.0f} {ratio:>13}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
