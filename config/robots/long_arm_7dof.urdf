<?xml version="1.0"?>
<!--
  long_arm_7dof: long_arm.urdf (read its header for the sources and the 6-DOF geometry) with a 7th revolute joint,
  a rotator (telescope_roll, about the boom axis) between the telescope tip and the wrist, so the arm is redundant
  for the 6-D camera task (vslam_control issue 14; the controller adds a null-space posture task, spec §8).
  Everything else is unchanged; with telescope_roll = 0 the kinematics are those of long_arm.urdf (the rotator
  has no length: the wrist yaw axis crosses it at its centre), and the dynamics differ only by the 10 kg rotator.

  Chain: base_link -slew(z)- slew_link -lift(y)- lift_boom -tilt(y)- tilt_boom =telescope_fixed= telescope
         -telescope_roll(x)- rotator_link -wrist_yaw(z)- wrist_yaw_link -wrist_pitch(y)- wrist_pitch_link
         -wrist_roll(x)- wrist_roll_link =tool0_fixed= tool0

  Nominal start configuration (joint order slew, lift, tilt, telescope_roll, wrist_yaw, wrist_pitch, wrist_roll):
    q0 = [0.0, -0.9, 1.2, 0.0, 0.0, -0.3, 0.0]   (the same camera pose as long_arm.urdf at its q0)
  Redundancy: at q0 the rotator axis (the boom, 17.2 deg below horizontal) and the wrist roll axis (levelled by
  the wrist pitch) are 17.2 deg apart, so J (6 x 7) has full rank 6 and a one-dimensional null space, mostly
  rotator / wrist motion.
