"""vslam_run --isolate (issue 13, part 3): a run in a private network namespace with its own /dev/shm cannot be seen
or reached by anybody else on the machine, even on its ROS_DOMAIN_ID, and still equals the offline loop."""

import os
import re
import shutil
import subprocess
import sys
import time

import pytest
from conftest import Proc
from test_pipeline import ROOT, RUN, assert_bag_complete, assert_matches_offline

# Runs while no other test of any suite on this machine runs (conftest.py): these runs judge a recorder that
# must keep up with a lockstep loop, kill times taken from it, or wall-clock behaviour.
pytestmark = pytest.mark.alone

ISOLATED = 'isolated (private network namespace'
NOT_ISOLATED = 'vslam_run: not isolated: '
DURATION = 2.0


def _probe_in_a_fresh_process(*prefix: str) -> subprocess.CompletedProcess:
    """isolate.probe() in a new single-threaded process (this one has threads, which a user namespace refuses)."""
    return subprocess.run([*prefix, sys.executable, '-c',
                           'from vslam_control.cli.isolate import probe; print(probe()[1] or "")'],
                          capture_output=True, text=True, timeout=60, cwd=ROOT)


@pytest.fixture(scope='module')
def can_isolate():
    proc = _probe_in_a_fresh_process()
    assert proc.returncode == 0, proc.stderr
    if proc.stdout.strip():
        pytest.skip(f'this machine cannot create the namespaces: {proc.stdout.strip()}')


def _domain(proc: Proc) -> int:
    return int(re.search(r'ROS_DOMAIN_ID=(\d+)', proc.wait_for_line('ROS_DOMAIN_ID=')).group(1))


class Outsider:
    """What another process on the machine can do with a run's printed ROS_DOMAIN_ID: an rclpy node in this (the
    test's) process on that domain, with the run's discovery settings, that lists the graph and either publishes
    torques on /effort_command with the run's QoS (``attack``) or listens to them (only one of the two: a node's own
    subscription would match its own publisher)."""

    def __init__(self, domain: int, attack: bool):
        import rclpy
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.node import Node
        from rclpy.qos import qos_profile_sensor_data

        from vslam_control.contract import messages
        from vslam_control.contract.topics import BY_NAME
        from vslam_control.ros.qos import topic_qos

        self.ctx = Context()
        rclpy.init(context=self.ctx, domain_id=domain)
        self.node = Node('outsider', context=self.ctx)
        msg_type = messages.msg_class(BY_NAME['/effort_command'].msgtype.rsplit('/', 1)[-1])
        self.heard = 0
        if attack:
            self.pub = self.node.create_publisher(msg_type, '/effort_command', topic_qos('/effort_command'))
            self.bogus = msg_type(name=[f'joint{i}' for i in range(1, 7)], effort=[50.0] * 6)
            self.sub = None
        else:                       # best effort, depth 1: it must not slow the run down
            self.sub = self.node.create_subscription(msg_type, '/effort_command', self._heard, qos_profile_sensor_data)
            self.pub = None
        self.ex = SingleThreadedExecutor(context=self.ctx)
        self.ex.add_node(self.node)
        self.topics: set[str] = set()
        self.nodes: set[str] = set()
        self.max_matched = 0              # subscriptions its publisher matched, or publishers its subscription did
        self.max_publishers = self.max_subscribers = 0      # on /effort_command in the graph, its own included
        self.polls = self.published = 0
        self._next = 0.0

    def _heard(self, _msg) -> None:
        self.heard += 1

    def poll(self) -> None:
        """Take what came in; every 20 ms look at the graph (and publish): cheap enough not to slow the runs."""
        self.ex.spin_once(timeout_sec=0.01)
        if time.monotonic() < self._next:
            return
        self._next = time.monotonic() + 0.02
        self.topics |= {name for name, _ in self.node.get_topic_names_and_types()}
        self.nodes |= {name for name in self.node.get_node_names() if name != 'outsider'}
        matched = self.pub.get_subscription_count() if self.pub else self.sub.get_publisher_count()
        self.max_matched = max(self.max_matched, matched)
        self.max_publishers = max(self.max_publishers, self.node.count_publishers('/effort_command'))
        self.max_subscribers = max(self.max_subscribers, self.node.count_subscribers('/effort_command'))
        if self.pub is not None:
            self.bogus.header.stamp.nanosec = self.published % 1000 * 1000000
            self.pub.publish(self.bogus)
            self.published += 1
        self.polls += 1

    def close(self) -> None:
        import rclpy

        self.ex.shutdown()
        self.node.destroy_node()
        rclpy.shutdown(context=self.ctx)


