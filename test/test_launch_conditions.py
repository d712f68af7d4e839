"""The launch file's conditions, evaluated for each sensor and composition without launch_ros (issue 28): the
launch test of the generated description skips where launch_ros is missing (it is not on the package index), and the
ast test reads node names, never conditions, so a detector started for the wrong sensor would pass both.

launch/vslam.launch.py itself is executed, its expressions untouched, against a small stand-in of the launch API it
imports, always (where launch_ros is installed, test_launch.py evaluates the real description too). The stand-in
follows launch's rules: PythonExpression = eval of the concatenated substitutions; IfCondition / UnlessCondition as
evaluate_condition_expression: 'true'/'1' and 'false'/'0' (case-insensitive), anything else an error."""

import importlib.util
import sys
import types
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
LAUNCH = ROOT / 'launch' / 'vslam.launch.py'


# --------------------------------------------------------------------------- the stand-in of the launch API
class _Subst:
    def resolve(self, ctx: dict) -> str:
        raise NotImplementedError


def _text(value, ctx) -> str:
    """launch's perform_substitutions of SomeSubstitutionsType: a str, a substitution, or a list of them."""
    if isinstance(value, str):
        return value
    if isinstance(value, _Subst):
        return value.resolve(ctx)
    return ''.join(_text(v, ctx) for v in value)


class LaunchConfiguration(_Subst):
    def __init__(self, name):
        self.name = name

    def resolve(self, ctx):
        return ctx[self.name]                        # an undeclared, unset argument raises, as in launch


class PythonExpression(_Subst):
    def __init__(self, expression):
        self.expression = expression

    def resolve(self, ctx):
        import math
        return str(eval(_text(self.expression, ctx), {'math': math}))     # noqa: S307 - launch does the same


class PathJoinSubstitution(_Subst):
    def __init__(self, parts):
        self.parts = parts

    def resolve(self, ctx):
        return '/'.join(_text(p, ctx) for p in self.parts)


class FindPackageShare(_Subst):
    def __init__(self, package):
        self.package = package

    def resolve(self, ctx):
        return f'/share/{self.package}'


def _condition_value(expression, ctx) -> bool:
    text = _text(expression, ctx).strip().lower()
    if text in ('true', '1'):
        return True
    if text in ('false', '0'):
        return False
    raise ValueError(f'invalid condition expression {text!r}')


class IfCondition:
    def __init__(self, predicate_expression):
        self.expression = predicate_expression

    def evaluate(self, ctx):
        return _condition_value(self.expression, ctx)


class UnlessCondition(IfCondition):
    def evaluate(self, ctx):
        return not _condition_value(self.expression, ctx)


class DeclareLaunchArgument:
    def __init__(self, name, default_value=None, choices=None, description=''):
        self.name, self.default_value, self.choices = name, default_value, choices


class Node:
    def __init__(self, package, executable, condition=None, **kw):
        self.package, self.executable, self.condition, self.kw = package, executable, condition, kw


class Shutdown:
    pass


class LaunchDescription:
    def __init__(self, entities):
        self.entities = list(entities)


def _stub_modules() -> dict[str, types.ModuleType]:
    mods = {}
    for name, attrs in {'launch': {'LaunchDescription': LaunchDescription},
                        'launch.actions': {'DeclareLaunchArgument': DeclareLaunchArgument, 'Shutdown': Shutdown},
                        'launch.conditions': {'IfCondition': IfCondition, 'UnlessCondition': UnlessCondition},
                        'launch.substitutions': {'LaunchConfiguration': LaunchConfiguration,
                                                 'PathJoinSubstitution': PathJoinSubstitution,
                                                 'PythonExpression': PythonExpression},
                        'launch_ros': {}, 'launch_ros.actions': {'Node': Node},
                        'launch_ros.substitutions': {'FindPackageShare': FindPackageShare}}.items():
        m = types.ModuleType(name)
        m.__dict__.update(attrs)
        mods[name] = m
    return mods


@pytest.fixture(scope='module')
def description():
    saved = {name: sys.modules.get(name) for name in _stub_modules()}
    sys.modules.update(_stub_modules())
    try:
        spec = importlib.util.spec_from_file_location('vslam_launch_conditions', LAUNCH)
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        return module.generate_launch_description()
    finally:
        for name, mod in saved.items():
            if mod is None:
                sys.modules.pop(name, None)
            else:
                sys.modules[name] = mod


def started(desc, **values) -> list[str]:
    args = {e.name: e for e in desc.entities if isinstance(e, DeclareLaunchArgument)}
    for name, value in values.items():
        assert name in args and value in args[name].choices, (name, value)
    ctx = {name: values.get(name, arg.default_value) for name, arg in args.items()}
    nodes = [e for e in desc.entities if isinstance(e, Node)]
    return sorted(n.executable for n in nodes if n.condition is None or n.condition.evaluate(ctx))


SEPARATE = ('simulator_node', 'observer_node', 'controller_node')


@pytest.mark.parametrize('viz', ['true', 'false'])
def test_each_sensor_starts_its_own_front_end_and_no_other(description, viz):
    extra = ('vslam_viz',) if viz == 'true' else ()
    assert started(description, sensor='ideal', viz=viz) == sorted((*SEPARATE, 'landmark_node', *extra))
    assert started(description, sensor='camera', viz=viz) == sorted((*SEPARATE, 'camera_node', 'marker_detector_node',
                                                                     *extra))
    for sensor in ('ideal', 'camera'):
        assert started(description, sensor=sensor, use_composition='true', viz=viz) == sorted(('vslam_composed',
                                                                                               *extra))


def test_the_defaults_are_the_ideal_sensor_in_separate_processes_with_the_viewer(description):
    assert started(description) == sorted((*SEPARATE, 'landmark_node', 'vslam_viz'))


def test_the_composed_process_is_told_the_sensor(description):
    composed = [e for e in description.entities if isinstance(e, Node) and e.executable == 'vslam_composed']
    assert len(composed) == 1
    for sensor in ('ideal', 'camera'):
        assert [_text(a, {'sensor': sensor}) for a in composed[0].kw['arguments']] == ['--sensor', sensor]
