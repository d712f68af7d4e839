"""ROS 2 adapters: the topic contract, message conversions, the four nodes, recording.

Modules here may import rclpy and message packages; the algorithm modules one level up never do.
"""
