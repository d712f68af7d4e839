"""The arm on MuJoCo: an independent plant behind the interface of :class:`~.plant.ArmSimulator` (issue 26).

The MuJoCo model is built from the same URDF by MuJoCo's own importer (``mujoco.MjSpec.from_file``); MjSpec then
adds what the URDF does not say: the hand-eye camera as a site on the ``ee_frame`` body, the locked joints made
rigid, gravity, armature, the integrator and the period. At load the model is checked against the Pinocchio model
the controller uses (:func:`check_against_pinocchio`): mass matrix and bias forces at random states.

What MuJoCo's URDF importer maps differently from Pinocchio's, and what this plant does about it:

* ``<dynamics damping>`` becomes MuJoCo's joint ``damping`` (viscous, passive force): the same law as the
  package's viscous friction. This plant sets it to the simulator's viscous friction (``simulator_node.
  friction_viscous``, else the URDF's), so ``implicitfast`` treats it implicitly as MuJoCo intends.
* ``<dynamics friction>`` becomes ``frictionloss``: *dry* friction solved as a constraint (a soft, exact Coulomb
  law, stiction included), not the package's smooth ``coulomb · tanh(q̇ / velocity_scale)`` (spec §8). To keep the
  plant's friction the one the scenario states, this plant sets ``frictionloss`` to 0 and applies the package's
  Coulomb term as a generalised passive force, evaluated at every force evaluation of the integrator (MuJoCo's
  passive-force callback, so RK4 sees it at each of its four stages, as the Pinocchio plant does).
* Joint limits are *soft* constraints (``solref``/``solimp``: the joint goes slightly past the stop and is pushed
  back), where the Pinocchio plant puts a joint past a stop at the stop with zero velocity. ``limit_hits`` counts
  the steps that end with a joint beyond its URDF limits.
* There is no velocity limit in MuJoCo: as a drive would, this plant saturates q̇ at the URDF velocity limit after
  each step, like the Pinocchio plant (``velocity_clamps``).
* The torque is saturated at ``torque_limit_scale`` × the URDF effort limit before it is applied (as
  ``qfrc_applied``, a generalised force, no actuator model), a non-finite entry becomes 0 (``torque_clamps``).
* Inertias: the URDF's ``<inertial>`` is used as given (``inertiafromgeom`` false, no ``balanceinertia``); fixed
  links are kept as bodies (``fusestatic`` false) so the ``ee_frame`` link exists to carry the camera site;
  contacts are off (the URDF's collision geometry would otherwise collide the links with one another).
* Gravity is Pinocchio's model gravity; armature is Pinocchio's ``model.armature`` (0 from a URDF, which has none).
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np

from vslam_control.errors import ConfigError
from vslam_control.method.lie import rpy_matrix
from vslam_control.method.robot import Friction, RobotModel
from vslam_control.world.plant import actuator_scale, torque_command

#: the scenario's integrator names → MuJoCo's
INTEGRATORS = {'implicitfast': mujoco.mjtIntegrator.mjINT_IMPLICITFAST, 'RK4': mujoco.mjtIntegrator.mjINT_RK4,
               'Euler': mujoco.mjtIntegrator.mjINT_EULER}
#: the load check's bound on the largest relative difference of M and of the bias forces (measured on
#: config/robots/long_arm.urdf: about 1e-15, rounding; a 1 % mass change on the wrist gives about 1e-3)
CHECK_TOLERANCE = 1e-6
CHECK_STATES = 20


@dataclass(frozen=True)
class ModelCheck:
    """The largest relative differences of MuJoCo's model from Pinocchio's over ``states`` random states."""

    mass_matrix: float      # max |ΔM_ij| / sqrt(M_ii M_jj) (Pinocchio's M)
    bias: float             # max |Δb_i| / max over the states of |b_i| (b = C(q,q̇)q̇ + g(q))
    camera_m: float         # max distance of the camera site from Pinocchio's camera frame [m]
    states: int

    @property
    def largest(self) -> float:
        return max(self.mass_matrix, self.bias)


@dataclass(frozen=True)
class ModelMismatch:
    """What a real arm has that the controller's model does not (issue 26, item 3), put into MuJoCo's model only,
    after the load check has passed on the nominal model.

    ``payload_fraction``: a point mass on the flange (the ``ee_frame`` origin) of this fraction of the mass the last
    joint carries (its link and every fixed link after it: the camera mount); ``dry_friction``: the plant's Coulomb
    friction as MuJoCo's ``frictionloss`` (a dry-friction constraint with stiction) instead of the smooth
    ``tanh`` law the controller models; ``armature``: reflected rotor inertia per joint [kg m²]."""

    payload_fraction: float = 0.0
    dry_friction: bool = False
    armature: tuple[float, ...] = ()

    @property
    def none(self) -> bool:
        return self.payload_fraction == 0.0 and not self.dry_friction and not any(self.armature)


def last_link_mass(robot: RobotModel) -> float:
    """The mass the last joint moves (Pinocchio's reduced model merges the fixed links after it into its body)."""
    return float(robot.model.inertias[robot.model.njoints - 1].mass)


# --------------------------------------------------------------------------- the model
def arm_spec(robot: RobotModel, urdf_path: str | Path, dt: float, integrator: str = 'implicitfast',
             viscous: np.ndarray | None = None, ee_frame: str = 'tool0',
             camera_xyz=(0.0, 0.0, 0.0), camera_rpy=(0.0, 0.0, 0.0)) -> mujoco.MjSpec:
    """MuJoCo's specification of ``urdf_path`` as ``robot`` (its Pinocchio model) has it: imported by MuJoCo,
    locked joints rigid, the camera site on ``ee_frame``, Pinocchio's gravity and armature, no contacts."""
    if integrator not in INTEGRATORS:
        raise ConfigError('simulator_node.mujoco_integrator',
                          f"unknown integrator '{integrator}' (one of: {', '.join(INTEGRATORS)})")
    where = 'simulator_node.plant'
    try:
        spec = mujoco.MjSpec.from_file(str(urdf_path))
    except Exception as exc:                     # mujoco raises ValueError with a multi-line text
        raise ConfigError(where, f"MuJoCo's URDF importer refused {urdf_path}: "
                          f'{_first(exc)}') from None
    spec.compiler.fusestatic = False
    spec.compiler.inertiafromgeom = mujoco.mjtInertiaFromGeom.mjINERTIAFROMGEOM_FALSE
    spec.compiler.balanceinertia = False
    spec.option.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONTACT
    spec.option.integrator = INTEGRATORS[integrator]
    spec.option.timestep = float(dt)
    spec.option.gravity = np.array(robot.model.gravity.linear, dtype=float)
    for name, value in robot.locked.items():
        _lock(spec, name, value)
    body = spec.body(ee_frame)
    if body is None:
        raise ConfigError(where, f"MuJoCo's model of {urdf_path} has no body '{ee_frame}' (ee_frame) for the camera")
    quat = np.empty(4)
    mujoco.mju_mat2Quat(quat, rpy_matrix(np.asarray(camera_rpy, dtype=float)).reshape(-1))
    body.add_site(name=robot.model.frames[robot.camera_fid].name, pos=np.asarray(camera_xyz, dtype=float), quat=quat)
    armature = np.asarray(robot.model.armature, dtype=float)
    damping = robot.friction.viscous if viscous is None else np.asarray(viscous, dtype=float)
    for i, name in enumerate(robot.joint_names):
        joint = spec.joint(name)
        if joint is None:
            raise ConfigError(where, f"MuJoCo's model of {urdf_path} has no joint '{name}'")
        # MuJoCo 4: damping is [linear, higher-order terms]; only the linear (viscous) term is set
        joint.damping = np.array([float(damping[i]), 0.0, 0.0])
        joint.frictionloss, joint.armature = 0.0, float(armature[i])
    return spec


def apply_mismatch(spec: mujoco.MjSpec, robot: RobotModel, mismatch: ModelMismatch, coulomb: np.ndarray,
                   ee_frame: str = 'tool0') -> None:
    """Put ``mismatch`` into ``spec`` (ModelMismatch says what each part is)."""
    if mismatch.payload_fraction > 0.0:
        mass = mismatch.payload_fraction * last_link_mass(robot)
        # a 5 cm sphere's inertia: a compact payload bolted to the flange
        i = 0.4 * mass * 0.05 ** 2
        spec.body(ee_frame).add_body(name='payload', mass=mass, inertia=[i, i, i], explicitinertial=True)
    if mismatch.armature:
        if len(mismatch.armature) != robot.nv:
            raise ConfigError('simulator_node.mujoco_armature',
                              f'needs {robot.nv} values, one per joint (got {len(mismatch.armature)})')
        if min(mismatch.armature) < 0:
            raise ConfigError('simulator_node.mujoco_armature', 'armature must be >= 0')
    for i, name in enumerate(robot.joint_names):
        joint = spec.joint(name)
        if mismatch.dry_friction:
            joint.frictionloss = float(coulomb[i])
        if mismatch.armature:
            joint.armature = float(joint.armature) + float(mismatch.armature[i])


def compile_model(spec: mujoco.MjSpec, robot: RobotModel, urdf_path: str | Path) -> mujoco.MjModel:
    """Compile ``spec`` and check that its joints are Pinocchio's, in Pinocchio's order."""
    where = 'simulator_node.plant'
    if _CHAINED:                                  # the compiler runs passive forces on a model Python cannot see
        mujoco.set_mjcb_passive(None)
    try:
        model = spec.compile()
    except Exception as exc:
        raise ConfigError(where, f'MuJoCo cannot compile the model of {urdf_path}: {_first(exc)}') from None
    finally:
        if _CHAINED:
            mujoco.set_mjcb_passive(_passive)
    names = [model.joint(j).name for j in range(model.njnt)]
    if names != list(robot.joint_names) or model.nq != robot.nq or model.nv != robot.nv:
        raise ConfigError(where, f"MuJoCo's joints {names} (nq={model.nq}) are not Pinocchio's "
                          f'{list(robot.joint_names)} (nq={robot.nq})')
    return model


def build_model(robot: RobotModel, urdf_path: str | Path, dt: float, integrator: str = 'implicitfast',
                viscous: np.ndarray | None = None, ee_frame: str = 'tool0',
                camera_xyz=(0.0, 0.0, 0.0), camera_rpy=(0.0, 0.0, 0.0)) -> mujoco.MjModel:
    """MuJoCo's model of ``urdf_path``, reduced and ordered as ``robot`` (its Pinocchio model)."""
    return compile_model(arm_spec(robot, urdf_path, dt, integrator, viscous, ee_frame, camera_xyz, camera_rpy),
                         robot, urdf_path)


def _first(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


def _lock(spec: mujoco.MjSpec, name: str, value: float) -> None:
    """Make joint ``name`` rigid at ``value``: its body's pose takes the joint's motion, and the joint goes (what
    pin.buildReducedModel does on the Pinocchio side)."""
    joint = spec.joint(name)
    if joint is None:
        raise ConfigError('/**.locked_joints', f"MuJoCo's model has no joint '{name}'")
    body = joint.parent
    quat = np.array(body.quat, dtype=float)
    R = np.empty(9)
    mujoco.mju_quat2Mat(R, quat)
    R = R.reshape(3, 3)
    axis = np.asarray(joint.axis, dtype=float)
    axis = axis / np.linalg.norm(axis)
    if joint.type == mujoco.mjtJoint.mjJNT_HINGE:
        dq = np.empty(4)
        mujoco.mju_axisAngle2Quat(dq, axis, float(value))
        Rq = np.empty(9)
        mujoco.mju_quat2Mat(Rq, dq)
        jpos = np.asarray(joint.pos, dtype=float)
        body.pos = np.asarray(body.pos, dtype=float) + R @ (jpos - Rq.reshape(3, 3) @ jpos)
        new = np.empty(4)
        mujoco.mju_mulQuat(new, quat, dq)
        body.quat = new
    elif joint.type == mujoco.mjtJoint.mjJNT_SLIDE:
        body.pos = np.asarray(body.pos, dtype=float) + R @ axis * float(value)
    else:
        raise ConfigError('/**.locked_joints', f"joint '{name}' is not a hinge or slide in MuJoCo's model")
    spec.delete(joint)


# --------------------------------------------------------------------------- the load check
def check_against_pinocchio(robot: RobotModel, model: mujoco.MjModel, states: int = CHECK_STATES,
                            seed: int = 0) -> ModelCheck:
    """MuJoCo's M(q) (mj_fullM) and bias forces (qfrc_bias) against Pinocchio's M(q) (CRBA, armature included) and
    C(q,q̇)q̇ + g(q) (RNEA at q̈ = 0), and the camera site against Pinocchio's camera frame, at random states:
    q uniform within the joint limits, q̇ uniform within the velocity limits."""
    rng = np.random.default_rng(seed)
    data = mujoco.MjData(model)
    lo = np.where(np.isfinite(robot.q_lower), robot.q_lower, -np.pi)
    hi = np.where(np.isfinite(robot.q_upper), robot.q_upper, np.pi)
    site = model.site(robot.model.frames[robot.camera_fid].name).id
    m_mj = np.zeros((model.nv, model.nv))
    dm = db = dcam = 0.0
    bias_mj, bias_pin = [], []
    for _ in range(states):
        q, dq = rng.uniform(lo, hi), rng.uniform(-robot.v_max, robot.v_max)
        data.qpos[:], data.qvel[:] = q, dq
        mujoco.mj_forward(model, data)
        mujoco.mj_fullM(model, data, m_mj)
        m_pin = robot.mass_matrix(q)
        d = np.sqrt(np.abs(np.diag(m_pin)))
        dm = max(dm, float(np.max(np.abs(m_mj - m_pin) / np.outer(d, d))))
        bias_mj.append(data.qfrc_bias.copy())
        bias_pin.append(robot.rnea(q, dq, np.zeros(robot.nv)).copy())
        _, p = robot.camera_pose(q)
        dcam = max(dcam, float(np.linalg.norm(data.site_xpos[site] - p)))
    bm, bp = np.array(bias_mj), np.array(bias_pin)
    scale = np.max(np.abs(bp), axis=0)
    scale[scale == 0] = 1.0
    db = float(np.max(np.abs(bm - bp) / scale))
    return ModelCheck(dm, db, dcam, states)


def checked_model(robot: RobotModel, urdf_path: str | Path, dt: float, integrator: str = 'implicitfast',
                  viscous: np.ndarray | None = None, ee_frame: str = 'tool0', camera_xyz=(0.0, 0.0, 0.0),
                  camera_rpy=(0.0, 0.0, 0.0), tolerance: float | None = None, mismatch: ModelMismatch | None = None,
                  coulomb: np.ndarray | None = None) -> tuple[mujoco.MjModel, ModelCheck]:
    """:func:`arm_spec` compiled and checked by :func:`check_against_pinocchio` (beyond ``tolerance``, default
    CHECK_TOLERANCE: a one-line ConfigError); then ``mismatch`` put in and compiled again. Returns the model to
    integrate and the check of the nominal one: the check proves the import, the mismatch is deliberate."""
    tolerance = CHECK_TOLERANCE if tolerance is None else tolerance
    spec = arm_spec(robot, urdf_path, dt, integrator, viscous, ee_frame, camera_xyz, camera_rpy)
    model = compile_model(spec, robot, urdf_path)
    check = check_against_pinocchio(robot, model)
    if not check.largest <= tolerance or not check.camera_m <= 1e-9:
        raise ConfigError('simulator_node.plant', f"MuJoCo's model of {urdf_path} does not match Pinocchio's: largest "
                          f'relative difference of M {check.mass_matrix:.3g}, of the bias forces {check.bias:.3g} '
                          f'(tolerance {tolerance:g}), camera {check.camera_m:.3g} m, over {check.states} random '
                          'states (a wrong URDF import would look like a controller failure)')
    if mismatch is not None and not mismatch.none:
        apply_mismatch(spec, robot, mismatch, robot.friction.coulomb if coulomb is None else coulomb, ee_frame)
        model = compile_model(spec, robot, urdf_path)
    return model, check


# --------------------------------------------------------------------------- the package's Coulomb friction
_PLANTS: dict[int, weakref.ref] = {}          # id(MjModel) → the plant whose friction it carries
_CHAINED: list = []                           # [a passive callback that was there before ours], once installed


def _passive(model, data) -> None:
    ref = _PLANTS.get(id(model))
    plant = ref() if ref is not None else None
    if plant is not None and plant.model is model:
        if plant.mismatch.dry_friction:       # MuJoCo's frictionloss is the Coulomb friction instead
            return
        f = plant.friction
        data.qfrc_passive -= f.coulomb * np.tanh(data.qvel / f.velocity_scale)
    elif _CHAINED and _CHAINED[0] is not None:
        _CHAINED[0](model, data)


def _install_passive() -> None:
    """Install the dispatcher once per process (MuJoCo's callbacks are global; get_mjcb_passive returns a new
    wrapper, so identity cannot tell whether it is ours)."""
    if not _CHAINED:
        _CHAINED.append(mujoco.get_mjcb_passive())
        mujoco.set_mjcb_passive(_passive)


# --------------------------------------------------------------------------- the plant
class MujocoArmSimulator:
    """The arm integrated by MuJoCo (``integrator``: implicitfast, RK4 or Euler) under a zero-order-hold torque,
    with the interface of :class:`~.plant.ArmSimulator`: ``step(tau, dt=None)``, ``q``, ``dq``, ``step_index``,
    ``t``, ``tau_applied``, ``torque_clamps``, ``velocity_clamps``, ``limit_hits``; ``mismatch``: what MuJoCo's
    model has that the controller's does not (none by default)."""

    def __init__(self, robot: RobotModel, friction: Friction, q0: np.ndarray, dq0: np.ndarray, dt: float,
                 torque_limit_scale: float = 1.0, torque_fault_window: tuple[float, float] | None = None, *,
                 urdf_path: str | Path, integrator: str = 'implicitfast', ee_frame: str = 'tool0',
                 camera_xyz=(0.0, 0.0, 0.0), camera_rpy=(0.0, 0.0, 0.0), mismatch: ModelMismatch | None = None):
        self.robot = robot
        self.mismatch = ModelMismatch() if mismatch is None else mismatch
        self.friction = friction
        self.torque_limit_scale = torque_limit_scale
        self.torque_fault_window = torque_fault_window
        self.integrator = integrator
        self.dt = float(dt)
        self.model, self.check = checked_model(robot, urdf_path, dt, integrator, friction.viscous, ee_frame,
                                               camera_xyz, camera_rpy, mismatch=self.mismatch,
                                               coulomb=friction.coulomb)
        self.data = mujoco.MjData(self.model)
        self.q = np.array(q0, dtype=float)
        self.dq = np.array(dq0, dtype=float)
        self.step_index = 0
        self.torque_clamps = 0
        self.velocity_clamps = 0
        self.limit_hits = 0
        self.tau_applied = np.zeros(robot.nv)
        self._tau_max = np.array(robot.tau_max, dtype=float)
        _PLANTS[id(self.model)] = weakref.ref(self)
        weakref.finalize(self, _PLANTS.pop, id(self.model), None)
        _install_passive()

    @property
    def description(self) -> str:
        """What the simulator status says the plant is: integrator, the load check, the mismatch."""
        c, mm = self.check, self.mismatch
        text = f'mujoco {self.integrator} (load check: M {c.mass_matrix:.1e}, bias {c.bias:.1e})'
        if mm.payload_fraction:
            text += f', payload {mm.payload_fraction:g} of the last link'
        if mm.dry_friction:
            text += ', dry friction'
        if any(mm.armature):
            text += f', armature {list(mm.armature)}'
        return text

    @property
    def t(self) -> float:
        return self.step_index * self.dt

    def step(self, tau: np.ndarray, dt: float | None = None) -> None:
        """Advance one period (``dt``: an interval of its own) with one ``mj_step`` under the saturated torque."""
        tau = torque_command(tau, len(self.dq))
        scale = actuator_scale(self.torque_limit_scale, self.torque_fault_window, self.t)
        tau = np.where(np.isfinite(tau), tau, 0.0)
        lim = self._tau_max * scale
        if np.any(np.abs(tau) > lim):
            self.torque_clamps += 1
            tau = np.clip(tau, -lim, lim)
        m, d = self.model, self.data
        m.opt.timestep = self.dt if dt is None else float(dt)
        d.qpos[:], d.qvel[:] = self.q, self.dq
        d.qfrc_applied[:] = tau
        mujoco.mj_step(m, d)
        q, dq = d.qpos.copy(), d.qvel.copy()
        vmax = self.robot.v_max
        if np.any(np.abs(dq) > vmax):
            self.velocity_clamps += 1
            dq = np.clip(dq, -vmax, vmax)
        if np.any(q < self.robot.q_lower) or np.any(q > self.robot.q_upper):
            self.limit_hits += 1
        self.tau_applied = tau.copy()
        self.q, self.dq = q, dq
        self.step_index += 1
