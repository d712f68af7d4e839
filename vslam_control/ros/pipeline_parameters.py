"""The parameters of a pipeline node (PipelineNode): declared once per process, loaded and validated at configure
with the input checks they set up, and changed while running where the node allows it."""

from __future__ import annotations

from vslam_control.contract import messages as m
from vslam_control.contract.topics import allowed_publishers
from vslam_control.errors import ConfigError
from vslam_control.ros.input_gate import InputGate
from vslam_control.ros.intrusion import CONFLICT, WATCH_PERIOD_S, Intrusion, SourceGuard, fqn
from vslam_control.ros.parameters import declare_scenario
from vslam_control.scenario.components import pipeline_topics
from vslam_control.scenario.schema import SHARED, Scenario, build_scenario, trusted_publishers


class PipelineParameters:
    """PipelineNode's parameters: :meth:`load_parameters` at configure, run-time changes checked by the schema and
    the node (:attr:`RUNTIME_PARAMETERS`, :meth:`apply_scenario`)."""

    #: parameters this node applies while running; all others are rejected (restart the node to change them)
    RUNTIME_PARAMETERS: frozenset[str] = frozenset()

    def declare_parameter(self, name, value=None, descriptor=None, ignore_override=False):
        """Declared once per process: a configure after cleanup (or after a failed one) reads the parameters the
        node already has, with the values they were given since."""
        if self.has_parameter(name):
            return self.get_parameter(name)
        if descriptor is None:
            return super().declare_parameter(name, value, ignore_override=ignore_override)
        return super().declare_parameter(name, value, descriptor, ignore_override)

    def load_parameters(self, section: str) -> tuple[Scenario, str]:
        """Declare and validate the node's parameters (declare_scenario), then set up its input checks: the step
        grid, and the intrusion guard over the topics this node subscribes to (ros/intrusion.py)."""
        from rclpy.clock import Clock, ClockType

        scn, mode = declare_scenario(self, section)
        self.gate = InputGate(self)                   # a configure after cleanup starts its counts afresh
        # realtime: stamps on whatever clock stamps them, in ns (no grid); lockstep: the step grid
        self.gate.dt_ns = 1 if mode == 'realtime' else int(round(scn.control_dt * 1e9))
        shared = scn.sections[SHARED]
        sensor = shared['sensor']
        trusted = trusted_publishers(scn)
        namespace = self.get_namespace()
        allowed = {t.name: frozenset(fqn(namespace, n) for n in allowed_publishers(t, sensor))
                   | trusted.get(t.name, frozenset())
                   for t in pipeline_topics(scn, mode) if self.NODE_NAME in t.subscribers}
        self.guard = guard = SourceGuard(self, allowed, shared['duplicate_publisher_grace_s'], self._on_intrusion,
                                         realtime=mode == 'realtime', enabled=shared['intrusion_detection'])
        self.gate.epoch = guard.epoch_of
        self.gate.on_conflict = lambda topic, k: guard.report(
            Intrusion(topic, CONFLICT, '', f'two different messages for step {k}'))
        self.pub_diagnostics = self.counted_publisher(m.msg_class('DiagnosticArray'), '/diagnostics')
        if guard.enabled and allowed:
            self._watch_timer = self.create_timer(WATCH_PERIOD_S, guard.check,
                                                  clock=Clock(clock_type=ClockType.STEADY_TIME))
        return scn, mode

    def enable_runtime_parameters(self, section: str) -> None:
        """Validate every run-time change with the schema and the node's own checks; reject with the reason."""
        from rcl_interfaces.msg import SetParametersResult

        self._section = section

        def callback(params) -> SetParametersResult:
            try:
                self._try_parameters(section, params)
            except ConfigError as exc:
                self.get_logger().warning(f'rejected parameter change: {exc}')
                return SetParametersResult(successful=False, reason=str(exc))
            return SetParametersResult(successful=True)
        self._param_callback = callback
        self.add_on_set_parameters_callback(callback)

    def _try_parameters(self, section: str, params) -> None:
        sections = {s: dict(v) for s, v in self.scn.sections.items()}
        changed = []
        for prm in params:
            sec = section if prm.name in sections[section] else SHARED if prm.name in sections[SHARED] else None
            if sec is None:
                continue                              # not a scenario parameter (mode, report_file, ...)
            if prm.name not in self.RUNTIME_PARAMETERS:
                raise ConfigError(f'{section}.{prm.name}', 'cannot be changed while running; restart the node')
            value = prm.value
            sections[sec][prm.name] = list(value) if hasattr(value, '__len__') and not isinstance(value, str) \
                else value
            changed.append(prm.name)
        if not changed:
            return
        raw = {sec: {'ros__parameters': v} for sec, v in sections.items()}
        new = build_scenario(raw, self.scn.name, self.scn.path)
        self.apply_scenario(new, changed)             # raises ConfigError to reject; applies on success
        self.scn = new
        self.get_logger().info(f"applied {', '.join(changed)}")

    def apply_scenario(self, scn: Scenario, changed: list[str]) -> None:
        raise ConfigError(f'{self._section}.{changed[0]}', 'cannot be changed while running')
