# The rehearsal of a real arm (issue 25), on this machine: the observer and the controller configured exactly as
# for a ros2_control arm (README, "Driving a real arm"), against a simulator that behaves like one: its own clock
# (the system clock, epoch stamps, no /clock), 500 Hz updates with jitter (std 100 us, 1 % of them 2 ms late),
# joint_state_broadcaster's joint list (its own order, a gripper joint, NaN efforts), forward_command_controller's
# hold-the-last-command semantics, no /ee_twist; and a camera at 30 Hz (not a divisor of 500) that stamps its frames
# on its own clock, 40 ms after the exposure (a driver stamping the host receive time), delivered 40 ms late.
# Run:  vslam_run --config config/rehearsal.yaml --mode realtime
# The paper's arm, landmarks, anchors and square as in paper.yaml.
/**:
  ros__parameters:
    # ---- what a real arm needs (the same values on the arm)
    use_sim_time: false                    # no /clock: every node takes its time from the stamps
    command_interface: forward_command     # ros2_control's forward_command_controller (effort)
    joints: [slew, lift, tilt, wrist_yaw, wrist_pitch, wrist_roll]   # its controllers.yaml joint list
    twist_source: joint_states             # the camera's twist is J(q)q̇ of /joint_states: no /ee_twist
    trusted_publishers: ['/joint_states=/joint_state_broadcaster']  # the arm's broadcaster
    # ---- the rehearsal's simulated camera: stamps on its own clock 40 ms after the exposure, delivered then
    camera_clock_offset_s: 0.04
    latency_s: 0.04
    robot_file: robots/long_arm.urdf
    ee_frame: tool0
    # camera optical frame (x right, y down, z forward) on the flange: z along tool0 +z
    camera_xyz: [0.0, 0.0, 0.0]
    camera_rpy: [0.0, 0.0, -1.5707963267948966]
    base_frame: base_link
    camera_frame: camera
    control_rate_hz: 500.0                 # the arm's update rate (controller_manager update_rate)
    camera_rate_hz: 30.0                   # the camera's own rate: any rate, no divisor needed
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
    # ---- behave like a ros2_control arm
    arm_clock: wall                        # epoch stamps at each update, no /clock
    update_jitter_s: 0.0001
    late_update_fraction: 0.01
    late_update_s: 0.002
    extra_joints: [gripper_finger_joint]   # listed by the broadcaster, not in the model: ignored by name
    shuffle_joints: true
    nan_efforts: true                      # no effort state interface
    publish_ee_twist: false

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
    # the camera stamps frames 40 ms after their exposure (measure it: vslam_calibrate, or the driver's docs)
    camera_time_offset_s: 0.04

controller_node:
  ros__parameters:
    variant: warped
    G: [40.0, 50.0, 60.0, 100.0]
    kd: [20.0, 20.0, 20.0, 20.0, 20.0, 20.0]
    feedforward: true
    startup_hold: true
    hold_release_potential: 1.0e-6
    square_side_m: 0.5
    square_axes: yz
    square_start_s: 8.0
    side_duration_s: 2.5
