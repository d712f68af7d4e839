"""Run log, error series and summary metrics of one closed-loop run.

The offline simulation and the ROS-bag replay both fill a :class:`RunLog` and hand it to
:func:`compute_metrics` and :func:`vslam_control.recording.plots.make_figures`, so the numbers in a
report and the curves in the figures always come from the same code path
(:func:`error_series`). No rclpy here.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np

FloatArray = np.ndarray

#: Relative tolerance below the effort limit that still counts as saturated: the controller
#: clips to exactly tau_max, but a round trip through a message or bag may lose the last ulp.
SATURATION_RTOL = 1e-9

#: Bumped if the .npz layout of :func:`save_log` changes.
LOG_FORMAT_VERSION = 1

_OPTIONAL_ARRAYS = ('landmarks', 'map_estimate')


@dataclass
class RunLog:
    """Time series of one closed-loop run, sampled at the control rate (N samples)."""

    t: np.ndarray  # (N,) s
    p_true: np.ndarray  # (N,3) true camera position, base frame
    R_true: np.ndarray  # (N,3,3)
    p_des: np.ndarray  # (N,3) desired
    R_des: np.ndarray  # (N,3,3)
    p_hat: np.ndarray  # (N,3) observer estimate
    R_hat: np.ndarray  # (N,3,3)
    tau: np.ndarray  # (N,nj) applied joint torque
    tau_max: np.ndarray  # (nj,) effort limits
    joint_names: list[str]
    observer_potential: np.ndarray  # (N,) U of the observer, NaN at samples without a camera update
    controller_potential: np.ndarray  # (N,)
    observer_jump_times: np.ndarray  # (k,) s
    controller_jump_times: np.ndarray  # (k,) s
    window: tuple[float, float]  # [t0, t1] s: the interval in which the square is drawn
    scenario: str = ''
    landmarks: np.ndarray | None = None  # (m,3) true landmark positions (for the 3-D plot), optional
    map_estimate: np.ndarray | None = None  # (m,3) final estimated map, optional
    hold_release_time: float | None = None  # start-up hold release time, optional

    @property
    def n_samples(self) -> int:
        return int(np.shape(self.t)[0])

    def validate(self) -> None:
        """Raise ValueError (one line) if the arrays do not describe one consistent run.

        Checked up front so that a bad log from a replay fails with a message naming the
        field, not with a broadcasting error deep inside einsum.
        """
        t = np.asarray(self.t)
        if t.ndim != 1 or t.shape[0] == 0:
            raise ValueError(f'RunLog.t must be a non-empty 1-D array, got shape {t.shape}')
        n = t.shape[0]
        if n > 1 and not np.all(np.diff(t) > 0):
            raise ValueError('RunLog.t must be strictly increasing')
        expected = {
            'p_true': (n, 3),
            'R_true': (n, 3, 3),
            'p_des': (n, 3),
            'R_des': (n, 3, 3),
            'p_hat': (n, 3),
            'R_hat': (n, 3, 3),
            'observer_potential': (n,),
            'controller_potential': (n,),
        }
        for name, shape in expected.items():
            got = np.shape(getattr(self, name))
            if got != shape:
                raise ValueError(f'RunLog.{name} has shape {got}, expected {shape} (N={n} samples)')
        tau = np.shape(self.tau)
        if len(tau) != 2 or tau[0] != n:
            raise ValueError(f'RunLog.tau has shape {tau}, expected ({n}, nj)')
        nj = tau[1]
        if np.shape(self.tau_max) != (nj,):
            raise ValueError(f'RunLog.tau_max has shape {np.shape(self.tau_max)}, expected ({nj},)')
        if len(self.joint_names) != nj:
            raise ValueError(f'RunLog.joint_names has {len(self.joint_names)} names for {nj} joints')
        for name in ('observer_jump_times', 'controller_jump_times'):
            if np.ndim(getattr(self, name)) != 1:
                raise ValueError(f'RunLog.{name} must be 1-D, got shape {np.shape(getattr(self, name))}')
        for name in _OPTIONAL_ARRAYS:
            arr = getattr(self, name)
            if arr is not None and (np.ndim(arr) != 2 or np.shape(arr)[1] != 3):
                raise ValueError(f'RunLog.{name} has shape {np.shape(arr)}, expected (m, 3)')
        if len(self.window) != 2 or not self.window[0] <= self.window[1]:
            raise ValueError(f'RunLog.window must be (t0, t1) with t0 <= t1, got {tuple(self.window)}')

    def window_mask(self) -> FloatArray:
        """Boolean mask of the samples with window[0] <= t <= window[1] (both ends inclusive)."""
        t = np.asarray(self.t)
        return (t >= self.window[0]) & (t <= self.window[1])


# --------------------------------------------------------------------------- error series
def rotation_angles(r: FloatArray) -> FloatArray:
    """Batched geodesic angle (rad, in [0, π]) of a stack of rotations of shape (N,3,3).

    Same quantity as :func:`vslam_control.method.lie.rotation_angle`, but vectorised and computed
    as atan2(‖vex(skew R)‖, (tr R − 1)/2) instead of arccos: the tracking errors of interest
    are ~0.1°, where arccos of a cosine ≈ 1 loses about half of the significant digits.
    """
    r = np.asarray(r, dtype=float)
    cos = 0.5 * (np.einsum('nii->n', r) - 1.0)
    axial = 0.5 * np.stack((r[:, 2, 1] - r[:, 1, 2], r[:, 0, 2] - r[:, 2, 0], r[:, 1, 0] - r[:, 0, 1]), axis=-1)
    return np.arctan2(np.linalg.norm(axial, axis=-1), cos)


def relative_rotation_angles(r_a: FloatArray, r_b: FloatArray) -> FloatArray:
    """Geodesic angle of r_aᵀ r_b per sample, (N,) rad."""
    return rotation_angles(np.einsum('nki,nkj->nij', r_a, r_b))


def error_series(log: RunLog) -> dict[str, FloatArray]:
    """Per-sample error curves shared by :func:`compute_metrics` and the figures.

    Keys: ``position_tracking_m`` ‖p_true − p_des‖, ``orientation_tracking_deg`` angle of
    R_desᵀR_true, ``position_estimation_m`` ‖p_true − p̂‖, ``rotation_estimation_fro``
    ‖R_true − R̂‖_F. All of shape (N,).
    """
    p_true = np.asarray(log.p_true, dtype=float)
    r_true = np.asarray(log.R_true, dtype=float)
    d_rot = r_true - np.asarray(log.R_hat, dtype=float)
    return {
        'position_tracking_m': np.linalg.norm(p_true - np.asarray(log.p_des, dtype=float), axis=-1),
        'orientation_tracking_deg': np.degrees(relative_rotation_angles(np.asarray(log.R_des, dtype=float), r_true)),
        'position_estimation_m': np.linalg.norm(p_true - np.asarray(log.p_hat, dtype=float), axis=-1),
        'rotation_estimation_fro': np.sqrt(np.einsum('nij,nij->n', d_rot, d_rot)),
    }


def saturation_mask(log: RunLog) -> FloatArray:
    """(N,) bool: samples at which at least one joint is at its effort limit."""
    limit = np.asarray(log.tau_max, dtype=float) * (1.0 - SATURATION_RTOL)
    return np.any(np.abs(np.asarray(log.tau, dtype=float)) >= limit, axis=-1)


def sample_period(t: FloatArray) -> float:
    """Nominal control period: the median step, robust to an occasional late sample."""
    t = np.asarray(t, dtype=float)
    return float(np.median(np.diff(t))) if t.shape[0] > 1 else 0.0


# --------------------------------------------------------------------------- metrics
def _rms(x: FloatArray) -> float:
    return float(np.sqrt(np.mean(np.square(x))))


def compute_metrics(log: RunLog, wall_time_s: float | None = None) -> dict:
    """Summary metrics of a run as a JSON-serialisable nested dict (plain Python scalars only).

    Tracking compares the TRUE pose with the DESIRED pose inside the drawing window (that is
    what the paper's figures judge); estimation compares TRUE with the observer at the window
    start and at the end, i.e. how well the observer had converged before drawing began.
    """
    log.validate()
    mask = log.window_mask()
    if not np.any(mask):
        # A run shorter than the square (e.g. a quick pipeline check): judge it over the whole run and say so.
        mask = np.ones(log.n_samples, dtype=bool)
        window_note = (f'window [{log.window[0]:g}, {log.window[1]:g}] s contains no samples; tracking and '
                       'estimation are over the whole run')
    else:
        window_note = None
    t = np.asarray(log.t, dtype=float)
    err = error_series(log)
    i0 = int(np.argmax(mask))  # first sample with t >= window[0] (mask is contiguous in t)
    duration = float(t[-1] - t[0]) + sample_period(t)
    wall = None if wall_time_s is None else float(wall_time_s)
    sat = saturation_mask(log)
    tau_abs = np.abs(np.asarray(log.tau, dtype=float))
    pre = t < log.window[0]
    return {
        'scenario': str(log.scenario),
        'samples': int(t.shape[0]),
        'duration_s': duration,
        'wall_time_s': wall,
        'real_time_factor': duration / wall if wall is not None and wall > 0.0 else None,
        'tracking': {
            'window_s': [float(log.window[0]), float(log.window[1])],
            'samples_in_window': int(np.count_nonzero(mask)) if window_note is None else 0,
            'rms_position_error_m': _rms(err['position_tracking_m'][mask]),
            'max_position_error_m': float(np.max(err['position_tracking_m'][mask])),
            'rms_orientation_error_deg': _rms(err['orientation_tracking_deg'][mask]),
            'max_orientation_error_deg': float(np.max(err['orientation_tracking_deg'][mask])),
            'final_position_error_m': float(err['position_tracking_m'][-1]),
            'final_orientation_error_deg': float(err['orientation_tracking_deg'][-1]),
        },
        'estimation': {
            'window_start_time_s': float(t[i0]),
            'position_error_at_window_start_m': float(err['position_estimation_m'][i0]),
            'rotation_error_at_window_start_fro': float(err['rotation_estimation_fro'][i0]),
            'final_position_error_m': float(err['position_estimation_m'][-1]),
            'final_rotation_error_fro': float(err['rotation_estimation_fro'][-1]),
        },
        'jumps': {
            'observer': int(np.size(log.observer_jump_times)),
            'controller': int(np.size(log.controller_jump_times)),
        },
        'torque': {
            'max_abs_nm': float(np.max(tau_abs)) if tau_abs.size else 0.0,
            'max_abs_per_joint_nm': {
                str(name): float(np.max(tau_abs[:, j])) for j, name in enumerate(log.joint_names)
            },
            'saturated_fraction': float(np.count_nonzero(sat)) / float(sat.shape[0]),
        },
        # Before the square starts the reference is the start pose: these show what the start-up hold prevents
        # (a controller acting on an unconverged estimate swings the arm around).
        'notes': [window_note] if window_note else [],
        'startup_hold': {
            'release_time_s': None if log.hold_release_time is None else float(log.hold_release_time),
            'max_position_error_before_window_m': _max_or_zero(err['position_tracking_m'][pre]),
            'max_orientation_error_before_window_deg': _max_or_zero(err['orientation_tracking_deg'][pre]),
            'saturated_fraction_before_window': float(np.count_nonzero(sat[pre])) / max(int(np.sum(pre)), 1),
        },
    }


def _max_or_zero(x: FloatArray) -> float:
    return float(np.max(x)) if x.size else 0.0


# --------------------------------------------------------------------------- table
_UNITS = (('_deg', 'deg'), ('_nm', 'N·m'), ('_fro', '-'), ('_m', 'm'), ('_s', 's'))


def _unit(key: str) -> str:
    for suffix, unit in _UNITS:
        if key.endswith(suffix):
            return unit
    return '-'


def _fmt(value: object) -> str:
    if value is None:
        return 'n/a'
    if isinstance(value, (bool, int, str)):
        return str(value)
    if isinstance(value, float):
        return 'nan' if math.isnan(value) else f'{value:.6g}'
    if isinstance(value, (list, tuple)):
        return '[' + ', '.join(_fmt(v) for v in value) + ']'
    return str(value)


def _flatten(d: dict, prefix: str = '') -> list[tuple[str, object, str]]:
    rows: list[tuple[str, object, str]] = []
    for key, value in d.items():
        name = f'{prefix}{key}'
        if isinstance(value, dict):
            # Per-joint dicts inherit the unit of their parent key (e.g. ..._per_joint_nm.joint1).
            sub = _flatten(value, name + '.')
            rows.extend((k, v, _unit(name) if u == '-' else u) for k, v, u in sub)
        else:
            rows.append((name, value, _unit(name)))
    return rows


def format_table(metrics: dict) -> str:
    """Aligned three-column text table (key, value, unit) of a :func:`compute_metrics` dict.

    Keys are dotted paths so that a line can be grepped and matched to the JSON file.
    """
    rows = [('key', 'value', 'unit')] + [(k, _fmt(v), u) for k, v, u in _flatten(metrics)]
    wk = max(len(r[0]) for r in rows)
    wv = max(len(r[1]) for r in rows)
    lines = [f'{k:<{wk}}  {v:>{wv}}  {u}'.rstrip() for k, v, u in rows]
    lines.insert(1, '-' * (wk + wv + 8))
    return '\n'.join(lines)


# --------------------------------------------------------------------------- persistence
def save_log(log: RunLog, path: str | Path) -> Path:
    """Write a RunLog to a compressed .npz (no pickles) at exactly ``path``; returns the path.

    Optional fields that are None are omitted and read back as None.
    """
    path = Path(path)
    arrays: dict[str, np.ndarray] = {'format_version': np.array(LOG_FORMAT_VERSION)}
    for f in fields(RunLog):
        value = getattr(log, f.name)
        if value is None:
            continue
        if f.name == 'joint_names':
            arrays[f.name] = np.array([str(n) for n in value], dtype=np.str_).reshape(-1)
        elif f.name == 'scenario':
            arrays[f.name] = np.array(str(value), dtype=np.str_)
        elif f.name in ('window', 'hold_release_time'):
            arrays[f.name] = np.asarray(value, dtype=float)
        else:
            arrays[f.name] = np.asarray(value)
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open('wb') as fh:  # a file handle stops numpy from appending '.npz'
        np.savez_compressed(fh, **arrays)
    return path


def load_log(path: str | Path) -> RunLog:
    """Read a RunLog written by :func:`save_log`; arrays come back bit-identical."""
    with np.load(Path(path), allow_pickle=False) as data:
        version = int(data['format_version']) if 'format_version' in data else None
        if version != LOG_FORMAT_VERSION:
            raise ValueError(f'{path}: unsupported run-log format version {version}, expected {LOG_FORMAT_VERSION}')
        kwargs: dict[str, object] = {}
        for f in fields(RunLog):
            if f.name not in data:
                continue
            value = data[f.name]
            if f.name == 'joint_names':
                kwargs[f.name] = [str(n) for n in value]
            elif f.name == 'scenario':
                kwargs[f.name] = str(value)
            elif f.name == 'window':
                kwargs[f.name] = (float(value[0]), float(value[1]))
            elif f.name == 'hold_release_time':
                kwargs[f.name] = float(value)
            else:
                kwargs[f.name] = value
    return RunLog(**kwargs)  # type: ignore[arg-type]


def recovery_metrics(log: RunLog, t_fault: float, t_fault_end: float | None = None,
                     threshold_m: float = 1e-3) -> dict:
    """How a run recovered from a fault at ``t_fault`` (ending at ``t_fault_end``, default: instantaneous).

    ``time_to_recover_s``: from the end of the fault until the true tracking error is below ``threshold_m`` for
    the rest of the run (None if it never is); ``max_position_error_during_m``: from the fault start until then.
    A fault that lasts the whole run (``t_fault_end = inf``) is timed from its start, and its maximum error is
    taken over the whole run.
    """
    t = np.asarray(log.t, dtype=float)
    series = error_series(log)
    err = series['position_tracking_m']
    whole_run = t_fault_end is not None and math.isinf(t_fault_end)
    t_end = t_fault if t_fault_end is None or whole_run else t_fault_end
    after = t >= t_end

    def settled(x: FloatArray) -> float | None:
        """First time after the fault from which ``x`` stays below the threshold."""
        bad = np.flatnonzero(after & (x >= threshold_m))
        if bad.size and bad[-1] == len(t) - 1:
            return None
        if bad.size:
            return float(t[bad[-1] + 1])
        return float(t[np.argmax(after)]) if np.any(after) else None
    recovered_at = settled(err)
    estimate_at = settled(series['position_estimation_m'])
    stop = recovered_at if recovered_at is not None and not whole_run else float(t[-1])
    during = (t >= t_fault) & (t <= stop)
    return {
        'fault_start_s': float(t_fault), 'fault_end_s': float(t[-1]) if whole_run else float(t_end),
        'time_to_recover_s': None if recovered_at is None else recovered_at - t_end,
        'time_to_estimate_within_s': None if estimate_at is None else estimate_at - t_end,
        'max_position_error_during_m': float(np.max(err[during])) if np.any(during) else 0.0,
        'threshold_m': threshold_m,
        'nonfinite_torques': int(np.count_nonzero(~np.all(np.isfinite(log.tau), axis=1))),
    }
