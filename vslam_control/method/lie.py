"""Lie-group operations on SO(3), SE(3) and SLAM_n(3) (math spec §1-§3).

Twist ordering in this package is always z = [ω; v] (spec §1). Pinocchio orders
motions as [v; ω]; :func:`swap_twist` is the one and only place where the two
orderings are converted.

Exp, J_l and the SE(3) exponential of the per-step path are the compiled kernels (kernels_lie.so3_exp, ...); the
other SO(3)/SE(3) maps (log, Rot(θ, u) for design-time geometry, rpy) come from Pinocchio. SLAM_n(3) has no library
implementation, so it is written here, stored as (R, p, η) with η of shape
3×n and never as a dense (n+4)×(n+4) matrix on the per-step path. The dense
forms (:meth:`SlamState.matrix`, :func:`algebra_matrix`, :func:`upsilon`) exist
for tests and documentation only.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from vslam_control.method import kernels_lie

FloatArray = np.ndarray


# --------------------------------------------------------------------------- twist ordering
def swap_twist(x: FloatArray) -> FloatArray:
    """Convert between Pinocchio's [v; ω] and this package's [ω; v] (spec §1, S = Sᵀ = S⁻¹; kernels_lie.swap_twist).

    Works on the leading axis, so it converts a 6-vector or the rows of a 6×n Jacobian.
    The map is an involution: the same call converts in both directions.
    """
    x = np.asarray(x)
    out = np.empty_like(x)
    kernels_lie.swap_twist(x, out)
    return out


# --------------------------------------------------------------------------- SO(3)
def cross3(a: FloatArray, b: FloatArray) -> FloatArray:
    """a × b for two 3-vectors (kernels_lie.cross3_into; np.cross is generic over broadcasting and slow on one pair)."""
    out = np.empty(3)
    kernels_lie.cross3_into(np.asarray(a, dtype=float), np.asarray(b, dtype=float), out)
    return out


def hat(w: FloatArray) -> FloatArray:
    """Γ(w): the skew matrix with hat(w) @ x = w × x."""
    return pin.skew(np.asarray(w, dtype=float))


def vex(a: FloatArray) -> FloatArray:
    """φ(A) = ½[A₃₂−A₂₃, A₁₃−A₃₁, A₂₁−A₁₂] (spec §1); the inverse of :func:`hat` on skew matrices."""
    return 0.5 * np.array([a[2, 1] - a[1, 2], a[0, 2] - a[2, 0], a[1, 0] - a[0, 1]])


def skew_part(a: FloatArray) -> FloatArray:
    """skew(A) = ½(A − Aᵀ)."""
    return 0.5 * (a - a.T)


def exp_so3(w: FloatArray) -> FloatArray:
    """Exp: so(3) → SO(3), Exp ω = I + (sinθ/θ) ω̂ + ((1−cosθ)/θ²) ω̂² (spec §1; kernels_lie.so3_exp)."""
    out = np.empty((3, 3))
    kernels_lie.so3_exp(np.asarray(w, dtype=float), out)
    return out


def log_so3(r: FloatArray) -> FloatArray:
    """Log: SO(3) → so(3) as a rotation vector."""
    return pin.log3(np.asarray(r, dtype=float))


def rot(theta: float, axis: FloatArray) -> FloatArray:
    """Rot(θ, u) = I + sinθ û + (1−cosθ)û², for a unit axis u (spec §1), by Pinocchio: design-time geometry (jump
    candidates, critical points) and the study's draws, not the per-step path (that is :func:`exp_so3`)."""
    return pin.exp3(float(theta) * np.asarray(axis, dtype=float))


def left_jacobian_so3(w: FloatArray) -> FloatArray:
    """J_l(ω) = I + (1−cosθ)/θ² ω̂ + (θ−sinθ)/θ³ ω̂² (spec §2; kernels_lie.so3_left_jacobian). J_r(ω) = J_l(ω)ᵀ."""
    out = np.empty((3, 3))
    kernels_lie.so3_left_jacobian(np.asarray(w, dtype=float), out)
    return out


def rotation_angle(r: FloatArray) -> float:
    """Geodesic angle of a rotation, in radians, in [0, π]."""
    c = 0.5 * (np.trace(r) - 1.0)
    return float(np.arccos(np.clip(c, -1.0, 1.0)))


def random_rotation(rng: np.random.Generator) -> FloatArray:
    """A rotation drawn uniformly (Haar measure) on SO(3)."""
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    return pin.Quaternion(q[0], q[1], q[2], q[3]).toRotationMatrix()


