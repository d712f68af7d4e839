# config/camera.yaml on the MuJoCo plant, through MuJoCo's rendered camera (issue 26, item 4). A copy of
# config/camera.yaml (there is no include mechanism) that differs from it only in three keys, which
# test/test_mujoco_camera.py checks: simulator_node.plant mujoco, simulator_node.mujoco_integrator implicitfast, and
# camera_node.renderer mujoco (what auto picks on this plant, written out): the images are rendered by MuJoCo's
# offscreen renderer (world/mujoco_camera.py: needs MUJOCO_GL=egl or osmesa) from the same markers, layout and
# camera_info, and finished by the package's distortion and noise step.
# Run offline:   vslam_sim --config config/camera_mujoco.yaml --out out/camera_mujoco
# Measured:      python bench/mujoco_camera.py (MuJoCo's images against the package's, on this plant)
#
# The comments below are camera.yaml's.
# The paper's experiment (config/paper.yaml) seen through a camera: every landmark and anchor is a printed
# AprilTag 36h11 marker; camera_node renders 1280x960 mono8 images at 50 Hz, marker_detector_node finds the markers
# and measures them (solvePnP, IPPE square), and the observer and controller run unchanged on those detections.
# Run offline:   vslam_sim --config config/camera.yaml --out out/camera
# Full loop:     vslam_run --config config/camera.yaml
#
# Why these numbers (landmarks 1.6-3.4 m from the camera, spread over +-38 deg horizontally and +-29 deg
# vertically from the start pose, and the camera moving 0.5 m while it draws the square):
# - a wide-angle lens, 94 x 77 deg field of view, so that the four anchors stay in view over the whole square:
#   a narrower lens loses anchors at the corners, and with them the absolute frame;
# - such a lens distorts: plumb_bob k1 = -0.12, k2 = 0.03 (typical of a 3.5 mm lens on a 1/3" sensor), which the
#   detector removes with the calibrated D;
# - 1280x960 (a 1.2 MP global-shutter machine-vision camera at 50 fps), f = 600 px: the 0.30 m markers are
#   50-100 px wide at 1.8-3.4 m (6-12 px per cell). With the same lens at 640x480 (f = 300 px) they are
#   25-50 px (3-6 px per cell): detection still works, but a tenth of a pixel of corner error is then 0.3-0.5 %
#   of depth per marker, and the loop tracks the square less accurately (docs/camera.md;
#   python bench/camera_loop.py measures both);
# - 0.30 m markers (black square 300 mm, printed on A2): most are 0.43-0.7 m from their nearest neighbour, so
#   larger ones would hide more of each other (from the start pose six map markers are already partly behind
#   nearer ones, ids 2 and 8 are 6 cm apart);
# - 50 Hz, a rate such a camera reaches and that divides the 1 kHz control rate; pixel noise of 2 grey levels
#   (a well-lit industrial sensor); no motion blur by default (the camera moves at most 0.2 m/s: under 0.5 px
#   in a 1 ms exposure): camera_node.exposure_s turns it on.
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
    camera_rate_hz: 50.0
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
    duration_s: 20.0
    twist_noise_angular: 0.0
    twist_noise_linear: 0.0
    plant: mujoco
    mujoco_integrator: implicitfast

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
    renderer: mujoco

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
    square_side_m: 0.5
    square_axes: yz
    square_start_s: 8.0
    side_duration_s: 2.5
