"""launch/vslam.launch.py: parses and names the package's executables (always); with launch_ros installed (a full
ROS 2 install: not on the package index), the generated description has the arguments, nodes and conditions."""

import ast
import importlib.util
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
LAUNCH = ROOT / 'launch' / 'vslam.launch.py'
FOUR = ('simulator_node', 'landmark_node', 'observer_node', 'controller_node')
ARGUMENTS = {'config', 'mode', 'use_composition', 'sensor', 'viz'}


def console_scripts() -> set[str]:
    """The executables setup.py declares (entry_points['console_scripts']), read with ast."""
    tree = ast.parse((ROOT / 'setup.py').read_text())
    for node in ast.walk(tree):
        if isinstance(node, ast.keyword) and node.arg == 'entry_points':
            scripts = ast.literal_eval(node.value)['console_scripts']
            return {line.split('=')[0].strip() for line in scripts}
    raise AssertionError('setup.py has no entry_points')


def calls(tree, name):
    return [n for n in ast.walk(tree) if isinstance(n, ast.Call) and getattr(n.func, 'id', None) == name]


def keyword(call, name):
    for kw in call.keywords:
        if kw.arg == name:
            return kw.value
    return None


def test_the_launch_file_parses_and_starts_executables_setup_py_declares():
    tree = ast.parse(LAUNCH.read_text(), filename=str(LAUNCH))
    executables = [ast.literal_eval(keyword(c, 'executable')) for c in calls(tree, 'Node')]
    assert set(FOUR) <= set(executables)
    assert set(executables) <= console_scripts(), set(executables) - console_scripts()
    assert 'vslam_composed' in executables                          # use_composition:=true
    assert all(ast.literal_eval(keyword(c, 'package')) == 'vslam_control' for c in calls(tree, 'Node'))
    assert all(keyword(c, 'parameters') is not None for c in calls(tree, 'Node'))    # the params file
    assert 'vslam_viz' in executables                               # viz:=true
    declared = {ast.literal_eval(c.args[0]) for c in calls(tree, 'DeclareLaunchArgument')}
    assert declared == ARGUMENTS
    assert any(isinstance(n, ast.FunctionDef) and n.name == 'generate_launch_description' for n in tree.body)


def test_setup_py_installs_the_launch_file_and_the_viewer_configs():
    text = (ROOT / 'setup.py').read_text()
    assert "'/launch', glob('launch/*.launch.py')" in text
    assert "glob('config/*.rviz')" in text and "glob('config/*.json')" in text
    assert (ROOT / 'config' / 'vslam.rviz').is_file() and (ROOT / 'config' / 'foxglove_layout.json').is_file()


def _description():
    spec = importlib.util.spec_from_file_location('vslam_launch', LAUNCH)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.generate_launch_description()


def test_the_generated_description_has_the_arguments_and_nodes():
    pytest.importorskip('launch_ros', reason='launch_ros is not installed: it is not on the package index (a full '
                                             'ROS 2 install has it); the ast test above still checks the file')
    from launch import LaunchContext
    from launch.actions import DeclareLaunchArgument
    from launch.utilities import normalize_to_list_of_substitutions, perform_substitutions
    from launch_ros.actions import Node

    desc = _description()
    args = {a.name: a for a in desc.entities if isinstance(a, DeclareLaunchArgument)}
    assert set(args) == ARGUMENTS
    assert perform_substitutions(LaunchContext(), args['config'].default_value) == 'paper.yaml'
    nodes = [e for e in desc.entities if isinstance(e, Node)]

    def executable(node, ctx):
        value = getattr(node, 'node_executable', None) or node._Node__node_executable
        return value if isinstance(value, str) else perform_substitutions(
            ctx, normalize_to_list_of_substitutions(value))

    def started(**values):
        ctx = LaunchContext()
        for name, arg in args.items():
            ctx.launch_configurations[name] = values.get(name, perform_substitutions(ctx, arg.default_value))
        return sorted(executable(n, ctx) for n in nodes if n.condition is None or n.condition.evaluate(ctx))

    assert started(viz='false') == sorted(FOUR)
    assert started() == sorted((*FOUR, 'vslam_viz'))
    assert started(use_composition='true', viz='false') == ['vslam_composed']
    assert started(sensor='camera', viz='false') == sorted(('simulator_node', 'camera_node', 'marker_detector_node',
                                                            'observer_node', 'controller_node'))


@pytest.mark.parametrize('executable', ['vslam_composed', 'simulator_node'])
def test_an_executable_takes_the_command_line_launch_ros_builds(executable, tmp_path, ros_domain):
    """Node(executable=..., arguments=[...], parameters=[params file, {'mode': ...}]) runs ``exe [arguments]
    --ros-args --params-file FILE --params-file TMP`` with TMP = {'/**': {'ros__parameters': {...}}} (launch_ros
    writes a dict there): the executable starts on it, reads the mode and stops cleanly on SIGINT."""
    import signal
    import sys

    import yaml
    from conftest import PARAMS, Proc, node_ready_line, ros_env

    exe = Path(sys.executable).parent / executable
    if not exe.exists():
        pytest.skip(f'{executable} is not installed in this environment (pip install -e .)')
    extra = tmp_path / 'launch_params.yaml'
    extra.write_text(yaml.safe_dump({'/**': {'ros__parameters': {'mode': 'realtime'}}}))
    arguments = ['--sensor', 'ideal'] if executable == 'vslam_composed' else []
    proc = Proc([str(exe), *arguments, '--ros-args', '--params-file', PARAMS, '--params-file', str(extra)],
                env=ros_env(ros_domain), cwd=tmp_path)
    try:
        proc.wait_for_line(node_ready_line(executable))
        proc.wait_for_line('realtime mode')                   # the simulator's first line: the dict's mode
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=30)
    finally:
        proc.kill()
    assert proc.returncode == 0, err
    assert 'Traceback' not in err
