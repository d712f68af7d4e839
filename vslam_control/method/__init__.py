"""The method: the paper's visual-SLAM observer and task-space controller, as corrected by the math spec
(``../shared/design/math-spec.md``; every equation cites its section). Imports nothing of the package but
:mod:`vslam_control.errors`: no scenario, no ROS, no simulated world.

Geometry and the arm:
- :mod:`.lie`: SO(3), SE(3) (Exp and J_l compiled, log via Pinocchio), SLAM_n(3) as (R, p, η), the one
  [v; ω] ↔ [ω; v] swap, quaternions (the wire format).
- :mod:`.robot`: :class:`~.robot.RobotModel`, Pinocchio's model/data: the camera frame, J, J̇q̇, RNEA, ABA, limits,
  friction.
- :mod:`.trajectory`: the desired pose: the 50 cm square, or the calibration motion, with a quintic time law.

Estimation:
- :mod:`.observer`: the hybrid VSLAM observer on SLAM_n(3) (spec §2-§6), anchors, jumps.
- :mod:`.estimator`: what the observer and the InEKF share: the state, its map bookkeeping, the frame split.
- :mod:`.dense_observer`: the dense-matrix reference of the observer's flow (the tests' and benchmarks' check).
- :mod:`.inekf`: the right-invariant EKF baseline, with the observer's interface.

Control:
- :mod:`.law_config`: :class:`~.law_config.LawConfig`, the variants and their parameters.
- :mod:`.law_potentials`: the potentials on SE(3) and their gradients (spec §7.3, §7.4; the paper's eq. 21-24).
- :mod:`.law_design`: the design checks of a gain set (critical points, condition (i)), the design report.
- :mod:`.control_laws`: :class:`~.control_laws.TaskSpaceLaw`, the hybrid law with its jumps (spec §7).
- :mod:`.controller`: :class:`~.controller.TaskSpaceController`: computed torque (spec §8) with the feedforward
  (spec §7.2), damped least squares, the start-up hold, torque limits, non-finite torques filtered.
- :mod:`.command_delay`: realtime delay compensation (the estimate carried to the joint state's step, the state
  predicted to the step the torque acts at).
- :mod:`.command_watchdog`: the command watchdog's timeout state machine (the safe hold after a command timeout on a
  forward_command arm; ``ros/command_watchdog_node.py`` is its node).

The compiled kernels of the per-step path (numba; ``NUMBA_DISABLE_JIT=1`` runs the same source as Python):
- :mod:`.kernels_jit` (the ``njit`` options, the cache), :mod:`.kernels_lie`, :mod:`.kernels_arm` (plant RK4
  stages, camera kinematics), :mod:`.kernels_control`, :mod:`.kernels_observer`, :mod:`.kernels_sensors`.
"""

__all__ = ['command_delay', 'command_watchdog', 'control_laws', 'controller', 'dense_observer', 'estimator', 'inekf',
           'kernels_arm', 'kernels_control', 'kernels_jit', 'kernels_lie', 'kernels_observer',
           'kernels_sensors', 'law_config', 'law_design', 'law_potentials', 'lie', 'observer', 'robot',
           'trajectory']
