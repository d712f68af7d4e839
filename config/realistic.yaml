# The paper's task under realistic sensing: range, bearing and velocity noise, a velocity bias, dropouts and a
# limited, partly occluded field of view. Same arm, landmarks and anchors as paper.yaml.
# Run offline:   vslam_sim --config config/realistic.yaml --out out/realistic
/**:
  ros__parameters:
    use_sim_time: true
    robot_file: robots/long_arm.urdf
    ee_frame: tool0
    camera_xyz: [0.0, 0.0, 0.0]
    camera_rpy: [0.0, 0.0, -1.5707963267948966]
    base_frame: base_link
    camera_frame: camera
    control_rate_hz: 1000.0
    camera_rate_hz: 100.0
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
    # MEMS-class velocity sensing on the end effector
    twist_noise_angular: 0.002        # rad/s per sample
    twist_noise_linear: 0.002         # m/s per sample
    twist_bias_angular: [0.001, -0.0005, 0.0008]
    twist_bias_linear: [0.001, 0.0005, -0.001]
    seed: 11

landmark_node:
  ros__parameters:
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
    # stereo/RGB-D class depth: 2 mm + 0.1 % of range, 1 mrad bearing
    range_noise_m: 0.002
    range_noise_rel: 0.001
    bearing_noise_rad: 0.001
    dropout_probability: 0.1
    frame_dropout_probability: 0.02
    # an occluder (e.g. a tool or cable) hiding a 15 deg cone in the upper left of the image
    occluder_direction: [-0.4, -0.4, 0.82]
    occluder_half_angle_deg: 15.0
    seed: 12

observer_node:
  ros__parameters:
    variant: hybrid
    k_o: 5.0
    k_map: 20.0
    k_anchor: 5.0
    initial_position: [3.6, 1.0, 0.0]
    initial_rpy: [0.0, 0.0, 0.0]

controller_node:
  ros__parameters:
    variant: warped
    G: [40.0, 50.0, 60.0, 100.0]
    kd: [20.0, 20.0, 20.0, 20.0, 20.0, 20.0]
    feedforward: true
    # the controller's own friction model is 20 % off the true one (URDF values are the truth)
    friction_viscous: [320.0, 640.0, 400.0, 4.0, 3.2, 1.6]
    friction_coulomb: [120.0, 240.0, 160.0, 1.6, 1.2, 0.8]
    startup_hold: true
    # with noise U does not go to zero: release when it reaches the noise floor
    hold_release_potential: 1.0e-3
    square_side_m: 0.5
    square_axes: yz
    square_start_s: 8.0
    side_duration_s: 2.5
