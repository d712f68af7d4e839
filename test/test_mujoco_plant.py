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


# --------------------------------------------------------------------------- the nodes on MuJoCo
def _simulator_statuses(bag: Path) -> list[dict]:
    from rosbags.highlevel import AnyReader

    from vslam_control.contract.messages import status_values
    from vslam_control.contract.topics import SIMULATOR_STATUS

    out = []
    with AnyReader([bag]) as reader:
        conns = [c for c in reader.connections if c.topic == '/simulator/status']
        for c, _, raw in reader.messages(connections=conns):
            vals = status_values(reader.deserialize(raw, c.msgtype), SIMULATOR_STATUS)
            if vals is not None:
                out.append(vals)
    return out


@pytest.mark.alone
def test_lockstep_nodes_on_mujoco_reproduce_the_offline_loop_on_mujoco(tmp_path):
    """simulator_node on the MuJoCo plant, in separate processes: the lockstep pipeline equals the offline loop on
    the same plant to 1e-9, every topic as on the Pinocchio plant, and the simulator says which plant it steps."""
    from test_pipeline import assert_bag_complete, assert_matches_offline, vslam_run

    overrides = ('simulator_node.plant=mujoco', 'simulator_node.mujoco_integrator=implicitfast',
                 'controller_node.startup_hold=false')
    bag = tmp_path / 'mujoco'
    proc = vslam_run('--duration', '1.0', '--bag', str(bag), '--no-metrics',
                     *[a for o in overrides for a in ('--set', o)])
    assert proc.returncode == 0, proc.stderr
    log, info = assert_matches_offline(bag, 1.0, overrides=overrides)
    # the MuJoCo plant is not the Pinocchio one: the same run on Pinocchio's RK4 moves the arm elsewhere
    pin = ClosedLoop(load_scenario(PAPER, ['simulator_node.duration_s=1.0', overrides[-1]])).run().log
    assert float(np.max(np.abs(log.p_true - pin.p_true))) > 1e-6
    assert_bag_complete(bag)
    statuses = _simulator_statuses(bag)
    assert statuses and all(s['plant'].startswith('mujoco implicitfast (load check: M ') for s in statuses)


@pytest.mark.alone
def test_realtime_nodes_on_mujoco_close_the_loop(tmp_path):
    """realtime on the MuJoCo plant: the simulator steps MuJoCo on its timer, the controller answers the joint
    states, nothing is lost, and the arm is held at its start (the start-up hold lasts past 2 s) by the
    controller's computed torque against MuJoCo's gravity (14 kN m on the lift: without it the arm falls)."""
    from test_pipeline import vslam_run

    from vslam_control.recording.bag_replay import read_run_log

    bag = tmp_path / 'rt_mujoco'
    proc = vslam_run('--mode', 'realtime', '--duration', '2.0', '--bag', str(bag), '--no-metrics',
                     '--set', 'simulator_node.plant=mujoco')
    assert proc.returncode == 0, proc.stderr
    report = __import__('json').loads((bag / 'vslam_run_report.json').read_text())
    assert report['lost'] == {}
    final = _simulator_statuses(bag)[-1]
    assert final['plant'].startswith('mujoco implicitfast') and final['done'] == 'true', final
    assert int(final['joint_limit_hits']) == 0 and int(final['velocity_clamps']) == 0, final
    log, _ = read_run_log(bag)
    assert len(log.t) > 100 and log.t[-1] > 1.5
    assert float(np.max(np.linalg.norm(log.p_true - log.p_true[0], axis=1))) < 1e-3
    assert float(np.min(np.abs(log.tau[:, 1]))) > 5e3


def test_vslam_run_exits_2_with_one_line_on_a_mismatch_before_anything_starts(tmp_path, monkeypatch, capsys):
    from vslam_control.cli import run as run_cli

    monkeypatch.setattr(mujoco_plant, 'CHECK_TOLERANCE', 0.0)
    bag = tmp_path / 'never'
    rc = run_cli.main(['--config', PAPER, '--bag', str(bag), '--set', 'simulator_node.plant=mujoco'])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and 'simulator_node.plant' in err, err
    assert "does not match Pinocchio's" in err
    assert not bag.exists()


