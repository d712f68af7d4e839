"""Recording and analysis: runs into rosbag2 (MCAP) bags and back out as a log, the metrics and figures of a run,
the topics of the ROS viewers, the arm's TF tree and the health rules of ``/diagnostics``. No rclpy.

- :mod:`.bag_writer`: :class:`~.bag_writer.BagWriter` (raw CDR in, MCAP out, each topic's QoS in the metadata),
  the Jazzy ``typestore``.
- :mod:`.bag_validation`: every replayed message checked (a bad one is skipped and counted per topic and reason),
  :class:`~.bag_validation.Streams` (the run's signals as arrays).
- :mod:`.bag_reader`: opening a bag (``open_reader``: one-line errors for missing or damaged bags) and reading its
  streams (``read_streams``).
- :mod:`.bag_replay`: a bag → :class:`~.metrics.RunLog` (``read_run_log``), the same log the offline loop makes.
- :mod:`.bag_repair`: a bag cut short by a kill (no summary, no metadata.yaml) rebuilt from its readable prefix.
- :mod:`.metrics`: :class:`~.metrics.RunLog` and the metrics of a run (tracking and estimation errors,
  convergence, recovery), shared by the offline loop, the replay and the studies.
- :mod:`.plots`: the figures of a run and of a study (matplotlib, Agg).
- :mod:`.visualization`: the derived topics for the ROS tools (robot description, TF, markers, paths, errors).
- :mod:`.tf_tree`: the arm's TF tree from joint states (Pinocchio forward kinematics, one transform per joint).
- :mod:`.health`: each node's health on ``/diagnostics``: the level rules and when to report.
"""

__all__ = ['bag_reader', 'bag_repair', 'bag_replay', 'bag_validation', 'bag_writer', 'health', 'metrics', 'plots',
           'tf_tree', 'visualization']