-->
<robot name="long_arm_7dof">
  <link name="base_link">
    <inertial>
      <!-- plausible assumption: 500 kg steel foundation plate 0.8 x 0.8 x 0.2 m (fixed, does not enter the dynamics) -->
      <mass value="500"/>
      <!-- COM: plausible assumption: geometric centre of the primitive -->
      <origin xyz="0 0 0.1" rpy="0 0 0"/>
      <!-- inertia about the COM, solid box 0.8 x 0.8 x 0.2 m: Ixx = m(ly^2+lz^2)/12, Iyy = m(lx^2+lz^2)/12, Izz = m(lx^2+ly^2)/12 -->
      <inertia ixx="28.3333" ixy="0" ixz="0" iyy="28.3333" iyz="0" izz="53.3333"/>
    </inertial>
    <visual>
      <!-- simple primitive with the same dimensions as the inertia model -->
      <origin xyz="0 0 0.1" rpy="0 0 0"/>
      <geometry><box size="0.8 0.8 0.2"/></geometry>
    </visual>
  </link>
  <joint name="slew" type="revolute">
    <parent link="base_link"/>
    <child link="slew_link"/>
    <!-- plausible assumption: slew bearing on top of the 0.2 m foundation plate -->
    <origin xyz="0 0 0.2" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <!-- limits [rad]: plausible assumption: +-166 deg slew (hose routing), like typical timber/service cranes; effort [N m]: plausible assumption: 20 kNm slew drive (no gravity load; ~4.3e3 kg m^2 outstretched inertia x 0.6 rad/s^2 = 2.6 kNm, plus friction); velocity [rad/s]: plausible assumption: 0.5 rad/s hydraulic slew -->
    <limit lower="-2.9" upper="2.9" effort="20000" velocity="0.5"/>
    <!-- TRUE friction used by the simulator: plausible assumption: viscous 400 N m s/rad, Coulomb 150 N m (slew bearing + gear) -->
    <dynamics damping="400" friction="150"/>
  </joint>
  <link name="slew_link">
    <inertial>
      <!-- plausible assumption: 400 kg slew column with slew gear and lift-cylinder mounts, 1.0 m tall -->
      <mass value="400"/>
      <!-- COM: plausible assumption: geometric centre of the primitive -->
      <origin xyz="0 0 0.5" rpy="0 0 0"/>
      <!-- inertia about the COM, solid cylinder r = 0.2 m, L = 1.0 m along z: Ixx = Iyy = m(3r^2+L^2)/12, Izz = m r^2/2 -->
      <inertia ixx="37.3333" ixy="0" ixz="0" iyy="37.3333" iyz="0" izz="8"/>
    </inertial>
    <visual>
      <!-- simple primitive with the same dimensions as the inertia model -->
      <origin xyz="0 0 0.5" rpy="0 0 0"/>
      <geometry><cylinder radius="0.2" length="1.0"/></geometry>
    </visual>
  </link>
  <joint name="lift" type="revolute">
    <parent link="slew_link"/>
    <child link="lift_boom"/>
    <!-- plausible assumption: lift pivot at the top of the 1.0 m slew column (1.2 m above base_link) -->
    <origin xyz="0 0 1" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <!-- limits [rad]: plausible assumption: boom from 80 deg up (q=-1.4) to 34 deg down (q=+0.6); positive q lowers the boom (right-hand rule about +y); effort [N m]: plausible assumption: 40 kNm; gravity torque outstretched horizontally is 17.4 kNm, leaving margin for 2 m/s^2 tip acceleration and friction; velocity [rad/s]: plausible assumption: 0.4 rad/s hydraulic lift -->
    <limit lower="-1.4" upper="0.6" effort="40000" velocity="0.4"/>
    <!-- TRUE friction used by the simulator: plausible assumption: viscous 800 N m s/rad, Coulomb 300 N m (cylinder seals + pins) -->
    <dynamics damping="800" friction="300"/>
  </joint>
  <link name="lift_boom">
    <inertial>
      <!-- Petrovic and Mattila 2022: lift boom mass 307.3 kg; COM at mid-length is a plausible assumption -->
      <mass value="307.3"/>
      <!-- COM: COM at mid-length is a plausible assumption -->
      <origin xyz="0.50355 0 0" rpy="0 0 0"/>
      <!-- inertia about the COM, solid box 1.0071 x 0.2 x 0.2 m (length along x) about its centre: Ixx = m(ly^2+lz^2)/12, Iyy = m(lx^2+lz^2)/12, Izz = m(lx^2+ly^2)/12 -->
      <inertia ixx="2.04867" ixy="0" ixz="0" iyy="26.9976" iyz="0" izz="26.9976"/>
    </inertial>
    <visual>
      <!-- simple primitive with the same dimensions as the inertia model -->
      <origin xyz="0.50355 0 0" rpy="0 0 0"/>
      <geometry><box size="1.0071 0.2 0.2"/></geometry>
    </visual>
  </link>
  <joint name="tilt" type="revolute">
    <parent link="lift_boom"/>
    <child link="tilt_boom"/>
    <!-- Petrovic and Mattila 2022: lift boom length 1.0071 m (lift pivot to tilt pivot) -->
    <origin xyz="1.0071 0 0" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <!-- limits [rad]: plausible assumption: tilt boom from 17 deg above the lift boom line (q=-0.3) to folded (q=2.7 rad, 155 deg); effort [N m]: plausible assumption: 25 kNm; gravity torque outstretched horizontally is 9.4 kNm, leaving margin for 2 m/s^2 tip acceleration and friction; velocity [rad/s]: plausible assumption: 0.5 rad/s hydraulic tilt -->
    <limit lower="-0.3" upper="2.7" effort="25000" velocity="0.5"/>
    <!-- TRUE friction used by the simulator: plausible assumption: viscous 500 N m s/rad, Coulomb 200 N m (cylinder seals + pins) -->
    <dynamics damping="500" friction="200"/>
  </joint>
  <link name="tilt_boom">
    <inertial>
      <!-- Petrovic and Mattila 2022: tilt boom mass 54.6 kg; COM at mid-length is a plausible assumption -->
      <mass value="54.6"/>
      <!-- COM: COM at mid-length is a plausible assumption -->
      <origin xyz="0.5661 0 0" rpy="0 0 0"/>
      <!-- inertia about the COM, solid box 1.1322 x 0.16 x 0.16 m about its centre: Ixx = m(ly^2+lz^2)/12, Iyy = m(lx^2+lz^2)/12, Izz = m(lx^2+ly^2)/12 -->
      <inertia ixx="0.23296" ixy="0" ixz="0" iyy="5.94902" iyz="0" izz="5.94902"/>
    </inertial>
    <visual>
      <!-- simple primitive with the same dimensions as the inertia model -->
      <origin xyz="0.5661 0 0" rpy="0 0 0"/>
      <geometry><box size="1.1322 0.16 0.16"/></geometry>
    </visual>
  </link>
  <!-- Telescope held at a FIXED extension: modelled as a separate link on a fixed joint, which Pinocchio
       merges into tilt_boom (one rigid body). Origin x = 1.1322 - 0.2 = 0.9322 m: plausible assumption that
       0.2 m of the 1.2 m telescope stays inside the tilt boom, so it sticks out 1.0 m beyond the tilt-boom tip. -->
  <joint name="telescope_fixed" type="fixed">
    <parent link="tilt_boom"/>
    <child link="telescope"/>
    <origin xyz="0.9322 0 0" rpy="0 0 0"/>
  </joint>
  <link name="telescope">
    <inertial>
      <!-- Petrovic and Mattila 2022: telescope mass 570.2 kg, length 1.2 m; COM at mid-length is a plausible assumption -->
      <mass value="570.2"/>
      <!-- COM: COM at mid-length is a plausible assumption -->
      <origin xyz="0.6 0 0" rpy="0 0 0"/>
      <!-- inertia about the COM, solid box 1.2 x 0.14 x 0.14 m about its centre: Ixx = m(ly^2+lz^2)/12, Iyy = m(lx^2+lz^2)/12, Izz = m(lx^2+ly^2)/12 -->
      <inertia ixx="1.86265" ixy="0" ixz="0" iyy="69.3553" iyz="0" izz="69.3553"/>
    </inertial>
    <visual>
      <!-- simple primitive with the same dimensions as the inertia model -->
      <origin xyz="0.6 0 0" rpy="0 0 0"/>
      <geometry><box size="1.2 0.14 0.14"/></geometry>
    </visual>
  </link>
  <!-- The 7th joint of long_arm_7dof: a rotator at the telescope tip, turning the wrist about the boom axis. -->
  <joint name="telescope_roll" type="revolute">
    <parent link="telescope"/>
    <child link="rotator_link"/>
    <!-- Petrovic and Mattila 2022: telescope length 1.2 m (the rotator, then the wrist, at the telescope tip) -->
    <origin xyz="1.2 0 0" rpy="0 0 0"/>
    <axis xyz="1 0 0"/>
    <!-- limits [rad]: plausible assumption: +-92 deg hydraulic rotator (hose routing through the swivel); effort [N m]: plausible assumption: 600 N m rotator motor (the wrist and camera: about 0.2 kg m^2 about the boom axis at q0, 31 kg whose gravity torque about it is 0 with the wrist in the boom's vertical plane and below 100 N m otherwise; Coulomb / velocity_scale / I = 2 / 0.05 / 0.19 = 210 1/s, which the 1 kHz integrator handles, see the camera payload note); velocity [rad/s]: plausible assumption: 1.0 rad/s -->
    <limit lower="-1.6" upper="1.6" effort="600" velocity="1.0"/>
    <!-- TRUE friction used by the simulator: plausible assumption: viscous 6 N m s/rad, Coulomb 2 N m (swivel seals) -->
    <dynamics damping="6" friction="2"/>
  </joint>
  <link name="rotator_link">
    <inertial>
      <!-- plausible assumption: 10 kg compact rotator housing; the wrist yaw axis passes through its centre -->
      <mass value="10"/>
      <!-- COM: plausible assumption: geometric centre of the primitive, on the rotator axis at the joint -->
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <!-- inertia about the COM, solid cylinder r = 0.08 m, L = 0.1 m along x: Ixx = m r^2/2, Iyy = Izz = m(3r^2+L^2)/12 -->
      <inertia ixx="0.032" ixy="0" ixz="0" iyy="0.0243333" iyz="0" izz="0.0243333"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0" rpy="0 1.5708 0"/>
      <geometry><cylinder radius="0.08" length="0.1"/></geometry>
    </visual>
  </link>
  <joint name="wrist_yaw" type="revolute">
    <parent link="rotator_link"/>
    <child link="wrist_yaw_link"/>
    <!-- plausible assumption: the wrist yaw axis crosses the rotator axis at the rotator's centre (zero offset), so
         with telescope_roll = 0 the arm has the geometry of long_arm.urdf -->
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <!-- limits [rad]: plausible assumption: +-115 deg rotary actuator; effort [N m]: plausible assumption: 400 N m rotary actuator; velocity [rad/s]: plausible assumption: 1.5 rad/s -->
    <limit lower="-2" upper="2" effort="400" velocity="1.5"/>
    <!-- TRUE friction used by the simulator: plausible assumption: viscous 5 N m s/rad, Coulomb 2 N m -->
    <dynamics damping="5" friction="2"/>
  </joint>
  <link name="wrist_yaw_link">
    <inertial>
      <!-- plausible assumption: 12 kg rotary-actuator housing, 0.15 m long -->
      <mass value="12"/>
      <!-- COM: plausible assumption: geometric centre of the primitive -->
      <origin xyz="0.075 0 0" rpy="0 0 0"/>
      <!-- inertia about the COM, solid cylinder r = 0.06 m, L = 0.15 m along x: Ixx = m r^2/2, Iyy = Izz = m(3r^2+L^2)/12 -->
      <inertia ixx="0.0216" ixy="0" ixz="0" iyy="0.0333" iyz="0" izz="0.0333"/>
    </inertial>
    <visual>
      <!-- simple primitive with the same dimensions as the inertia model -->
      <origin xyz="0.075 0 0" rpy="0 1.5708 0"/>
      <geometry><cylinder radius="0.06" length="0.15"/></geometry>
    </visual>
  </link>
  <joint name="wrist_pitch" type="revolute">
    <parent link="wrist_yaw_link"/>
    <child link="wrist_pitch_link"/>
    <!-- plausible assumption: wrist yaw link length 0.15 m -->
    <origin xyz="0.15 0 0" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <!-- limits [rad]: plausible assumption: +-115 deg; effort [N m]: plausible assumption: 300 N m actuator; velocity [rad/s]: plausible assumption: 1.5 rad/s -->
    <limit lower="-2" upper="2" effort="300" velocity="1.5"/>
    <!-- TRUE friction used by the simulator: plausible assumption: viscous 4 N m s/rad, Coulomb 1.5 N m -->
    <dynamics damping="4" friction="1.5"/>
  </joint>
  <link name="wrist_pitch_link">
    <inertial>
      <!-- plausible assumption: 8 kg wrist pitch actuator, 0.12 m long -->
      <mass value="8"/>
      <!-- COM: plausible assumption: geometric centre of the primitive -->
      <origin xyz="0.06 0 0" rpy="0 0 0"/>
      <!-- inertia about the COM, solid cylinder r = 0.05 m, L = 0.12 m along x: Ixx = m r^2/2, Iyy = Izz = m(3r^2+L^2)/12 -->
      <inertia ixx="0.01" ixy="0" ixz="0" iyy="0.0146" iyz="0" izz="0.0146"/>
    </inertial>
    <visual>
      <!-- simple primitive with the same dimensions as the inertia model -->
      <origin xyz="0.06 0 0" rpy="0 1.5708 0"/>
      <geometry><cylinder radius="0.05" length="0.12"/></geometry>
    </visual>
  </link>
  <joint name="wrist_roll" type="revolute">
    <parent link="wrist_pitch_link"/>
    <child link="wrist_roll_link"/>
    <!-- plausible assumption: wrist pitch link length 0.12 m -->
    <origin xyz="0.12 0 0" rpy="0 0 0"/>
    <axis xyz="1 0 0"/>
    <!-- limits [rad]: plausible assumption: +-178 deg roll; effort [N m]: plausible assumption: 200 N m actuator; velocity [rad/s]: plausible assumption: 2.0 rad/s -->
    <limit lower="-3.1" upper="3.1" effort="200" velocity="2"/>
    <!-- TRUE friction used by the simulator: plausible assumption: viscous 2 N m s/rad, Coulomb 1 N m -->
    <dynamics damping="2" friction="1"/>
  </joint>
  <link name="wrist_roll_link">
    <inertial>
      <!-- plausible assumption: 5 kg roll actuator + flange + camera, 0.08 m long -->
      <mass value="5"/>
      <!-- COM: plausible assumption: geometric centre of the primitive -->
      <origin xyz="0.04 0 0" rpy="0 0 0"/>
      <!-- inertia about the COM, solid cylinder r = 0.05 m, L = 0.08 m along x: Ixx = m r^2/2, Iyy = Izz = m(3r^2+L^2)/12 -->
      <inertia ixx="0.00625" ixy="0" ixz="0" iyy="0.00579167" iyz="0" izz="0.00579167"/>
    </inertial>
    <visual>
      <!-- simple primitive with the same dimensions as the inertia model -->
      <origin xyz="0.04 0 0" rpy="0 1.5708 0"/>
      <geometry><cylinder radius="0.05" length="0.08"/></geometry>
    </visual>
  </link>
  <!-- Wrist flange / end-effector frame. Placed at the end of the 0.08 m roll link (plausible assumption).
       rpy = (0, pi/2, 0) turns tool0 so that its +z axis is the roll axis (+x of wrist_roll_link): the camera
       mounted on tool0 looks along the approach direction. -->
  <joint name="tool0_fixed" type="fixed">
    <parent link="wrist_roll_link"/>
    <child link="tool0"/>
    <origin xyz="0.08 0 0" rpy="0 1.5707963267948966 0"/>
  </joint>
  <!-- massless flange frame -->
  <link name="tool0"/>
  <!-- Camera payload: plausible assumption: stereo/RGB-D camera in a protective housing plus its mounting plate,
       6 kg, a 0.12 x 0.30 x 0.25 m box whose centre sits on the roll axis 0.06 m beyond the flange. Besides being
       physical, its roll inertia keeps the wrist_roll friction-to-inertia ratio (Coulomb / velocity_scale / I)
       near 240 1/s, which a 1 kHz fixed-step integrator handles; the bare 0.006 kg m^2 roll link gave 3200 1/s. -->
  <joint name="camera_payload_fixed" type="fixed">
    <parent link="wrist_roll_link"/>
    <child link="camera_payload"/>
    <origin xyz="0.14 0 0" rpy="0 0 0"/>
  </joint>
  <link name="camera_payload">
    <inertial>
      <!-- plausible assumption: 6 kg camera + housing + plate -->
      <mass value="6"/>
      <!-- COM: plausible assumption: geometric centre of the box -->
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <!-- inertia about the COM, solid box lx=0.12, ly=0.30, lz=0.25 m: Ixx = m(ly^2+lz^2)/12, Iyy = m(lx^2+lz^2)/12, Izz = m(lx^2+ly^2)/12 -->
      <inertia ixx="0.07625" ixy="0" ixz="0" iyy="0.0384500" iyz="0" izz="0.0522"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry><box size="0.12 0.30 0.25"/></geometry>
    </visual>
  </link>
</robot>
