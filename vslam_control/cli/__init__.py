"""The command line: the console scripts, each a thin layer that parses its options, calls the other parts and
turns a :class:`~vslam_control.errors.ConfigError` into one line on stderr and exit code 2.

- :mod:`.sim` (``vslam_sim``): the closed loop in one process, no ROS.
- :mod:`.run` (``vslam_run``): the whole ROS 2 pipeline, recorded to a bag, ending with the replay's metrics;
  :mod:`.pipeline_run` (one run: the recorder, the node processes, the watch, the end), :mod:`.supervisor` (the node
  processes), :mod:`.node_options` (the parameter file and the per-node options), :mod:`.dds` (the domain and the
  Fast DDS profile), :mod:`.intrusion_monitor`, :mod:`.run_report`, :mod:`.netns` (``--netns``), :mod:`.isolate`
  (``--isolate``).
- :mod:`.replay` (``vslam_replay``): metrics and figures of a recorded bag.
- :mod:`.study` (``vslam_study``): the Monte-Carlo study, locally or on a Dask cluster.
- :mod:`.markers` (``vslam_markers``): printable markers at their true size, and calibration boards.
- :mod:`.calibrate` (``vslam_calibrate``): camera calibration from the package's markers (subcommands): the
  intrinsics from views of a board, and (:mod:`.calibrate_mount`) the camera mount, the anchors and the time offset
  from a recorded calibration motion, written as a params overlay.
- :mod:`.common`: the error convention and the output folder every tool shares.

The nodes' own entry points (``simulator_node``, ...) are in ``ros/``.
"""

__all__ = ['calibrate', 'calibrate_mount', 'common', 'dds', 'intrusion_monitor', 'isolate', 'markers', 'netns',
           'node_options', 'pipeline_run', 'replay', 'run', 'run_report', 'sim', 'study', 'supervisor']
