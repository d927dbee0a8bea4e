"""SE(3): rigid transforms as immutable values (paper eq. (se3), Definitions 2-6).

Parameterisation: a 4x4 homogeneous matrix ``g = [[R, p], [0, 1]]`` (metres).
Tangent order ``xi = (v, w)``: linear first, angular second, as in the paper;
``hat(xi) = [[w^, v], [0, 0]]``. The exponential map is exact (closed form
with small-angle series), not the first-order approximation of eq. (rod).

Adjoint conventions (for ``g = (R, p)`` and ``xi = (v, w)``):

* ``Ad_g = [[R, p^ R], [0, R]]`` so that ``hat(Ad_g xi) = g hat(xi) g^-1``;
* ``ad_xi = [[w^, v^], [0, w^]]`` so that ``ad_xi eta = vee([hat xi, hat eta])``;
* ``ad*_xi = ad_xi^T`` acting on wrenches ``(f, m)``, so that
  ``<ad*_xi mu, eta> = <mu, ad_xi eta>``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from geoservo._types import FloatArray
from geoservo.lie.so3 import (
    SO3,
    left_jacobian,
    left_jacobian_inverse,
    project_to_so3,
    skew,
    unskew,
)


def hat(xi: ArrayLike) -> FloatArray:
    """Twist (6,) = (v, w) -> 4x4 element of se(3)."""
    x = np.asarray(xi, dtype=np.float64).reshape(6)
    out = np.zeros((4, 4))
    out[:3, :3] = skew(x[3:])
    out[:3, 3] = x[:3]
    return out


def vee(X: ArrayLike) -> FloatArray:
    """4x4 element of se(3) -> twist (6,) = (v, w)."""
    M = np.asarray(X, dtype=np.float64).reshape(4, 4)
    return np.concatenate([M[:3, 3], unskew(M[:3, :3])])


def ad(xi: ArrayLike) -> FloatArray:
    """The 6x6 Lie-algebra adjoint ``ad_xi`` (paper eq. (adjoint)), ``ad_xi eta = [xi, eta]``."""
    x = np.asarray(xi, dtype=np.float64).reshape(6)
    V, W = skew(x[:3]), skew(x[3:])
    out = np.zeros((6, 6))
    out[:3, :3] = W
    out[:3, 3:] = V
    out[3:, 3:] = W
    return out


def coad(xi: ArrayLike) -> FloatArray:
    """The co-adjoint ``ad*_xi = ad_xi^T`` acting on wrenches/momenta (paper Def. 6)."""
    return ad(xi).T


@dataclass(frozen=True, eq=False)
class SE3:
    """A rigid transform; build with :meth:`exp`, :meth:`from_matrix`, :meth:`from_rt`."""

    matrix: FloatArray

    def __post_init__(self) -> None:
        m = np.array(self.matrix, dtype=np.float64).reshape(4, 4)
        m.setflags(write=False)
        object.__setattr__(self, "matrix", m)

    # ----- constructors -------------------------------------------------
    @staticmethod
    def identity() -> SE3:
        return SE3(np.eye(4))

    @staticmethod
    def from_rt(rotation: SO3 | ArrayLike, translation: ArrayLike) -> SE3:
        """From a rotation (SO3 or 3x3 matrix) and a translation (3,) in metres."""
        R = rotation.matrix if isinstance(rotation, SO3) else np.asarray(rotation, float)
        m = np.eye(4)
        m[:3, :3] = R
        m[:3, 3] = np.asarray(translation, dtype=np.float64).reshape(3)
        return SE3(m)

    @staticmethod
    def from_matrix(g: ArrayLike, *, project: bool = False, atol: float = 1e-6) -> SE3:
        """From a 4x4 matrix. ``project=True`` snaps the rotation block to SO(3) (SVD),
        as needed for poses read from rounded text (the paper's Appendix C)."""
        M = np.asarray(g, dtype=np.float64)
        if M.shape != (4, 4):
            raise ValueError(f"a pose must be a 4x4 matrix, got shape {M.shape}")
        if not np.all(np.isfinite(M)):
            raise ValueError("pose has non-finite entries")
        R = SO3.from_matrix(M[:3, :3], project=project, atol=atol).matrix
        return SE3.from_rt(R, M[:3, 3])

    @staticmethod
    def from_xyz_rpy(xyz: ArrayLike, rpy: ArrayLike) -> SE3:
        """From a translation and roll-pitch-yaw, ``R = Rz(yaw) Ry(pitch) Rx(roll)``."""
        r, p, y = np.asarray(rpy, dtype=np.float64).reshape(3)
        return SE3.from_rt(SO3.from_rpy(r, p, y), xyz)

    @staticmethod
    def exp(xi: ArrayLike) -> SE3:
        """Exact exponential of a twist (6,) = (v, w): ``[[exp(w^), V(w) v], [0, 1]]``."""
        x = np.asarray(xi, dtype=np.float64).reshape(6)
        R = SO3.exp(x[3:]).matrix
        return SE3.from_rt(R, left_jacobian(x[3:]) @ x[:3])

    # ----- accessors ----------------------------------------------------
    @property
    def rotation(self) -> FloatArray:
        """The 3x3 rotation block R."""
        return self.matrix[:3, :3]

    @property
    def translation(self) -> FloatArray:
        """The translation (3,) in metres."""
        return self.matrix[:3, 3]

    # ----- group operations --------------------------------------------
    def log(self) -> FloatArray:
        """Twist (6,) = (v, w) with ``exp(log g) = g``; rotation angle in [0, pi]."""
        w = SO3(self.rotation).log()
        return np.concatenate([left_jacobian_inverse(w) @ self.translation, w])

    def inverse(self) -> SE3:
        R = self.rotation
        return SE3.from_rt(R.T, -R.T @ self.translation)

    def __matmul__(self, other: SE3) -> SE3:
        return SE3(self.matrix @ other.matrix)

    def apply(self, x: ArrayLike) -> FloatArray:
        """Transform points (..., 3)."""
        pts = np.asarray(x, dtype=np.float64)
        return pts @ self.rotation.T + self.translation

    def adjoint(self) -> FloatArray:
        """The 6x6 adjoint ``Ad_g`` (paper Definition 2): ``hat(Ad_g xi) = g hat(xi) g^-1``."""
        R, p = self.rotation, self.translation
        out = np.zeros((6, 6))
        out[:3, :3] = R
        out[:3, 3:] = skew(p) @ R
        out[3:, 3:] = R
        return out

    def normalized(self) -> SE3:
        """The same transform with its rotation re-projected onto SO(3)."""
        return SE3.from_rt(project_to_so3(self.rotation), self.translation)

    def __repr__(self) -> str:
        return (
            f"SE3(xyz={np.array2string(self.translation, precision=4)}, "
            f"rotvec={np.array2string(SO3(self.rotation).log(), precision=4)})"
        )
