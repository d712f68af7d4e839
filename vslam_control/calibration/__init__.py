"""Calibration from the package's own markers: the camera's intrinsics, its mount on the flange, the anchors and
the camera's time offset.

- :mod:`.board`: :class:`~.board.MarkerBoard`, a grid of markers of one family (rows x cols, marker side and gap
  in metres, consecutive ids from a first id): OpenCV's ``cv2.aruco.GridBoard`` for detection, and the board as a
  :class:`~vslam_control.perception.markers.MarkerLayout` placed in the world, which both renderers draw.
- :mod:`.sources`: the views of a calibration: the images of a directory, or ``sensor_msgs/Image`` messages of a
  rosbag2 bag (one topic), as grey images.
- :mod:`.intrinsics`: K and the distortion (plumb_bob or rational_polynomial) from the views with OpenCV: the
  board's corners found in each view, poor views rejected with their reason, the reprojection RMS, the coverage of
  the image, the standard deviations; written as a ROS camera_info YAML and as the ``camera_node`` section of a
  scenario.
- :mod:`.simulated`: well-spread poses of a camera in front of the board and the views a renderer (the package's
  or MuJoCo's, passed in) draws from them: a recording with known intrinsics.
- :mod:`.hand_eye`: the mount (and optionally the anchors' centres and the camera's time offset) from one recorded
  motion, by Levenberg-Marquardt on the reprojection error of the anchor markers' corners, with 1σ from the
  residuals and a refusal of motions that do not make the unknowns observable.
- :mod:`.mount_bag`: that motion read from a rosbag2 bag of ``vslam_run`` (joint states, images, camera info, the
  run's params.yaml), the markers found by the package's detector; the params overlay it writes.
- :mod:`.mount_simulated`: a simulated calibration motion with a known mount, anchors and time offset.
"""

__all__ = ['board', 'hand_eye', 'intrinsics', 'mount_bag', 'mount_simulated', 'simulated', 'sources']
