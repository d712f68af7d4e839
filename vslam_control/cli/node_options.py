"""What vslam_run hands its node processes besides their module: the scenario as a ROS 2 parameter file, and the
options of its command line that address single nodes (``--kill``, ``--restart``, ``--restart-set``, ``--node-set``).

``rehearsal/faults.py`` reads a fault's injection with the same parser (:func:`parse_faults`).
"""

from __future__ import annotations

from pathlib import Path

import yaml

from vslam_control.errors import ConfigError
from vslam_control.scenario.schema import BORROWED, SHARED, copy_value


def parse_faults(args, nodes: tuple[str, ...]) -> tuple[list[tuple[str, float]], set[str], dict[str, list[str]]]:
    kills = []
    for text in args.kill:
        name, _, t = text.partition('@')
        try:
            kills.append((name, float(t)))
        except ValueError:
            raise ConfigError('--kill', f"expected NODE@SECONDS (got '{text}')") from None
    nodes = set(nodes)
    for name in [k for k, _ in kills] + list(args.restart):
        if name not in nodes:
            raise ConfigError('--kill/--restart', f"unknown node '{name}' (known: {', '.join(sorted(nodes))})")
    if (kills or args.restart) and args.composed:
        raise ConfigError('--composed', 'cannot kill or restart single nodes of a composed run')
    return kills, set(args.restart), node_parameters(args.restart_set, nodes, '--restart-set')


def node_parameters(texts: list[str], nodes, option: str) -> dict[str, list[str]]:
    """NODE.PARAM=VALUE items → per-node ``-p NODE:PARAM:=VALUE`` arguments (validated by the node itself)."""
    extra: dict[str, list[str]] = {}
    for text in texts:
        lhs, eq, rhs = text.partition('=')
        node, dot, param = lhs.partition('.')
        if not (eq and dot) or node not in nodes:
            raise ConfigError(option, f"expected NODE.PARAM=VALUE with NODE one of {', '.join(sorted(nodes))} "
                                      f"(got '{text}')")
        try:
            value = yaml.safe_load(rhs)
        except yaml.YAMLError as exc:
            raise ConfigError(option, f"cannot parse value {rhs!r}: {exc.__class__.__name__}") from None
        extra.setdefault(node, []).extend(['-p', f'{node}:{param}:={_ros_value(value)}'])
    return extra


def _ros_value(v) -> str:
    if isinstance(v, list):
        return '[' + ', '.join(_ros_value(x) for x in v) + ']'
    if isinstance(v, bool):
        return 'true' if v else 'false'
    if isinstance(v, (int, float)):
        return repr(float(v)) if isinstance(v, float) else str(v)
    return str(v)


def write_params(scn, mode: str, path: Path, report_dir: Path) -> None:
    """The validated scenario as a ROS 2 parameter file: absolute robot path, mode, reports, no empty lists."""
    params = scn.to_ros_params()
    for node, sources in BORROWED.items():
        for section, keys in sources.items():
            params[node]['ros__parameters'].update({k: copy_value(scn.sections[section][k]) for k in keys})
    shared = params[SHARED]['ros__parameters']
    shared['robot_file'] = str(scn.resolve(shared['robot_file']).resolve())
    for section, body in params.items():
        values = body['ros__parameters']
        for key in [k for k, v in values.items() if isinstance(v, list) and not v]:
            del values[key]                          # rcl cannot type an empty list; the schema default applies
        if section != SHARED:
            values['mode'] = mode
            values['report_file'] = str(report_dir / f'{section}.json')
    params['simulator_node']['ros__parameters']['expected_recorders'] = 1
    path.write_text(yaml.safe_dump(params, sort_keys=False))
