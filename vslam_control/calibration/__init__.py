"""Camera calibration from the package's own markers: the camera mount on the flange, the anchors and the time offset.

- :mod:`.hand_eye`: the mount (and optionally the anchors' centres and the camera's time offset) from one recorded
  motion, by Levenberg-Marquardt on the reprojection error of the anchor markers' corners, with 1σ from the
  residuals and a refusal of motions that do not make the unknowns observable.
- :mod:`.mount_bag`: that motion read from a rosbag2 bag of ``vslam_run`` (joint states, images, camera info, the
  run's params.yaml), the markers found by the package's detector; the params overlay it writes.
- :mod:`.mount_simulated`: a simulated calibration motion with a known mount, anchors and time offset.
"""

__all__ = ['hand_eye', 'mount_bag', 'mount_simulated']
