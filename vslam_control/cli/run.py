"""``vslam_run``: start the whole ROS 2 pipeline, record it to a rosbag2 (MCAP), print the replay's metrics.

The four nodes run as separate processes (or composed in one with ``--composed``), isolated on a free random
ROS_DOMAIN_ID with localhost-only discovery and a fast-discovery Fast DDS profile. The recorder runs in this
process. The simulator starts stepping only once the whole graph (and the recorder) is connected.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import os
import signal
import sys
import tempfile
from pathlib import Path

from vslam_control.cli.common import run_tool
from vslam_control.cli.dds import DomainLock, dds_environment, fastdds_profile
from vslam_control.cli.node_options import node_parameters, parse_faults, write_params
from vslam_control.cli.pipeline_run import REMOTE_NODES, PipelineRun
from vslam_control.errors import ConfigError
from vslam_control.scenario.components import command_watchdog_on
from vslam_control.scenario.schema import SHARED, load_scenario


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
    ap.add_argument('--overlay', dest='overlays', action='append', default=[], metavar='FILE',
                    help='a parameter file applied over the scenario, key by key (repeatable, in order; '
                         'e.g. the calibration_overlay.yaml of vslam_calibrate mount)')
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


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from vslam_control.cli.isolate import run_isolated  # --isolate: private network and /dev/shm namespaces (issue 13)

    return run_tool('vslam_run', lambda: run_isolated(args, lambda tag, note: _run(args, tag, note),
                                                      program=argv is None))


def _run(args, isolation: str = '', isolation_note: str | None = None) -> int:
    from vslam_control.contract.topics import WATCHDOG, pipeline_nodes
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
    scn = load_scenario(args.config, overrides, args.overlays)
    ClosedLoop(scn)                                      # validate every section before anything starts
    if args.mode == 'lockstep':
        _ = scn.camera_every                             # the step grid (ConfigError if the rates do not divide)
    nodes = pipeline_nodes(scn.value(SHARED, 'sensor'))
    if command_watchdog_on(scn, args.mode):
        if args.composed:
            raise ConfigError('--composed', '/**.command_watchdog needs separate processes: a composed simulator '
                              "hears only its in-process controller, never the watchdog's hold")
        nodes = (*nodes, WATCHDOG)
    elif scn.value(SHARED, 'command_watchdog'):
        print(f'vslam_run: /**.command_watchdog: no {WATCHDOG} in {args.mode} (realtime only: a lockstep simulator '
              'waits for the answer to each step)', file=sys.stderr)
    faults = parse_faults(args, nodes)
    if ('controller_node' in faults[1] and args.mode == 'lockstep'
            and scn.value(SHARED, 'command_interface') == 'forward_command'):
        raise ConfigError('--restart', 'controller_node cannot be restarted in a lockstep run with '
                          'command_interface forward_command: its commands carry no stamp, so the answers it would '
                          "replay from its input history would be applied as the current step's (use joint_state)")
    args.node_params = node_parameters(args.node_set, nodes, '--node-set')
    bag = Path(args.bag) if args.bag else Path('bags') / f"{scn.name}_{_dt.datetime.now():%Y%m%d_%H%M%S}"
    if bag.exists():
        raise ConfigError('--bag', f'{bag} exists already; not overwriting a recording')
    bag.parent.mkdir(parents=True, exist_ok=True)

    stop_signal: list[int] = []

    def on_signal(signum, _frame):
        stop_signal.append(signum)

    if args.netns and args.composed:
        raise ConfigError('--netns', 'needs separate node processes (not --composed)')
    # Everything taken from here on (the domain lock, the veth link, the signal handlers) is given back in the
    # finally, also when the parameter file or the link cannot be made: main() runs in-process in the tests.
    lock = DomainLock()
    link = None
    old: dict = {}
    try:
        with tempfile.TemporaryDirectory(prefix='vslam_run_') as tmp:
            tmpdir = Path(tmp)
            params = tmpdir / 'params.yaml'
            (tmpdir / 'reports').mkdir()
            write_params(scn, args.mode, params, tmpdir / 'reports')
            profile = tmpdir / 'fastdds_profile.xml'
            node_envs: dict[str, dict] = {}
            old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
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
            return PipelineRun(args, scn, nodes, faults, bag=bag, tmpdir=tmpdir, params=params, env=env,
                               node_envs=node_envs, domain=lock.domain, link=link, stop_signal=stop_signal,
                               isolation=isolation, isolation_note=isolation_note).run()
    finally:
        if link is not None:
            link.close()
        lock.release()
        for s, h in old.items():
            signal.signal(s, h)

if __name__ == '__main__':
    sys.exit(main())
