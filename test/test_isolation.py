"""Two vslam_run at once on one machine never see each other's topics; processes start without a shell; scenario
files cannot construct Python objects."""

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
from test_pipeline import ROOT, RUN, assert_bag_complete, assert_matches_offline

# Runs while no other test of any suite on this machine runs (conftest.py): these runs judge a recorder that
# must keep up with a lockstep loop, kill times taken from it, or wall-clock behaviour.
pytestmark = pytest.mark.alone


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


def test_fastdds_profiles_keep_discovery_local_or_on_the_link(tmp_path):
    from vslam_control.cli.dds import dds_environment, fastdds_profile

    env = dds_environment(42, tmp_path / 'p.xml')
    assert env['ROS_AUTOMATIC_DISCOVERY_RANGE'] == 'LOCALHOST' and env['ROS_DOMAIN_ID'] == '42'
    assert 'interfaceWhiteList' not in fastdds_profile() and 'initialPeersList' not in fastdds_profile()
    linked = fastdds_profile('10.213.5.1', ('10.213.5.2',))
    assert '<useBuiltinTransports>false</useBuiltinTransports>' in linked      # no shared memory across the link
    assert '<address>10.213.5.1</address></interfaceWhiteList>' in linked


# Process starts seen by the audit hook while a test audits (None otherwise). A hook cannot be removed once added,
# so there is one for the whole session and it records only inside ``audited()``.
_AUDITED: list | None = None
_START_EVENTS = ('subprocess.Popen', 'os.system', 'os.exec', 'os.posix_spawn', 'os.spawn', 'os.fork', 'os.forkpty',
                 'pty.spawn')


def _audit_hook(event, args):
    if _AUDITED is not None and event in _START_EVENTS:
        _AUDITED.append((event, args))


@pytest.fixture
def audited():
    """Record every process start (audit events) of the test; restores os.environ, which vslam_run's main()
    changes in-process (its domain, discovery range, Fast DDS profile)."""
    global _AUDITED
    if not getattr(sys, '_vslam_audit_hook', False):
        sys.addaudithook(_audit_hook)
        sys._vslam_audit_hook = True
    saved = dict(os.environ)
    _AUDITED = events = []
    try:
        yield events
    finally:
        _AUDITED = None
        os.environ.clear()
        os.environ.update(saved)


def test_every_process_of_a_run_starts_without_a_shell_on_the_runs_domain(tmp_path, audited, capfd):
    """vslam_run (its main() in this process, so that every process start is audited): each node is the venv's
    python with an argv list (no shell), on the run's own domain, with localhost-only discovery."""
    from vslam_control.cli.pipeline_run import NODE_MODULES
    from vslam_control.cli.run import main

    bag = tmp_path / 'audited'
    assert main(['--duration', '0.3', '--bag', str(bag), '--no-metrics']) == 0
    err = capfd.readouterr().err
    domain = re.search(r'ROS_DOMAIN_ID=(\d+)', err).group(1)
    assert 'bag complete' in err
    assert [e for e, _ in audited if e != 'subprocess.Popen'] == []          # no os.system, exec*, spawn*, fork
    starts = [args for e, args in audited if e == 'subprocess.Popen']
    assert sys.prefix != sys.base_prefix and Path(sys.executable).parent == Path(sys.prefix) / 'bin'   # a venv
    modules = []
    for executable, argv, cwd, env in starts:
        # shell=True would make this ['/bin/sh', '-c', '<one string>'] with /bin/sh as the executable
        assert os.fspath(executable) == sys.executable, argv
        assert isinstance(argv, list) and argv[0] == sys.executable and argv[1] == '-m', argv
        assert env['ROS_DOMAIN_ID'] == domain and env['ROS_AUTOMATIC_DISCOVERY_RANGE'] == 'LOCALHOST', argv
        assert Path(env['FASTRTPS_DEFAULT_PROFILES_FILE']).name == 'fastdds_profile.xml'
        assert cwd is None
        modules.append(argv[2])
    assert sorted(modules) == sorted(NODE_MODULES[n] for n in ('simulator_node', 'landmark_node', 'observer_node',
                                                               'controller_node'))
    assert_bag_complete(bag)


_PAYLOADS = {
    'object': '!!python/object:vslam_payload.Touch {{path: {marker}}}',      # __setstate__ would create the file
    'object/apply os.system': '!!python/object/apply:os.system ["touch {marker}"]',
    'object/apply open': '!!python/object/apply:builtins.open ["{marker}", "w"]',
}


@pytest.fixture
def payload_module(tmp_path, monkeypatch):
    """An importable class whose construction from YAML (``!!python/object``) would leave a file behind."""
    (tmp_path / 'vslam_payload.py').write_text(
        'from pathlib import Path\n\n\nclass Touch:\n    def __setstate__(self, state):\n'
        '        Path(state["path"]).touch()\n')
    monkeypatch.syspath_prepend(str(tmp_path))


@pytest.mark.parametrize('kind', list(_PAYLOADS))
def test_a_scenario_file_with_a_python_tag_is_refused_and_nothing_is_constructed(tmp_path, payload_module, kind):
    from vslam_control.errors import ConfigError
    from vslam_control.scenario.schema import load_scenario

    marker = tmp_path / 'constructed'
    scn = tmp_path / 'evil.yaml'
    scn.write_text('simulator_node:\n  ros__parameters:\n    duration_s: '
                   + _PAYLOADS[kind].format(marker=marker) + '\n')
    with pytest.raises(ConfigError) as exc:
        load_scenario(scn)
    assert exc.value.param == '--config' and 'invalid YAML at line 3' in str(exc.value)
    assert '\n' not in str(exc.value)
    assert not marker.exists()


def test_vslam_run_refuses_a_python_tag_in_one_line_before_anything_starts(tmp_path, payload_module, audited, capsys):
    from vslam_control.cli.run import main

    marker, bag = tmp_path / 'constructed', tmp_path / 'never'
    scn = tmp_path / 'evil.yaml'
    scn.write_text('simulator_node:\n  ros__parameters:\n    duration_s: '
                   + _PAYLOADS['object/apply os.system'].format(marker=marker) + '\n')
    assert main(['--config', str(scn), '--bag', str(bag)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith('vslam_run: error: --config: ') and 'invalid YAML' in err
    # nor through --set, whose value is YAML too
    assert main(['--set', f'simulator_node.duration_s={_PAYLOADS["object"].format(marker=marker)}',
                 '--bag', str(bag)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and 'simulator_node.duration_s: cannot parse value' in err
    assert not marker.exists() and not bag.exists() and audited == []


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
