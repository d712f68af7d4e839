"""The simulated world: what stands in for the arm and the camera when there is no real one.

- :mod:`.plant`: :class:`~.plant.ArmSimulator`, the arm's rigid-body dynamics with the true friction (RK4 on
  Pinocchio's ABA under a zero-order-hold torque), torque and joint limits, injected actuator faults.
- :mod:`.mujoco_plant`: :class:`~.mujoco_plant.MujocoArmSimulator`, the same interface on MuJoCo's model of the
  same URDF (an independent plant, ``simulator_node.plant: mujoco``; integrator implicitfast, RK4 or Euler),
  checked against the Pinocchio model at load (M and the bias forces at random states).
- :mod:`.mujoco_camera`: :class:`~.mujoco_camera.MujocoMarkerRenderer`, the marker wall rendered by MuJoCo's
  offscreen renderer behind the interface of the package's renderer (``camera_node.renderer: mujoco``).
- :mod:`.sensors`: the landmark camera (range × bearing, field of view, occluder, dropouts), the direction sensor,
  the body-velocity sensor, the measurement delay.
- :mod:`.arm_clock`: a ros2_control arm's update times (jitter, late updates) and joint-state layout (its own
  order, extra joints, NaN efforts), for the realtime rehearsal of a real arm.
- :mod:`.latency`: late camera frames applied exactly at their stamp (spec §12).
- :mod:`.offline_loop`: the closed loop in one process (``run_closed_loop``, ``ClosedLoop``), and the kernels'
  warm-up (``compile_kernels``).

The models (plant, mujoco_plant, sensors, latency, arm_clock) import only the method, mujoco_camera the method and
perception, so that ``scenario/`` can build them; the offline loop sits above the scenario and runs what it builds
(README, Layout).

MuJoCo reads ``MUJOCO_GL`` (its OpenGL backend) once, when it is first imported, which the MuJoCo modules here do:
unset, on Linux, it is set to ``egl`` here first (headless Mesa EGL: the offscreen renderer needs no display; any
value set is kept, and elsewhere the platform's default stays). It only chooses the backend MuJoCo loads: an EGL
that is missing fails when a renderer is made (mujoco_camera's one-line error), never at import.
"""

import os
import sys

if sys.platform.startswith('linux') and 'mujoco' not in sys.modules:
    os.environ.setdefault('MUJOCO_GL', 'egl')

__all__ = ['arm_clock', 'latency', 'mujoco_camera', 'mujoco_plant', 'offline_loop', 'plant', 'sensors']
