"""``vslam_run``: start the whole ROS 2 pipeline, record it to a rosbag2 (MCAP), print the replay's metrics.

The four nodes run as separate processes (or composed in one with ``--composed``), isolated on a free random
ROS_DOMAIN_ID with localhost-only discovery and a fast-discovery Fast DDS profile. The recorder runs in this
process. The simulator starts stepping only once the whole graph (and the recorder) is connected.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import fcntl
import os
import random
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import yaml

from vslam_control.cli.common import run_tool
from vslam_control.errors import ConfigError
from vslam_control.scenario.schema import BORROWED, SHARED, copy_value, load_scenario, trusted_publishers

NODE_MODULES = {
    'simulator_node': 'vslam_control.ros.simulator_node',
    'landmark_node': 'vslam_control.ros.landmark_node',
    'camera_node': 'vslam_control.ros.camera_node',
    'marker_detector_node': 'vslam_control.ros.marker_detector_node',
    'observer_node': 'vslam_control.ros.observer_node',
    'controller_node': 'vslam_control.ros.controller_node',
}
IMAGE_TOPICS = ('/camera/image_raw', '/camera/detections')
COMPOSED_MODULE = 'vslam_control.ros.composed'
REMOTE_NODES = ('observer_node', 'controller_node')     # the compute host of --netns
DOMAIN_LOCK_DIR = Path(tempfile.gettempdir()) / 'vslam_control_domains'

def fastdds_profile(own_ip: str | None = None, peers: tuple[str, ...] = ()) -> str:
    """The Fast DDS participant profile of the run: fast discovery announcements.

    With ``own_ip`` (``--netns``) the participant talks UDPv4 on that address only, with no shared-memory
    transport (which would bypass the link between the namespaces), and discovers by unicast to ``peers``.
    """
    transports = link = peer_list = ''
    if own_ip is not None:
        transports = f"""
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>vslam_link</transport_id>
      <type>UDPv4</type>
      <interfaceWhiteList><address>{own_ip}</address></interfaceWhiteList>
    </transport_descriptor>
  </transport_descriptors>"""
        link = """
      <userTransports><transport_id>vslam_link</transport_id></userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>"""
        locators = ''.join(f'<locator><udpv4><address>{a}</address></udpv4></locator>' for a in (own_ip, *peers))
        peer_list = f"""
        <initialPeersList>{locators}</initialPeersList>"""
    return f"""<?xml version="1.0" encoding="UTF-8" ?>
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">{transports}
  <participant profile_name="vslam_run" is_default_profile="true">
    <rtps>{link}
      <builtin>{peer_list}
        <discovery_config>
          <initialAnnouncements>
            <count>20</count>
            <period><sec>0</sec><nanosec>100000000</nanosec></period>
          </initialAnnouncements>
          <leaseDuration><sec>3</sec><nanosec>0</nanosec></leaseDuration>
          <leaseAnnouncement><sec>0</sec><nanosec>500000000</nanosec></leaseAnnouncement>
        </discovery_config>
      </builtin>
    </rtps>
  </participant>
