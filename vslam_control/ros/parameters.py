"""A node's scenario as ROS parameters: declared from the one schema (scenario/schema.py) with its descriptions,
types and ranges, validated as the offline tools validate a scenario, plus how the node is scheduled (``mode``)."""

from __future__ import annotations

from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, ParameterType
from rclpy.node import Node

from vslam_control.errors import ConfigError
from vslam_control.scenario.schema import BORROWED, SCHEMA, SHARED, Param, Scenario, build_scenario

_TYPES = {'float': ParameterType.PARAMETER_DOUBLE, 'int': ParameterType.PARAMETER_INTEGER,
          'bool': ParameterType.PARAMETER_BOOL, 'str': ParameterType.PARAMETER_STRING,
          'float[]': ParameterType.PARAMETER_DOUBLE_ARRAY, 'int[]': ParameterType.PARAMETER_INTEGER_ARRAY,
          'str[]': ParameterType.PARAMETER_STRING_ARRAY}

MODES = ('lockstep', 'realtime')


def _descriptor(p: Param) -> ParameterDescriptor:
    text = p.description + (f" (one of: {', '.join(p.choices)})" if p.choices else '')
    d = ParameterDescriptor(description=text)
    if p.kind in ('float[]', 'int[]', 'str[]'):
        # Lists are checked by the schema; dynamic typing lets [0, 1] stand for [0.0, 1.0] as it does in YAML.
        d.dynamic_typing = True
        return d
    d.type = _TYPES[p.kind]
    if p.kind == 'float' and p.min is not None and p.max is not None:
        d.floating_point_range = [FloatingPointRange(from_value=float(p.min), to_value=float(p.max), step=0.0)]
    if p.kind == 'int' and p.min is not None and p.max is not None:
        d.integer_range = [IntegerRange(from_value=int(p.min), to_value=int(p.max), step=1)]
    return d


# Parameters every node declares besides the schema: how it is scheduled.
EXTRA = (Param('mode', 'str', 'lockstep', 'lockstep (deterministic, waits for inputs) or realtime (wall clock)',
               choices=MODES),)


def declare_scenario(node: Node, section: str) -> tuple[Scenario, str]:
    """Declare the shared and ``section`` parameters of the schema and return the validated scenario and mode.

    Sections of other nodes keep their defaults, except the parameters this node borrows from them
    (config.BORROWED, declared under the same names); the scenario is validated exactly as the offline tools do.
    """
    values: dict[str, dict] = {s: {} for s in SCHEMA}
    mode = 'lockstep'
    borrowed = BORROWED.get(section, {})
    for sec in (SHARED, section, *borrowed):
        for p in SCHEMA[sec]:
            if p.name == 'use_sim_time' or (sec in borrowed and p.name not in borrowed[sec]):
                continue                      # rclpy declares use_sim_time itself
            default = None if isinstance(p.default, list) and not p.default else p.default
            try:
                node.declare_parameter(p.name, default, _descriptor(p))
            except Exception as exc:          # rclpy raises several types for a bad override
                raise ConfigError(f'{section}.{p.name}', f'{type(exc).__name__}: {exc}') from None
            v = node.get_parameter(p.name).value
            if v is None and sec in borrowed:
                v = _from_params_files(sec, p.name)
            if v is not None:
                values[sec][p.name] = list(v) if isinstance(v, (list, tuple)) or hasattr(v, 'tolist') else v
    for p in EXTRA:
        try:
            node.declare_parameter(p.name, p.default, _descriptor(p))
        except Exception as exc:
            raise ConfigError(f'{section}.{p.name}', f'{type(exc).__name__}: {exc}') from None
        mode = node.get_parameter('mode').value
    if mode not in MODES:
        raise ConfigError(f'{section}.mode', f"unknown mode '{mode}' (choose one of {', '.join(MODES)})")
    raw = {s: {'ros__parameters': v} for s, v in values.items() if v}
    scn = build_scenario(raw, node.get_name())
    if mode == 'lockstep':
        _ = scn.camera_every        # the step grid: the camera rate must divide the control rate (ConfigError)
    return scn, mode


#: the arguments rclpy was initialised with (run_nodes): where a node finds its parameter files
INIT_ARGS: list[str] = []


def _from_params_files(section: str, key: str):
    """A borrowed parameter the node was not given itself, from ``section`` of the parameter files the process
    was started with (--params-file), so that `marker_detector_node --ros-args --params-file config/camera.yaml`
    knows the marker ids the scenario lists under landmark_node. The last file that sets it wins, as in rcl."""
    from pathlib import Path

    import yaml

    found = None
    args = INIT_ARGS
    for i, a in enumerate(args[:-1]):
        if a != '--params-file':
            continue
        try:
            raw = yaml.safe_load(Path(args[i + 1]).read_text()) or {}
        except (OSError, yaml.YAMLError):
            continue                     # rcl itself reports an unreadable parameter file
        body = raw.get(section, {}) if isinstance(raw, dict) else {}
        params = body.get('ros__parameters', {}) if isinstance(body, dict) else {}
        if isinstance(params, dict) and key in params:
            found = params[key]
    return found
