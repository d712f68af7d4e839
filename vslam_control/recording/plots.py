"""Figures of one closed-loop run, laid out like the paper's Figs. 3-7.

The curves come from :func:`vslam_control.recording.metrics.error_series`, the same function that
feeds :func:`vslam_control.recording.metrics.compute_metrics`, so a figure never disagrees with the
metrics table. The Agg backend is selected here because the simulation and the bag replay
run headless (CI, containers, ROS nodes without a display). No rclpy here.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use('Agg')

import matplotlib.pyplot as plt  # after matplotlib.use: the backend must be chosen first
import numpy as np

from vslam_control.recording.metrics import RunLog, error_series

FIGURE_NAMES = (
    'fig3_trajectory_3d.png',
    'fig4_estimation_error.png',
    'fig5_tracking_error.png',
    'fig6_joint_torques.png',
    'fig7_potentials.png',
)

_DPI = 150


def _title(log: RunLog, text: str) -> str:
    return f'{text} — {log.scenario}' if log.scenario else text


def _mark_times(ax, times: np.ndarray, color: str, label: str) -> None:
    """Vertical lines at event times, as ONE collection (a run may have hundreds of jumps)."""
    times = np.asarray(times, dtype=float).reshape(-1)
    if times.size:
        ax.vlines(times, 0.0, 1.0, transform=ax.get_xaxis_transform(), colors=color, linestyles=':',
                  linewidth=0.8, alpha=0.7, label=label)


def _mark_context(ax, log: RunLog, shade_window: bool = True) -> None:
    """Shade the drawing window and mark the start-up hold release, common to the time plots."""
    if shade_window:
        ax.axvspan(log.window[0], log.window[1], color='0.85', alpha=0.5, label='drawing window')
    if log.hold_release_time is not None:
        ax.axvline(log.hold_release_time, color='tab:purple', linestyle='-.', linewidth=1.0, label='hold release')


def _log_y_if_positive(ax, *series: np.ndarray) -> None:
    """Log y only when there is positive data, so an exact-zero curve does not break the plot."""
    if any(np.any(np.asarray(s)[np.isfinite(s)] > 0.0) for s in series):
        ax.set_yscale('log')


# Below these a log plot shows only round-off (e.g. the 1e-16 of a quaternion round trip through a bag), so
# values are drawn at the floor: a bag replay and the offline run then give the same picture.
ERROR_FLOOR = 1e-12       # m, and ‖R − R̂‖_F
POTENTIAL_FLOOR = 1e-20   # U ~ error²


def _positive(x: np.ndarray, floor: float) -> np.ndarray:
    """Values for a log axis: below ``floor`` (zeros included) drawn at the floor; NaN stays a gap."""
    x = np.asarray(x, dtype=float).copy()
    x[np.isfinite(x) & (x < floor)] = floor
    return x


def _save(fig, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=_DPI)
    plt.close(fig)
    return path


def _fig3(log: RunLog, path: Path) -> Path:
    fig = plt.figure(figsize=(7.0, 6.0))
    try:
        ax = fig.add_subplot(projection='3d')
        pts = [np.asarray(log.p_des), np.asarray(log.p_true), np.asarray(log.p_hat)]
        ax.plot(*pts[0].T, 'k--', linewidth=1.2, label='desired')
        ax.plot(*pts[1].T, color='tab:blue', linewidth=1.2, label='true')
        ax.plot(*pts[2].T, color='tab:orange', linewidth=1.0, alpha=0.8, label='estimated')
        ax.scatter(*pts[1][0], color='tab:blue', marker='o', s=20, label='start')
        if log.landmarks is not None and len(log.landmarks):
            pts.append(np.asarray(log.landmarks))
            ax.scatter(*pts[-1].T, color='tab:green', marker='^', s=18, label='landmarks (true)')
        if log.map_estimate is not None and len(log.map_estimate):
            pts.append(np.asarray(log.map_estimate))
            ax.scatter(*pts[-1].T, color='tab:red', marker='x', s=18, label='map (estimated)')
        allp = np.concatenate([p[np.all(np.isfinite(p), axis=1)] for p in pts])
        span = np.ptp(allp, axis=0) if allp.size else np.ones(3)
        ax.set_box_aspect(np.maximum(span, 1e-3 * max(float(span.max()), 1e-6)))  # equal scale, no flat axis
        ax.set_xlabel('x [m]')
        ax.set_ylabel('y [m]')
        ax.set_zlabel('z [m]')
        ax.set_title(_title(log, 'Camera trajectory'))
        ax.legend(loc='upper left', fontsize='small')
        return _save(fig, path)
    finally:
        plt.close(fig)


def _fig4(log: RunLog, err: dict[str, np.ndarray], path: Path) -> Path:
    fig, axes = plt.subplots(2, 1, sharex=True, figsize=(7.0, 5.5))
    try:
        t = np.asarray(log.t)
        for ax, key, label in (
            (axes[0], 'position_estimation_m', r'$\|p - \hat p\|$ [m]'),
            (axes[1], 'rotation_estimation_fro', r'$\|R - \hat R\|_F$'),
        ):
            ax.plot(t, _positive(err[key], ERROR_FLOOR), color='tab:blue', linewidth=1.0)
            _log_y_if_positive(ax, err[key])
            _mark_times(ax, log.observer_jump_times, 'tab:red', 'observer jump')
            _mark_context(ax, log, shade_window=False)
            ax.set_ylabel(label)
            ax.grid(True, which='both', alpha=0.3)
        axes[0].set_title(_title(log, 'Estimation error'))
        axes[1].set_xlabel('t [s]')
        if len(log.observer_jump_times) or log.hold_release_time is not None:
            axes[0].legend(loc='upper right', fontsize='small')
        return _save(fig, path)
    finally:
        plt.close(fig)


def _fig5(log: RunLog, err: dict[str, np.ndarray], path: Path) -> Path:
    fig, ax = plt.subplots(figsize=(7.0, 4.0))
    try:
        t = np.asarray(log.t)
        _mark_context(ax, log)
        ax.plot(t, 1e3 * err['position_tracking_m'], color='tab:blue', linewidth=1.0, label='position')
        ax.set_xlabel('t [s]')
        ax.set_ylabel(r'$\|p - p_d\|$ [mm]', color='tab:blue')
        ax.grid(True, alpha=0.3)
        ax2 = ax.twinx()
        (lo,) = ax2.plot(t, err['orientation_tracking_deg'], color='tab:orange', linewidth=1.0, label='orientation')
        ax2.set_ylabel(r'$\angle(R_d^\top R)$ [deg]', color='tab:orange')
        handles, labels = ax.get_legend_handles_labels()
        ax.legend(handles + [lo], labels + [lo.get_label()], loc='upper right', fontsize='small')
        ax.set_title(_title(log, 'Tracking error'))
        return _save(fig, path)
    finally:
        plt.close(fig)


def _fig6(log: RunLog, path: Path) -> Path:
    """One panel per order of magnitude of the effort limits, so wrist torques are not flattened by the booms."""
    tau = np.asarray(log.tau, dtype=float)
    tau_max = np.asarray(log.tau_max, dtype=float)
    big = tau_max >= 0.1 * float(np.max(tau_max)) if tau_max.size else np.zeros(0, dtype=bool)
    groups = [g for g in (np.flatnonzero(big), np.flatnonzero(~big)) if g.size]
    fig, axes = plt.subplots(len(groups), 1, sharex=True, figsize=(7.0, 2.6 + 2.2 * len(groups)), squeeze=False)
    try:
        t = np.asarray(log.t)
        colors = plt.rcParams['axes.prop_cycle'].by_key()['color']
        for ax, group in zip(axes[:, 0], groups):
            for j in group:
                c = colors[j % len(colors)]
                ax.plot(t, tau[:, j], color=c, linewidth=1.0, label=str(log.joint_names[j]))
                ax.axhline(tau_max[j], color=c, linestyle='--', linewidth=0.8, alpha=0.6)
                ax.axhline(-tau_max[j], color=c, linestyle='--', linewidth=0.8, alpha=0.6)
            _mark_context(ax, log, shade_window=False)
            ax.set_ylabel(r'$\tau$ [N·m]')
            ax.grid(True, alpha=0.3)
            ax.legend(loc='upper right', fontsize='small', ncol=2)
        axes[0, 0].set_title(_title(log, 'Joint torques (dashed: effort limits)'))
        axes[-1, 0].set_xlabel('t [s]')
        return _save(fig, path)
    finally:
        plt.close(fig)


def _fig7(log: RunLog, path: Path) -> Path:
    fig, axes = plt.subplots(2, 1, sharex=True, figsize=(7.0, 5.5))
    try:
        t = np.asarray(log.t)
        for ax, pot, jumps, name in (
            (axes[0], log.observer_potential, log.observer_jump_times, 'observer'),
            (axes[1], log.controller_potential, log.controller_jump_times, 'controller'),
        ):
            pot = np.asarray(pot, dtype=float)
            ok = np.isfinite(pot)  # the observer potential is NaN between camera updates: connect the updates
            ax.plot(t[ok], _positive(pot[ok], POTENTIAL_FLOOR), color='tab:blue', linewidth=1.0, label=f'U ({name})')
            _log_y_if_positive(ax, pot)
            _mark_times(ax, jumps, 'tab:red', f'{name} jump')
            ax.set_ylabel(f'{name} potential')
            ax.grid(True, which='both', alpha=0.3)
            ax.legend(loc='upper right', fontsize='small')
        axes[0].set_title(_title(log, 'Potentials'))
        axes[1].set_xlabel('t [s]')
        return _save(fig, path)
    finally:
        plt.close(fig)


def make_figures(log: RunLog, out_dir: str | Path) -> list[Path]:
    """Write the five figures (names in :data:`FIGURE_NAMES`) into ``out_dir``; return their paths."""
    log.validate()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    err = error_series(log)
    paths = [out / name for name in FIGURE_NAMES]
    return [
        _fig3(log, paths[0]),
        _fig4(log, err, paths[1]),
        _fig5(log, err, paths[2]),
        _fig6(log, paths[3]),
        _fig7(log, paths[4]),
    ]


# --------------------------------------------------------------------------- Monte-Carlo study (study.py)
STUDY_FIGURE_NAMES = (
    'study_convergence_time.png',
    'study_error_vs_initial_attitude.png',
    'study_controllers_vs_initial_tracking.png',
)


def _study_runs(results: list[dict], noise: str, **match) -> list[dict]:
    return [r for r in results if r['noise'] == noise and all(r[k] == v for k, v in match.items())]


def study_figures(results: list[dict], out_dir: str | Path, noise: str = 'none', controller: str = 'warped',
                  estimator: str = 'hybrid', threshold_m: float = 1e-3) -> list[Path]:
    """Convergence-time histograms per estimator, final error against the initial attitude error per estimator
    (both with ``controller``), and final error against the initial tracking error per controller (with
    ``estimator``), all at noise level ``noise``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = [out / name for name in STUDY_FIGURE_NAMES]
    estimators = sorted({r['estimator'] for r in results}, key=['hybrid', 'continuous', 'paper', 'inekf'].index)
    controllers = sorted({r['controller'] for r in results}, key=['warped', 'auxiliary', 'smooth', 'paper'].index)

    fig, axes = plt.subplots(1, len(estimators), figsize=(3.2 * len(estimators), 3.0), sharey=True, squeeze=False)
    for ax, e in zip(axes[0], estimators):
        rs = _study_runs(results, noise, estimator=e, controller=controller)
        times = [r['t_converge_s'] for r in rs if r['converged']]
        if times:
            ax.hist(times, bins=20, color='C0')
        ax.set_title(f'{e}: {len(times)}/{len(rs)} converged', fontsize=9)
        ax.set_xlabel('time to converge [s]')
    axes[0][0].set_ylabel('runs')
    fig.suptitle(f'Time to converge (1 mm, 0.05°), controller {controller}, noise {noise}', fontsize=10)
    _save(fig, paths[0])

    _study_scatter(paths[1], [(e, _study_runs(results, noise, estimator=e, controller=controller)) for e in estimators],
                   'attitude_error_deg', 'final_position_error_m', threshold_m, '1 mm',
                   'initial attitude error of the estimate [deg]', 'final true position error [m]',
                   f'Final tracking error against the initial attitude error (controller {controller})')
    _study_scatter(paths[2], [(c, _study_runs(results, noise, estimator=estimator, controller=c)) for c in controllers],
                   'initial_tracking_error_deg', 'final_orientation_error_deg', 0.05, '0.05°',
                   'initial orientation tracking error [deg]', 'final orientation tracking error [deg]',
                   f'Controllers: final against initial tracking error (estimator {estimator})')
    return paths