</profiles>
"""


def dds_environment(domain: int, profile: Path, across_link: bool = False) -> dict[str, str]:
    """Environment of every process of a run: its own domain, discovery on localhost only by default.

    Across the ``--netns`` link the range must include the link's subnet; the profiles still keep DDS on the link
    addresses, which exist only between the two namespaces.
    """
    return {'ROS_DOMAIN_ID': str(domain), 'ROS_AUTOMATIC_DISCOVERY_RANGE': 'SUBNET' if across_link else 'LOCALHOST',
            'FASTRTPS_DEFAULT_PROFILES_FILE': str(profile)}


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog='vslam_run', description=__doc__)
    ap.add_argument('--config', default='paper.yaml', help='scenario parameter file (default: config/paper.yaml)')
    ap.add_argument('--bag', default=None, help='bag directory to record into (default: bags/<scenario>_<time>)')
    ap.add_argument('--duration', type=float, default=None, help='simulated seconds (default: the scenario)')
    ap.add_argument('--mode', choices=('lockstep', 'realtime'), default='lockstep')
    ap.add_argument('--composed', action='store_true', help='run the nodes in one process on one executor')
    ap.add_argument('--sensor', choices=('ideal', 'camera'), default=None,
                    help='landmark sensor (default: the scenario\'s /**.sensor): ideal (landmark_node) or camera '
                         '(camera_node renders images, marker_detector_node measures the markers)')
    ap.add_argument('--image-every', type=int, default=1, metavar='K',
                    help='record every K-th image of /camera/image_raw and /camera/detections (default: all)')
    ap.add_argument('--tf-every', type=int, default=10, metavar='K',
                    help='derived /tf in the bag every K-th control step (default 10: 100 Hz at 1 kHz)')
    ap.add_argument('--path-rate', type=float, default=10.0, metavar='HZ',
                    help='samples per second of the derived paths, map markers and /evaluation/errors (default 10)')
    ap.add_argument('--no-viz', action='store_true',
                    help='record the pipeline topics only: no derived robot description, TF, markers or paths')
    ap.add_argument('--set', dest='overrides', action='append', default=[], metavar='SECTION.KEY=VALUE',
                    help='override a parameter (repeatable), as for vslam_sim')
    ap.add_argument('--stall-timeout', type=float, default=60.0,
                    help='give up when simulated time does not advance for this many wall seconds')
    ap.add_argument('--no-metrics', action='store_true', help='skip the replay metrics at the end')
    ap.add_argument('--kill', action='append', default=[], metavar='NODE@T',
                    help='fault injection: SIGKILL NODE when simulated time reaches T s (separate processes only)')
    ap.add_argument('--restart', action='append', default=[], metavar='NODE',
                    help='supervision: start NODE again whenever it dies (reported, not fatal)')
    ap.add_argument('--restart-set', action='append', default=[], metavar='NODE.PARAM=VALUE',
                    help='parameter overrides for restarted nodes, e.g. observer_node.initial_position=[4,1,0]')
    ap.add_argument('--node-set', action='append', default=[], metavar='NODE.PARAM=VALUE',
                    help="a parameter for one node's process only, as a launch file's per-node parameters; not "
                         "checked by vslam_run but by the node when it is configured (a node that refuses it is "
                         'named with its reason, exit 2)')
    ap.add_argument('--netns', action='store_true',
                    help='two-host rehearsal: run observer_node and controller_node in a new network namespace '
                         'joined to this one by a veth pair, all DDS traffic between them over that link (root)')
    ap.add_argument('--isolate', action=argparse.BooleanOptionalAction, default=None,
                    help='run everything in a private network namespace (lo only) with its own /dev/shm, so that no '
                         'process outside the run can discover or publish into it (default: isolated where the '
                         'machine allows it, else one warning; not with --netns). See cli/isolate.py')
    return ap


def _parse_faults(args, nodes: tuple[str, ...]) -> tuple[list[tuple[str, float]], set[str], dict[str, list[str]]]:
    kills = []
    for text in args.kill:
        name, _, t = text.partition('@')
        try:
            kills.append((name, float(t)))
        except ValueError:
            raise ConfigError('--kill', f"expected NODE@SECONDS (got '{text}')") from None
    nodes = set(nodes)
    for name in [k for k, _ in kills] + list(args.restart):
        if name not in nodes:
            raise ConfigError('--kill/--restart', f"unknown node '{name}' (known: {', '.join(sorted(nodes))})")
    if (kills or args.restart) and args.composed:
        raise ConfigError('--composed', 'cannot kill or restart single nodes of a composed run')
    return kills, set(args.restart), _node_parameters(args.restart_set, nodes, '--restart-set')


def _node_parameters(texts: list[str], nodes, option: str) -> dict[str, list[str]]:
    """NODE.PARAM=VALUE items → per-node ``-p NODE:PARAM:=VALUE`` arguments (validated by the node itself)."""
    extra: dict[str, list[str]] = {}
    for text in texts:
        lhs, eq, rhs = text.partition('=')
        node, dot, param = lhs.partition('.')
        if not (eq and dot) or node not in nodes:
            raise ConfigError(option, f"expected NODE.PARAM=VALUE with NODE one of {', '.join(sorted(nodes))} "
                                      f"(got '{text}')")
        try:
            value = yaml.safe_load(rhs)
        except yaml.YAMLError as exc:
            raise ConfigError(option, f"cannot parse value {rhs!r}: {exc.__class__.__name__}") from None
        extra.setdefault(node, []).extend(['-p', f'{node}:{param}:={_ros_value(value)}'])
    return extra


def _ros_value(v) -> str:
    if isinstance(v, list):
        return '[' + ', '.join(_ros_value(x) for x in v) + ']'
    if isinstance(v, bool):
        return 'true' if v else 'false'
    if isinstance(v, (int, float)):
        return repr(float(v)) if isinstance(v, float) else str(v)
    return str(v)


class DomainLock:
    """A free ROS_DOMAIN_ID, held with an advisory lock so that concurrent runs never share one."""

    def __init__(self, rng: random.Random | None = None):
        DOMAIN_LOCK_DIR.mkdir(parents=True, exist_ok=True)
        rng = rng or random.SystemRandom()
        candidates = list(range(1, 233))          # 233+ fail in Fast DDS ("port number is too high")
        rng.shuffle(candidates)
        for d in candidates:
            fh = open(DOMAIN_LOCK_DIR / f'{d}.lock', 'w')
            try:
                fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                fh.close()
                continue
            self.domain, self._fh = d, fh
            return
        raise ConfigError('ROS_DOMAIN_ID', 'no free domain id in 1..232')

    def release(self) -> None:
        self._fh.close()


def write_params(scn, mode: str, path: Path, report_dir: Path) -> None:
    """The validated scenario as a ROS 2 parameter file: absolute robot path, mode, reports, no empty lists."""
    params = scn.to_ros_params()
    for node, sources in BORROWED.items():
        for section, keys in sources.items():
            params[node]['ros__parameters'].update({k: copy_value(scn.sections[section][k]) for k in keys})
    shared = params[SHARED]['ros__parameters']
    shared['robot_file'] = str(scn.resolve(shared['robot_file']).resolve())
    for section, body in params.items():
        values = body['ros__parameters']
        for key in [k for k, v in values.items() if isinstance(v, list) and not v]:
            del values[key]                          # rcl cannot type an empty list; the schema default applies
        if section != SHARED:
            values['mode'] = mode
            values['report_file'] = str(report_dir / f'{section}.json')
    params['simulator_node']['ros__parameters']['expected_recorders'] = 1
    path.write_text(yaml.safe_dump(params, sort_keys=False))


class Supervisor:
    """Starts, watches and stops the node processes (no shell)."""

    def __init__(self, names_and_cmds: list[tuple[str, list[str]]], env: dict, log_dir: Path,
                 node_envs: dict[str, dict] | None = None):
        self.procs: dict[str, subprocess.Popen] = {}
        self.logs: dict[str, Path] = {}
        self.cmds = dict(names_and_cmds)
        self.env = env
        self.node_envs = node_envs or {}
        self.restarts: dict[str, int] = {}
        for name, cmd in names_and_cmds:
            self.logs[name] = log_dir / f'{name}.log'
            self._start(name, cmd)

    def _start(self, name: str, cmd: list[str]) -> None:
        self.procs[name] = subprocess.Popen(cmd, env=self.node_envs.get(name, self.env), stdin=subprocess.DEVNULL,
                                            stdout=self.logs[name].open('a'), stderr=subprocess.STDOUT,
                                            start_new_session=True, preexec_fn=_die_with_parent)

    def kill(self, name: str) -> None:
        p = self.procs[name]
        if p.poll() is None:
            p.kill()
            p.wait()

    def restart(self, name: str, extra: list[str]) -> None:
        self.restarts[name] = self.restarts.get(name, 0) + 1
        self._start(name, self.cmds[name] + extra)

    def exited(self) -> dict[str, int]:
        return {n: p.returncode for n, p in self.procs.items() if p.poll() is not None}

    def stop(self, idle, timeout: float = 8.0) -> None:
        """SIGINT, then SIGTERM, then SIGKILL: clean shutdown first. ``idle()`` runs while waiting (the recorder
        keeps recording what the nodes publish on their way out)."""
        for sig, wait in ((signal.SIGINT, timeout), (signal.SIGTERM, 3.0), (signal.SIGKILL, 2.0)):
            alive = [p for p in self.procs.values() if p.poll() is None]
            if not alive:
                return
            for p in alive:
                try:
                    p.send_signal(sig)
                except ProcessLookupError:
                    pass
            deadline = time.monotonic() + wait
            while time.monotonic() < deadline and any(p.poll() is None for p in alive):
                idle()

    def tail(self, name: str, lines: int = 5) -> str:
        try:
            text = self.logs[name].read_text().strip().splitlines()
        except OSError:
            return ''
        return ' | '.join(text[-lines:])


def _die_with_parent() -> None:
    """In the child, before exec: get SIGTERM if vslam_run itself dies (even by SIGKILL), so no node is orphaned."""
    import ctypes

    try:
        ctypes.CDLL('libc.so.6', use_errno=True).prctl(1, signal.SIGTERM)     # PR_SET_PDEATHSIG
    except OSError:
        pass


class IntrusionMonitor:
    """vslam_run's own watch on the run's graph (every single-writer topic of the table, and /diagnostics), and the
    intrusions the nodes report on /diagnostics (ros/intrusion.py). The recorder node is its graph view."""

    def __init__(self, recorder, scn, sensor: str, sim_time_s):
        from vslam_control.contract.topics import allowed_publishers, topics_for
        from vslam_control.ros.intrusion import PublisherWatch

        self.enabled = bool(scn.value(SHARED, 'intrusion_detection'))
        self.grace_s = float(scn.value(SHARED, 'duplicate_publisher_grace_s'))
        trusted = trusted_publishers(scn)
        allowed = {t.name: frozenset('/' + n for n in allowed_publishers(t, sensor)) | trusted.get(t.name, frozenset())
                   for t in topics_for(sensor, scn.value(SHARED, 'command_interface'))}
        self.sim_time_s = sim_time_s
        self.found: list[str] = []                        # one line per intrusion, in the order seen
        self.first_seen_s: dict[tuple[str, str], float] = {}
        self.watch = PublisherWatch(recorder, allowed, self.grace_s, self._found_by_graph)
        self._next = 0.0

    def _found_by_graph(self, intrusion) -> None:
        self.first_seen_s.setdefault((intrusion.topic, intrusion.publisher), self.sim_time_s())
        self._add(f'{intrusion.describe()} (seen by vslam_run)')

    def _add(self, line: str) -> None:
        if line not in self.found:
            self.found.append(line)
            print(f'\nvslam_run: intrusion: {line}', file=sys.stderr)

    def on_diagnostics(self, raw: bytes) -> None:
        """A node's report on /diagnostics (level ERROR with an intrusion_kind)."""
        from rclpy.serialization import deserialize_message

        from vslam_control.contract import messages as m
        try:
            msg = deserialize_message(raw, m.msg_class('DiagnosticArray'))
        except Exception:                       # noqa: BLE001 - an undecodable report is itself not ours
            return
        for st in msg.status:
            level = st.level[0] if isinstance(st.level, bytes) else int(st.level)
            if level >= 2 and any(kv.key == 'intrusion_kind' for kv in st.values):
                self._add(f'{st.name} reports {st.message}')

    def poll(self, now: bool = False) -> None:
        """Look at the graph (every 0.25 s, or ``now``)."""
        if self.enabled and (now or time.monotonic() >= self._next):
            self._next = time.monotonic() + 0.25
            self.watch.check()

    def restarted(self, name: str) -> None:
        """A restart leaves the old endpoints in the graph until their lease expires (3 s in the run's profile)."""
        self.watch.tolerate_duplicates('/' + name, self.grace_s)

    def foreign_publishers(self) -> dict[str, list[dict]]:
        out: dict[str, list[dict]] = {}
        for topic, names in self.watch.foreign.items():
            for name in names:
                ns, _, node = name.rpartition('/')
                out.setdefault(topic, []).append({'node': node, 'namespace': ns or '/',
                                                  'first_seen_s': self.first_seen_s.get((topic, name))})
        return out


