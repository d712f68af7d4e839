"""Typed, ROS-free wrapper over Pinocchio for the manipulator carrying the camera (math spec §8).

Everything this module returns uses the package's twist ordering z = [ω; v] (spec §1) and the LOCAL (body)
frame of the camera. Pinocchio orders motions [v; ω]; the conversion is done only with :func:`kernels_lie.swap_twist`.

The wrapper owns one ``pin.Model`` and one ``pin.Data``. The methods are called at 1 kHz by the simulator and the
controller, so each does the minimum number of Pinocchio passes (one forward-kinematics pass in
:meth:`RobotModel.kinematics`) and no Python loops over joints.

The robot file is checked when it is loaded, so that a bad URDF is one :class:`ConfigError` line and never a
numpy error (a singular M, NaN torques) in the middle of a run. Pinocchio silently fills what a URDF leaves out
(a missing ``<inertia>`` becomes zeros, omitted ``lower``/``upper`` become 0, an effort or velocity of 0 is kept),
and urdfdom rejects a missing ``effort``/``velocity`` attribute only with a generic error, so the file is read
with ElementTree first and checked here (:func:`_check_urdf_xml`), then the built model (:meth:`RobotModel._check`).
No default is substituted for missing dynamics data: any value would be a guess about the real arm.
"""

from __future__ import annotations

import math
import os
import sys
import tempfile
import xml.etree.ElementTree as ET
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pinocchio as pin

from vslam_control.errors import ConfigError
from vslam_control.method import kernels_arm, lie

FloatArray = np.ndarray
_INERTIA_KEYS = ('ixx', 'ixy', 'ixz', 'iyy', 'iyz', 'izz')
_ONE_DOF = ('revolute', 'prismatic')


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
        """τ_f = viscous·q̇ + coulomb·tanh(q̇ / velocity_scale), elementwise (kernels_arm.friction_torque)."""
        out = np.empty(len(dq))
        kernels_arm.friction_torque(self.viscous, self.coulomb, self.velocity_scale, dq, out)
        return out


@dataclass(slots=True)
class Kinematics:
    """Camera-frame kinematics at (q, q̇), all in [ω; v] ordering and the LOCAL (body) camera frame (spec §8).

    (The per-step records, this one, trajectory.Reference, control_laws.LawOutput and controller.ControlOutput, are
    plain slotted dataclasses: a frozen dataclass's __init__ costs about a microsecond more per object.)"""

    R: FloatArray  # (3,3) camera orientation in the base frame
    p: FloatArray  # (3,) camera position in the base frame
    J: FloatArray  # (6,nv) body Jacobian, z = J q̇
    jdot_dq: FloatArray  # (6,) J̇q̇: the SPATIAL frame acceleration at q̈ = 0, not the classical one (spec §8)
    z: FloatArray  # (6,) body twist J q̇


