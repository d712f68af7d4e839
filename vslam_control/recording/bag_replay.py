"""The bag → :class:`~vslam_control.recording.metrics.RunLog` reader of a recorded run (rosbags only, no rclpy).

:func:`read_run_log` turns any rosbag2 bag with the required topics back into a RunLog, so the replay
reports metrics and figures through exactly the code path of the offline simulation. The messages are
validated first (:mod:`vslam_control.recording.bag_validation`); this module aligns the streams with
vectorised numpy. A damaged bag is read from what its MCAP file still holds
(:mod:`vslam_control.recording.bag_repair`).
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np
import yaml

from vslam_control.contract.messages import parse_float, parse_floats
from vslam_control.errors import ConfigError, first_line
from vslam_control.recording.bag_reader import bag_metadata, read_streams, scrub
from vslam_control.recording.bag_repair import rebuild_bag, single_mcap
from vslam_control.recording.bag_validation import Streams, int_or_none, reasons_text
from vslam_control.recording.bag_writer import SCENARIO_KEY
from vslam_control.recording.metrics import RunLog


def _run_params(bag: Path) -> dict:
    """The shared (``/**``) parameters of the run from the params.yaml vslam_run keeps beside the data ({} if none)."""
    try:
        data = yaml.safe_load((bag / 'params.yaml').read_text())
    except (OSError, yaml.YAMLError, UnicodeDecodeError):
        return {}
    shared = data.get('/**') if isinstance(data, dict) else None
    shared = shared.get('ros__parameters') if isinstance(shared, dict) else None
    shared = dict(shared) if isinstance(shared, dict) else {}
    sim = data.get('simulator_node') if isinstance(data, dict) else None
    sim = sim.get('ros__parameters') if isinstance(sim, dict) else None
    if isinstance(sim, dict) and isinstance(sim.get('mode'), str):
        shared.setdefault('mode', sim['mode'])       # the nodes' mode: realtime stamps are on no grid
    return shared


def _hold_index(stamps: np.ndarray, t_ns: np.ndarray) -> np.ndarray:
    """Index of the latest sample with stamp <= each of ``t_ns`` (-1 if none): exact match or zero-order hold.

    ``stamps`` must be sorted and unique (:class:`~vslam_control.recording.bag_validation.Streams` keeps one
    message per stamp).
    """
    return np.searchsorted(stamps, t_ns, side='right') - 1


def _status_column(status: list[tuple[int, dict[str, str]]], key: str) -> list[str | None]:
    return [values.get(key) for _, values in status]


def _time_origin_ns(ctl: list[tuple[int, dict[str, str]]]) -> int:
    """The stamp the controller's reference time counts from (realtime: its first joint state, on the arm's
    clock; lockstep: 0), as its status reports it (0 if it does not)."""
    text = _last_value(ctl, 'time_origin_ns')
    try:
        return int(text) if text is not None else 0
    except ValueError:
        return 0


def _jump_times(status: list[tuple[int, dict[str, str]]], origin_ns: int = 0) -> np.ndarray:
    return np.array([ns - origin_ns for ns, values in status if values.get('jumped', '').strip().lower() == 'true'],
                    dtype=np.int64) / 1e9


def _last_value(status: list[tuple[int, dict[str, str]]], key: str) -> str | None:
    for _, values in reversed(status):
        if key in values:
            return values[key]
    return None


def _foreign_publishers(bag: Path, warnings: list[str]) -> dict[str, list[dict]] | None:
    """``foreign_publishers`` of the run report in the bag (topic → publishers vslam_run saw in the graph that the
    topic table does not name), with one warning per topic; None if the report or the key is absent."""
    import json

    path = bag / 'vslam_run_report.json'
    if not path.is_file():
        return None
    try:
        report = json.loads(path.read_text())
    except (OSError, ValueError, UnicodeDecodeError):
        warnings.append('vslam_run_report.json in the bag is unreadable: unexpected publishers, if any, are unknown')
        return None
    if not isinstance(report, dict) or 'foreign_publishers' not in report:
        return None
    given = report['foreign_publishers']
    out: dict[str, list[dict]] = {}
    malformed = 0
    for topic, publishers in (given.items() if isinstance(given, dict) else ()):
        for pub in publishers if isinstance(publishers, list) else [publishers]:
            if not isinstance(pub, dict) or not isinstance(pub.get('node'), str):
                malformed += 1
                continue
            seen = pub.get('first_seen_s')
            seen = float(seen) if isinstance(seen, (int, float)) and not isinstance(seen, bool) \
                and math.isfinite(seen) else None
            out.setdefault(str(topic), []).append(
                {'node': pub['node'], 'namespace': str(pub.get('namespace') or '/'), 'first_seen_s': seen})
    if malformed or not isinstance(given, dict):
        warnings.append('vslam_run_report.json: foreign_publishers has malformed entries (ignored)')
    for topic, pubs in sorted(out.items()):
        one = len(pubs) == 1
        who = ', '.join(f"'{p['node']}' ({p['namespace']})" for p in pubs)
        seen = [p['first_seen_s'] for p in pubs if p['first_seen_s'] is not None]
        when = f' (first seen at {min(seen):g} s)' if seen else ''
        what, verb = ('an unexpected publisher', 'was') if one else ('unexpected publishers', 'were')
        warnings.append(f'messages on {topic} recorded while {what} {who} {verb} in the graph cannot be '
                        f'attributed{when}')
    return dict(sorted(out.items()))


def read_run_log(bag_dir: str | Path) -> tuple[RunLog, dict]:
    """Rebuild the RunLog of a recorded run from its topics alone; returns (log, info).

    Sample times are the ground-truth stamps. Desired pose, estimate and effort are aligned to them by
    stamp: an exact match in lockstep, otherwise the latest earlier message (zero-order hold, realtime
    runs); leading samples before every stream has a message are dropped.

    Every message is validated first (see :class:`~vslam_control.recording.bag_validation.Streams`): one that does not
    decode, has a negative stamp or one off the control-step grid (the step is known from the params.yaml vslam_run
    keeps in the bag), non-finite values, wrong array lengths, joint names other than the run's, a frame other than the
    base frame on the pose and map topics, or status values that do not parse, is skipped and counted per topic and
    reason; of several messages with one stamp the first recorded is used (what a lockstep consumer used) and the later
    ones are counted ``duplicate`` or ``conflicting_stamp``. ``info`` holds the message count per topic, the scenario,
    the bag metadata (storage, version, custom_data), how many samples needed the hold per stream, the skipped messages
    (``skipped_messages``: {topic: {reason: count}}), stamps with conflicting messages, the unexpected publishers the
    run report names (``foreign_publishers``, only if it has the key) and ``warnings`` (one line each: skipped messages
    per topic, conflicting stamps, unexpected publishers, missing status fields filled with safe defaults). Raises
    ConfigError (one line, naming the bag as given) for a path that is not a bag, missing topics, or a required topic
    without a single valid message.
    """
    shown = os.fspath(bag_dir)
    bag = Path(bag_dir)
    streams, counts, types, recovered = _validated_streams(bag, shown)
    empty = [name for name in streams.required if not streams.kept[name]]
    if empty:
        raise ConfigError('bag', f'{shown}: no valid message left on ' + '; '.join(
            f"{name} ({sum(streams.skipped.get(name, {}).values())} skipped: "
            f"{reasons_text(streams.skipped.get(name, {})) or 'none recorded'})" for name in empty))
    meta = bag_metadata(bag) if (bag / 'metadata.yaml').is_file() else {}
    custom = meta.get('custom_data') or {}
    custom = {str(k): str(v) for k, v in custom.items()} if isinstance(custom, dict) else {}
    warnings: list[str] = []
    foreign = _foreign_publishers(bag, warnings)
    warnings += streams.warnings()

    gt_ns, r_true, p_true = streams.poses('/ground_truth/ee_pose')
    des_ns, r_des, p_des = streams.poses('/controller/desired_pose')
    hat_ns, r_hat, p_hat = streams.poses('/vslam/pose')
    cmd = streams.command_topic                 # /effort_command, or the forward_command array's topic
    tau_ns = streams.stamps(cmd)
    names = streams.joint_names
    tau = np.array([v for _, v in streams.kept[cmd]], dtype=float).reshape(len(tau_ns), len(names))

    aligned = {'/controller/desired_pose': _hold_index(des_ns, gt_ns), '/vslam/pose': _hold_index(hat_ns, gt_ns),
               cmd: _hold_index(tau_ns, gt_ns)}
    first = max(int(np.argmax(idx >= 0)) if np.any(idx >= 0) else len(gt_ns) for idx in aligned.values())
    if first >= len(gt_ns):
        raise ConfigError('bag', f'{shown}: no ground-truth stamp has a desired pose, estimate and effort at or '
                          f'before it (stamps {gt_ns[0]}..{gt_ns[-1]} ns)')
    t_ns = gt_ns[first:]
    idx = {k: v[first:] for k, v in aligned.items()}
    stamps = {'/controller/desired_pose': des_ns, '/vslam/pose': hat_ns, cmd: tau_ns}
    held = {k: int(np.count_nonzero(stamps[k][v] != t_ns)) for k, v in idx.items()}
    obs = streams.status('/vslam/status')
    ctl = streams.status('/controller/status')
    # times from the controller's origin: the reference's time, also on an arm's epoch-stamped clock
    origin_ns = _time_origin_ns(ctl)
    t = (t_ns - origin_ns) / 1e9
    observer_potential = _observer_potential(obs, t_ns)
    controller_potential = _controller_potential(ctl, t_ns)
    window = _square_window(ctl, t, warnings)

    tau_max = _effort_limits(ctl, names, warnings, shown, cmd)
    hold = [parse_float(v) for v in _status_column(ctl, 'hold_release_time_s') if v is not None]
    hold = [h for h in hold if math.isfinite(h)]

    latest_map = streams.latest('/vslam/map')
    map_estimate = None if latest_map is None else latest_map[1][np.argsort(latest_map[0], kind='stable')]
    latest_landmarks = streams.latest('/ground_truth/landmarks')
    landmarks = None if latest_landmarks is None else latest_landmarks[1]    # in the order the landmark node has them

    scenario = custom.get(SCENARIO_KEY) or bag.resolve().name
    log = RunLog(
        t=t, p_true=p_true[first:], R_true=r_true[first:], p_des=p_des[idx['/controller/desired_pose']],
        R_des=r_des[idx['/controller/desired_pose']], p_hat=p_hat[idx['/vslam/pose']],
        R_hat=r_hat[idx['/vslam/pose']], tau=tau[idx[cmd]], tau_max=tau_max, joint_names=names,
        observer_potential=observer_potential, controller_potential=controller_potential,
        observer_jump_times=_jump_times(obs, origin_ns), controller_jump_times=_jump_times(ctl, origin_ns),
        window=(float(window[0]), float(window[1])), scenario=scenario, landmarks=landmarks, map_estimate=map_estimate,
        hold_release_time=hold[-1] if hold else None)
    try:
        log.validate()
    except ValueError as exc:
        raise ConfigError('bag', f'{shown}: inconsistent run: {exc}') from None
    if recovered is not None:
        warnings.append(f"bag is damaged (no metadata.yaml or a truncated file): read the {recovered['messages']} "
                        "messages its MCAP file still holds; `vslam_replay --repair` makes it a complete bag again")
    info = {
        'recovered': recovered,
        'bag': shown,
        'scenario': scenario,
        'scenario_from': 'custom_data' if custom.get(SCENARIO_KEY) else 'directory name',
        'custom_data': custom,
        'storage': meta.get('storage_identifier'),
        'version': meta.get('version'),
        'ros_distro': meta.get('ros_distro'),
        'message_counts': dict(sorted(counts.items())),
        'topic_types': dict(sorted(types.items())),
        'samples': int(len(t_ns)),
        'time_origin_ns': int(origin_ns),
        'dropped_leading_samples': int(first),
        'held_samples': held,
        'observer_status_messages': len(obs),
        'controller_status_messages': len(ctl),
        'observer_jumps_reported': int_or_none(_last_value(obs, 'jumps')),
        'controller_jumps_reported': int_or_none(_last_value(ctl, 'jumps')),
        'skipped_messages': {name: dict(sorted(r.items())) for name, r in sorted(streams.skipped.items())},
        'conflicting_stamps': dict(sorted(streams.conflicting_stamps.items())),
        'command_topic': cmd,
        'checks': {'base_frame': streams.base_frame, 'base_frame_from': streams.base_frame_from,
                   'step_ns': streams.step_ns, 'joint_names_from': streams.joint_names_from},
        'warnings': warnings,
    }
    if foreign is not None:
        info['foreign_publishers'] = foreign
    return log, info


def _validated_streams(bag: Path, shown: str) -> tuple[Streams, dict, dict, dict | None]:
    """The bag's validated streams, message counts and types; from what its MCAP file still holds when the bag is
    damaged (no metadata: the recorder was killed; or an unreadable file), with what was recovered (else None)."""
    import tempfile

    params = _run_params(bag) if bag.is_dir() else {}
    with tempfile.TemporaryDirectory(prefix='vslam_replay_') as tmp:
        damaged = single_mcap(bag) is not None and not (bag / 'metadata.yaml').is_file()
        if not damaged:
            try:
                return (*read_streams(bag, shown=shown, params=params), None)
            except ConfigError as exc:
                if 'lacks topics' in exc.message or 'wrong type' in exc.message or single_mcap(bag) is None:
                    raise
        mcap_path = single_mcap(bag)
        copy = Path(tmp) / 'recovered'
        try:
            recovered = rebuild_bag(mcap_path, copy)
        except (ConfigError, KeyError, ValueError, OSError) as exc:
            detail = scrub(first_line(exc), copy, shown)
            raise ConfigError('bag', f'{shown}: cannot recover {mcap_path.name}: {detail}') from None
        if recovered['messages'] == 0:
            raise ConfigError('bag', f'{shown}: nothing readable in {mcap_path.name}')
        return (*read_streams(copy, shown=shown, params=params), recovered)


def _observer_potential(obs: list[tuple[int, dict[str, str]]], t_ns: np.ndarray) -> np.ndarray:
    """At the sample with the status stamp (or the latest earlier one), NaN elsewhere: the observer reports on
    camera frames only."""
    obs_ns = np.array([ns for ns, _ in obs], dtype=np.int64)
    obs_u = np.array([parse_float(v or '') for v in _status_column(obs, 'potential')], dtype=float)
    potential = np.full(len(t_ns), math.nan)
    at = _hold_index(t_ns, obs_ns)
    ok = (at >= 0) & (obs_ns <= t_ns[-1])           # statuses before the first or after the last sample are dropped
    potential[at[ok]] = obs_u[ok]                     # ascending stamps: the last status of a sample wins
    return potential


def _controller_potential(ctl: list[tuple[int, dict[str, str]]], t_ns: np.ndarray) -> np.ndarray:
    """The last controller status at or before each sample (NaN before the first)."""
    ctl_ns = np.array([ns for ns, _ in ctl], dtype=np.int64)
    ctl_u = np.array([parse_float(v or '') for v in _status_column(ctl, 'potential')], dtype=float)
    potential = np.full(len(t_ns), math.nan)
    if ctl:
        ci = _hold_index(ctl_ns, t_ns)
        potential[ci >= 0] = ctl_u[ci[ci >= 0]]
    return potential


def _square_window(ctl: list[tuple[int, dict[str, str]]], t: np.ndarray, warnings: list[str]) -> tuple[float, float]:
    """The square's time window as the controller reported it; the whole run (and a warning) if it did not."""
    window_text = (_last_value(ctl, 'window_start_s'), _last_value(ctl, 'window_end_s'))
    window = (parse_float(window_text[0] or ''), parse_float(window_text[1] or ''))
    if not all(math.isfinite(w) for w in window) or window[0] > window[1]:
        warnings.append(f'controller status has no valid window ({window_text}); using the whole run')
        window = (float(t[0]), float(t[-1]))
    return window


def _effort_limits(ctl: list[tuple[int, dict[str, str]]], names: list[str], warnings: list[str],
                   shown: str = 'bag', command_topic: str = '/effort_command') -> np.ndarray:
    """tau_max ordered like the effort columns; +inf (never saturated) with a warning if the status lacks it."""
    limits = parse_floats(_last_value(ctl, 'effort_limits') or '')
    status_names = [n.strip() for n in (_last_value(ctl, 'joint_names') or '').split(',') if n.strip()]
    if len(limits) != len(names) or not np.all(limits > 0):
        warnings.append(f'controller status effort_limits {limits.tolist()} do not fit {len(names)} joints; '
                        'saturation is not evaluated')
        return np.full(len(names), math.inf)
    if status_names and status_names != names:
        if sorted(status_names) != sorted(names):
            raise ConfigError('bag', f'{shown}: controller status joint_names {status_names} differ from the '
                              f'{command_topic} joints {names}')
        limits = limits[[status_names.index(n) for n in names]]
    return limits
