"""`colcon build` gives the `ros2 run` layout, and an installed node finds its config through the ament index."""

import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import Proc, node_ready_line, ros_env

ROOT = Path(__file__).resolve().parents[1]
EXECUTABLES = ('simulator_node', 'landmark_node', 'camera_node', 'marker_detector_node', 'observer_node',
               'controller_node', 'vslam_composed', 'vslam_viz', 'vslam_run', 'vslam_replay', 'vslam_sim', 'vslam_markers',
               'vslam_calibrate')


@pytest.fixture(scope='module')
def install(tmp_path_factory):
    if shutil.which('colcon') is None and not (Path(sys.executable).parent / 'colcon').exists():
        pytest.skip('colcon is not installed')
    colcon = shutil.which('colcon') or str(Path(sys.executable).parent / 'colcon')
    ws = tmp_path_factory.mktemp('ws')
    src = ws / 'src' / 'vslam_control'
    shutil.copytree(ROOT, src, ignore=shutil.ignore_patterns('.git', '.venv*', 'build', 'install', 'log', 'out',
                                                             '*.egg-info', '__pycache__', 'bags'))
    proc = subprocess.run([colcon, 'build'], cwd=ws, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    log = (ws / 'log' / 'latest_build' / 'logger_all.log').read_text()
    assert "type 'ros.ament_python'" in log          # catkin_pkg accepted package.xml (else: plain python)
    return ws / 'install' / 'vslam_control'


def test_executables_and_share_files_are_where_ros2_run_looks(install):
    lib = install / 'lib' / 'vslam_control'
    for exe in EXECUTABLES:
        assert os.access(lib / exe, os.X_OK), exe
    share = install / 'share' / 'vslam_control'
    for rel in ('package.xml', 'config/paper.yaml', 'config/realistic.yaml', 'config/camera.yaml',
                'config/robots/long_arm.urdf', 'config/vslam.rviz', 'config/foxglove_layout.json',
                'launch/vslam.launch.py'):
        assert (share / rel).is_file(), rel
    assert (install / 'share' / 'ament_index' / 'resource_index' / 'packages' / 'vslam_control').is_file()


def _installed_env(install: Path, domain: int) -> dict:
    site = next((install / 'lib').glob('python3*/site-packages'))
    return ros_env(domain, AMENT_PREFIX_PATH=str(install), PYTHONPATH=str(site))


def test_installed_package_finds_config_through_the_ament_index(install, tmp_path, ros_domain):
    code = ('from vslam_control.scenario.schema import resolve_data_file; import vslam_control; '
            "print(resolve_data_file('robots/long_arm.urdf')); print(vslam_control.__file__)")
    proc = subprocess.run([sys.executable, '-c', code], env=_installed_env(install, ros_domain), capture_output=True,
                          text=True, timeout=60, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    urdf, module = proc.stdout.split()
    assert Path(urdf).resolve() == (install / 'share' / 'vslam_control' / 'config' / 'robots' /
                                    'long_arm.urdf').resolve()
    assert str(install) in module


def test_installed_node_runs_like_ros2_run(install, tmp_path, ros_domain):
    exe = install / 'lib' / 'vslam_control' / 'observer_node'
    params = install / 'share' / 'vslam_control' / 'config' / 'paper.yaml'
    proc = Proc([str(exe), '--ros-args', '--params-file', str(params)], env=_installed_env(install, ros_domain),
                cwd=tmp_path)
    try:
        proc.wait_for_line(node_ready_line('observer_node'))      # built, and SIGINT is its own from here on
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=20)
    finally:
        proc.kill()
    assert proc.returncode == 0, err
    assert 'Traceback' not in err and '[observer_node]: published ' in err     # the clean shutdown path ran
