"""The MuJoCo plant (issue 26, items 1-2): the model built from the same URDF is checked against Pinocchio's at load,
a wrong model fails with one line, and the offline closed loop on it follows the Pinocchio plant's."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from vslam_control.cli import sim as sim_cli
from vslam_control.errors import ConfigError
from vslam_control.method.robot import RobotModel
from vslam_control.scenario.schema import load_scenario
from vslam_control.world import mujoco_plant
from vslam_control.world.mujoco_plant import CHECK_TOLERANCE, MujocoArmSimulator, checked_model
from vslam_control.world.offline_loop import ClosedLoop
from vslam_control.world.plant import ArmSimulator

ROOT = Path(__file__).resolve().parents[1]
URDF = ROOT / 'config' / 'robots' / 'long_arm.urdf'
PAPER = str(ROOT / 'config' / 'paper.yaml')
# 2 s of the paper's loop with the controller acting from the first step (with the start-up hold the arm would
# stand still and any two plants would agree): the camera moves 0.34 m
SHORT = ['simulator_node.duration_s=2.0', 'controller_node.startup_hold=false']


def test_load_check_passes_on_the_long_arm():
    robot = RobotModel(URDF, 'tool0')
    _, check = checked_model(robot, URDF, 0.001, 'RK4')
    assert check.states >= 20
    assert check.largest <= CHECK_TOLERANCE           # measured about 2e-13
    assert check.camera_m <= 1e-9


def test_load_check_fails_with_one_line_on_a_wrong_mass(tmp_path):
    robot = RobotModel(URDF, 'tool0')                # Pinocchio: the true file
    text = URDF.read_text()
    wrong = text.replace('<mass value="5"/>', '<mass value="5.05"/>', 1)   # wrist_roll_link +1 %
    assert wrong != text
    bad = tmp_path / 'long_arm_wrong.urdf'
    bad.write_text(wrong)
    with pytest.raises(ConfigError) as info:
        checked_model(robot, bad, 0.001)
    assert info.value.param == 'simulator_node.plant'
    assert '\n' not in str(info.value)
    assert 'relative difference of M' in str(info.value)


def test_load_check_with_a_locked_joint():
    robot = RobotModel(URDF, 'tool0', locked_joints=['wrist_pitch'], locked_positions=[0.4])
    model, check = checked_model(robot, URDF, 0.001)
    assert [model.joint(j).name for j in range(model.njnt)] == robot.joint_names
    assert model.nv == 5
    assert check.largest <= CHECK_TOLERANCE and check.camera_m <= 1e-9


def test_unknown_integrator_is_a_config_error():
    robot = RobotModel(URDF, 'tool0')
    with pytest.raises(ConfigError) as info:
        checked_model(robot, URDF, 0.001, 'RK45')
    assert info.value.param == 'simulator_node.mujoco_integrator'
    with pytest.raises(ConfigError, match='mujoco_integrator'):
        load_scenario(PAPER, ['simulator_node.plant=mujoco', 'simulator_node.mujoco_integrator=RK45'])


def test_offline_loop_on_mujoco_follows_the_pinocchio_plant():
    ref = ClosedLoop(load_scenario(PAPER, SHORT))
    assert isinstance(ref.sim, ArmSimulator)
    a = ref.run().log
    moved = float(np.max(np.linalg.norm(a.p_true - a.p_true[0], axis=1)))
    assert moved > 0.1
    diffs = {}
    for integrator in ('RK4', 'implicitfast'):
        loop = ClosedLoop(load_scenario(PAPER, SHORT + ['simulator_node.plant=mujoco',
                                                        f'simulator_node.mujoco_integrator={integrator}']))
        assert isinstance(loop.sim, MujocoArmSimulator)
        b = loop.run().log
        diffs[integrator] = float(np.max(np.linalg.norm(a.p_true - b.p_true, axis=1)))
        assert loop.sim.torque_clamps == ref.sim.torque_clamps
        assert loop.sim.velocity_clamps == ref.sim.velocity_clamps
    # RK4 with the same friction is the Pinocchio plant's integrator: measured 1.8e-15 m
    assert diffs['RK4'] <= 1e-9
    # implicitfast is first order (implicit damping): measured 3.1 mm apart, a different plant but the same motion
    assert 1e-6 < diffs['implicitfast'] < 0.01


def test_vslam_sim_exits_2_with_one_line_on_a_mismatch(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(mujoco_plant, 'CHECK_TOLERANCE', 0.0)      # rounding (about 1e-13) now fails the check
    rc = sim_cli.main(['--config', PAPER, '--out', str(tmp_path / 'out'), '--no-figures', '--quiet',
                       '--set', 'simulator_node.plant=mujoco', '--set', 'simulator_node.duration_s=0.01'])
    err = capsys.readouterr().err.strip()
    assert rc == 2
    assert len(err.splitlines()) == 1
    assert 'simulator_node.plant' in err
