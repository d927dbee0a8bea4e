"""The null-space term of the torque law on a redundant arm (n > 6 joints).

The task-space law (:mod:`geoservo.control.passivity`) fixes the flange's motion; on an
arm with more than 6 joints the joints can still move without moving the flange (the
self-motion, e.g. the FR3's elbow). Left alone, nothing damps it. The null-space term adds
joint damping on the self-motion and an optional posture spring, through the dynamically
consistent projector (Khatib 1987)

    N = I - J^T Jbar^T,   Jbar = M^-1 J^T (J M^-1 J^T)^-1      (J the 6 x n body Jacobian),

    tau_null = N tau_0,   tau_0 = -D_n qd_n - K_n (q - q_0),   qd_n = N^T qd = qd - Jbar J qd,

so it gives the flange no acceleration (``J M^-1 N = 0``) and does no work in the task space.
``D_n`` (N m s/rad) and ``K_n`` (N m/rad) are diagonal, ``q_0`` the posture (rad).

Energy. The joint kinetic energy splits into the task part and the null-space part,
``1/2 qd^T M qd = 1/2 xi^T Mt xi + 1/2 qd_n^T M qd_n`` (``Mt = (J M^-1 J^T)^-1``; the cross
term vanishes since ``J Jbar = I``). With the plant equal to the model, the law
``tau = G + J^T (u_ES + u_DI - J^-T G) + tau_null`` gives, for the desired energy extended
by the null-space kinetic energy, ``E = H_d + 1/2 qd_n^T M qd_n = 1/2 qd^T M qd + V(g, g*)``,

    dE/dt = -xi^T K_d xi - qd_n^T D_n qd_n - qd_n^T K_n (q - q_0),

and, adding the posture potential ``P = 1/2 (q - q_0)^T K_n (q - q_0)``,

    d(E + P)/dt = -xi^T K_d xi - qd_n^T D_n qd_n + xi^T Jbar^T K_n (q - q_0).

Without the posture spring (``K_n = 0``, the default) ``E`` is non-increasing:
``dE/dt = -xi^T K_d xi - qd_n^T D_n qd_n <= 0`` (Theorem 1 on a redundant arm). With it, the
last term has no sign: the projected spring does no work in the task space, so it cannot
be the gradient of a potential on the whole joint space (Dietrich, Ott, Albu-Schaeffer 2015);
it vanishes when the flange is at rest (``xi = 0``), where the null-space dynamics alone
dissipate ``E + P``. For ``n = 6`` the null space is empty and the term is zero.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from geoservo._types import FloatArray
from geoservo.robot.model import ArmTerms

#: Default null-space joint damping, N m s/rad.
DEFAULT_NULLSPACE_DAMPING = 2.0


def _per_joint(value: float | tuple[float, ...], n: int, key: str, unit: str) -> FloatArray:
    arr = np.asarray(value, dtype=np.float64).reshape(-1)
    if arr.size == 1:
        arr = np.full(n, float(arr[0]))
    if arr.shape != (n,) or not np.all(np.isfinite(arr)) or np.any(arr < 0):
        raise ValueError(
            f"controller.{key}: expected one non-negative number or {n} (one per joint), {unit}, "
            f"got {value!r}"
        )
    return arr


@dataclass(frozen=True)
class NullSpaceSettings:
    """``[controller] nullspace_damping, nullspace_stiffness, posture`` (redundant arms only).

    Attributes:
        damping: ``D_n``, N m s/rad: one number for every joint or one per joint.
        stiffness: ``K_n``, N m/rad: the posture spring (0: none, the default).
        posture: (n,) ``q_0``, rad; ``None``: the scenario's target joint angles (set when a
            scenario is read), else the joint angles at the first step of a run (the start).
    """

    damping: float | tuple[float, ...] = DEFAULT_NULLSPACE_DAMPING
    stiffness: float | tuple[float, ...] = 0.0
    posture: tuple[float, ...] | None = None

    def __post_init__(self) -> None:
        for key, value in (("nullspace_damping", self.damping), ("nullspace_stiffness", self.stiffness)):
            arr = np.asarray(value, dtype=np.float64).reshape(-1)
            if arr.size == 0 or not np.all(np.isfinite(arr)) or np.any(arr < 0):
                raise ValueError(f"controller.{key}: expected non-negative numbers, got {value!r}")
        if self.posture is not None and not np.all(np.isfinite(self.posture)):
            raise ValueError(f"controller.posture: joint angles must be finite, got {self.posture!r}")

    def gains(self, n: int) -> tuple[FloatArray, FloatArray]:
        """``(D_n, K_n)`` as (n,) diagonals.

        Raises:
            ValueError: a per-joint list of the wrong length (the message names the key).
        """
        return (
            _per_joint(self.damping, n, "nullspace_damping", "N m s/rad"),
            _per_joint(self.stiffness, n, "nullspace_stiffness", "N m/rad"),
        )

    def check(self, n: int) -> None:
        """Validate the per-joint lengths against an arm of ``n`` joints."""
        self.gains(n)
        if self.posture is not None and len(self.posture) != n:
            raise ValueError(f"controller.posture: expected {n} joint angles (rad), got {len(self.posture)}")

    @property
    def has_spring(self) -> bool:
        """A posture spring is set (some ``K_n > 0``)."""
        return bool(np.any(np.asarray(self.stiffness, dtype=np.float64) > 0))


@dataclass(frozen=True)
class NullSpaceTerm:
    """One evaluation of the null-space term.

    Attributes:
        tau: (n,) ``N tau_0``, N m.
        qd_null: (n,) ``qd_n``, rad/s.
        power: ``qd^T tau = qd_n^T tau_0`` (W), the power it delivers (all of it in the null space).
        dissipation: ``-qd_n^T D_n qd_n`` (W, <= 0).
        posture_energy: ``P = 1/2 (q - q_0)^T K_n (q - q_0)`` (J).
        kinetic_energy: ``1/2 qd_n^T M qd_n`` (J).
    """

    tau: FloatArray
    qd_null: FloatArray
    power: float
    dissipation: float
    posture_energy: float
    kinetic_energy: float


def null_space_torque(terms: ArmTerms, settings: NullSpaceSettings, posture: ArrayLike) -> NullSpaceTerm:
    """``tau_null = N (-D_n qd_n - K_n (q - q_0))`` at the state of ``terms`` (see the module).

    Zero (and zero energies) on a 6-joint arm.

    Args:
        terms: the arm terms (``J_b_inv`` the dynamically consistent inverse for n > 6).
        settings: the gains.
        posture: (n,) ``q_0``, rad.
    """
    n = terms.nq
    if not terms.redundant:
        z = np.zeros(n)
        return NullSpaceTerm(z, z.copy(), 0.0, 0.0, 0.0, 0.0)
    D, K = settings.gains(n)
    q0 = np.asarray(posture, dtype=np.float64).reshape(n)
    qd_n = terms.qd_null
    dq = terms.q - q0
    tau0 = -D * qd_n - K * dq
    tau = terms.null_projector @ tau0
    return NullSpaceTerm(
        tau=np.asarray(tau, dtype=np.float64),
        qd_null=qd_n,
        power=float(terms.qd @ tau),
        dissipation=-float(qd_n @ (D * qd_n)),
        posture_energy=0.5 * float(dq @ (K * dq)),
        kinetic_energy=0.5 * float(qd_n @ terms.M @ qd_n),
    )


__all__ = [
    "DEFAULT_NULLSPACE_DAMPING",
    "NullSpaceSettings",
    "NullSpaceTerm",
    "null_space_torque",
]
