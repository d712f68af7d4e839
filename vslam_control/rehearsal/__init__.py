"""Rehearsal: tools for testing a deployment, not part of one. They drive ``vslam_run`` and the offline loop with
faults and outside participants, and read the evidence back out of the bags; nothing else in the package imports
them.

- :mod:`.faults`: the fault matrix: each fault, how it is injected, what is expected, its measured outcome.
- :mod:`.evidence`: the evidence that a fault happened, from the loop's objects (offline) or the bag (ROS).
- :mod:`.fault_checks`: whether the evidence shows exactly what the fault injects.
- :mod:`.attacks`: the intrusion rows: an outside participant publishing into a run.
- :mod:`.outsider`: that participant, an independent rclpy node (``python -m vslam_control.rehearsal.outsider``).
"""

__all__ = ['attacks', 'evidence', 'fault_checks', 'faults', 'outsider']
