"""Two vslam_run at once on one machine never see each other's topics."""

import re
import subprocess
import sys
from pathlib import Path

from test_pipeline import ROOT, RUN, assert_bag_complete, assert_matches_offline


def test_two_runs_at_once_are_isolated(tmp_path):
    bags = [tmp_path / 'a', tmp_path / 'b']
    procs = [subprocess.Popen([*RUN, '--composed', '--duration', '1.0', '--bag', str(b), '--no-metrics'], cwd=ROOT,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for b in bags]
    outs = [p.communicate(timeout=240) for p in procs]
    for p, (_, err) in zip(procs, outs):
        assert p.returncode == 0, err
    domains = [re.search(r'ROS_DOMAIN_ID=(\d+)', err).group(1) for _, err in outs]
    assert domains[0] != domains[1]
    for b in bags:
        # any cross-talk would add messages or break the lockstep equality with the offline loop
        assert_bag_complete(b)
        assert_matches_offline(b, 1.0)


def test_discovery_is_localhost_only_and_processes_start_without_a_shell(tmp_path):
    from vslam_control.cli.run import dds_environment, fastdds_profile

    env = dds_environment(42, tmp_path / 'p.xml')
    assert env['ROS_AUTOMATIC_DISCOVERY_RANGE'] == 'LOCALHOST' and env['ROS_DOMAIN_ID'] == '42'
    assert 'interfaceWhiteList' not in fastdds_profile() and 'initialPeersList' not in fastdds_profile()
    linked = fastdds_profile('10.213.5.1', ('10.213.5.2',))
    assert '<useBuiltinTransports>false</useBuiltinTransports>' in linked      # no shared memory across the link
    assert '<address>10.213.5.1</address></interfaceWhiteList>' in linked
    src = ''.join(p.read_text() for p in (ROOT / 'vslam_control').rglob('*.py'))
    assert 'shell=True' not in src and 'yaml.load(' not in src and 'os.system(' not in src
    assert Path(sys.executable).exists()


def _can_make_namespaces() -> str | None:
    """None if network namespaces can be created here, else the reason."""
    import os
    import shutil

    if shutil.which('ip') is None:
        return "no 'ip' command (iproute2)"
    if os.geteuid() != 0:
        return 'network namespaces need root (CAP_NET_ADMIN)'
    name = f'vslam_probe_{os.getpid()}'
    proc = subprocess.run(['ip', 'netns', 'add', name], capture_output=True, text=True)
    if proc.returncode != 0:
        return f'cannot create a network namespace: {proc.stderr.strip()}'
    subprocess.run(['ip', 'netns', 'del', name], capture_output=True)
    return None


def test_loop_closes_across_a_veth_link_between_network_namespaces(tmp_path):
    """Observer and controller in their own network namespace (a second host): lockstep still equals offline."""
    import json

    import pytest

    reason = _can_make_namespaces()
    if reason:
        pytest.skip(reason)
    bag = tmp_path / 'split'
    proc = subprocess.run([*RUN, '--netns', '--duration', '1.0', '--bag', str(bag), '--no-metrics'], cwd=ROOT,
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    report = json.loads((bag / 'vslam_run_report.json').read_text())
    spaces = report['network_namespaces']
    here = subprocess.run(['readlink', '/proc/self/ns/net'], capture_output=True, text=True).stdout.strip()
    assert spaces['simulator_node'] == spaces['landmark_node'] == here
    assert spaces['observer_node'] == spaces['controller_node'] != here
    # Every step sends at least the twist and joint state to the far side and the torque back.
    assert report['link']['rx_packets'] + report['link']['tx_packets'] >= 3 * 1000
    assert_bag_complete(bag)
    assert_matches_offline(bag, 1.0)
    leftover = subprocess.run(['ip', 'netns', 'list'], capture_output=True, text=True).stdout
    assert report['link']['namespace'] not in leftover                  # torn down


def test_netns_errors_are_one_line_and_leave_nothing(tmp_path):
    import os

    fake = tmp_path / 'bin'
    fake.mkdir()
    (fake / 'ip').write_text('#!/bin/sh\necho "mount --make-shared /run/netns failed: Operation not permitted" >&2\n'
                             'exit 1\n')
    (fake / 'ip').chmod(0o755)
    env = {**os.environ, 'PATH': f"{fake}:{os.environ['PATH']}"}
    bag = tmp_path / 'never'
    proc = subprocess.run([*RUN, '--netns', '--duration', '0.1', '--bag', str(bag)], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and len(proc.stderr.strip().splitlines()) == 1, proc.stderr
    assert '--netns' in proc.stderr and 'Operation not permitted' in proc.stderr
    assert not bag.exists()
    proc = subprocess.run([*RUN, '--netns', '--composed', '--bag', str(bag)], cwd=ROOT, capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 2 and 'not --composed' in proc.stderr and not bag.exists()
