"""The lifecycle of a pipeline node (PipelineNode): its transitions, what each makes or releases, and the numba
kernels a realtime node gets ready at configure."""

from __future__ import annotations

from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn

from vslam_control.errors import ConfigError
from vslam_control.ros.realtime_process import apply, settings_of
from vslam_control.scenario.schema import SHARED

_KERNELS_WARM: list[float] = []


def warm_kernels(logger=None) -> float:
    """Compile or load every numba kernel of the per-step path once per process (world.offline_loop.compile_kernels), at
    configure: a realtime node that met them at its first step stalled for as long as that took (under a second
    from a warm cache, 17-24 s from an empty one, when the drive held the arm for the whole start-up). Returns the
    seconds it took the first time (0 afterwards)."""
    if _KERNELS_WARM:
        return 0.0
    from vslam_control.world.offline_loop import compile_kernels

    seconds = compile_kernels()
    _KERNELS_WARM.append(seconds)
    if logger is not None:
        logger.info(f'compiled kernels ready in {seconds:.2f} s')
    return seconds


class PipelineLifecycle:
    """PipelineNode's transitions (its docstring tells the lifecycle): the hooks a subclass fills (setup, activate,
    deactivate), the callbacks rclpy's state machine calls, and the release of everything configure made."""

    def setup(self) -> None:
        """configure: parameters, model, publishers (the subclass's constructor work)."""

    def activate(self) -> None:
        """After the subscriptions are made on activate: start what the node publishes by itself."""

    def deactivate(self) -> None:
        """deactivate: stop taking inputs (default), so nothing more is published."""
        self._unsubscribe_all()

    def start(self) -> None:
        """configure, then activate (what autostart does); a failed configure raises its ConfigError."""
        if self.trigger_configure() != TransitionCallbackReturn.SUCCESS:
            raise ConfigError(self.NODE_NAME, f'configure failed: {self.configure_error}')
        self.trigger_activate()

    def _LifecycleNodeMixin__change_state(self, transition_id: int) -> TransitionCallbackReturn:
        """rclpy 7.1's change_state service raises out of its callback for a transition the current state does not
        have (a request by id), which kills the node: here such a request is refused (FAILURE), as rclcpp does."""
        from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy

        try:
            return LifecycleNode._LifecycleNodeMixin__change_state(self, transition_id)
        except _rclpy.RCLError as exc:
            self.get_logger().warning(f'refused lifecycle transition {transition_id} in state '
                                      f'{self._state_machine.current_state[1]}: {exc}')
            return TransitionCallbackReturn.FAILURE

    def create_timer(self, *args, **kwargs):
        timer = super().create_timer(*args, **kwargs)
        self._made_timers.append(timer)
        return timer

    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        try:
            self.setup()
        except Exception as exc:                     # any reason is the node's answer to configure, in one line
            self.configure_error = str(exc) if isinstance(exc, ConfigError) else f'{type(exc).__name__}: {exc}'
            if not self.autostart:               # (standalone, run_nodes prints the one line and exits 2)
                self.get_logger().error(f'configure failed: {self.configure_error}')
            self._release()
            return TransitionCallbackReturn.FAILURE
        if getattr(self, 'mode', '') == 'realtime':
            warm_kernels(self.get_logger())
        self.configure_error = ''
        return TransitionCallbackReturn.SUCCESS

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        if not self._subs:                            # (a node that kept its inputs while inactive has them)
            for spec in self._sub_specs:
                self._make_subscription(*spec)
        self.active = True
        self.activate()
        if getattr(self, 'mode', '') == 'realtime':
            if getattr(self, '_input_watch', None) is None:
                self.start_input_watch()
            if self.bus is not None:
                self.bus.share_clock(self)
            settings = settings_of(self.scn.sections[SHARED])
            if settings.any:
                logger = self.get_logger()
                self.realtime_process = apply(settings, logger.warning, logger.info)
        return super().on_activate(state)

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        self.active = False
        self.deactivate()
        return super().on_deactivate(state)

    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._release()
        return TransitionCallbackReturn.SUCCESS

    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        self.active = False
        self._release()
        return TransitionCallbackReturn.SUCCESS

    def on_error(self, state: LifecycleState) -> TransitionCallbackReturn:
        self.active = False
        self._release()
        return TransitionCallbackReturn.SUCCESS

    def _release(self) -> None:
        """Everything configure made: subscriptions, timers, publishers, the parameter callback."""
        self._unsubscribe_all()
        self._sub_specs.clear()
        for timer in self._made_timers:
            self.destroy_timer(timer)
        self._made_timers.clear()
        for pub in self._counted:
            self.destroy_publisher(pub._pub)
        self._counted.clear()
        if self._param_callback is not None:
            self.remove_on_set_parameters_callback(self._param_callback)
            self._param_callback = None
        self.guard = None
        self._input_watch = None
        self._heartbeat = None                       # (its idle timer is among the timers above)

    def _unsubscribe_all(self) -> None:
        for topic, sub, callback in self._subs:
            if sub is None:
                self.bus.unsubscribe(topic, callback)
            else:
                self.destroy_subscription(sub)
            if self.guard is not None:
                self.guard.unwatch(topic)
        self._subs.clear()
