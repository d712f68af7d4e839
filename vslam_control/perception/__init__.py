"""Perception: square fiducial markers, the pinhole camera model, image rendering and marker detection.

Plain Python (numpy + OpenCV), no rclpy, like the rest of the core. Two sides, kept apart on purpose:

- the simulated camera, :mod:`.render`, which reads the true marker layout and camera pose;
- the front end, :mod:`.detector`, which sees only an image, the calibrated intrinsics and the marker ids and
  sizes it is told about (what a real deployment has); it never imports :mod:`.render`.

:mod:`.markers` (families, ids, sizes, poses on the wall, printable images) and :mod:`.camera_model` (K, D) are
shared by both; :mod:`.camera_sensor` joins them into the landmark sensor of the offline loop.
"""

__all__ = ['camera_model', 'camera_sensor', 'detector', 'markers', 'render']