class Progress:
    def __init__(self, total_s: float):
        self.total = max(total_s, 1e-9)
        self.tty = sys.stderr.isatty()
        self.next_mark = 0.25

    def show(self, t: float) -> None:
        frac = min(t / self.total, 1.0)
        if self.tty:
            n = int(frac * 30)
            print(f'\r[{"#" * n}{"." * (30 - n)}] {t:6.2f} / {self.total:.2f} s sim', end='', file=sys.stderr,
                  flush=True)
        elif frac >= self.next_mark:
            print(f'simulated {t:.2f} / {self.total:.2f} s', file=sys.stderr, flush=True)
            self.next_mark += 0.25

    def done(self) -> None:
        if self.tty:
            print(file=sys.stderr)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from vslam_control.cli.isolate import run_isolated  # --isolate: private network and /dev/shm namespaces (issue 13)

    return run_tool('vslam_run', lambda: run_isolated(args, lambda tag, note: _run(args, tag, note),
                                                      program=argv is None))


def _run(args, isolation: str = '', isolation_note: str | None = None) -> int:
    from vslam_control.contract.topics import pipeline_nodes
    from vslam_control.world.offline_loop import ClosedLoop

    overrides = list(args.overrides)
    if args.duration is not None:
        overrides.append(f'simulator_node.duration_s={args.duration}')
    if args.sensor is not None:
        overrides.append(f'/**.sensor={args.sensor}')
    if args.image_every < 1:
        raise ConfigError('--image-every', f'must be a positive integer (got {args.image_every})')
    if args.tf_every < 1:
        raise ConfigError('--tf-every', f'must be a positive integer (got {args.tf_every})')
    if not args.path_rate > 0:
        raise ConfigError('--path-rate', f'must be > 0 (got {args.path_rate})')
    scn = load_scenario(args.config, overrides)
    ClosedLoop(scn)                                      # validate every section before anything starts
    nodes = pipeline_nodes(scn.value(SHARED, 'sensor'))
    faults = _parse_faults(args, nodes)
    if ('controller_node' in faults[1] and args.mode == 'lockstep'
            and scn.value(SHARED, 'command_interface') == 'forward_command'):
        raise ConfigError('--restart', 'controller_node cannot be restarted in a lockstep run with '
                          'command_interface forward_command: its commands carry no stamp, so the answers it would '
                          "replay from its input history would be applied as the current step's (use joint_state)")
    args.node_params = _node_parameters(args.node_set, nodes, '--node-set')
    bag = Path(args.bag) if args.bag else Path('bags') / f"{scn.name}_{_dt.datetime.now():%Y%m%d_%H%M%S}"
    if bag.exists():
        raise ConfigError('--bag', f'{bag} exists already; not overwriting a recording')
    bag.parent.mkdir(parents=True, exist_ok=True)
    duration = float(scn.value('simulator_node', 'duration_s'))

    stop_signal: list[int] = []

    def on_signal(signum, _frame):
        stop_signal.append(signum)

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    if args.netns and args.composed:
        raise ConfigError('--netns', 'needs separate node processes (not --composed)')
    lock = DomainLock()
    link = None
    with tempfile.TemporaryDirectory(prefix='vslam_run_') as tmp:
        tmpdir = Path(tmp)
        params = tmpdir / 'params.yaml'
        (tmpdir / 'reports').mkdir()
        write_params(scn, args.mode, params, tmpdir / 'reports')
        profile = tmpdir / 'fastdds_profile.xml'
        node_envs: dict[str, dict] = {}
        try:
            if args.netns:
                from vslam_control.cli.netns import VethLink

                link = VethLink(lock.domain)
                profile.write_text(fastdds_profile(link.host_ip, (link.remote_ip,)))
                remote_profile = tmpdir / 'fastdds_profile_remote.xml'
                remote_profile.write_text(fastdds_profile(link.remote_ip, (link.host_ip,)))
            else:
                profile.write_text(fastdds_profile())
            os.environ.update(dds_environment(lock.domain, profile, across_link=link is not None))
            os.environ.pop('ROS_LOCALHOST_ONLY', None)
            env = dict(os.environ)
            if link is not None:
                node_envs = {n: {**env, 'FASTRTPS_DEFAULT_PROFILES_FILE': str(remote_profile)} for n in REMOTE_NODES}
            return _supervise(args, scn, bag, params, env, tmpdir, duration, stop_signal, lock.domain, faults,
                              link, node_envs, nodes, isolation, isolation_note)
        finally:
            if link is not None:
                link.close()
            lock.release()
            for s, h in old.items():
                signal.signal(s, h)


