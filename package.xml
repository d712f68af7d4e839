<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>vslam_control</name>
  <version>0.1.0</version>
  <description>Task-space torque control of robot manipulators from a hybrid geometric visual SLAM observer on SLAM_n(3) (corrected Hashemi and Mattila method).</description>
  <maintainer email="maintainers@vslam-control.org">vslam_control maintainers</maintainer>
  <license>Apache-2.0</license>

  <depend>rclpy</depend>
  <depend>std_msgs</depend>
  <depend>sensor_msgs</depend>
  <depend>geometry_msgs</depend>
  <depend>nav_msgs</depend>
  <depend>rosgraph_msgs</depend>
  <depend>diagnostic_msgs</depend>
  <depend>visualization_msgs</depend>
  <exec_depend>tf2_msgs</exec_depend>
  <exec_depend>launch</exec_depend>
  <exec_depend>launch_ros</exec_depend>
  <depend>python3-numpy</depend>
  <depend>python3-numba</depend>
  <depend>pinocchio</depend>
  <depend>python3-matplotlib</depend>
  <depend>python3-yaml</depend>
  <depend>python3-opencv</depend>
  <!-- dask[distributed] (vslam_study on a Dask cluster) comes from PyPI: setup.py install_requires -->
  <!-- mujoco (simulator_node.plant: mujoco) comes from PyPI: setup.py install_requires -->

  <test_depend>python3-pytest</test_depend>
  <test_depend>ament_flake8</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