def _study_scatter(path: Path, groups: list[tuple[str, list[dict]]], x_key: str, y_key: str, line: float,
                   line_label: str, xlabel: str, ylabel: str, title: str) -> Path:
    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    for k, (label, rs) in enumerate(groups):
        # distinct markers: groups that coincide (e.g. hybrid and continuous from generic starts) stay visible
        ax.scatter([r[x_key] for r in rs], _positive(np.array([r[y_key] for r in rs], dtype=float), 1e-9),
                   s=14 if k % 2 else 8, marker='oD^s'[k % 4], facecolors='none' if k % 2 else f'C{k}',
                   edgecolors=f'C{k}', linewidths=0.8, label=label)
    ax.axhline(line, color='k', lw=0.8, ls='--', label=line_label)
    ax.set_yscale('log')
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=10)
    ax.legend(fontsize=8)
    return _save(fig, path)


# --------------------------------------------------------------------------- near-critical family (study.py)
CRITICAL_FIGURE_NAME = 'critical_time_vs_epsilon.png'
_CRITICAL_PANELS = (('observer', 'estimator', 'observer family: time for the estimate to converge'),
                    ('controller', 'controller', 'controller family: time for the tracking to converge'))


def critical_figure(results: list[dict], out_dir: str | Path, times: dict | None = None) -> Path:
    """Time to converge against ε (log axis, smaller ε to the right), one panel per family, both laws of each.

    ``times`` maps (family, estimator, controller, noise, run) to the run's time to converge under its cell's
    criterion (None: did not converge within the run: drawn as a triangle at the run's duration, *censored*);
    without it the fixed criterion of the records is used. Filled markers: no noise (the line joins the medians);
    hollow: realistic noise.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    fig, axes = plt.subplots(1, 2, figsize=(11.0, 4.2), squeeze=False)
    for ax, (family, key, title) in zip(axes[0], _CRITICAL_PANELS):
        rs = [r for r in results if r['family'] == family]
        laws = sorted({r[key] for r in rs}, key=['hybrid', 'warped', 'continuous', 'smooth'].index)
        top = max([r['duration_s'] for r in rs], default=1.0)
        for k, law in enumerate(laws):
            color = f'C{k}'
            for noise, filled in (('none', True), ('realistic', False)):
                sub = [r for r in rs if r[key] == law and r['noise'] == noise]
                if not sub:
                    continue
                shift = 1.12 ** (k - 0.5 + (0.0 if filled else 0.35))     # side by side, not on top of each other
                t = [_critical_time(r, times) for r in sub]
                eps = np.array([r['epsilon'] * shift for r in sub])
                done = np.array([x is not None for x in t])
                tv = np.array([x if x is not None else top for x in t], dtype=float)
                face = color if filled else 'none'
                label = f"{law}{'' if filled else ' (noise)'}"
                ax.scatter(eps[done], tv[done], s=16, marker='o', facecolors=face, edgecolors=color, linewidths=0.8,
                           label=label)
                if (~done).any():
                    ax.scatter(eps[~done], tv[~done], s=30, marker='^', facecolors=face, edgecolors=color,
                               linewidths=0.8, label=f'{label}: censored (≥ {top:g} s)')
                if filled:
                    levels = sorted({r['epsilon'] for r in sub}, reverse=True)
                    med = []
                    for e in levels:
                        v = np.array([x if x is not None else np.inf for x, r in zip(t, sub) if r['epsilon'] == e])
                        med.append(float(np.median(v)))
                    med = np.minimum(np.array(med), top)
                    ax.plot(levels, med, color=color, lw=1.0, alpha=0.8)
        ax.set_xscale('log')
        ax.invert_xaxis()
        ax.set_xlabel('ε: perturbation from the critical point [rad]')
        ax.set_ylabel('time to converge [s]')
        ax.set_ylim(bottom=0.0)
        ax.grid(True, which='both', alpha=0.3)
        ax.set_title(title, fontsize=10)
        ax.legend(fontsize=7)
    fig.suptitle('Near-critical starts: time to converge against ε (1 mm, 0.05° without noise; relative with noise)',
                 fontsize=10)
    return _save(fig, out / CRITICAL_FIGURE_NAME)


def _critical_time(r: dict, times: dict | None) -> float | None:
    if times is not None:
        return times.get((r['family'], r['estimator'], r['controller'], r['noise'], r['run']))
    return r['t_converge_s'] if r['converged'] else None
