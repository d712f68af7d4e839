"""The camera mount on the flange, the anchors and the camera's time offset from one recorded motion (issue 27).

The model. Image i, stamped t_i on the camera's clock, shows the world at the arm's time t_i − δ. The flange pose
F(q) comes from the robot model's forward kinematics at q(t_i − δ), interpolated linearly between the recorded
joint states; the camera is C_i = F(q(t_i − δ)) · M with the mount M = (R_m, t_m) (camera in flange, as
``camera_xyz`` / ``camera_rpy`` make it). Corner c of anchor marker a is X_ac = c_a + R_a · s_a u_c (u_c the unit
square's corners in cv2.aruco order, s_a the printed side, c_a the marker's centre in the base frame) and is seen at
the pinhole projection of C_i⁻¹ X_ac with K, in ideal (undistorted) pixels: the corners the detector measures are
undistorted with the calibrated K and D before they come here. The residual is the reprojection error of every
detected anchor corner in every image; the map landmarks (unknown positions) are not used.

The unknowns: the mount (3 rotation, R_m = Exp(φ) R_m0 with φ about the flange axes, and 3 translation), with
``anchors`` the centre of every anchor marker seen in enough images (3 each; the marker's orientation is not an
unknown: it follows the scenario's rule for the estimated centre, facing ``marker_facing_point`` or along its fixed
``marker_normals`` row, which is what the scenario builds from the written ``anchor_positions``), with
``time_offset`` δ. Solved by Levenberg-Marquardt (numpy; the Jacobian by central differences, FK again only for δ),
seeded with the better of the told mount and the mean of the per-image mounts from solvePnP on the told anchors.

What is observable. The base frame is fixed by the joint states and the robot model (no gauge freedom): with the
anchors told, a single image fixes the camera in the base frame and hence the mount. With the anchors free it is the
robot-world-hand-eye problem: if the flange only ever rotates about one axis a, shifting the mount along a (flange)
and every anchor along the same line in the base frame, or turning the mount and the world about that line, leaves
every image unchanged; rotations about two axes or more remove that (:data:`MIN_SPREAD_DEG`). δ moves every image
by δ·(pose velocity): it needs the anchors moving in the images (:data:`MIN_CORNER_SPEED_PX_S`), and a constant
velocity would make it a constant pose shift, which the conditioning check catches.

Uncertainty: covariance s² (JᵀJ)⁻¹ at the solution, s² = rᵀr / (m − n); 1σ per unknown in mm, deg and ms. The
condition number is that of J with unit-norm columns; beyond :data:`MAX_CONDITION` the weakest combination of
unknowns is named and the motion refused.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import cv2
import numpy as np
import pinocchio as pin

from vslam_control.errors import ConfigError
from vslam_control.method import lie
from vslam_control.perception.markers import UNIT_CORNERS, wall_rotation

MIN_IMAGES = 10                 # images showing at least one anchor marker
MIN_ANCHOR_IMAGES = 5           # images an anchor must be seen in to be estimated (otherwise kept as told)
MIN_SPREAD_DEG = 10.0           # anchors free: the second-largest spread of the flange's rotations
MIN_CORNER_SPEED_PX_S = 10.0    # time offset: RMS speed of the anchor corners in the images
MAX_CONDITION = 1e6             # of the column-normalised Jacobian
MAX_RMS_PX = 3.0                # a fit worse than this: the told intrinsics, sizes or anchors do not fit the images
#: 1σ beyond these: the motion does not determine the unknown (the issue's accuracy goals: 1 mm, 0.1°, 2 mm, 2 ms)
MAX_SIGMA = {'mm': 1.0, 'deg': 0.1, 'anchor_mm': 2.0, 'ms': 2.0}
MAX_OFFSET_S = 0.1              # the time offset is searched within ± this of its seed
FD_ROT, FD_POS, FD_TIME = 1e-6, 1e-6, 2e-3      # central-difference steps [rad, m, s]
MAX_ITERATIONS = 50


@dataclass(frozen=True)
class AnchorModel:
    """The anchor markers as the scenario describes them: ids, told centres, sides and the orientation rule."""

    ids: np.ndarray                     # (na,) int64
    centres: np.ndarray                 # (na,3) told, base frame [m]
    sizes: np.ndarray                   # (na,) black-square sides [m]
    normals: np.ndarray | None = None   # (na,3) fixed face normals, or None: each faces ``facing_point``
    facing_point: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, 1.0]))

    def rotations(self, centres: np.ndarray) -> np.ndarray:
        """(na,3,3) base ← marker for markers at ``centres`` (the rule of perception.markers.MarkerLayout.facing)."""
        normals = self.normals if self.normals is not None else np.asarray(self.facing_point) - centres
        return np.array([wall_rotation(n) for n in normals]).reshape(-1, 3, 3)


@dataclass(frozen=True)
class MountData:
    """One recorded motion as arrays. Corners are in IDEAL pixels (undistorted with the calibrated K and D)."""

    joint_t: np.ndarray                 # (nj,) joint-state stamps [s], increasing
    joint_q: np.ndarray                 # (nj,nq) joint positions in the robot model's order
    image_t: np.ndarray                 # (n,) image stamps [s]
    obs_image: np.ndarray               # (m,) image index of each detected anchor marker
    obs_marker: np.ndarray              # (m,) its marker id
    obs_corners: np.ndarray             # (m,4,2) its corners, ideal pixels, cv2.aruco order
    K: np.ndarray                       # (3,3)


@dataclass(frozen=True)
class MountEstimate:
    camera_xyz: np.ndarray              # (3,) [m]
    camera_rpy: np.ndarray              # (3,) [rad] (URDF rpy, lie.rpy_matrix)
    rotation: np.ndarray                # (3,3) camera in flange
    anchor_ids: np.ndarray              # (na,) every anchor of the model
    anchor_positions: np.ndarray        # (na,3) estimated where ``anchors_estimated``, else as told
    anchors_estimated: np.ndarray       # (na,) bool
    time_offset_s: float                # δ (the seed's value when not estimated)
    time_offset_estimated: bool
    sigma_xyz_mm: np.ndarray            # (3,) 1σ of the mount translation
    sigma_rot_deg: np.ndarray           # (3,) 1σ of the mount rotation about the flange axes
    sigma_anchor_mm: np.ndarray         # (na,3) 1σ (NaN where not estimated)
    sigma_time_offset_ms: float         # NaN when not estimated
    rms_px: float
    images_used: int
    corners_used: int
    condition: float                    # of the column-normalised Jacobian
    spread_deg: tuple[float, float, float]     # the flange's rotation spread about its principal axes
    corner_speed_px_s: float            # RMS image speed of the anchor corners
    iterations: int
    seed: str                           # 'told' or 'pnp'


def interpolate_q(joint_t: np.ndarray, joint_q: np.ndarray, t: np.ndarray) -> np.ndarray:
    """q at times ``t`` (n,), linear between the joint states (the joint states are at the arm's control rate)."""
    return np.column_stack([np.interp(t, joint_t, joint_q[:, j]) for j in range(joint_q.shape[1])])


def _project(K: np.ndarray, pts: np.ndarray) -> np.ndarray:
    z = pts[:, 2:3]
    return (pts[:, :2] / z) * (K[0, 0], K[1, 1]) + (K[0, 2], K[1, 2])


class _Problem:
    """The residual of the current unknowns and its Jacobian (columns: mount φ, mount t, anchors, δ)."""

    def __init__(self, data: MountData, anchors: AnchorModel, fk: Callable, image_rows: np.ndarray,
                 estimated: np.ndarray, time_offset: bool):
        self.data, self.anchors, self.fk, self.time_offset = data, anchors, fk, time_offset
        index = {int(i): k for k, i in enumerate(anchors.ids)}
        self.rows = image_rows                          # (m,) image of each observation
        self.anchor_of = np.array([index[int(i)] for i in data.obs_marker], dtype=np.int64)
        self.uv = data.obs_corners.reshape(-1, 2)       # (4m,2)
        self.local = UNIT_CORNERS[None, :, :] * anchors.sizes[self.anchor_of][:, None, None]   # (m,4,3)
        self.estimated = np.flatnonzero(estimated)      # anchors that are unknowns
        self.n = 6 + 3 * len(self.estimated) + int(time_offset)

    def flange(self, delta: float) -> tuple[np.ndarray, np.ndarray]:
        q = interpolate_q(self.data.joint_t, self.data.joint_q, self.data.image_t - delta)
        return self.fk(q)

    def residual(self, state, flange) -> np.ndarray:
        Rm, tm, C, _ = state
        Rf, pf = flange
        Rc = Rf @ Rm                                         # (n,3,3)
        pc = pf + Rf @ tm
        Ra = self.anchors.rotations(C)
        a = self.anchor_of
        X = C[a][:, None, :] + np.einsum('mij,mcj->mci', Ra[a], self.local)     # (m,4,3)
        i = self.rows
        Xc = np.einsum('mji,mcj->mci', Rc[i], X - pc[i][:, None, :]).reshape(-1, 3)
        if np.any(Xc[:, 2] <= 1e-6):
            return np.full(self.uv.size, 1e6)
        return (_project(self.data.K, Xc) - self.uv).reshape(-1)

    @staticmethod
    def moved(state, dx: np.ndarray, estimated: np.ndarray, time_offset: bool):
        Rm, tm, C, delta = state
        C = C.copy()
        C[estimated] += dx[6:6 + 3 * len(estimated)].reshape(-1, 3)
        return (lie.exp_so3(dx[:3]) @ Rm, tm + dx[3:6], C, delta + (dx[-1] if time_offset else 0.0))

    def jacobian(self, state, flange, r0: np.ndarray) -> np.ndarray:
        J = np.empty((r0.size, self.n))
        steps = [FD_ROT] * 3 + [FD_POS] * (3 + 3 * len(self.estimated))
        for k, h in enumerate(steps):
            dx = np.zeros(self.n)
            dx[k] = h
            plus = self.residual(self.moved(state, dx, self.estimated, self.time_offset), flange)
            dx[k] = -h
            minus = self.residual(self.moved(state, dx, self.estimated, self.time_offset), flange)
            J[:, k] = (plus - minus) / (2 * h)
        if self.time_offset:
            delta = state[3]
            plus = self.residual(state, self.flange(delta + FD_TIME))
            minus = self.residual(state, self.flange(delta - FD_TIME))
            J[:, -1] = (plus - minus) / (2 * FD_TIME)
        return J


def rotation_spread_deg(R: np.ndarray) -> tuple[tuple[float, float, float], np.ndarray]:
    """The spread (max − min, deg) of the rotations ``R`` (n,3,3) along the principal axes of their rotation
    vectors about their mean, largest first, and those axes (rows) in the frame of the mean."""
    u, _, vt = np.linalg.svd(R.sum(axis=0))
    mean = u @ vt
    if np.linalg.det(mean) < 0:
        mean = u @ np.diag([1.0, 1.0, -1.0]) @ vt
    w = np.array([lie.log_so3(mean.T @ r) for r in R])
    w -= w.mean(axis=0)
    _, _, axes = np.linalg.svd(w, full_matrices=False) if len(w) >= 3 else (None, None, np.eye(3))
    proj = w @ axes.T
    spread = np.degrees(proj.max(axis=0) - proj.min(axis=0))
    order = np.argsort(-spread)
    return tuple(float(s) for s in spread[order]), axes[order]


def _axis_name(v: np.ndarray) -> str:
    k = int(np.argmax(np.abs(v)))
    return 'xyz'[k] if abs(v[k]) > 0.9 else f'({v[0]:.2f}, {v[1]:.2f}, {v[2]:.2f})'


def _pnp_seed(data: MountData, anchors: AnchorModel, flange, rows_per_image) -> tuple[np.ndarray, np.ndarray] | None:
    """The mean over the images of F_i⁻¹ · (camera pose from solvePnP on the told anchors' corners)."""
    Rf, pf = flange
    corners = anchors.centres[:, None, :] + np.einsum('nij,ncj->nci', anchors.rotations(anchors.centres),
                                                      UNIT_CORNERS[None] * anchors.sizes[:, None, None])
    index = {int(i): k for k, i in enumerate(anchors.ids)}
    rots, trans = [], []
    for img, obs in rows_per_image.items():
        obj = np.concatenate([corners[index[int(data.obs_marker[o])]] for o in obs])
        uv = np.concatenate([data.obs_corners[o] for o in obs])
        try:
            ok, rvec, tvec = cv2.solvePnP(obj, uv, data.K, None, flags=cv2.SOLVEPNP_SQPNP)
        except cv2.error:
            continue
        if not ok:
            continue
        Rcw, _ = cv2.Rodrigues(rvec)                        # base → camera
        Rc, pc = Rcw.T, -Rcw.T @ tvec.reshape(3)            # camera in base
        rots.append(Rf[img].T @ Rc)
        trans.append(Rf[img].T @ (pc - pf[img]))
    if not rots:
        return None
    u, _, vt = np.linalg.svd(np.sum(rots, axis=0))
    Rm = u @ vt
    if np.linalg.det(Rm) < 0:
        return None
    return Rm, np.median(np.array(trans), axis=0)


def estimate_mount(data: MountData, anchors: AnchorModel, fk: Callable, told_xyz, told_rpy, *,
                   estimate_anchors: bool = False, estimate_time_offset: bool = False,
                   told_time_offset_s: float = 0.0) -> MountEstimate:
    """Fit the mount (and the anchors' centres, and δ) to the anchor corners of one motion; ConfigError (one line)
    for a motion that does not make them observable or a fit that does not explain the images.

    ``fk(q)``: (n,nq) → flange poses (R (n,3,3), p (n,3)) in the base frame."""
    if len(data.joint_t) < 2:
        raise ConfigError('bag', f'{len(data.joint_t)} joint states: need a recorded motion')
    known = np.isin(data.obs_marker, anchors.ids)
    lo, hi = data.joint_t[0] + told_time_offset_s, data.joint_t[-1] + told_time_offset_s
    margin = MAX_OFFSET_S if estimate_time_offset else 0.0
    in_time = (data.image_t[data.obs_image] >= lo + margin) & (data.image_t[data.obs_image] <= hi - margin)
    keep = known & in_time
    images = np.unique(data.obs_image[keep])
    n_images = len(images)
    if n_images < MIN_IMAGES:
        raise ConfigError('bag', f'{n_images} images show an anchor marker (of {len(data.image_t)}, within the '
                          f'joint states): need at least {MIN_IMAGES}; keep the anchors '
                          f'{", ".join(str(int(i)) for i in anchors.ids)} in view during the motion')
    # Only the images used, re-indexed.
    sub = MountData(data.joint_t, data.joint_q, data.image_t[images], np.searchsorted(images, data.obs_image[keep]),
                    data.obs_marker[keep], np.asarray(data.obs_corners[keep], dtype=float), data.K)
    seen = np.array([len(np.unique(sub.obs_image[sub.obs_marker == i])) for i in anchors.ids])
    estimated = (seen >= MIN_ANCHOR_IMAGES) if estimate_anchors else np.zeros(len(anchors.ids), dtype=bool)
    if estimate_anchors and not np.any(estimated):
        raise ConfigError('--anchors', f'no anchor marker is seen in {MIN_ANCHOR_IMAGES} images or more')
    prob = _Problem(sub, anchors, fk, sub.obs_image, estimated, estimate_time_offset)

    flange0 = prob.flange(told_time_offset_s)
    spread, axes = rotation_spread_deg(flange0[0])
    if estimate_anchors and spread[1] < MIN_SPREAD_DEG:
        what = (f'no rotation (spread {spread[0]:.1f}°)' if spread[0] < MIN_SPREAD_DEG else
                f'rotations about one axis only ({spread[0]:.1f}° about flange {_axis_name(axes[0])}, '
                f'{spread[1]:.1f}° about any other)')
        raise ConfigError('--anchors', f'the motion has {what}: the mount and the anchors are not both observable; '
                          f'rotate the camera about at least two axes by >= {MIN_SPREAD_DEG:g}° (or leave out '
                          '--anchors to keep the told anchors)')

    # Seed: the told mount, or the mean PnP mount if it explains the images better.
    Rm0 = lie.rpy_matrix(np.asarray(told_rpy, dtype=float))
    state = (Rm0, np.asarray(told_xyz, dtype=float).copy(), anchors.centres.astype(float).copy(),
             float(told_time_offset_s))
    cost = float(np.sum(prob.residual(state, flange0) ** 2))
    seed = 'told'
    groups: dict[int, list[int]] = {}
    for o, img in enumerate(sub.obs_image):
        groups.setdefault(int(img), []).append(o)
    pnp = _pnp_seed(sub, anchors, flange0, groups)
    if pnp is not None:
        alt = (pnp[0], pnp[1], state[2], state[3])
        alt_cost = float(np.sum(prob.residual(alt, flange0) ** 2))
        if alt_cost < cost:
            state, cost, seed = alt, alt_cost, 'pnp'

    # Levenberg-Marquardt.
    flange = flange0
    lam = 1e-3
    r = prob.residual(state, flange)
    iterations = 0
    for _ in range(MAX_ITERATIONS):
        iterations += 1
        J = prob.jacobian(state, flange, r)
        A, g = J.T @ J, J.T @ r
        improved = step_small = False
        for _ in range(20):
            dx = np.linalg.solve(A + lam * np.diag(np.diag(A) + 1e-12), -g)
            trial = prob.moved(state, dx, prob.estimated, prob.time_offset)
            if abs(trial[3] - told_time_offset_s) > MAX_OFFSET_S:
                lam *= 10.0
                continue
            tflange = prob.flange(trial[3]) if prob.time_offset else flange
            tr = prob.residual(trial, tflange)
            tcost = float(tr @ tr)
            if tcost < cost:
                improved = True
                step_small = cost - tcost < 1e-12 * max(cost, 1e-30) or np.max(np.abs(dx)) < 1e-10
                state, flange, r, cost = trial, tflange, tr, tcost
                lam = max(lam / 10.0, 1e-9)
                break
            lam *= 10.0
        if not improved or step_small:
            break

    J = prob.jacobian(state, flange, r)
    m, n = r.size, prob.n
    rms = float(np.sqrt(np.mean(r ** 2)) * np.sqrt(2.0))      # per corner (both coordinates)
    if rms > MAX_RMS_PX:
        hint = '' if estimate_time_offset else ", or the camera's clock is offset (try --time-offset)"
        raise ConfigError('bag', f'the reprojection RMS is {rms:.1f} px after the fit: the told intrinsics, marker '
                          f'sizes or anchor layout do not fit the images{hint}')
    speed = float('nan')
    if estimate_time_offset:
        speed = float(np.sqrt(np.mean(J[:, -1] ** 2) * 2.0))
        if speed < MIN_CORNER_SPEED_PX_S:
            raise ConfigError('--time-offset', f'the anchor corners hardly move in the images ({speed:.2f} px/s '
                              f'RMS, need >= {MIN_CORNER_SPEED_PX_S:g}): the time offset needs the camera moving; '
                              'move the arm during the recording or leave out --time-offset')
    norms = np.linalg.norm(J, axis=0)
    if np.any(norms == 0):
        raise ConfigError('bag', 'an unknown does not change the images at all: not observable')
    s = np.linalg.svd(J / norms, compute_uv=False)
    cond = float(s[0] / s[-1]) if s[-1] > 0 else float('inf')
    names = (['mount rotation x', 'mount rotation y', 'mount rotation z', 'mount x', 'mount y', 'mount z']
             + [f'anchor {int(anchors.ids[a])} {c}' for a in prob.estimated for c in 'xyz']
             + (['time offset'] if estimate_time_offset else []))
    if cond > MAX_CONDITION:
        _, _, vt = np.linalg.svd(J / norms)
        weak = np.argsort(-np.abs(vt[-1]))[:3]
        raise ConfigError('bag', f'the motion does not make the unknowns observable (condition number {cond:.1e}; '
                          f'weakest: {", ".join(names[k] for k in weak)}): move the camera through well-spread '
                          'rotations about at least two axes in front of the anchors')
    s2 = float(r @ r) / max(m - n, 1)
    cov = s2 * np.linalg.inv(J.T @ J)
    sd = np.sqrt(np.diag(cov))
    limits = ([np.radians(MAX_SIGMA['deg'])] * 3 + [MAX_SIGMA['mm'] * 1e-3] * 3
              + [MAX_SIGMA['anchor_mm'] * 1e-3] * (3 * len(prob.estimated))
              + ([MAX_SIGMA['ms'] * 1e-3] if estimate_time_offset else []))
    ratio = sd / np.asarray(limits)
    if np.max(ratio) > 1.0:
        k = int(np.argmax(ratio))
        unit, scale = ('deg', np.degrees(1.0)) if k < 3 else ('ms', 1e3) if names[k] == 'time offset' else ('mm', 1e3)
        raise ConfigError('bag', f'the motion does not determine {names[k]} (1σ {sd[k] * scale:.3g} {unit}, at most '
                          f'{limits[k] * scale:g}; condition number {cond:.3g}): move the camera through well-spread '
                          'rotations about at least two axes in front of the anchors, or record longer')
    Rm, tm, C, delta = state
    sigma_anchor = np.full((len(anchors.ids), 3), np.nan)
    sigma_anchor[prob.estimated] = sd[6:6 + 3 * len(prob.estimated)].reshape(-1, 3) * 1e3
    return MountEstimate(
        camera_xyz=tm, camera_rpy=np.array(pin_rpy(Rm)), rotation=Rm, anchor_ids=anchors.ids.copy(),
        anchor_positions=C, anchors_estimated=estimated, time_offset_s=float(delta),
        time_offset_estimated=estimate_time_offset, sigma_xyz_mm=sd[3:6] * 1e3, sigma_rot_deg=np.degrees(sd[:3]),
        sigma_anchor_mm=sigma_anchor,
        sigma_time_offset_ms=float(sd[-1] * 1e3) if estimate_time_offset else float('nan'),
        rms_px=rms, images_used=n_images, corners_used=m // 2, condition=cond, spread_deg=spread,
        corner_speed_px_s=speed, iterations=iterations, seed=seed)


def pin_rpy(R: np.ndarray) -> np.ndarray:
    """URDF rpy of a rotation (the inverse of lie.rpy_matrix)."""
    return np.asarray(pin.rpy.matrixToRpy(np.asarray(R, dtype=float)), dtype=float)


# --------------------------------------------------------------------------- from a scenario
def anchor_model(scn) -> AnchorModel:
    """The scenario's anchor markers (ids, told centres, sides, orientation rule), as build_marker_layout makes
    them."""
    from vslam_control.scenario.components import build_marker_layout
    from vslam_control.scenario.schema import SHARED

    s = scn.sections[SHARED]
    layout = build_marker_layout(scn)
    na = len(s['anchor_ids'])
    if na == 0:
        raise ConfigError(f'{SHARED}.anchor_ids', 'the scenario has no anchors: the mount is found from the anchor '
                          'markers')
    rows = slice(len(layout) - na, None)
    normals = np.asarray(s['marker_normals'], dtype=float).reshape(-1, 3)[rows] if s['marker_normals'] else None
    return AnchorModel(layout.ids[rows].copy(), layout.centres[rows].copy(), layout.sizes[rows].copy(), normals,
                       np.asarray(s['marker_facing_point'], dtype=float))


def flange_fk(scn) -> Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]:
    """q (n,nq) → the flange (``ee_frame``) poses in the base frame: the scenario's camera frame times the told
    mount's inverse."""
    from vslam_control.scenario.components import build_robot
    from vslam_control.scenario.schema import SHARED

    robot = build_robot(scn)
    s = scn.sections[SHARED]
    Rm = lie.rpy_matrix(np.asarray(s['camera_rpy'], dtype=float))
    tm = np.asarray(s['camera_xyz'], dtype=float)

    def fk(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        R = np.empty((len(q), 3, 3))
        p = np.empty((len(q), 3))
        for k, qk in enumerate(np.asarray(q, dtype=float)):
            Rc, pc = robot.camera_pose(qk)
            R[k] = Rc @ Rm.T
            p[k] = pc - R[k] @ tm
        return R, p

    fk.joint_names = list(robot.joint_names)        # type: ignore[attr-defined]
    return fk
