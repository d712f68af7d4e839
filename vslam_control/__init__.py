"""vslam_control: task-space torque control of a robot arm from a hybrid visual SLAM observer.

The package is cut into parts by role (README, Layout, has the map and the import rules that
``test/test_layout.py`` checks): ``method`` (the paper's method as corrected), ``perception`` (the camera path),
``contract`` (topics and messages), ``scenario`` (the schema and the components), ``recording`` (bags, metrics,
plots, viewers, health), ``world`` (the simulated arm and sensors, the offline loop), ``studies``, ``ros`` (the
rclpy adapters), ``cli`` (the console scripts) and ``rehearsal`` (fault and intrusion harnesses). Only ``ros``,
``cli`` and ``rehearsal`` import rclpy.
"""

__version__ = '0.1.0'
