"""The arm's TF tree from its joint states, as robot_state_publisher builds it, without ROS.

Frames follow REP 105 / REP 103: ``world`` (fixed, the root of the tree) → the URDF's root link (the scenario's
``base_frame``, normally ``base_link``; Pinocchio's world frame, so the transform is the identity) → one transform
per URDF joint, parent link → child link → the camera frame the package adds to the model (``camera_frame`` at
``camera_xyz`` / ``camera_rpy`` on ``ee_frame``). What moves goes on ``/tf`` at each joint state (every revolute
or prismatic joint the model actuates); what does not goes once on ``/tf_static``: fixed joints, joints locked by
``/**.locked_joints`` (held at their locked position: they are no longer in the joint states), the camera mount and
world → root.

The link poses come from one Pinocchio forward-kinematics pass of the package's :class:`~vslam_control.method.robot.
RobotModel` (its model, a data of our own), T_parent_child = T_world_parent⁻¹ T_world_child, so the chain root →
camera composes to exactly the camera pose the simulator publishes as ``/ground_truth/ee_pose`` (test_tf.py checks
it to 1e-9 with an independent composition).
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from vslam_control.method.robot import RobotModel

WORLD_FRAME = 'world'


@dataclass(frozen=True)
class Transform:
    """The pose of ``child`` in ``parent``: x_parent = R x_child + p."""

    parent: str
    child: str
    R: np.ndarray
    p: np.ndarray


@dataclass(frozen=True)
class UrdfJoint:
    name: str
    kind: str          # revolute, prismatic, continuous, fixed, ...
    parent: str        # parent link
    child: str         # child link


def urdf_joints(urdf_text: str) -> list[UrdfJoint]:
    """The joints of a URDF in file order (name, type, parent link, child link)."""
    root = ET.fromstring(urdf_text)
    out = []
    for joint in root.findall('joint'):
        parent, child = joint.find('parent'), joint.find('child')
        if parent is None or child is None:
            continue
        out.append(UrdfJoint(joint.get('name', ''), joint.get('type', ''), parent.get('link', ''),
                             child.get('link', '')))
    return out


def urdf_root_link(urdf_text: str) -> str:
    """The one link that is no joint's child."""
    root = ET.fromstring(urdf_text)
    children = {j.child for j in urdf_joints(urdf_text)}
    roots = [link.get('name', '') for link in root.findall('link') if link.get('name', '') not in children]
    if len(roots) != 1:
        raise ValueError(f'the URDF has {len(roots)} root links ({roots}); a tree has one')
    return roots[0]


class RobotTf:
    """Static and moving transforms of the arm (see the module docstring)."""

    def __init__(self, robot: RobotModel, urdf_text: str, camera_frame: str, world_frame: str = WORLD_FRAME):
        model = robot.model
        self.robot = robot
        self.joint_names = list(robot.joint_names)
        self._model = model
        self._data = model.createData()
        self.root_link = urdf_root_link(urdf_text)
        self.world_frame = world_frame
        self.camera_frame = camera_frame
        actuated = set(robot.joint_names)
        self.moving_joints: list[UrdfJoint] = []
        fixed: list[UrdfJoint] = []
        for joint in urdf_joints(urdf_text):
            (self.moving_joints if joint.name in actuated else fixed).append(joint)
        if {j.name for j in self.moving_joints} != actuated:
            missing = sorted(actuated - {j.name for j in self.moving_joints})
            raise ValueError(f'joints {missing} of the model are not in the URDF text')
        self._pairs = [(self._body(j.parent), self._body(j.child)) for j in self.moving_joints]
        cam_fid = robot.camera_fid
        self.camera_parent = self._link_of(cam_fid)

        # Static part, at any configuration (the middle of the limits): what no actuated joint moves.
        self._fk(robot.q_centre)
        static = [Transform(world_frame, self.root_link, np.eye(3), np.zeros(3))] \
            if self.root_link != world_frame else []
        static += [self._relative(j.parent, j.child, self._body(j.parent), self._body(j.child)) for j in fixed]
        static.append(self._relative(self.camera_parent, camera_frame, self._body(self.camera_parent), cam_fid))
        self.static_transforms: list[Transform] = static
        root = self._data.oMf[self._body(self.root_link)]
        if not root.isIdentity(1e-12):
            raise ValueError(f"the URDF root link '{self.root_link}' is not at Pinocchio's world frame")

    # ------------------------------------------------------------------ helpers
    def _body(self, link: str) -> int:
        if not self._model.existFrame(link, pin.FrameType.BODY):
            raise ValueError(f"link '{link}' is not a body frame of the model")
        return int(self._model.getFrameId(link, pin.FrameType.BODY))

    def _link_of(self, fid: int) -> str:
        """The link a frame is attached to: the nearest BODY frame at or above it."""
        model = self._model
        f = model.frames[model.frames[fid].parentFrame]
        while f.type != pin.FrameType.BODY and f.parentFrame != 0:
            f = model.frames[f.parentFrame]
        if f.type != pin.FrameType.BODY:
            raise ValueError(f'frame {model.frames[fid].name} is not attached to a link')
        return f.name

    def _fk(self, q: np.ndarray) -> None:
        pin.forwardKinematics(self._model, self._data, q)
        pin.updateFramePlacements(self._model, self._data)

    def _relative(self, parent: str, child: str, fp: int, fc: int) -> Transform:
        x = self._data.oMf[fp].actInv(self._data.oMf[fc])
        return Transform(parent, child, np.array(x.rotation), np.array(x.translation))

    # ------------------------------------------------------------------ the moving part
    def moving_transforms(self, q: Sequence[float] | np.ndarray) -> list[Transform]:
        """parent link → child link of every actuated joint at the joint positions ``q`` (model order)."""
        q = np.asarray(q, dtype=float)
        if q.shape != (self.robot.nq,):
            raise ValueError(f'q has shape {q.shape}, the model has {self.robot.nq} joints')
        self._fk(q)
        return [self._relative(j.parent, j.child, fp, fc) for j, (fp, fc) in zip(self.moving_joints, self._pairs)]
