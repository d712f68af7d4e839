"""One run of the pipeline under vslam_run (``cli/run.py`` prepares it): the recorder in this process, the node
processes, the loop that records and supervises them (stop signals, failed transitions, intrusions, stalls, the
``--kill`` faults and the ``--restart`` restarts), and the end: the nodes stopped, the bag checked for completeness,
the report, the exit code.
"""

from __future__ import annotations

import os
import shutil
import signal
import sys
import time
from pathlib import Path

import yaml

from vslam_control.cli.intrusion_monitor import IntrusionMonitor
from vslam_control.cli.run_report import Progress, check_completeness, cpu_line
from vslam_control.cli.supervisor import Supervisor, transition_reason
from vslam_control.errors import ConfigError
from vslam_control.scenario.schema import SHARED

NODE_MODULES = {
    'simulator_node': 'vslam_control.ros.simulator_node',
    'landmark_node': 'vslam_control.ros.landmark_node',
    'camera_node': 'vslam_control.ros.camera_node',
    'marker_detector_node': 'vslam_control.ros.marker_detector_node',
    'observer_node': 'vslam_control.ros.observer_node',
    'controller_node': 'vslam_control.ros.controller_node',
    'command_watchdog_node': 'vslam_control.ros.command_watchdog_node',
}
IMAGE_TOPICS = ('/camera/image_raw', '/camera/detections')
COMPOSED_MODULE = 'vslam_control.ros.composed'
REMOTE_NODES = ('observer_node', 'controller_node')     # the compute host of --netns