def _supervise(args, scn, bag: Path, params: Path, env: dict, tmpdir: Path, duration: float,
               stop_signal: list[int], domain: int, faults, link=None, node_envs=None,
               nodes: tuple[str, ...] = (), isolation: str = '', isolation_note: str | None = None) -> int:
    import rclpy
    from rclpy.experimental import EventsExecutor
    from rclpy.signals import SignalHandlerOptions

    from vslam_control.contract.topics import topics_for
    from vslam_control.ros.lifecycle_manager import LifecycleManager
    from vslam_control.ros.recorder import BagRecorder

    t_supervise = time.monotonic()
    rclpy.init(args=[], signal_handler_options=SignalHandlerOptions.NO)
    sensor = scn.value(SHARED, 'sensor')
    interface = scn.value(SHARED, 'command_interface')
    every = {t: args.image_every for t in IMAGE_TOPICS} if args.image_every > 1 else {}
    monitor_box: list[IntrusionMonitor] = []
    derived = None
    if not args.no_viz:
        from vslam_control.recording.visualization import DerivedTopics, VizConfig

        # TF, markers and paths for RViz / Foxglove, computed in the recorder's callbacks (ros/recorder.py)
        derived = DerivedTopics.from_scenario(scn, VizConfig(tf_every=args.tf_every, path_rate_hz=args.path_rate))
    recorder = BagRecorder(bag, topics_for(sensor, interface),
                           {'scenario': scn.name, 'mode': args.mode, 'sensor': sensor, 'command_interface': interface,
                            'composed': str(bool(args.composed)).lower(),
                            'domain_id': str(domain), 'image_every': str(args.image_every),
                            'tf_every': str(args.tf_every),
                            'path_rate_hz': repr(float(args.path_rate)),
                            'derived_topics': str(derived is not None).lower()},
                           every=every, compress=sensor == 'camera',
                           on_message={'/diagnostics': lambda raw: monitor_box[0].on_diagnostics(raw)},
                           derived=derived)
    if recorder.bag_only:
        print(f"vslam_run: {', '.join(recorder.bag_only)}: in the bag only, not published live (their message "
              'package is not installed; a full ROS 2 install has it)', file=sys.stderr)
    monitor = IntrusionMonitor(recorder, scn, sensor, lambda: recorder.sim_time_ns * 1e-9)
    monitor_box.append(monitor)
    # The parameter file the nodes ran with, beside the data: any node of the run can be started again from it
    # (without the run's own bookkeeping: its report files live in a temporary folder).
    kept = yaml.safe_load(params.read_text())
    for body in kept.values():
        for key in ('report_file', 'expected_recorders'):
            body['ros__parameters'].pop(key, None)
    (bag / 'params.yaml').write_text(yaml.safe_dump(kept, sort_keys=False))
    executor = EventsExecutor()
    executor.add_node(recorder)
    # The nodes wait, unconfigured, for this process to drive their lifecycle (ros/lifecycle_manager.py).
    ros_args = ['--ros-args', '--params-file', str(params), '-p', 'autostart:=false']
    own = args.node_params
    if args.composed:
        cmds = [('composed', [sys.executable, '-m', COMPOSED_MODULE, '--sensor', sensor, *ros_args,
                              *(a for name in nodes for a in own.get(name, []))])]
    else:
        cmds = [(name, [*(link.prefix() if link is not None and name in REMOTE_NODES else []), sys.executable,
                        '-m', NODE_MODULES[name], *ros_args, *own.get(name, [])]) for name in nodes]
    log_dir = bag / 'logs'                   # each node's log beside the data: what it said is part of the run
    log_dir.mkdir()
    sup = Supervisor(cmds, env, log_dir, node_envs)
    lifecycle = LifecycleManager(recorder)
    for name in nodes:
        lifecycle.bring_up(name)
    configure_failed, failure_node = False, ''
    extra_report: dict = {}
    sim_name = 'composed' if args.composed else 'simulator_node'
    kills, restartable, restart_extra = faults
    events: list[str] = []
    progress = Progress(duration)
    failure: str | None = None
    last_sim, last_advance = -1, time.monotonic()
    where = f', {"+".join(REMOTE_NODES)} in network namespace {link.namespace}' if link is not None else ''
    if isolation_note:
        print(isolation_note, file=sys.stderr)
    print(f'vslam_run: {scn.name}, {args.mode}{", composed" if args.composed else ""}, ROS_DOMAIN_ID={domain}'
          f'{where}{isolation}, recording to {bag}', file=sys.stderr)
    try:
        while True:
            # Record for 20 ms, then supervise once: one round of checks (four waitpid calls among them) per
            # message would cost the recorder more than the recording on a busy 2-core machine.
            t_check = time.monotonic() + 0.02
            while (left := t_check - time.monotonic()) > 0 and not stop_signal:
                executor.spin_once(timeout_sec=left)
            if stop_signal:
                failure = f'stopped by {signal.Signals(stop_signal[0]).name}'
                break
            failed = lifecycle.poll()
            if failed:
                f = failed[0]
                log = 'composed' if args.composed else f.node
                failure = f'{f.node} failed to {f.transition}: {_transition_reason(sup.logs[log], f.node)}'
                configure_failed = f.transition == 'configure'
                failure_node = f.node
                break
            t_ns = recorder.sim_time_ns
            monitor.poll()
            if monitor.found and args.mode == 'lockstep':
                failure = f'intrusion at simulated t = {t_ns * 1e-9:.3f} s: {monitor.found[0]}'
                break
            if link is not None and t_ns > 0 and 'network_namespaces' not in extra_report:
                from vslam_control.cli.netns import net_namespace_of

                # Stepping has begun, so every node is up (lockstep): where each one runs.
                extra_report['network_namespaces'] = {n: net_namespace_of(p.pid) for n, p in sup.procs.items()}
            if t_ns != last_sim:
                last_sim, last_advance = t_ns, time.monotonic()
                progress.show(t_ns * 1e-9)
            elif time.monotonic() - last_advance > args.stall_timeout:
                failure = f'no progress for {args.stall_timeout:g} s at simulated t = {t_ns * 1e-9:.3f} s'
                break
            for name, t_kill in list(kills):
                if t_ns * 1e-9 >= t_kill:
                    sup.kill(name)
                    kills.remove((name, t_kill))
                    events.append(f'killed {name} (SIGKILL) at simulated t = {t_ns * 1e-9:.3f} s')
                    print(f'\nvslam_run: {events[-1]}', file=sys.stderr)
            exited = sup.exited()
            for name in [n for n in exited if n in restartable and n != sim_name]:
                events.append(f'{name} exited with code {exited[name]}; restarted at simulated t = '
                              f'{t_ns * 1e-9:.3f} s')
                print(f'\nvslam_run: {events[-1]}', file=sys.stderr)
                sup.restart(name, restart_extra.get(name, []))
                lifecycle.bring_up(name)
                monitor.restarted(name)
                last_advance = time.monotonic()
            exited = sup.exited()
            if sim_name in exited and exited[sim_name] == 0 and len(exited) == 1:
                break
            if sim_name in exited and exited[sim_name] == 4:
                _drain(executor, recorder)             # the simulator's /diagnostics report names the intruder
                failure = (f'intrusion at simulated t = {t_ns * 1e-9:.3f} s: '
                           f'{monitor.found[0] if monitor.found else "reported by " + sim_name}')
                break
            bad = {n: c for n, c in exited.items() if not (n == sim_name and c == 0)}
            if bad:
                name, code = next(iter(bad.items()))
                failure = f'{name} exited with code {code} at simulated t = {t_ns * 1e-9:.3f} s: {sup.tail(name)}'
                break
        _drain(executor, recorder)
        monitor.poll(now=True)                     # who else is in the graph, for the report
    finally:
        progress.done()
        sup.stop(lambda: executor.spin_once(timeout_sec=0.02))
        lifecycle.close()
        _drain(executor, recorder)                # what the nodes published while shutting down
        recorder.close()
        executor.shutdown()
        recorder.destroy_node()
        rclpy.try_shutdown()
    if configure_failed:
        # Nothing ran: no recording is left behind (the bag folder was this run's own), exit 2 as for a bad option.
        shutil.rmtree(bag, ignore_errors=True)
        raise ConfigError(failure_node, failure[len(failure_node) + 1:])
    counts = dict(recorder.counts)
    derived_counts = {k: v for k, v in recorder.derived_counts.items() if v}
    t = os.times()
    extra_report['recorder_cpu'] = {'cpu_s': t.user + t.system, 'wall_s': time.monotonic() - t_supervise,
                                    'cpu_fraction': (t.user + t.system) / max(time.monotonic() - t_supervise, 1e-9)}
    print(f'vslam_run: recorded {sum(counts.values())} messages on {sum(1 for v in counts.values() if v)} topics '
          f'to {bag}', file=sys.stderr)
    if derived_counts:
        print(f'vslam_run: derived {sum(derived_counts.values())} messages on {len(derived_counts)} topics (robot '
              'description, TF, markers, paths, errors) from them', file=sys.stderr)
        extra_report['derived'] = derived_counts
        extra_report['derived_live'] = sorted(recorder.live)
        extra_report['derived_s'] = recorder.derived_s
    if link is not None:
        extra_report['link'] = {'namespace': link.namespace, 'host_ip': link.host_ip, 'remote_ip': link.remote_ip,
                                **link.counters()}
        print(f"vslam_run: {extra_report['link']['rx_packets'] + extra_report['link']['tx_packets']} packets "
              f"crossed the veth link", file=sys.stderr)
    extra_report['intrusions'] = list(monitor.found)
    extra_report['foreign_publishers'] = monitor.foreign_publishers()
    extra_report['bag_bytes'] = sum(f.stat().st_size for f in bag.iterdir() if f.is_file())
    if every:
        extra_report['recorded_every'] = every
    print(f"vslam_run: bag size {extra_report['bag_bytes'] / 1e6:.1f} MB", file=sys.stderr)
    completeness, complete, report = _check_completeness(tmpdir / 'reports', counts, bag, events, extra_report,
                                                         every)
    print(f'vslam_run: {completeness}', file=sys.stderr)
    print('vslam_run: CPU ' + _cpu_line(report), file=sys.stderr)
    if failure is None and monitor.found:
        # realtime ran to its end (the simulator held the arm with its safe torque): still not a clean run
        failure = f"{len(monitor.found)} intrusion(s) during the run: {'; '.join(monitor.found)}"
        if not complete:
            failure += f' ({completeness})'
    if failure is None and not complete:
        failure = completeness
    if failure is not None:
        print(f'vslam_run: error: {failure}', file=sys.stderr)
        return 130 if stop_signal and stop_signal[0] == signal.SIGINT else 1
    if not args.no_metrics:
        from vslam_control.recording.bag_replay import read_run_log
        from vslam_control.recording.metrics import compute_metrics, format_table

        log, info = read_run_log(bag)
        print(format_table(compute_metrics(log)))
        for warning in info['warnings']:
            print(f'vslam_run: warning: {warning}', file=sys.stderr)
        print(f'replay with: vslam_replay {bag} --out out/{bag.name}')
    return 0


