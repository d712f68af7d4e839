# The paper's experiment (config/paper.yaml) on an independent plant: MuJoCo's model of the same URDF
# (robots/long_arm.urdf, imported by MuJoCo's own importer and checked against Pinocchio's M and bias forces at
# load), integrated by MuJoCo's implicitfast integrator, while the observer and the controller keep their Pinocchio
# model. Everything else is paper.yaml's, key for key (test/test_mujoco_plant.py checks that only
# simulator_node.plant and simulator_node.mujoco_integrator differ).
# Run offline:   vslam_sim --config config/paper_mujoco.yaml --out out/paper_mujoco
# Full loop:     vslam_run --config config/paper_mujoco.yaml
# Model error:   add --set simulator_node.mujoco_payload_fraction=0.25 (or mujoco_dry_friction=true,
#                mujoco_armature=[...]); python bench/mujoco_plant.py measures the table of docs/results.md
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
    camera_rate_hz: 100.0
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
    plant: mujoco
    mujoco_integrator: implicitfast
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