class PipelineRun:
    """One run, once ``cli/run.py`` has its domain, Fast DDS profile and parameter file, in phases: :meth:`start` (the
    recorder, the node processes and their lifecycles), :meth:`watch_once` over and over (record, then one round of
    checks: stop signal, failed transitions, intrusions, stalls, kills and restarts, the end), :meth:`shut_down`, and
    :meth:`finish` (the completeness check, the report, the exit code, the metrics).

    The run's state lives in attributes, because every round of checks reads and updates it and the end reports it.
    """

    def __init__(self, args, scn, nodes: tuple[str, ...], faults, *, bag: Path, tmpdir: Path, params: Path,
                 env: dict, node_envs: dict[str, dict], domain: int, link, stop_signal: list[int],
                 isolation: str = '', isolation_note: str | None = None):
        self.args, self.scn, self.nodes = args, scn, nodes
        self.kills, self.restartable, self.restart_extra = faults
        self.bag, self.tmpdir, self.params = bag, tmpdir, params
        self.env, self.node_envs, self.domain, self.link = env, node_envs, domain, link
        self.stop_signal = stop_signal               # filled by run.py's signal handler: stop at the next check
        self.isolation, self.isolation_note = isolation, isolation_note
        self.sensor = scn.value(SHARED, 'sensor')
        self.duration = float(scn.value('simulator_node', 'duration_s'))
        self.sim_name = 'composed' if args.composed else 'simulator_node'
        self.every = {t: args.image_every for t in IMAGE_TOPICS} if args.image_every > 1 else {}
        self.events: list[str] = []                  # kills and restarts, for the run report
        self.extra_report: dict = {}
        self.failure: str | None = None
        self.configure_failed, self.failure_node = False, ''

    def run(self) -> int:
        try:
            self.start()
            while not self.watch_once():
                pass
            _drain(self.executor, self.recorder)
            self.monitor.poll(now=True)                     # who else is in the graph, for the report
        finally:
            self.shut_down()
        return self.finish()

    # --------------------------------------------------------------------------- start
    def start(self) -> None:
        """rclpy, the recorder and the intrusion monitor, the node processes, and their lifecycles brought up."""
        import rclpy
        from rclpy.experimental import EventsExecutor
        from rclpy.signals import SignalHandlerOptions

        from vslam_control.ros.lifecycle_manager import LifecycleManager

        self.t_start = time.monotonic()
        rclpy.init(args=[], signal_handler_options=SignalHandlerOptions.NO)
        self.recorder = self._recorder()
        self.monitor = IntrusionMonitor(self.recorder, self.scn, self.sensor, lambda: self.recorder.sim_time_ns * 1e-9,
                                        self.args.mode)
        self._keep_params()
        self.executor = EventsExecutor()
        self.executor.add_node(self.recorder)
        self._schedule_recorder()
        cmds = self._commands()
        log_dir = self.bag / 'logs'              # each node's log beside the data: what it said is part of the run
        log_dir.mkdir()
        self.sup = Supervisor(cmds, self.env, log_dir, self.node_envs)
        self.lifecycle = LifecycleManager(self.recorder)
        for name in self.nodes:
            self.lifecycle.bring_up(name)
        self.progress = Progress(self.duration)
        self.last_sim, self.last_advance = -1, time.monotonic()
        link, args = self.link, self.args
        where = f', {"+".join(REMOTE_NODES)} in network namespace {link.namespace}' if link is not None else ''
        if self.isolation_note:
            print(self.isolation_note, file=sys.stderr)
        print(f'vslam_run: {self.scn.name}, {args.mode}{", composed" if args.composed else ""}, '
              f'ROS_DOMAIN_ID={self.domain}{where}{self.isolation}, recording to {self.bag}', file=sys.stderr)

    def _schedule_recorder(self) -> None:
        """Realtime with ``/**.realtime_priority``: this process (the recorder, every DDS thread it has by now) at
        SCHED_FIFO just below the nodes (ros/realtime_process.py), reset on fork, so the nodes start normal and
        raise themselves at activate. Normal scheduling beside FIFO node processes lost messages under load."""
        from vslam_control.ros.realtime_process import apply_recorder

        priority = int(self.scn.value(SHARED, 'realtime_priority'))
        if self.args.mode == 'realtime' and priority:
            self.recorder_policy = apply_recorder(priority, lambda line: print(f'vslam_run: {line}', file=sys.stderr))

    def _recorder(self):
        """The recorder of the bag (ros/recorder.py); it hands /diagnostics to the intrusion monitor."""
        from vslam_control.contract.topics import topics_for
        from vslam_control.ros.recorder import BagRecorder

        args, scn, sensor = self.args, self.scn, self.sensor
        interface = scn.value(SHARED, 'command_interface')
        derived = None
        if not args.no_viz:
            from vslam_control.recording.visualization import DerivedTopics, VizConfig

            # TF, markers and paths for RViz / Foxglove, computed in the recorder's callbacks (ros/recorder.py)
            derived = DerivedTopics.from_scenario(scn, VizConfig(tf_every=args.tf_every, path_rate_hz=args.path_rate))
        recorder = BagRecorder(self.bag, topics_for(sensor, interface),
                               {'scenario': scn.name, 'mode': args.mode, 'sensor': sensor,
                                'command_interface': interface,
                                'composed': str(bool(args.composed)).lower(),
                                'domain_id': str(self.domain), 'image_every': str(args.image_every),
                                'tf_every': str(args.tf_every),
                                'path_rate_hz': repr(float(args.path_rate)),
                                'derived_topics': str(derived is not None).lower()},
                               every=self.every, compress=sensor == 'camera',
                               on_message={'/diagnostics': lambda raw: self.monitor.on_diagnostics(raw)},
                               derived=derived)
        if recorder.bag_only:
            print(f"vslam_run: {', '.join(recorder.bag_only)}: in the bag only, not published live (their message "
                  'package is not installed; a full ROS 2 install has it)', file=sys.stderr)
        return recorder

    def _keep_params(self) -> None:
        # The parameter file the nodes ran with, beside the data: any node of the run can be started again from it
        # (without the run's own bookkeeping: its report files live in a temporary folder).
        kept = yaml.safe_load(self.params.read_text())
        for body in kept.values():
            for key in ('report_file', 'expected_recorders'):
                body['ros__parameters'].pop(key, None)
        (self.bag / 'params.yaml').write_text(yaml.safe_dump(kept, sort_keys=False))

    def _commands(self) -> list[tuple[str, list[str]]]:
        """(name, command) of each process: the nodes, or the one composed process."""
        args, nodes, link = self.args, self.nodes, self.link
        # The nodes wait, unconfigured, for this process to drive their lifecycle (ros/lifecycle_manager.py).
        ros_args = ['--ros-args', '--params-file', str(self.params), '-p', 'autostart:=false']
        own = args.node_params
        if args.composed:
            return [('composed', [sys.executable, '-m', COMPOSED_MODULE, '--sensor', self.sensor, *ros_args,
                                  *(a for name in nodes for a in own.get(name, []))])]
        return [(name, [*(link.prefix() if link is not None and name in REMOTE_NODES else []), sys.executable,
                        '-m', NODE_MODULES[name], *ros_args, *own.get(name, [])]) for name in nodes]

    # --------------------------------------------------------------------------- the loop
    def watch_once(self) -> bool:
        """Record for 20 ms, then check once; True when the run is over (``failure`` says why if it failed)."""
        # Record for 20 ms, then supervise once: one round of checks (four waitpid calls among them) per
        # message would cost the recorder more than the recording on a busy 2-core machine.
        t_check = time.monotonic() + 0.02
        while (left := t_check - time.monotonic()) > 0 and not self.stop_signal:
            self.executor.spin_once(timeout_sec=left)
        if self.stop_signal:
            self.failure = f'stopped by {signal.Signals(self.stop_signal[0]).name}'
            return True
        if self._transition_failed():
            return True
        t_ns = self.recorder.sim_time_ns
        self.monitor.poll()
        if self.monitor.found and self.args.mode == 'lockstep':
            self.failure = f'intrusion at simulated t = {t_ns * 1e-9:.3f} s: {self.monitor.found[0]}'
            return True
        if self.link is not None and t_ns > 0 and 'network_namespaces' not in self.extra_report:
            from vslam_control.cli.netns import net_namespace_of

            # Stepping has begun, so every node is up (lockstep): where each one runs.
            self.extra_report['network_namespaces'] = {n: net_namespace_of(p.pid) for n, p in self.sup.procs.items()}
        if self._stalled(t_ns):
            return True
        self._inject_kills(t_ns)
        self._restart_exited(t_ns)
        return self._ended(t_ns)

    def _transition_failed(self) -> bool:
        failed = self.lifecycle.poll()
        if failed:
            f = failed[0]
            log = 'composed' if self.args.composed else f.node
            self.failure = f'{f.node} failed to {f.transition}: {transition_reason(self.sup.logs[log], f.node)}'
            self.configure_failed = f.transition == 'configure'
            self.failure_node = f.node
        return bool(failed)

    def _stalled(self, t_ns: int) -> bool:
        """The progress line while simulated time advances; True when it has not for --stall-timeout."""
        if t_ns != self.last_sim:
            self.last_sim, self.last_advance = t_ns, time.monotonic()
            self.progress.show(t_ns * 1e-9)
        elif time.monotonic() - self.last_advance > self.args.stall_timeout:
            self.failure = f'no progress for {self.args.stall_timeout:g} s at simulated t = {t_ns * 1e-9:.3f} s'
            return True
        return False

    def _event(self, line: str) -> None:
        self.events.append(line)
        print(f'\nvslam_run: {line}', file=sys.stderr)

    def _inject_kills(self, t_ns: int) -> None:
        for name, t_kill in list(self.kills):
            if t_ns * 1e-9 >= t_kill:
                self.sup.kill(name)
                self.kills.remove((name, t_kill))
                self._event(f'killed {name} (SIGKILL) at simulated t = {t_ns * 1e-9:.3f} s')

    def _restart_exited(self, t_ns: int) -> None:
        exited = self.sup.exited()
        for name in [n for n in exited if n in self.restartable and n != self.sim_name]:
            self._event(f'{name} exited with code {exited[name]}; restarted at simulated t = {t_ns * 1e-9:.3f} s')
            self.sup.restart(name, self.restart_extra.get(name, []))
            self.lifecycle.bring_up(name)
            self.monitor.restarted(name)
            self.last_advance = time.monotonic()

    def _ended(self, t_ns: int) -> bool:
        """True when the simulator has ended (alone: the run is done) or a process died that nobody restarts."""
        exited, sim_name = self.sup.exited(), self.sim_name
        if sim_name in exited and exited[sim_name] == 0 and len(exited) == 1:
            return True
        if sim_name in exited and exited[sim_name] == 4:
            _drain(self.executor, self.recorder)     # the simulator's /diagnostics report names the intruder
            found = self.monitor.found
            self.failure = (f'intrusion at simulated t = {t_ns * 1e-9:.3f} s: '
                            f'{found[0] if found else "reported by " + sim_name}')
            return True
        bad = {n: c for n, c in exited.items() if not (n == sim_name and c == 0)}
        if bad:
            name, code = next(iter(bad.items()))
            self.failure = (f'{name} exited with code {code} at simulated t = {t_ns * 1e-9:.3f} s: '
                            f'{self.sup.tail(name)}')
            return True
        return False

    # --------------------------------------------------------------------------- the end
    def shut_down(self) -> None:
        """The nodes stopped (recording what they publish on their way out), then the recorder and rclpy."""
        import rclpy

        from vslam_control.ros.realtime_process import leave as leave_realtime

        # Also after a start that failed half-way: whatever was started is stopped, nothing is left running.
        have = {name: getattr(self, name, None) is not None for name in ('progress', 'sup', 'lifecycle', 'executor',
                                                                          'recorder')}
        if have['progress']:
            self.progress.done()
        if have['sup']:
            self.sup.stop(lambda: self.executor.spin_once(timeout_sec=0.02))
        if have['lifecycle']:
            self.lifecycle.close()
        if have['recorder'] and have['executor']:
            _drain(self.executor, self.recorder)            # what the nodes published while shutting down
        leave_realtime()                                    # (the recorder's FIFO: the teardown at the normal policy)
        if have['recorder']:
            self.recorder.close()
        if have['executor']:
            self.executor.shutdown()
        if have['recorder']:
            self.recorder.destroy_node()
        rclpy.try_shutdown()

    def finish(self) -> int:
        """The exit code: 2 (and no bag) if a node refused to configure; else the report, then 1 (130 after SIGINT)
        for a failed or incomplete run, 0 with the replay's metrics for a good one."""
        failure, found = self.failure, self.monitor.found
        if self.configure_failed:
            # Nothing ran: no recording is left behind (the bag folder was this run's own), exit 2 as for a bad option.
            shutil.rmtree(self.bag, ignore_errors=True)
            raise ConfigError(self.failure_node, failure[len(self.failure_node) + 1:])
        completeness, complete = self.report()
        if failure is None and found:
            # realtime ran to its end (the simulator held the arm with its safe torque): still not a clean run
            failure = f"{len(found)} intrusion(s) during the run: {'; '.join(found)}"
            if not complete:
                failure += f' ({completeness})'
        if failure is None and not complete:
            failure = completeness
        if failure is not None:
            print(f'vslam_run: error: {failure}', file=sys.stderr)
            return 130 if self.stop_signal and self.stop_signal[0] == signal.SIGINT else 1
        if not self.args.no_metrics:
            self._print_metrics()
        return 0

    def report(self) -> tuple[str, bool]:
        """What was recorded, derived and sent over the link, on stderr and in the run report beside the data; the
        completeness verdict and whether the bag is complete."""
        recorder, bag, extra_report, link = self.recorder, self.bag, self.extra_report, self.link
        counts = dict(recorder.counts)
        derived_counts = {k: v for k, v in recorder.derived_counts.items() if v}
        t = os.times()
        extra_report['recorder_policy'] = getattr(self, 'recorder_policy', 'normal')
        extra_report['recorder_cpu'] = {'cpu_s': t.user + t.system, 'wall_s': time.monotonic() - self.t_start,
                                        'cpu_fraction': (t.user + t.system) / max(time.monotonic() - self.t_start,
                                                                                  1e-9)}
        print(f'vslam_run: recorded {sum(counts.values())} messages on {sum(1 for v in counts.values() if v)} '
              f'topics to {bag}', file=sys.stderr)
        if derived_counts:
            print(f'vslam_run: derived {sum(derived_counts.values())} messages on {len(derived_counts)} topics '
                  '(robot description, TF, markers, paths, errors) from them', file=sys.stderr)
            extra_report['derived'] = derived_counts
            extra_report['derived_live'] = sorted(recorder.live)
            extra_report['derived_s'] = recorder.derived_s
        if link is not None:
            extra_report['link'] = {'namespace': link.namespace, 'host_ip': link.host_ip,
                                    'remote_ip': link.remote_ip, **link.counters()}
            print(f"vslam_run: {extra_report['link']['rx_packets'] + extra_report['link']['tx_packets']} packets "
                  f"crossed the veth link", file=sys.stderr)
        extra_report['intrusions'] = list(self.monitor.found)
        extra_report['foreign_publishers'] = self.monitor.foreign_publishers()
        extra_report['bag_bytes'] = sum(f.stat().st_size for f in bag.iterdir() if f.is_file())
        if self.every:
            extra_report['recorded_every'] = self.every
        print(f"vslam_run: bag size {extra_report['bag_bytes'] / 1e6:.1f} MB", file=sys.stderr)
        completeness, complete, report = check_completeness(self.tmpdir / 'reports', counts, bag, self.events,
                                                            extra_report, self.every)
        print(f'vslam_run: {completeness}', file=sys.stderr)
        print('vslam_run: CPU ' + cpu_line(report), file=sys.stderr)
        return completeness, complete

    def _print_metrics(self) -> None:
        from vslam_control.recording.bag_replay import read_run_log
        from vslam_control.recording.metrics import compute_metrics, format_table

        log, info = read_run_log(self.bag)
        print(format_table(compute_metrics(log)))
        for warning in info['warnings']:
            print(f'vslam_run: warning: {warning}', file=sys.stderr)
        print(f'replay with: vslam_replay {self.bag} --out out/{self.bag.name}')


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