def test_model_mismatches_go_into_mujocos_model_only_after_the_check():
    """payload, dry friction and armature: the load check is of the nominal model (it passes), MuJoCo's model
    then has them, and they are refused on the Pinocchio plant with a line naming the key."""
    robot = RobotModel(URDF, 'tool0')
    nominal = ClosedLoop(load_scenario(PAPER, ['simulator_node.plant=mujoco'])).sim
    mm = ['simulator_node.plant=mujoco', 'simulator_node.mujoco_payload_fraction=0.25',
          'simulator_node.mujoco_dry_friction=true', 'simulator_node.mujoco_armature=[10,10,10,0.1,0.1,0.1]']
    sim = ClosedLoop(load_scenario(PAPER, mm)).sim
    assert sim.check.largest <= CHECK_TOLERANCE
    added = float(np.sum(sim.model.body_mass) - np.sum(nominal.model.body_mass))
    assert added == pytest.approx(0.25 * mujoco_plant.last_link_mass(robot)) and added > 2.0
    np.testing.assert_array_equal(sim.model.dof_frictionloss, robot.friction.coulomb)
    np.testing.assert_array_equal(sim.model.dof_armature, [10, 10, 10, 0.1, 0.1, 0.1])
    assert 'payload 0.25 of the last link, dry friction' in sim.description
    # the mismatched plant is a different arm: its mass matrix is not Pinocchio's
    assert mujoco_plant.check_against_pinocchio(robot, sim.model).largest > 1e-3
    for key in ('mujoco_payload_fraction=0.1', 'mujoco_dry_friction=true'):
        with pytest.raises(ConfigError) as info:
            ClosedLoop(load_scenario(PAPER, [f'simulator_node.{key}']))
        assert info.value.param == f"simulator_node.{key.split('=')[0]}"
    with pytest.raises(ConfigError, match='mujoco_armature'):
        ClosedLoop(load_scenario(PAPER, ['simulator_node.plant=mujoco', 'simulator_node.mujoco_armature=[1,2]']))


def test_paper_mujoco_is_the_paper_scenario_on_the_mujoco_plant():
    paper = load_scenario(PAPER).sections
    on_mujoco = load_scenario(str(ROOT / 'config' / 'paper_mujoco.yaml')).sections
    differ = {(s, k) for s in paper for k in paper[s] if paper[s][k] != on_mujoco[s][k]}
    assert differ == {('simulator_node', 'plant'), ('simulator_node', 'mujoco_integrator')} or differ == {
        ('simulator_node', 'plant')}, differ
    assert on_mujoco['simulator_node']['plant'] == 'mujoco'
    assert on_mujoco['simulator_node']['mujoco_integrator'] == 'implicitfast'


def test_an_invalid_mujoco_gl_is_one_line_on_the_mujoco_plant_and_harmless_on_pinocchios(tmp_path):
    """mujoco refuses to import when MUJOCO_GL names no backend it has: one line naming MUJOCO_GL and exit 2 on the
    MuJoCo plant, nothing written; the Pinocchio plant never imports mujoco and runs."""
    import os
    import subprocess
    import sys

    env = {**os.environ, 'MUJOCO_GL': 'no-such-backend'}
    for config, rc in (('paper_mujoco.yaml', 2), ('paper.yaml', 0)):
        out = tmp_path / config
        proc = subprocess.run([sys.executable, '-m', 'vslam_control.cli.sim', '--config', str(ROOT / 'config' / config),
                               '--out', str(out), '--no-figures', '--quiet', '--set', 'simulator_node.duration_s=0.01'],
                              capture_output=True, text=True, env=env, timeout=300, cwd=ROOT)
        assert proc.returncode == rc, proc.stderr
        if rc:
            err = proc.stderr.strip()
            assert len(err.splitlines()) == 1 and 'MUJOCO_GL' in err and 'simulator_node.plant' in err, err
            assert not out.exists()
