"""The ROS 2 adapters: thin rclpy nodes over the other parts. Messages in (``contract/``), arrays into the same
components the offline loop uses (``scenario/components.py``), a ``step``, a publish.

The nodes (each a ``ros2 run`` executable):
- :mod:`.simulator_node` (the arm, ``/clock``), :mod:`.landmark_node` (the simulated landmark camera),
  :mod:`.camera_node` (rendered images), :mod:`.marker_detector_node` (images → landmarks),
  :mod:`.observer_node`, :mod:`.controller_node`, :mod:`.command_watchdog_node` (the safe hold of a forward_command
  arm whose controller stops commanding); :mod:`.composed` (all of them in one process),
  :mod:`.viz_node` (``vslam_viz``: the viewers' topics live), :mod:`.recorder` (the bag, in ``vslam_run``).

What they share:
- :mod:`.pipeline_node`: :class:`~.pipeline_node.PipelineNode`, the managed-node base, put together from
  :mod:`.pipeline_lifecycle`, :mod:`.pipeline_parameters`, :mod:`.pipeline_inputs` and :mod:`.pipeline_outputs`;
  :mod:`.frame_sensor` (the base of the camera-side nodes).
- :mod:`.parameters` (the schema as declared ROS parameters), :mod:`.qos` (the topic table's QoS as rclpy profiles),
  :mod:`.spinning` (main() of one node or composed nodes, the spin loop), :mod:`.local_bus` (the in-process hand-off
  of composed nodes, counted publishers), :mod:`.input_gate` (frame, stamp, step window and source checks; drops
  counted per reason), :mod:`.step_clock` (the control-step grid), :mod:`.intrusion` (who may publish),
  :mod:`.lifecycle_manager` (bringing managed nodes up, as nav2_lifecycle_manager does), :mod:`.buffers` (buffers of
  a long realtime run, resident from the start), :mod:`.realtime_process` (SCHED_FIFO, locked memory, the garbage
  collector out of the cycle, CPU affinity: as controller_manager runs).

The attacker node of the intrusion tests is not here: it is ``rehearsal/outsider.py``.
"""

__all__ = ['buffers', 'camera_node', 'command_watchdog_node', 'composed', 'controller_node', 'frame_sensor',
           'input_gate', 'intrusion', 'landmark_node', 'lifecycle_manager', 'local_bus', 'marker_detector_node',
           'observer_node', 'parameters', 'pipeline_inputs', 'pipeline_lifecycle', 'pipeline_node',
           'pipeline_outputs', 'pipeline_parameters', 'qos', 'realtime_process', 'recorder', 'simulator_node',
           'spinning', 'step_clock', 'viz_node']
