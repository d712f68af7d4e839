# The calibration motion through the camera (issue 27): config/camera.yaml's arm, camera, markers, observer and
# controller, with the controller doing the calibration motion instead of the square (controller_node.trajectory:
# calibration): from its start pose the camera is turned by 20 deg about each camera axis both ways, then about the
# diagonals (12 poses), shifted by up to 3 cm, each move 1.5 s with a quintic time law and each pose held 1 s
# (sharp images, a settled arm), then back to the start; the anchors stay in view. It is what vslam_calibrate
# calibrates from: record every image and /joint_states with
#     vslam_run --config config/calibration.yaml --bag bags/calibration
# (lockstep; every image is recorded unless --image-every is given).
#
# The camera runs at 10 Hz here, not camera.yaml's 50: a 1280x960 mono8 image is 1.2 MB, and every image of the
# 38 s motion is recorded (380 images, about 0.5 GB; at 50 Hz 2.3 GB). The arm dwells 1 s at each pose: 10 sharp
# frames per pose, and 15 during each move for the time offset.
#
# The rehearsal in simulation (docs/calibration.md, "The calibration rehearsal"): the simulated world differs from
# what the nodes are told, by the errors a calibration must find:
# - the camera mount: 5 mm and 1 deg off camera_xyz / camera_rpy (simulator_node.true_camera_xyz / true_camera_rpy);
# - anchor 101: 10 mm off its anchor_positions entry (landmark_node.true_anchor_positions);
# - the camera's clock: 40 ms ahead of the arm's, the frame stamped t shows the world at t - 40 ms
#   (/**.camera_clock_offset_s; the observer is told 0, observer_node.camera_time_offset_s).
# These keys are the simulated world's only: on a real arm (no simulator_node, landmark_node or camera_node) they do
# nothing, and the file is the calibration motion as it is. Without them (--set simulator_node.true_camera_xyz=[]
# ...) the world is what the nodes are told.
/**:
  ros__parameters:
    use_sim_time: true
    robot_file: robots/long_arm.urdf
    ee_frame: tool0
    # camera optical frame (x right, y down, z forward) on the flange: z along tool0 +z
    camera_xyz: [0.0, 0.0, 0.0]
    camera_rpy: [0.0, 0.0, -1.5707963267948966]
    base_frame: base_link
    camera_frame: camera
    control_rate_hz: 1000.0
    camera_rate_hz: 10.0
    # the simulated camera's true clock, 40 ms ahead of the arm's (the observer is told 0)
    camera_clock_offset_s: 0.04
    sensor: camera
    marker_family: apriltag_36h11
    marker_size_m: 0.3
    anchor_marker_size_m: 0.3
    landmarks_per_marker: centre
    # the markers hang facing the arm's camera start position
    marker_facing_point: [3.0, 0.0, 1.3]
    # Four calibrated fiducials on the wall in front of the arm (non-coplanar: Q is positive definite, spec §6)
    anchor_ids: [100, 101, 102, 103]
    anchor_positions: [
      5.0, -1.0, 0.5,
      5.5, 1.0, 0.7,
      4.8, 0.3, 2.3,
      6.0, -0.4, 1.8,
    ]

simulator_node:
  ros__parameters:
    q0: [0.0, -0.9, 1.2, 0.0, -0.3, 0.0]
    duration_s: 38.0
    # the simulated world's true camera mount: 5 mm (3, -4, 0) and 1 deg (about the camera's x axis) off the told
    # camera_xyz [0, 0, 0] / camera_rpy [0, 0, -pi/2]
    true_camera_xyz: [0.003, -0.004, 0.0]
    true_camera_rpy: [0.017453292519943295, 0.0, -1.5707963267948966]
    twist_noise_angular: 0.0
    twist_noise_linear: 0.0

landmark_node:
  ros__parameters:
    # 20 map landmarks (unknown to the observer) between 1.6 and 3.2 m in front of the camera
    landmark_ids: [0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15, 16, 17, 18, 19]
    landmark_positions: [
      5.600, -0.911, 0.896,
      6.036, -1.087, 2.489,
      5.841, 0.360, 1.525,
      4.960, -1.459, 2.403,
      5.080, -1.486, 1.863,
      5.998, 0.048, 2.129,
      4.608, -0.108, 0.438,
      5.914, 1.335, 1.607,
      5.875, 0.414, 1.520,
      5.349, 0.045, 2.465,
      5.085, -0.010, 1.139,
      5.045, -0.808, 1.755,
      5.008, -1.562, 0.354,
      5.312, -0.984, 1.208,
      5.407, 0.615, 1.040,
      5.486, -0.958, 0.591,
      6.193, -0.417, 2.322,
      5.868, -1.588, 1.187,
      5.595, 1.056, 2.745,
      6.182, -1.106, 1.734,
    ]
    fov_deg: 100.0
    # the simulated world's true anchors: anchor 101 10 mm (0, 6, 8) off its calibrated position
    true_anchor_positions: [
      5.0, -1.0, 0.5,
      5.5, 1.006, 0.708,
      4.8, 0.3, 2.3,
      6.0, -0.4, 1.8,
    ]
    max_range_m: 8.0

camera_node:
  ros__parameters:
    image_width: 1280
    image_height: 960
    fx: 600.0
    fy: 600.0
    cx: 639.5
    cy: 479.5
    distortion: [-0.12, 0.03, 0.0, 0.0, 0.0]
    pixel_noise_std: 2.0
    noise_seed: 4

marker_detector_node:
  ros__parameters:
    max_reprojection_px: 1.0
    border_margin_px: 2.0
    max_view_angle_deg: 75.0

observer_node:
  ros__parameters:
    variant: hybrid
    k_o: 5.0
    k_map: 20.0
    k_anchor: 5.0
    # the paper's start: position (3.6, 1, 0) m; attitude: identity, i.e. the optical axis pointing up
    # instead of forward (a 120 deg error)
    initial_position: [3.6, 1.0, 0.0]
    initial_rpy: [0.0, 0.0, 0.0]

controller_node:
  ros__parameters:
    variant: warped
    G: [40.0, 50.0, 60.0, 100.0]
    kd: [20.0, 20.0, 20.0, 20.0, 20.0, 20.0]
    feedforward: true
    startup_hold: true
    # measured points carry pixel noise: U settles at a noise floor instead of going to zero
    hold_release_potential: 1.0e-3
    trajectory: calibration
    calibration_poses: 12
    calibration_rotation_deg: 20.0
    calibration_translation_m: 0.03
    calibration_start_s: 4.0
    calibration_move_s: 1.5
    calibration_dwell_s: 1.0
