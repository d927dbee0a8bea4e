"""SO(3): rotations as immutable values.

Parameterisation: a 3x3 rotation matrix ``R`` (``R^T R = I``, ``det R = 1``).
Tangent: the rotation vector ``w`` (3,), ``exp(w) = I + sin|w|/|w| w^ +
(1 - cos|w|)/|w|^2 w^^`` (Rodrigues), exact, with Taylor branches below a
dtype-aware threshold.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from geoservo._types import FloatArray


def small_angle_threshold(dtype: np.dtype | type = np.float64) -> float:
    """Angle below which the series branches are used (about eps**(1/4))."""
    return float(np.finfo(dtype).eps ** 0.25)


def skew(w: ArrayLike) -> FloatArray:
    """The hat map on R^3: ``skew(w) @ x == cross(w, x)`` (paper Definition 3)."""
    x, y, z = np.asarray(w, dtype=np.float64).reshape(3)
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def unskew(W: ArrayLike) -> FloatArray:
    """The vee map on so(3): inverse of :func:`skew` (antisymmetric part is used)."""
    M = np.asarray(W, dtype=np.float64)
    return 0.5 * np.array([M[2, 1] - M[1, 2], M[0, 2] - M[2, 0], M[1, 0] - M[0, 1]])


def _exp_coefficients(theta: float) -> tuple[float, float, float]:
    """``A = sin t / t``, ``B = (1 - cos t)/t^2``, ``C = (t - sin t)/t^3`` with series near 0."""
    if theta < small_angle_threshold():
        t2 = theta * theta
        return 1.0 - t2 / 6.0 + t2 * t2 / 120.0, 0.5 - t2 / 24.0, 1.0 / 6.0 - t2 / 120.0
    return (
        np.sin(theta) / theta,
        (1.0 - np.cos(theta)) / (theta * theta),
        (theta - np.sin(theta)) / theta**3,
    )


def project_to_so3(M: ArrayLike) -> FloatArray:
    """Nearest rotation matrix to ``M`` in the Frobenius norm (SVD, det fixed to +1)."""
    A = np.asarray(M, dtype=np.float64).reshape(3, 3)
    if not np.all(np.isfinite(A)):
        raise ValueError("rotation matrix has non-finite entries")
    U, _, Vt = np.linalg.svd(A)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt)) or 1.0])
    return U @ D @ Vt


@dataclass(frozen=True, eq=False)
class SO3:
    """A rotation. Build with :meth:`exp`, :meth:`from_matrix`, :meth:`from_rpy`."""

    matrix: FloatArray

    def __post_init__(self) -> None:
        m = np.array(self.matrix, dtype=np.float64).reshape(3, 3)
        m.setflags(write=False)
        object.__setattr__(self, "matrix", m)

    @staticmethod
    def identity() -> SO3:
        return SO3(np.eye(3))

    @staticmethod
    def from_matrix(R: ArrayLike, *, project: bool = False, atol: float = 1e-6) -> SO3:
        """A rotation from a 3x3 matrix; ``project=True`` snaps it to SO(3) by SVD."""
        M = np.asarray(R, dtype=np.float64).reshape(3, 3)
        if project:
            return SO3(project_to_so3(M))
        if not np.allclose(M.T @ M, np.eye(3), atol=atol) or np.linalg.det(M) <= 0:
            raise ValueError(
                "matrix is not a rotation (R^T R != I or det R <= 0); "
                "pass project=True to snap it to the nearest rotation"
            )
        return SO3(M)

    @staticmethod
    def from_rpy(roll: float, pitch: float, yaw: float) -> SO3:
        """``R = Rz(yaw) Ry(pitch) Rx(roll)`` (URDF convention)."""
        cr, sr = np.cos(roll), np.sin(roll)
        cp, sp = np.cos(pitch), np.sin(pitch)
        cy, sy = np.cos(yaw), np.sin(yaw)
        Rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
        Ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
        Rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
        return SO3(Rz @ Ry @ Rx)

    @staticmethod
    def exp(w: ArrayLike) -> SO3:
        """Exponential map from a rotation vector (3,) (Rodrigues, exact)."""
        w = np.asarray(w, dtype=np.float64).reshape(3)
        theta = float(np.linalg.norm(w))
        A, B, _ = _exp_coefficients(theta)
        W = skew(w)
        return SO3(np.eye(3) + A * W + B * (W @ W))

    def log(self) -> FloatArray:
        """Rotation vector (3,) with angle in [0, pi]; inverse of :meth:`exp`."""
        R = self.matrix
        cos_t = float(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))
        theta = float(np.arccos(cos_t))
        if theta < small_angle_threshold():
            # R = I + W + W^2/2 + ..., antisymmetric part gives w to O(theta^3)
            return unskew(R) * (1.0 + theta * theta / 6.0)
        if np.pi - theta < 1e-4:
            # near pi: axis from the symmetric part, sign from the antisymmetric part
            S = 0.5 * (R + np.eye(3))
            k = int(np.argmax(np.diag(S)))
            axis = S[:, k] / np.sqrt(max(S[k, k], 1e-300))
            axis /= np.linalg.norm(axis)
            s = unskew(R)
            if float(axis @ s) < 0:
                axis = -axis
            return axis * theta
        return unskew(R) * (theta / np.sin(theta))

    def inverse(self) -> SO3:
        return SO3(self.matrix.T)

    def __matmul__(self, other: SO3) -> SO3:
        return SO3(self.matrix @ other.matrix)

    def apply(self, x: ArrayLike) -> FloatArray:
        """Rotate points (..., 3)."""
        return np.asarray(x, dtype=np.float64) @ self.matrix.T

    def angle(self) -> float:
        """Rotation angle in [0, pi] (rad)."""
        return float(np.arccos(np.clip((np.trace(self.matrix) - 1.0) / 2.0, -1.0, 1.0)))

    def __repr__(self) -> str:
        return f"SO3(rotvec={np.array2string(self.log(), precision=4)})"


def left_jacobian(w: ArrayLike) -> FloatArray:
    """Left Jacobian of SO(3), ``V = I + B w^ + C w^^`` (the translation part of SE(3) exp)."""
    w = np.asarray(w, dtype=np.float64).reshape(3)
    theta = float(np.linalg.norm(w))
    _, B, C = _exp_coefficients(theta)
    W = skew(w)
    return np.eye(3) + B * W + C * (W @ W)


def left_jacobian_inverse(w: ArrayLike) -> FloatArray:
    """Inverse of :func:`left_jacobian`, ``I - w^/2 + D w^^`` with ``D`` series near 0."""
    w = np.asarray(w, dtype=np.float64).reshape(3)
    theta = float(np.linalg.norm(w))
    W = skew(w)
    if theta < small_angle_threshold():
        D = 1.0 / 12.0 + theta * theta / 720.0
    else:
        half = 0.5 * theta
        D = (1.0 - half * np.cos(half) / np.sin(half)) / (theta * theta)
    return np.eye(3) - 0.5 * W + D * (W @ W)
