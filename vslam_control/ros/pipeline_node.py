"""PipelineNode: the base of the pipeline nodes, one managed (lifecycle) node put together from its parts by role:
pipeline_lifecycle (transitions), pipeline_parameters (load, run-time changes), pipeline_inputs (subscriptions,
source checks, intrusions) and pipeline_outputs (counted publishers, reporting, the report at exit)."""

from __future__ import annotations

from rcl_interfaces.msg import ParameterDescriptor
from rclpy.lifecycle import LifecycleNode

from vslam_control.ros.input_gate import InputGate
from vslam_control.ros.intrusion import SourceGuard
from vslam_control.ros.local_bus import CountedPublisher, LocalBus
from vslam_control.ros.pipeline_inputs import PipelineInputs
from vslam_control.ros.pipeline_lifecycle import PipelineLifecycle
from vslam_control.ros.pipeline_outputs import PipelineOutputs
from vslam_control.ros.pipeline_parameters import PipelineParameters


# The parts come before LifecycleNode, so that their overrides of rclpy's methods (the on_* transition callbacks,
# declare_parameter, create_timer, _LifecycleNodeMixin__change_state) are the ones rclpy calls.
class PipelineNode(PipelineLifecycle, PipelineParameters, PipelineInputs, PipelineOutputs, LifecycleNode):
    """Base of the pipeline nodes: managed (lifecycle) nodes with counted publishers, input checks and a shutdown
    report of what was published.

    The lifecycle, as Nav2 and ros2_control bring nodes up:

    - constructed (unconfigured): only ``report_file`` and ``autostart`` are declared;
    - ``configure``: :meth:`setup` (the subclass) declares and validates its parameters with the schema, builds
      the robot model and the law, creates its publishers; subscriptions are noted, not made. A
      :class:`ConfigError` (or any other exception) fails the transition: the node stays unconfigured, the reason
      is logged as ``configure failed: <reason>`` and kept in :attr:`configure_error`;
    - ``activate``: the subscriptions are made and :meth:`activate` (the subclass) starts what it publishes on
      its own (the simulator's start-up, the true landmarks). The simulator starts stepping only when every
      subscriber is matched, so it waits for the other nodes' activation;
    - ``deactivate``: the subscriptions are destroyed, so the node stops publishing (the controller overrides
      this: it keeps answering with its safe torque, see ControllerNode.deactivate);
    - ``cleanup`` / ``shutdown``: publishers, subscriptions, timers and the parameter callback are released; a
      second ``configure`` builds everything again from the (possibly changed) parameters.
    """

    #: the node's name in the topic table (topics.TOPICS), known before it is built (LocalBus needs it)
    NODE_NAME = ''

    def __init__(self, bus: LocalBus | None = None, **kwargs):
        super().__init__(self.NODE_NAME, **kwargs)
        import time
        self._t_created = time.monotonic()
        self.bus = bus
        self.published: dict[str, int] = {}
        self._counted: list[CountedPublisher] = []
        self._sub_specs: list[tuple] = []            # (msg_type, topic, callback, latest_only), made on activate
        self._subs: list[tuple] = []                 # (topic, subscription or None for the bus, callback)
        self._made_timers: list = []
        self._param_callback = None
        self.active = False
        self.configure_error = ''
        self.gate = InputGate(self)
        self.guard: SourceGuard | None = None
        self.declare_parameter('report_file', '', ParameterDescriptor(
            description='write the published message counts here as JSON on shutdown (empty: do not)'))
        self.autostart = bool(self.declare_parameter('autostart', True, ParameterDescriptor(
            description='configure and activate at start-up (standalone use); false: wait for a lifecycle '
                        'manager (vslam_run) to drive the transitions')).value)
