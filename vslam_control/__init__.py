"""vslam_control: task-space torque control of a robot arm from a hybrid visual SLAM observer.

The algorithm modules (lie, observer, control_laws, controller, robot, sensors,
trajectory, simulation, metrics, plots, config) never import rclpy; the ROS 2
nodes are thin adapters over them.
"""

__version__ = '0.1.0'