class RobotModel:
    """A fixed-base manipulator loaded from a URDF, with a hand-eye camera frame added to it.

    Only models with nq == nv (revolute / prismatic joints) are accepted: the controller of spec §7-§8 treats q
    and q̇ as living in the same vector space (it integrates q with q += dt·q̇ and inverts J as a square matrix).

    ``locked_joints`` are held at ``locked_positions`` (default: 0, or the middle of the joint's limits when 0 is
    outside them) by ``pin.buildReducedModel``: they become fixed joints, their links are merged into the body
    before them, and q, q̇, τ and every joint vector (q0, friction, the joint states) have only the other joints.
    A gripper's fingers, for example, need no values anywhere else.
    """

    def __init__(
        self,
        urdf_path: str | Path,
        ee_frame: str,
        camera_xyz: tuple[float, float, float] | FloatArray = (0.0, 0.0, 0.0),
        camera_rpy: tuple[float, float, float] | FloatArray = (0.0, 0.0, 0.0),
        camera_frame: str = 'camera',
        velocity_scale: float = 0.05,
        locked_joints: tuple[str, ...] | list[str] = (),
        locked_positions: tuple[float, ...] | list[float] = (),
        base_frame: str | None = None,
    ) -> None:
        path = Path(urdf_path)
        if not path.is_file():
            raise ConfigError('robot_file', f'no such file: {path}')
        try:
            text = path.read_text()
        except (OSError, UnicodeDecodeError) as exc:
            raise ConfigError('robot_file', f'cannot read {path}: {exc}') from None
        locked_joints = [str(name) for name in locked_joints]
        _check_urdf_xml(path, text, set(locked_joints))
        full = _build_model(path)
        model, locked = _lock_joints(full, locked_joints, list(locked_positions))
        self.locked: dict[str, float] = locked      # locked joint → the position it is held at
        if model.nq != model.nv:
            raise ConfigError(
                'robot_file',
                f'{path}: nq={model.nq} != nv={model.nv}; only revolute/prismatic joints are supported '
                '(continuous / floating / spherical joints are not; a joint that does not move can be locked '
                'with locked_joints)',
            )
        if model.nv == 0:
            raise ConfigError('robot_file', f'{path}: the model has no actuated joints')
        # With nq == nv every non-universe joint has exactly one coordinate; sort by idx_q to get q order.
        joints = sorted(range(1, model.njoints), key=lambda j: model.joints[j].idx_q)
        self.joint_names: list[str] = [model.names[j] for j in joints]
        _check_model(path, model)

        if not model.existFrame(ee_frame):
            known = ', '.join(f.name for f in model.frames if f.name != 'universe')
            raise ConfigError('ee_frame', f"unknown frame '{ee_frame}' (known: {known})")
        if model.frames[model.getFrameId(ee_frame)].parentJoint == 0:
            raise ConfigError('ee_frame', f"frame '{ee_frame}' is fixed to the base (no joint moves it): the camera "
                              'could not be controlled')
        if base_frame is not None:
            _check_base_frame(model, base_frame)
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

    @property
    def q_centre(self) -> FloatArray:
        """The middle of the joint limits (finite: checked at load)."""
        return 0.5 * (self.q_lower + self.q_upper)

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
        j = pin.getFrameJacobian(model, data, fid, pin.LOCAL)      # a new array: its rows are swapped in place
        jdot_dq, z = np.empty(6), np.empty(6)
        kernels_arm.camera_kinematics(j, a.vector, dq, jdot_dq, z)
        return Kinematics(np.array(x.rotation), np.array(x.translation), j, jdot_dq, z)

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


# --------------------------------------------------------------------------- load-time checks of the robot file
def _number(path: Path, where: str, element: ET.Element, key: str) -> float:
    raw = element.get(key)
    if raw is None:
        raise ConfigError('robot_file', f'{path}: {where}: <{element.tag}> has no {key} attribute')
    try:
        value = float(raw)
    except ValueError:
        raise ConfigError('robot_file', f'{path}: {where}: {key}={raw!r} is not a number') from None
    if not math.isfinite(value):
        raise ConfigError('robot_file', f'{path}: {where}: {key}={raw!r} is not finite')
    return value