def rpy_matrix(rpy: FloatArray) -> FloatArray:
    """Rotation from URDF-style fixed-axis roll, pitch, yaw (R = Rz(y) Ry(p) Rx(r))."""
    return pin.rpy.rpyToMatrix(np.asarray(rpy, dtype=float))


# --------------------------------------------------------------------------- quaternions (the wire format)
def quaternion_from_matrix(r: FloatArray) -> tuple[float, float, float, float]:
    """Unit quaternion (x, y, z, w) of a rotation matrix, through Pinocchio (geometry_msgs order).

    The matrix goes in column-major: eigenpy 3.13's Quaternion(Matrix3) leaks the temporary it converts a row-major
    (numpy's default) array into, 80 bytes a call, and the observer's estimate is a numpy product: 80 B per published
    pose, the observer_node growth of issue 13 (measured by bench/soak.py). A column-major array maps without that
    copy; the quaternion is the same to the bit."""
    q = pin.Quaternion(np.asfortranarray(r, dtype=float))
    q.normalize()
    return float(q.x), float(q.y), float(q.z), float(q.w)


def matrix_from_quaternion(x: float, y: float, z: float, w: float) -> FloatArray:
    """R of the quaternion (x, y, z, w)/‖·‖, the formula of pin.Quaternion.toRotationMatrix in scalar
    arithmetic: four floats in, one array out (one numpy call instead of two Pinocchio objects).
    Raises ValueError for a zero or non-finite quaternion."""
    n2 = x * x + y * y + z * z + w * w
    if not math.isfinite(n2) or n2 < 1e-18:
        raise ValueError('quaternion is zero or not finite')
    s = 2.0 / n2
    xx, yy, zz = s * x * x, s * y * y, s * z * z
    xy, xz, yz, wx, wy, wz = s * x * y, s * x * z, s * y * z, s * w * x, s * w * y, s * w * z
    return np.array(((1.0 - yy - zz, xy - wz, xz + wy),
                     (xy + wz, 1.0 - xx - zz, yz - wx),
                     (xz - wy, yz + wx, 1.0 - xx - yy)))


def rotation_as_sent(r: FloatArray) -> FloatArray:
    """The rotation a node receives when ``r`` is published as a quaternion: what the offline loop must use
    wherever the result is not continuous in the pose (image rendering), so that it equals the lockstep run."""
    return matrix_from_quaternion(*quaternion_from_matrix(r))


# --------------------------------------------------------------------------- SE(3), [ω; v] ordering
def se3_exp(z: FloatArray) -> tuple[FloatArray, FloatArray]:
    """exp of a body twist z = [ω; v]: returns (Exp ω, J_l(ω) v) (spec §2; kernels_lie.se3_exp)."""
    r, p = np.empty((3, 3)), np.empty(3)
    kernels_lie.se3_exp(np.asarray(z, dtype=float), r, p)
    return r, p


def se3_log(r: FloatArray, p: FloatArray) -> FloatArray:
    """log of (R, p) as a twist [ω; v]."""
    return swap_twist(pin.log6(pin.SE3(r, np.asarray(p, dtype=float))).vector)


def se3_inverse(r: FloatArray, p: FloatArray) -> tuple[FloatArray, FloatArray]:
    return r.T, -r.T @ p


def se3_compose(r1: FloatArray, p1: FloatArray, r2: FloatArray, p2: FloatArray) -> tuple[FloatArray, FloatArray]:
    return r1 @ r2, r1 @ p2 + p1


def adjoint(r: FloatArray, p: FloatArray) -> FloatArray:
    """Ad_X = [[R, 0], [p̂R, R]] for X = (R, p), in [ω; v] ordering (spec §1)."""
    out = np.zeros((6, 6))
    out[0:3, 0:3] = r
    out[3:6, 3:6] = r
    out[3:6, 0:3] = hat(p) @ r
    return out


def adjoint_inverse_apply(r: FloatArray, p: FloatArray, z: FloatArray) -> FloatArray:
    """Ad_{X⁻¹} z = [Rᵀω; Rᵀ(v − p×ω)] without forming the 6×6 matrix (spec §1; kernels_lie.adjoint_inverse_apply)."""
    out = np.empty(6)
    kernels_lie.adjoint_inverse_apply(np.asarray(r, dtype=float), np.asarray(p, dtype=float),
                                      np.asarray(z, dtype=float), out)
    return out


def ad(z: FloatArray) -> FloatArray:
    """ad_z = [[ω̂, 0], [v̂, ω̂]] (spec §1): the twist bracket, ad_z y = [z, y]."""
    out = np.zeros((6, 6))
    wh = hat(z[0:3])
    out[0:3, 0:3] = wh
    out[3:6, 3:6] = wh
    out[3:6, 0:3] = hat(z[3:6])
    return out