def _transition_reason(log: Path, node: str) -> str:
    """The reason ``node`` logged for a failed transition (PipelineNode.on_configure), or what its log ends with."""
    try:
        lines = log.read_text(errors='replace').splitlines()
    except OSError:
        lines = []
    marker = 'configure failed: '
    for line in reversed(lines):
        if marker in line and f'[{node}]' in line:
            return line.split(marker, 1)[1].strip()
    return ' | '.join(lines[-3:]) or 'no reason in its log'


def _drain(executor, recorder, quiet_s: float = 1.0, max_s: float = 10.0) -> None:
    """Spin the recorder until nothing has arrived for ``quiet_s`` (long enough for a starved process on a loaded
    machine to deliver what is still queued)."""
    quiet_since = time.monotonic()
    n_before = sum(recorder.counts.values())
    deadline = time.monotonic() + max_s
    while time.monotonic() < deadline and time.monotonic() - quiet_since < quiet_s:
        executor.spin_once(timeout_sec=0.02)
        n = sum(recorder.counts.values())
        if n != n_before:
            n_before, quiet_since = n, time.monotonic()


def _cpu_line(report: dict) -> str:
    """'simulator_node 35 %, ..., recorder 40 %' from the run report (CPU share of each process's lifetime)."""
    parts = [f"{'+'.join(p['nodes'])} {100 * p['cpu_fraction']:.0f} %" for p in report.get('cpu_per_process', [])]
    rec = report.get('recorder_cpu')
    if rec:
        parts.append(f"recorder {100 * rec['cpu_fraction']:.0f} %")
    return ', '.join(parts) or 'not reported'