def _check_urdf_xml(path: Path, text: str, locked: set[str]) -> None:
    """What Pinocchio/urdfdom would accept silently (or refuse with a generic error), checked on the XML.

    * every revolute/prismatic joint has a <limit> with an effort and a velocity (URDF requires both; urdfdom
      refuses the file without them but only says "not a valid URDF model", with its reasons on stderr);
    * every link that moves (a non-fixed, non-locked joint between it and the root) has either no <inertial>
      (a massless link, e.g. a flange frame), an all-zero one, or a mass > 0 with a positive-definite <inertia>
      about its centre of mass. Pinocchio fills a missing <inertia> with zeros and accepts negative or indefinite
      matrices, which make M(q) singular or indefinite: the forward dynamics then give NaN or nonsense mid-run.
    Links that do not move (the base plate) never enter the dynamics: only their numbers are checked (a <mass>
    with a finite value, finite <inertia> attributes), as urdfdom cannot parse them otherwise.
    """
    try:
        root = ET.fromstring(text)
    except ET.ParseError as exc:
        raise ConfigError('robot_file', f'{path}: not valid XML ({exc})') from None
    if root.tag != 'robot':
        raise ConfigError('robot_file', f'{path}: the root element is <{root.tag}>, not <robot>')
    parent_of: dict[str, tuple[str, bool]] = {}          # child link → (parent link, the joint moves it)
    for joint in root.findall('joint'):
        name, kind = joint.get('name', '?'), joint.get('type', '?')
        where = f"joint '{name}'"
        if kind in _ONE_DOF:
            limit = joint.find('limit')
            if limit is None:
                raise ConfigError('robot_file', f'{path}: {where} ({kind}) has no <limit>: effort and velocity '
                                  'limits are required (the controller clips to the effort limit)')
            for key in ('effort', 'velocity'):
                if _number(path, where, limit, key) < 0:    # Pinocchio would refuse it ("min_effort > max_effort")
                    raise ConfigError('robot_file', f'{path}: {where}: {key} limit {limit.get(key)} must be > 0')
            for key in ('lower', 'upper'):
                if limit.get(key) is not None:
                    _number(path, where, limit, key)
        parent, child = joint.find('parent'), joint.find('child')
        if parent is not None and child is not None:
            parent_of[child.get('link', '')] = (parent.get('link', ''), kind != 'fixed' and name not in locked)

    def moves(link: str) -> bool:
        seen = set()
        while link in parent_of and link not in seen:
            seen.add(link)
            link, moving = parent_of[link]
            if moving:
                return True
        return False

    for link in root.findall('link'):
        name = link.get('name', '?')
        inertial = link.find('inertial')
        if inertial is None:
            continue
        where = f"link '{name}'"
        mass_el, inertia_el = inertial.find('mass'), inertial.find('inertia')
        if mass_el is None:
            raise ConfigError('robot_file', f'{path}: {where}: <inertial> has no <mass>')
        # Every link, moving or not: urdfdom cannot parse an <inertial> with a missing or non-finite number (it
        # prints its own lines to stderr), whether or not the link enters the dynamics.
        _number(path, where, mass_el, 'value')
        if inertia_el is not None:
            for key in _INERTIA_KEYS:
                _number(path, where, inertia_el, key)
        if not moves(name):
            continue
        if inertia_el is None:
            raise ConfigError('robot_file', f'{path}: {where}: <inertial> has no <inertia> (Pinocchio would use '
                              'zeros); give the inertia about the centre of mass, or remove <inertial> for a '
                              'massless link')
        mass = _number(path, where, mass_el, 'value')
        xx, xy, xz, yy, yz, zz = (_number(path, where, inertia_el, k) for k in _INERTIA_KEYS)
        inertia = np.array([[xx, xy, xz], [xy, yy, yz], [xz, yz, zz]])
        if mass < 0:
            raise ConfigError('robot_file', f'{path}: {where}: negative mass {mass:g} kg')
        if mass == 0:
            if np.any(inertia != 0):
                raise ConfigError('robot_file', f'{path}: {where}: zero mass with a non-zero <inertia>')
            continue                                   # an all-zero <inertial>: a massless link
        eig = np.linalg.eigvalsh(inertia)
        if eig[0] <= 0:
            raise ConfigError('robot_file', f'{path}: {where}: <inertia> is not positive definite (eigenvalues '
                              f"{', '.join(f'{e:.4g}' for e in eig)} kg m^2)")


@contextmanager
def _stderr_captured(out: list[str]):
    """Send file descriptor 2 to a temporary file for the duration (urdfdom writes its errors there from C++).

    On success the caller writes the text back; on failure it goes into the one-line error instead of appearing
    as several lines of C++ diagnostics before it. Without a usable fd 2 nothing is captured.
    """
    try:
        sys.stderr.flush()
        saved = os.dup(2)
    except (OSError, ValueError, AttributeError):
        yield
        return
    with tempfile.TemporaryFile() as tmp:
        os.dup2(tmp.fileno(), 2)
        try:
            yield
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            tmp.seek(0)
            out.append(tmp.read().decode(errors='replace'))


def _build_model(path: Path) -> pin.Model:
    captured: list[str] = []
    try:
        with _stderr_captured(captured):
            model = pin.buildModelFromUrdf(str(path))
    except (RuntimeError, ValueError) as exc:  # Pinocchio raises RuntimeError/ValueError on a malformed URDF
        reasons = [ln.split(':', 1)[1].strip() for ln in ''.join(captured).splitlines() if ln.startswith('Error:')]
        detail = f' ({reasons[0]})' if reasons else ''
        raise ConfigError('robot_file', f'cannot parse URDF {path}{detail}: {exc}') from exc
    if captured and captured[0]:
        sys.stderr.write(captured[0])                 # not an error: let it through
    return model