def _children(pid: int) -> list[int]:
    out = []
    for d in os.listdir('/proc'):
        if d.isdigit():
            try:
                with open(f'/proc/{d}/stat') as fh:
                    if int(fh.read().rsplit(')', 1)[1].split()[1]) == pid:
                        out.append(int(d))
            except (OSError, ValueError, IndexError):
                continue
    return out


def _where(pid: int) -> dict:
    """Network and mount namespace of a process, the device of the /dev/shm it sees, and what that holds."""
    shm = f'/proc/{pid}/root/dev/shm'
    with open(f'/proc/{pid}/cmdline', 'rb') as fh:
        cmd = fh.read().replace(b'\0', b' ').decode()
    return {'cmd': cmd, 'net': os.readlink(f'/proc/{pid}/ns/net'), 'mnt': os.readlink(f'/proc/{pid}/ns/mnt'),
            'shm_dev': os.stat(shm).st_dev, 'shm_files': sorted(os.listdir(shm))}


@pytest.fixture(scope='module')
def runs(can_isolate, tmp_path_factory):
    """An isolated run and a plain one (the control) at the same time, each watched by an outsider on its domain from
    its ROS_DOMAIN_ID line until it ends; the outsider of the isolated run publishes torques all along. While the
    isolated run steps, where each of its processes lives is recorded."""
    from vslam_control.cli.dds import fastdds_profile

    tmp = tmp_path_factory.mktemp('isolate')
    bags = {'isolated': tmp / 'isolated', 'plain': tmp / 'plain'}
    flags = {'isolated': '--isolate', 'plain': '--no-isolate'}
    procs = {k: Proc([*RUN, flags[k], '--duration', str(DURATION), '--bag', str(bag), '--no-metrics'], cwd=ROOT)
             for k, bag in bags.items()}
    outsiders: dict[str, Outsider] = {}
    where: dict[int, dict] = {}
    try:
        domains = {k: _domain(p) for k, p in procs.items()}
        profile = tmp / 'fastdds_profile.xml'
        profile.write_text(fastdds_profile())
        with pytest.MonkeyPatch.context() as mp:          # the discovery settings of the runs
            mp.setenv('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
            mp.setenv('FASTRTPS_DEFAULT_PROFILES_FILE', str(profile))
            mp.delenv('ROS_LOCALHOST_ONLY', raising=False)
            outsiders = {k: Outsider(d, attack=k == 'isolated') for k, d in domains.items()}
        iso = procs['isolated']
        while any(p.poll() is None for p in procs.values()):
            for k, outsider in outsiders.items():
                if procs[k].poll() is None:
                    outsider.poll()
            if not where and iso.poll() is None and 'simulated ' in iso.text():    # stepping: every node is up
                try:
                    where = {pid: _where(pid) for pid in [iso.pid, *_children(iso.pid)]}
                except OSError:
                    where = {}                        # raced with the end of the run; asserted on below
        outs = {k: p.communicate(timeout=60) for k, p in procs.items()}
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.kill()
        for outsider in outsiders.values():
            outsider.close()
    for k, p in procs.items():
        assert p.returncode == 0, f'{k}: {outs[k][1]}'
    return {'bags': bags, 'stderr': {k: err for k, (_, err) in outs.items()}, 'outsiders': outsiders,
            'where': where, 'pid': procs['isolated'].pid}


def _run_topics() -> set[str]:
    from vslam_control.contract.topics import topics_for

    return {t.name for t in topics_for('ideal')}


def test_an_outsider_on_the_domain_sees_none_of_an_isolated_run_and_cannot_publish_into_it(runs):
    o = runs['outsiders']['isolated']
    assert ISOLATED in runs['stderr']['isolated'] and NOT_ISOLATED not in runs['stderr']['isolated']
    assert o.polls > 50 and o.published > 50
    assert o.nodes == set()
    assert o.topics & (_run_topics() - {'/effort_command'}) == set()      # its own /effort_command aside
    assert o.topics <= {'/effort_command', '/rosout', '/parameter_events'}          # nothing but its own
    assert o.max_matched == 0 and o.max_publishers == 1 and o.max_subscribers == 0


def test_the_control_an_outsider_sees_a_plain_run_hears_its_torques_and_could_publish_into_it(runs):
    """Without this the test above could pass vacuously (an outsider that sees nothing at all). This outsider only
    listens: its publisher would be an intrusion, which the run reports and stops on (ros/intrusion.py)."""
    o = runs['outsiders']['plain']
    assert ISOLATED not in runs['stderr']['plain'] and NOT_ISOLATED not in runs['stderr']['plain']
    assert {'simulator_node', 'landmark_node', 'observer_node', 'controller_node'} <= o.nodes
    assert {'/joint_states', '/vslam/pose', '/ee_twist', '/clock'} <= o.topics
    assert o.max_matched >= 1 and o.heard > 0                     # matched with the controller, heard its torques
    assert o.max_subscribers >= 3         # the simulator and the recorder besides itself: a publisher would reach them


def test_every_process_of_an_isolated_run_is_in_its_namespaces_with_shared_memory_of_its_own(runs):
    from vslam_control.cli.pipeline_run import NODE_MODULES

    where = runs['where']
    assert where, 'the isolated run ended before it was seen stepping'
    me = _where(os.getpid())
    run = where[runs['pid']]
    assert sorted(w['cmd'].split()[2] for pid, w in where.items() if pid != runs['pid']) == sorted(
        NODE_MODULES[n] for n in ('simulator_node', 'landmark_node', 'observer_node', 'controller_node'))
    for w in where.values():
        assert (w['net'], w['mnt'], w['shm_dev']) == (run['net'], run['mnt'], run['shm_dev']), w['cmd']
    assert run['net'] != me['net'] and run['mnt'] != me['mnt'] and run['shm_dev'] != me['shm_dev']
    # Fast DDS still uses shared memory inside (its segments are files there), and none of them is out here.
    segments = [f for f in run['shm_files'] if f.startswith('fastrtps_') and not f.startswith('fastrtps_port')]
    assert segments, run['shm_files']
    assert set(segments).isdisjoint(os.listdir('/dev/shm'))


def test_an_isolated_run_equals_the_offline_loop_and_its_metrics_the_plain_runs(runs):
    from vslam_control.recording.bag_replay import read_run_log
    from vslam_control.recording.metrics import compute_metrics

    bags = runs['bags']
    assert_bag_complete(bags['isolated'])            # ... although the outsider published torques all along
    assert_matches_offline(bags['isolated'], DURATION)            # every sample to 1e-9

    def flat(d, prefix=''):
        for k, v in d.items():
            yield from flat(v, f'{prefix}{k}.') if isinstance(v, dict) else [(prefix + k, v)]

    a, b = (dict(flat(compute_metrics(read_run_log(bags[k])[0]))) for k in ('isolated', 'plain'))
    assert a.keys() == b.keys() and len(a) > 10
    for k in a:
        if isinstance(a[k], float):
            assert abs(a[k] - b[k]) <= 1e-9, k
        else:
            assert a[k] == b[k], k


def _isolated_harness(*prefix: str, isolate: str = 'None', netns: bool = False, threads: bool = False,
                      **env: str) -> subprocess.CompletedProcess:
    """isolate.run_isolated() as main() calls it, in a new process, around a body that prints a start line and
    where it runs (network namespace, /dev/shm device, uid, interfaces, marker, pid) instead of a whole run.
    ``threads``: import numpy first, which starts its BLAS threads, as vslam_run has them when main() runs."""
    code = f"""
import os, socket, sys
{'import numpy' if threads else ''}
from argparse import Namespace
from vslam_control.cli.common import run_tool
from vslam_control.cli.isolate import run_isolated

if 'VSLAM_ISOLATED' not in os.environ:
    print('started', os.getpid(), len(os.listdir('/proc/self/task')), flush=True)

def body(tag, note):
    if note:
        print(note, file=sys.stderr)
    print(f'vslam_run: paper, lockstep, ROS_DOMAIN_ID=7{{tag}}, recording to bags/x', file=sys.stderr)
    print(os.readlink('/proc/self/ns/net'), os.stat('/dev/shm').st_dev, os.getuid(),
          ','.join(n for _, n in socket.if_nameindex()), os.environ.get('VSLAM_ISOLATED'), os.getpid())
    return 0

sys.exit(run_tool('vslam_run', lambda: run_isolated(Namespace(isolate={isolate}, netns={netns}), body)))
"""
    return subprocess.run([*prefix, sys.executable, '-c', code], capture_output=True, text=True, timeout=60,
                          cwd=ROOT, env={**os.environ, 'PYTHONPATH': str(ROOT), **env})


START = 'vslam_run: paper, lockstep, ROS_DOMAIN_ID=7, recording to bags/x'
TAGGED = ('vslam_run: paper, lockstep, ROS_DOMAIN_ID=7, isolated (private network namespace, own /dev/shm), '
          'recording to bags/x')


def _where_the_body_ran(proc: subprocess.CompletedProcess, threads: bool) -> tuple[str, str, str]:
    """(network namespace, uid, pid) of the harness's body; checks lo only, a /dev/shm of its own, the marker, and
    that the body ran in the process that started (same pid, with or without a re-exec)."""
    assert proc.returncode == 0, proc.stderr
    started, (net, shm_dev, uid, interfaces, marker, pid) = proc.stdout.splitlines()[0], proc.stdout.split()[3:]
    assert started.split()[1] == pid and (int(started.split()[2]) > 1) == threads
    assert int(shm_dev) != os.stat('/dev/shm').st_dev and interfaces == 'lo' and marker == net
    return net, uid, pid


def test_the_default_is_isolated_with_lo_only_and_says_so_on_the_start_line(can_isolate):
    proc = _isolated_harness(threads=True)             # as root: unshare in the process itself, threads or not
    net, _, _ = _where_the_body_ran(proc, threads=True)
    assert net != os.readlink('/proc/self/ns/net') and proc.stderr.splitlines() == [TAGGED]
    proc = _isolated_harness(isolate='False')
    assert proc.stdout.split()[3] == os.readlink('/proc/self/ns/net') and proc.stderr.splitlines() == [START]


def test_without_root_a_user_namespace_isolates_as_the_same_uid(can_isolate):
    """Unprivileged (nobody, keeping only the right to read this root-owned venv): a user namespace with the uid
    mapped onto itself."""
    if os.geteuid() != 0 or shutil.which('setpriv') is None:
        pytest.skip('needs root and setpriv (util-linux) to become another user')
    prefix = ['setpriv', '--reuid=65534', '--regid=65534', '--clear-groups', '--inh-caps=+dac_override',
              '--ambient-caps=+dac_override', 'env', 'HOME=/tmp']
    proc = _probe_in_a_fresh_process(*prefix)
    if proc.returncode != 0 or proc.stdout.strip():
        pytest.skip(f'no unprivileged user namespaces here: {proc.stdout.strip() or proc.stderr[-300:]}')
    proc = _isolated_harness(*prefix)
    net, uid, _ = _where_the_body_ran(proc, threads=False)
    assert net != os.readlink('/proc/self/ns/net') and uid == '65534' and proc.stderr.splitlines() == [TAGGED]


def test_a_process_with_threads_executes_itself_again_to_enter_a_user_namespace(can_isolate, tmp_path):
    """The kernel makes user namespaces for single-threaded processes only, and vslam_run has threads (numpy's) when
    main() runs: it executes itself again, same pid and command line, through a stage that enters them. (The
    unprivileged way, taken as root here: a re-executed nobody could not read this root-owned Python.)"""
    from vslam_control.cli.isolate import VIA_USERNS

    proc = _isolated_harness(threads=True, **{VIA_USERNS: '1'})
    net, uid, _ = _where_the_body_ran(proc, threads=True)
    assert net != os.readlink('/proc/self/ns/net') and uid == str(os.getuid()) and proc.stderr.splitlines() == [
        TAGGED]
    # vslam_run itself: the re-executed command line reaches main() again and stops at its bad parameter, one line
    bag = tmp_path / 'never'
    proc = subprocess.run([*RUN, '--isolate', '--set', 'observer.k_o=-1', '--bag', str(bag)], cwd=ROOT,
                          capture_output=True, text=True, timeout=120, env={**os.environ, VIA_USERNS: '1'})
    assert proc.returncode == 2 and len(proc.stderr.strip().splitlines()) == 1, proc.stderr
    assert 'observer_node.k_o' in proc.stderr and not bag.exists()


NO_CAPS = ['setpriv', '--bounding-set=-all', '--inh-caps=-all']      # root without capabilities: no namespaces


def test_where_namespaces_cannot_be_made_the_default_warns_once_with_the_start_line_and_isolate_exits_2(tmp_path):
    if os.geteuid() != 0 or shutil.which('setpriv') is None:
        pytest.skip('needs root and setpriv (util-linux) to take the capabilities away')
    proc = _probe_in_a_fresh_process(*NO_CAPS)
    assert proc.returncode == 0 and proc.stdout.strip(), (proc.stdout, proc.stderr)
    reason = proc.stdout.strip()
    assert 'unshare(CLONE_NEWNET) not permitted' in reason, reason
    proc = _isolated_harness(*NO_CAPS, threads=True)
    assert proc.returncode == 0 and proc.stdout.split()[3] == os.readlink('/proc/self/ns/net'), proc.stderr
    assert proc.stderr.splitlines() == [f'{NOT_ISOLATED}{reason}', START]
    bag = tmp_path / 'never'
    proc = subprocess.run([*NO_CAPS, *RUN, '--isolate', '--duration', '0.1', '--bag', str(bag)], cwd=ROOT,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and proc.stderr.splitlines() == [f'vslam_run: error: --isolate: {reason}']
    assert not bag.exists()


def test_netns_implies_no_isolation_with_a_note_and_isolate_netns_is_refused(tmp_path):
    """--netns keeps the machine's network namespace (its veth link, ip netns); that a --netns run still works,
    with its simulator in this namespace, is test_isolation.py::test_loop_closes_across_a_veth_link_between_...,
    which runs with the default."""
    proc = _isolated_harness(netns=True)
    assert proc.returncode == 0 and proc.stdout.split()[3] == os.readlink('/proc/self/ns/net'), proc.stderr
    note, start = proc.stderr.splitlines()
    assert note.startswith(NOT_ISOLATED) and '--netns' in note and start == START
    bag = tmp_path / 'never'
    proc = subprocess.run([*RUN, '--isolate', '--netns', '--bag', str(bag)], cwd=ROOT, capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 2 and len(proc.stderr.strip().splitlines()) == 1, proc.stderr
    assert proc.stderr.startswith('vslam_run: error: --isolate: cannot be combined with --netns')
    assert not bag.exists()


def test_main_called_from_python_never_moves_the_caller_unasked(tmp_path, capsys):
    from vslam_control.cli.isolate import MARKER
    from vslam_control.cli.run import main

    here = os.readlink('/proc/self/ns/net'), os.readlink('/proc/self/ns/mnt')
    existing = tmp_path / 'exists'
    existing.mkdir()
    assert main(['--bag', str(existing), '--duration', '0.1']) == 2
    assert capsys.readouterr().err.strip().splitlines() == [
        f'vslam_run: error: --bag: {existing} exists already; not overwriting a recording']
    assert (os.readlink('/proc/self/ns/net'), os.readlink('/proc/self/ns/mnt')) == here
    assert MARKER not in os.environ
