"""The configuration schema and the one-line errors of the command-line tools."""

import subprocess
import sys

import pytest

from vslam_control.errors import ConfigError
from vslam_control.scenario.schema import SCHEMA, load_scenario, resolve_data_file
from vslam_control.world.offline_loop import ClosedLoop, run_closed_loop


def test_paper_and_realistic_scenarios_load_and_build():
    for name in ('paper.yaml', 'realistic.yaml'):
        scn = load_scenario(name)
        assert scn.camera_every == 10 and scn.control_dt == pytest.approx(1e-3)
        loop = ClosedLoop(scn)
        assert loop.robot.nv == 6 and len(loop.camera.ids) == 24


def test_every_parameter_has_a_description_and_a_valid_default():
    for section, params in SCHEMA.items():
        for p in params:
            assert p.description, f'{section}.{p.name}'
    scn = load_scenario('paper.yaml')
    assert set(scn.get('observer_node')) >= {'robot_file', 'k_o', 'variant'}


def test_overrides_take_aliases_and_yaml_values():
    scn = load_scenario('paper.yaml', ['observer.k_o=3', 'controller_node.G=[1, 2, 3, 4]', 'camera_rate_hz=50'])
    assert scn.value('observer_node', 'k_o') == 3.0
    assert scn.value('controller_node', 'G') == [1.0, 2.0, 3.0, 4.0]
    assert scn.camera_every == 20


@pytest.mark.parametrize('override,param', [
    ('observer.k_o=-1', 'observer_node.k_o'),
    ('observer.k_oo=1', 'observer_node.k_oo'),
    ('controller.variant=fancy', 'controller_node.variant'),
    ('controller.kd=[1, 2]', 'controller_node.kd'),
    ('simulator.q0="abc"', 'simulator_node.q0'),
    ('landmarks.fov_deg=true', 'landmark_node.fov_deg'),
])
def test_schema_errors_name_the_parameter(override, param):
    with pytest.raises(ConfigError) as exc:
        load_scenario('paper.yaml', [override])
    assert exc.value.param == param


def test_a_camera_rate_off_the_step_grid_is_refused_for_lockstep_and_offline_runs_only():
    scn = load_scenario('paper.yaml', ['camera_rate_hz=300'])       # realtime takes frames by their stamps
    assert scn.camera_steps_nominal == 3
    with pytest.raises(ConfigError) as exc:
        _ = scn.camera_every
    assert exc.value.param == '/**.camera_rate_hz' and 'lockstep and offline' in str(exc.value)
    with pytest.raises(ConfigError) as exc:
        run_closed_loop(scn)
    assert exc.value.param == '/**.camera_rate_hz'


@pytest.mark.parametrize('override,param', [
    ('controller.G=[1, 1, -1, 1]', 'controller_node.G'),
    ('controller.kd=[-5]', 'controller_node.kd'),
    ('anchor_ids=[100, 101]', 'observer_node.anchor_positions'),
    ('robot_file=robots/missing.urdf', '/**.robot_file'),
    ('ee_frame=no_such_frame', '/**.ee_frame'),
    ('simulator.q0=[0, 0, 0]', 'simulator_node.q0'),
])
def test_build_errors_name_the_parameter(override, param):
    overrides = [override]
    if override.startswith('anchor_ids'):
        overrides.append('anchor_positions=[5.0, -1.0, 0.5, 5.5, 1.0, 0.7]')
    with pytest.raises(ConfigError) as exc:
        ClosedLoop(load_scenario('paper.yaml', overrides))
    assert exc.value.param == param, str(exc.value)


def test_collinear_anchors_are_rejected():
    with pytest.raises(ConfigError, match='collinear'):
        ClosedLoop(load_scenario('paper.yaml', [
            'anchor_positions=[5, 0, 0, 5, 1, 0, 5, 2, 0, 5, 3, 0]']))


@pytest.mark.parametrize('override,needle', [
    ('controller.G=[1, 1, -1, 1]', 'controller_node.G'),
    ('observer.k_anchor=-2', 'observer_node.k_anchor'),
    ('anchor_positions=[5, 0, 0, 5, 1, 0, 5, 2, 0, 5, 3, 0]', 'collinear'),
    ('robot_file=robots/missing.urdf', 'robot_file'),
    ('ee_frame=no_such_frame', 'ee_frame'),
])
def test_vslam_sim_exits_2_with_one_line_and_no_output(tmp_path, override, needle):
    out = tmp_path / 'out'
    proc = subprocess.run([sys.executable, '-m', 'vslam_control.cli.sim', '--out', str(out), '--set', override],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0] and 'Traceback' not in proc.stderr
    assert not out.exists()


def test_missing_scenario_file_is_a_one_line_error(tmp_path):
    proc = subprocess.run([sys.executable, '-m', 'vslam_control.cli.sim', '--config', str(tmp_path / 'x.yaml'),
                           '--out', str(tmp_path / 'o')], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and len(proc.stderr.strip().splitlines()) == 1


def test_data_files_resolve_from_the_package():
    assert resolve_data_file('robots/long_arm.urdf').is_file()
    assert resolve_data_file('paper.yaml').is_file()


def test_exponent_numbers_are_numbers_even_where_yaml_1_1_reads_strings():
    scn = load_scenario('paper.yaml', ['controller.hold_release_potential=1e-4'])
    assert scn.value('controller_node', 'hold_release_potential') == 1e-4
    with pytest.raises(ConfigError, match='must be a number'):
        load_scenario('paper.yaml', ['controller.hold_release_potential=abc'])
