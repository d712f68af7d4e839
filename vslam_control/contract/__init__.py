"""The contract: what crosses the wire between the nodes, the recorder, the replay and the viewers. No rclpy.

- :mod:`.topics`: the topic table: every topic's name, message type, QoS and the one node that may publish on it
  (``TOPICS``, ``BY_NAME``, ``topics_for``, ``allowed_publishers``), the command interfaces.
- :mod:`.messages`: conversions between ROS messages and arrays (poses, twists, joint states, point clouds of
  landmarks, images, camera info, statuses, diagnostics), stamps to and from nanoseconds. Message packages are
  imported where a message is built, so the bag reader uses the conversions without a ROS install.

Below both ``recording/`` and ``ros/``, so that the bag reader and the nodes share one definition of each topic.
"""

__all__ = ['messages', 'topics']