def _lock_joints(model: pin.Model, names: list[str], positions: list[float]) -> tuple[pin.Model, dict[str, float]]:
    """The reduced model with ``names`` fixed (pin.buildReducedModel), and the position each is held at."""
    if not names:
        if positions:
            raise ConfigError('locked_positions', f'{len(positions)} values given but locked_joints is empty')
        return model, {}
    joints = [model.names[j] for j in range(1, model.njoints)]
    for name in names:
        if name not in joints:
            raise ConfigError('locked_joints', f"unknown joint '{name}' (joints: {', '.join(joints)})")
    if len(set(names)) != len(names):
        raise ConfigError('locked_joints', f'a joint is listed twice: {names}')
    if positions and len(positions) != len(names):
        raise ConfigError('locked_positions', f'needs one value per locked joint ({len(names)} joints: {names}; '
                          f'got {len(positions)}), or none for the defaults')
    q_ref = pin.neutral(model)
    locked: dict[str, float] = {}
    for i, name in enumerate(names):
        j = model.getJointId(name)
        jm = model.joints[j]
        lo, hi = float(model.lowerPositionLimit[jm.idx_q]), float(model.upperPositionLimit[jm.idx_q])
        if jm.nq == 1 and jm.nv == 1:
            default = 0.0 if lo <= 0.0 <= hi else 0.5 * (lo + hi)
        elif jm.nq == 2 and jm.nv == 1:                 # continuous joint: q = (cos θ, sin θ), no limits
            lo, hi, default = -math.inf, math.inf, 0.0
        else:
            raise ConfigError('locked_joints', f"joint '{name}' has {jm.nq} coordinates; only 1-DOF joints can be "
                              'locked')
        value = float(positions[i]) if positions else default
        if not lo <= value <= hi:
            raise ConfigError('locked_positions', f"{value:g} for joint '{name}' is outside its limits "
                              f'[{lo:g}, {hi:g}]')
        if jm.nq == 1:
            q_ref[jm.idx_q] = value
        else:
            q_ref[jm.idx_q:jm.idx_q + 2] = (math.cos(value), math.sin(value))
        locked[name] = value
    ids = [model.getJointId(name) for name in names]
    return pin.buildReducedModel(model, ids, q_ref), locked


def _check_model(path: Path, model: pin.Model) -> None:
    """Limits and mass of the (reduced) model, per joint in q order: what the controller and simulator rely on."""
    for j in range(1, model.njoints):
        name, iv = model.names[j], model.joints[j].idx_v
        where = f"{path}: joint '{name}'"
        effort, velocity = float(model.effortLimit[iv]), float(model.velocityLimit[iv])
        lo, hi = float(model.lowerPositionLimit[iv]), float(model.upperPositionLimit[iv])
        if not (math.isfinite(effort) and effort > 0):
            raise ConfigError('robot_file', f'{where}: effort limit {effort:g} must be > 0 (the controller clips '
                              'its torque to it, the simulated actuator saturates at it); or lock the joint')
        if not (math.isfinite(velocity) and velocity > 0):
            raise ConfigError('robot_file', f'{where}: velocity limit {velocity:g} must be > 0 (the simulator '
                              'enforces it as a hard limit: 0 would freeze the joint); or lock the joint')
        if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
            raise ConfigError('robot_file', f'{where}: position limits [{lo:g}, {hi:g}] leave no motion (URDF '
                              'lower/upper default to 0); give them, or lock the joint')
        mass = sum(model.inertias[k].mass for k in model.subtrees[j])
        if not mass > 0:
            links = [f.name for f in model.frames if f.type == pin.FrameType.BODY and f.parentJoint in
                     set(model.subtrees[j])]
            raise ConfigError('robot_file', f"{where} moves no mass (links {', '.join(links)} have no <inertial> "
                              'or zero mass): M(q) would be singular')
    q_mid = 0.5 * (model.lowerPositionLimit + model.upperPositionLimit)
    data = model.createData()
    m = np.triu(pin.crba(model, data, q_mid))
    m = m + np.triu(m, 1).T
    eig = np.linalg.eigvalsh(m)
    if not eig[0] > 1e-12 * max(eig[-1], 1.0):
        raise ConfigError('robot_file', f'{path}: the joint-space inertia M(q) is singular at the middle of the '
                          f'joint limits (smallest eigenvalue {eig[0]:.3g}): some joint moves a body with no '
                          'inertia about its axis')


def _check_base_frame(model: pin.Model, base_frame: str) -> None:
    """base_frame labels every base-frame quantity, which Pinocchio computes in its world frame: the frame must
    be the world frame itself (the root link or a frame fixed to it with an identity placement)."""
    world = [f.name for f in model.frames if f.parentJoint == 0 and f.name != 'universe'
             and f.placement.isIdentity(1e-12)]
    if not model.existFrame(base_frame):
        raise ConfigError('base_frame', f"unknown frame '{base_frame}' (frames at the model's root: "
                          f"{', '.join(world)})")
    frame = model.frames[model.getFrameId(base_frame)]
    if base_frame not in world and base_frame != 'universe':
        why = 'moves with a joint' if frame.parentJoint != 0 else 'is offset from the root'
        raise ConfigError('base_frame', f"frame '{base_frame}' {why}; base-frame quantities are expressed at the "
                          f"model's root (frames there: {', '.join(world)})")
