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


def test_discovery_is_localhost_only_and_processes_start_without_a_shell():
    src = (ROOT / 'vslam_control' / 'cli' / 'run.py').read_text()
    assert "'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST'" in src
    assert 'shell=True' not in ''.join(p.read_text() for p in (ROOT / 'vslam_control').rglob('*.py'))
    assert 'yaml.load(' not in ''.join(p.read_text() for p in (ROOT / 'vslam_control').rglob('*.py'))
    assert Path(sys.executable).exists()