def _check_completeness(report_dir: Path, recorded: dict[str, int], bag: Path,
                        events: list[str], extra: dict | None = None,
                        every: dict[str, int] | None = None) -> tuple[str, bool, dict]:
    """Compare what each node says it published with what the bag holds; write both next to the bag's data.

    Returns the verdict, whether the bag is complete, and the report written."""
    import json

    published: dict[str, int] = {}
    nodes = []
    cpu: dict[str, dict] = {}           # per process: its nodes, CPU seconds and CPU share of its lifetime
    for f in sorted(report_dir.glob('*.json')):
        try:
            rep = json.loads(f.read_text())
        except (OSError, ValueError):
            continue
        nodes.append(rep.get('node', f.stem))
        for topic, n in rep.get('published', {}).items():
            published[topic] = published.get(topic, 0) + n      # /diagnostics has several writers
        if 'cpu_s' in rep:
            proc = cpu.setdefault(str(rep.get('pid')), {'nodes': [], 'cpu_s': rep['cpu_s'], 'wall_s': rep['wall_s']})
            proc['nodes'].append(rep.get('node', f.stem))
            proc['cpu_fraction'] = proc['cpu_s'] / max(proc['wall_s'], 1e-9)
    if not published:
        return 'no node reported its published counts (killed?)', False, {}
    # A topic recorded every k-th message holds ceil(n / k) of the n published.
    expected = {t: -(-n // (every or {}).get(t, 1)) for t, n in published.items()}
    lost = {t: n - recorded.get(t, 0) for t, n in expected.items() if recorded.get(t, 0) < n}
    # A node killed with SIGKILL cannot report; its restarted instance reports what it published itself, so
    # recorded ≥ published on its topics and nothing counts as lost.
    report = {'published': published, 'recorded': recorded, 'lost': lost, 'reporting_nodes': nodes,
              'cpu_per_process': list(cpu.values()), 'events': events, **(extra or {})}
    (bag / 'vslam_run_report.json').write_text(json.dumps(report, indent=2) + '\n')
    if lost:
        return 'messages missing from the bag: ' + ', '.join(f'{t} {n}' for t, n in lost.items()), False, report
    return (f'bag complete: all {sum(published.values())} published messages recorded ({len(nodes)} nodes '
            'reported)', True, report)


if __name__ == '__main__':
    sys.exit(main())
