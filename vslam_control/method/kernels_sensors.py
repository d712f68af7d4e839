"""Compiled kernels of the simulated landmark sensor (world/sensors.py, spec §2; kernels_jit says how they are
compiled): which landmarks are in view, and the range × bearing noise on them."""

from __future__ import annotations

import math

import numpy as np

from vslam_control.method.kernels_jit import njit
from vslam_control.method.kernels_lie import so3_exp


# --------------------------------------------------------------------------- sensors (world/sensors.py, spec §2)
@njit
def landmark_view(positions, r, p, cos_fov, min_range, max_range, use_occ, occ_axis, cos_occ, y, ranges, visible):
    """The camera-frame points y_i = Rᵀ(η_i − p) (rows of y), their ranges, and which are in view: within
    [min_range, max_range], inside the cone y_z ≥ cos(fov/2)·‖y‖ about the optical axis +z, and, with ``use_occ``
    (an occluder is configured), outside the occluder's cone y·axis < cos_occ·‖y‖."""
    for j in range(positions.shape[0]):
        d0, d1, d2 = positions[j, 0] - p[0], positions[j, 1] - p[1], positions[j, 2] - p[2]
        for i in range(3):
            y[j, i] = d0 * r[0, i] + d1 * r[1, i] + d2 * r[2, i]
        rj = math.sqrt(y[j, 0] * y[j, 0] + y[j, 1] * y[j, 1] + y[j, 2] * y[j, 2])
        ranges[j] = rj
        safe = max(rj, 1e-12)
        ok = rj >= min_range and rj <= max_range and y[j, 2] >= cos_fov * safe
        if use_occ and ok:
            ok = (y[j, 0] * occ_axis[0] + y[j, 1] * occ_axis[1] + y[j, 2] * occ_axis[2]) < cos_occ * safe
        visible[j] = ok


@njit
def rotate_by_noise(u, w, angle, out):
    """out_i = Exp(angle · (u_i × w_i)) u_i: each row u_i turned by a small angle about an axis perpendicular to it,
    ``w`` the rows of standard normal draws (bearing and direction noise)."""
    axis = np.empty(3)
    rot = np.empty((3, 3))
    for j in range(u.shape[0]):
        a0 = u[j, 1] * w[j, 2] - u[j, 2] * w[j, 1]
        a1 = u[j, 2] * w[j, 0] - u[j, 0] * w[j, 2]
        a2 = u[j, 0] * w[j, 1] - u[j, 1] * w[j, 0]
        axis[0], axis[1], axis[2] = angle * a0, angle * a1, angle * a2
        so3_exp(axis, rot)
        u0, u1, u2 = u[j, 0], u[j, 1], u[j, 2]
        for i in range(3):
            out[j, i] = rot[i, 0] * u0 + rot[i, 1] * u1 + rot[i, 2] * u2


@njit
def landmark_noise(y, ranges, dr, db, bearing_noise, range_noise, range_noise_rel, out):
    """Range × bearing noise on the visible points (rows of y, their ranges r, draws dr (k,) and db (k,3)): the bearing
    u = y/r is turned by ``bearing_noise`` × a standard normal axis ⊥ u (:func:`rotate_by_noise`, when > 0), the range
    becomes r + (range_noise + range_noise_rel·r)·dr, and out = u·r."""
    k = y.shape[0]
    u = np.empty((k, 3))
    for j in range(k):
        for i in range(3):
            u[j, i] = y[j, i] / ranges[j]
    if bearing_noise > 0:
        turned = np.empty((k, 3))
        rotate_by_noise(u, db, bearing_noise, turned)
        u = turned
    for j in range(k):
        rj = ranges[j] + (range_noise + range_noise_rel * ranges[j]) * dr[j]
        for i in range(3):
            out[j, i] = u[j, i] * rj