def ad_apply(z: FloatArray, y: FloatArray) -> FloatArray:
    """ad_z y = [ω×ω_y; v×ω_y + ω×v_y] without forming the matrix (kernels_lie.ad_apply)."""
    out = np.empty(6)
    kernels_lie.ad_apply(np.asarray(z, dtype=float), np.asarray(y, dtype=float), out)
    return out


def se3_matrix(r: FloatArray, p: FloatArray) -> FloatArray:
    out = np.eye(4)
    out[0:3, 0:3] = r
    out[0:3, 3] = p
    return out


def twist_matrix(z: FloatArray) -> FloatArray:
    """ẑ = [[ω̂, v], [0, 0]] (spec §1)."""
    out = np.zeros((4, 4))
    out[0:3, 0:3] = hat(z[0:3])
    out[0:3, 3] = z[3:6]
    return out


def phi_bar(b: FloatArray) -> FloatArray:
    """The paper's φ̄(B) = [φ(B₁₁); ½B₁₂] for a 4×4 B (spec §1). ⟨B, ẑ⟩_F = 2φ̄(B)ᵀz."""
    return np.concatenate((vex(skew_part(b[0:3, 0:3])), 0.5 * b[0:3, 3]))


# --------------------------------------------------------------------------- SLAM_n(3)
@dataclass
class SlamState:
    """X = Ψ(R, p, η) ∈ SLAM_n(3) (spec §2), with η the 3×n landmark matrix."""

    R: FloatArray
    p: FloatArray
    eta: FloatArray

    @property
    def n(self) -> int:
        return int(self.eta.shape[1])

    def copy(self) -> SlamState:
        return SlamState(self.R.copy(), self.p.copy(), self.eta.copy())

    def compose(self, other: SlamState) -> SlamState:
        """Ψ(R₁,p₁,η₁)Ψ(R₂,p₂,η₂) = Ψ(R₁R₂, R₁p₂+p₁, R₁η₂+η₁) (spec §2)."""
        return SlamState(self.R @ other.R, self.R @ other.p + self.p, self.R @ other.eta + self.eta)

    def inverse(self) -> SlamState:
        """Ψ(Rᵀ, −Rᵀp, −Rᵀη) (spec §2)."""
        rt = self.R.T
        return SlamState(rt, -rt @ self.p, -rt @ self.eta)

    def matrix(self) -> FloatArray:
        """Dense (n+4)×(n+4) form, for tests only."""
        n = self.n
        out = np.eye(n + 4)
        out[0:3, 0:3] = self.R
        out[0:3, 3] = self.p
        out[0:3, 4:] = self.eta
        return out

    @staticmethod
    def from_matrix(x: FloatArray) -> SlamState:
        return SlamState(x[0:3, 0:3].copy(), x[0:3, 3].copy(), x[0:3, 4:].copy())

    @staticmethod
    def identity(n: int) -> SlamState:
        return SlamState(np.eye(3), np.zeros(3), np.zeros((3, n)))


def slam_exp(omega: FloatArray, v: FloatArray, xi: FloatArray) -> SlamState:
    """exp V(ω, v, ξ) = Ψ(Exp ω, J_l(ω)v, J_l(ω)ξ) (spec §2); ξ is 3×n."""
    jl = left_jacobian_so3(omega)
    return SlamState(exp_so3(omega), jl @ v, jl @ xi)


def algebra_matrix(omega: FloatArray, v: FloatArray, xi: FloatArray) -> FloatArray:
    """Dense V(ω, v, ξ) = [[ω̂, v, ξ], [0, 0, 0], [0, 0, 0]], for tests only."""
    n = xi.shape[1]
    out = np.zeros((n + 4, n + 4))
    out[0:3, 0:3] = hat(omega)
    out[0:3, 3] = v
    out[0:3, 4:] = xi
    return out


def slam_adjoint_apply(x: SlamState, omega: FloatArray, v: FloatArray, xi: FloatArray):
    """Ad_X V(ω,v,ξ) = V(Rω, Rv + p×Rω, Rξᵢ + ηᵢ×Rω) (spec §2)."""
    rw = x.R @ omega
    return rw, x.R @ v + np.cross(x.p, rw), x.R @ xi + np.cross(x.eta.T, rw).T


def upsilon(b: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Υ(B): Frobenius projection of a dense (n+4)×(n+4) B onto the algebra (spec §2).

    Returns the algebra coordinates (ω, v, ξ) of the projection; tests only.
    """
    return vex(skew_part(b[0:3, 0:3])), b[0:3, 3].copy(), b[0:3, 4:].copy()
