"""Typed, ROS-free wrapper over Pinocchio for the manipulator carrying the camera (math spec §8).

Everything this module returns uses the package's twist ordering z = [ω; v] (spec §1) and the LOCAL (body)
frame of the camera. Pinocchio orders motions [v; ω]; the conversion is done only with :func:`lie.swap_twist`.

The wrapper owns one ``pin.Model`` and one ``pin.Data``. The methods are called at 1 kHz by the simulator and the
controller, so each does the minimum number of Pinocchio passes (one forward-kinematics pass in
:meth:`RobotModel.kinematics`) and no Python loops over joints.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pinocchio as pin

from vslam_control import lie
from vslam_control.errors import ConfigError

FloatArray = np.ndarray


@dataclass(frozen=True)
class Friction:
    """Joint friction F(q̇) of spec §8 (the F term in τ = M J⁻¹(a − J̇q̇) + Cq̇ + g + F).

    Coulomb friction is smoothed with tanh so the simulated dynamics stay Lipschitz (a sign() would chatter
    at q̇ = 0 under a fixed-step integrator); ``velocity_scale`` is the speed at which it reaches 76 %.
    """

    viscous: FloatArray  # (nv,) N·m·s/rad
    coulomb: FloatArray  # (nv,) N·m
    velocity_scale: float  # rad/s

    def torque(self, dq: FloatArray) -> FloatArray:
        """τ_f = viscous·q̇ + coulomb·tanh(q̇ / velocity_scale), elementwise."""
        return self.viscous * dq + self.coulomb * np.tanh(dq / self.velocity_scale)


@dataclass
class Kinematics:
    """Camera-frame kinematics at (q, q̇), all in [ω; v] ordering and the LOCAL (body) camera frame (spec §8)."""

    R: FloatArray  # (3,3) camera orientation in the base frame
    p: FloatArray  # (3,) camera position in the base frame
    J: FloatArray  # (6,nv) body Jacobian, z = J q̇
    jdot_dq: FloatArray  # (6,) J̇q̇: the SPATIAL frame acceleration at q̈ = 0, not the classical one (spec §8)
    z: FloatArray  # (6,) body twist J q̇


class RobotModel:
    """A fixed-base manipulator loaded from a URDF, with a hand-eye camera frame added to it.

    Only models with nq == nv (revolute / prismatic joints) are accepted: the controller of spec §7-§8 treats q
    and q̇ as living in the same vector space (it integrates q with q += dt·q̇ and inverts J as a square matrix).
    """

    def __init__(
        self,
        urdf_path: str | Path,
        ee_frame: str,
        camera_xyz: tuple[float, float, float] | FloatArray = (0.0, 0.0, 0.0),
        camera_rpy: tuple[float, float, float] | FloatArray = (0.0, 0.0, 0.0),
        camera_frame: str = 'camera',
        velocity_scale: float = 0.05,
    ) -> None:
        path = Path(urdf_path)
        if not path.is_file():
            raise ConfigError('robot_file', f'no such file: {path}')
        try:
            model = pin.buildModelFromUrdf(str(path))
        except (RuntimeError, ValueError) as exc:  # Pinocchio raises RuntimeError/ValueError on a malformed URDF
            raise ConfigError('robot_file', f'cannot parse URDF {path}: {exc}') from exc
        if model.nq != model.nv:
            raise ConfigError(
                'robot_file',
                f'{path}: nq={model.nq} != nv={model.nv}; only revolute/prismatic joints are supported '
                '(continuous / floating / spherical joints are not)',
            )
        if model.nv == 0:
            raise ConfigError('robot_file', f'{path}: the model has no actuated joints')

        if not model.existFrame(ee_frame):
            known = ', '.join(f.name for f in model.frames if f.name != 'universe')
            raise ConfigError('ee_frame', f"unknown frame '{ee_frame}' (known: {known})")
        if model.existFrame(camera_frame):
            raise ConfigError('camera_frame', f"frame '{camera_frame}' already exists in {path}; choose another name")

        # Hand-eye mount: camera = ee_frame placement · (camera_xyz, camera_rpy), attached to the same joint.
        ee_id = model.getFrameId(ee_frame)
        ee = model.frames[ee_id]
        mount = pin.SE3(lie.rpy_matrix(np.asarray(camera_rpy, dtype=float)), np.asarray(camera_xyz, dtype=float))
        camera = pin.Frame(camera_frame, ee.parentJoint, ee_id, ee.placement * mount, pin.FrameType.OP_FRAME)
        self.camera_fid: int = int(model.addFrame(camera, False))

        self.model: pin.Model = model
        self.data: pin.Data = model.createData()
        self.nq: int = int(model.nq)
        self.nv: int = int(model.nv)
        # With nq == nv every non-universe joint has exactly one coordinate; sort by idx_q to get q order.
        joints = sorted(range(1, model.njoints), key=lambda j: model.joints[j].idx_q)
        self.joint_names: list[str] = [model.names[j] for j in joints]

        self.q_lower: FloatArray = np.array(model.lowerPositionLimit, dtype=float)
        self.q_upper: FloatArray = np.array(model.upperPositionLimit, dtype=float)
        self.v_max: FloatArray = np.array(model.velocityLimit, dtype=float)
        self.tau_max: FloatArray = np.array(model.effortLimit, dtype=float)
        # URDF <dynamics damping friction>: damping → viscous, friction → Coulomb (Pinocchio's dry-friction limit).
        self.friction: Friction = Friction(
            viscous=np.array(model.damping, dtype=float),
            coulomb=np.array(model.upperDryFrictionLimit, dtype=float),
            velocity_scale=float(velocity_scale),
        )
        self._zero_v = np.zeros(self.nv)

    # ------------------------------------------------------------------ kinematics
    def camera_pose(self, q: FloatArray) -> tuple[FloatArray, FloatArray]:
        """(R, p) of the camera frame in the base frame."""
        pin.forwardKinematics(self.model, self.data, q)
        x = pin.updateFramePlacement(self.model, self.data, self.camera_fid)
        return np.array(x.rotation), np.array(x.translation)

    def kinematics(self, q: FloatArray, dq: FloatArray) -> Kinematics:
        """Pose, body Jacobian, body twist and J̇q̇ of the camera from ONE forward-kinematics pass (spec §8).

        forwardKinematics(q, q̇, 0) makes data.a the bias acceleration, so getFrameAcceleration(LOCAL) is the
        spatial J̇q̇ that the computed-torque law needs. The classical acceleration would be off by ω×v in the
        linear part (spec §8), which is why it is not used. The Jacobian is assembled from the same pass with
        computeJointJacobians(model, data) (no q argument: reuses data.oMi, no second FK) + getFrameJacobian.
        """
        model, data, fid = self.model, self.data, self.camera_fid
        pin.forwardKinematics(model, data, q, dq, self._zero_v)
        x = pin.updateFramePlacement(model, data, fid)
        a = pin.getFrameAcceleration(model, data, fid, pin.LOCAL)  # read right after FK (spec §8)
        pin.computeJointJacobians(model, data)
        j = lie.swap_twist(pin.getFrameJacobian(model, data, fid, pin.LOCAL))
        return Kinematics(
            R=np.array(x.rotation),
            p=np.array(x.translation),
            J=j,
            jdot_dq=lie.swap_twist(a.vector),
            z=j @ dq,
        )

    def camera_state(self, q: FloatArray, dq: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """(R, p, z) of the camera at (q, q̇): what the simulator publishes (spec §8). One forward-kinematics pass
        with velocities and no Jacobian: z is the LOCAL frame velocity, equal to J q̇ of :meth:`kinematics`."""
        model, data, fid = self.model, self.data, self.camera_fid
        pin.forwardKinematics(model, data, q, dq)
        x = pin.updateFramePlacement(model, data, fid)
        v = pin.getFrameVelocity(model, data, fid, pin.LOCAL)
        return np.array(x.rotation), np.array(x.translation), lie.swap_twist(v.vector)

    # ------------------------------------------------------------------ dynamics
    def rnea(self, q: FloatArray, dq: FloatArray, ddq: FloatArray) -> FloatArray:
        """Inverse dynamics M(q)q̈ + C(q,q̇)q̇ + g(q), without friction (spec §8)."""
        return pin.rnea(self.model, self.data, q, dq, ddq)

    def aba(self, q: FloatArray, dq: FloatArray, tau: FloatArray) -> FloatArray:
        """Forward dynamics q̈ = M⁻¹(τ − Cq̇ − g); pass τ − F(q̇) to simulate friction."""
        return pin.aba(self.model, self.data, q, dq, tau)

    def gravity(self, q: FloatArray) -> FloatArray:
        """Generalised gravity g(q)."""
        return pin.computeGeneralizedGravity(self.model, self.data, q)

    def mass_matrix(self, q: FloatArray) -> FloatArray:
        """Joint-space inertia M(q), symmetric (CRBA fills the upper triangle; mirror it to be safe)."""
        m = np.triu(pin.crba(self.model, self.data, q))
        return m + np.triu(m, 1).T
