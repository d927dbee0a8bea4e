"""xArm6 model on pinocchio: FK ``g(q)``, body Jacobian ``J_b(q)``, ``M(q)``, gravity.

Model (what never changes) is separate from data (scratch state), as in
pinocchio: :class:`ArmModel` wraps a ``pinocchio.Model`` built from the URDF
shipped in ``geoservo/assets``; every function takes the model and a
``pinocchio.Data`` created by :meth:`ArmModel.create_data` explicitly.

Frames: ``T_base_flange`` is the pose of frame ``link6`` (the flange) in the
arm base frame. Twists are body (flange-frame) twists ``(v, w)``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

import numpy as np
import pinocchio as pin
from numpy.typing import ArrayLike

from geoservo._types import FloatArray
from geoservo.lie import SE3

#: Reflected rotor inertia per joint (kg m^2). Not published by UFactory: chosen
#: of the order the geared xArm joints have (docs/equations.md section 4: 0.05-0.2 kg m^2).
DEFAULT_ARMATURE: tuple[float, ...] = (0.15, 0.15, 0.1, 0.05, 0.05, 0.05)


def default_urdf_path() -> Path:
    """Path of the xArm6 URDF shipped with geoservo."""
    return Path(str(resources.files("geoservo") / "assets" / "xarm6.urdf"))


@dataclass(frozen=True)
class ArmParameters:
    """Settings of an arm model that the URDF does not carry.

    Attributes:
        armature: (6,) reflected rotor inertia added to each joint, kg m^2.
        mass_scale: factor on every link mass and inertia (model perturbation).
        urdf: path of the URDF; ``None`` means the shipped xArm6.
        flange_frame: name of the flange frame in the URDF.
    """

    armature: tuple[float, ...] = DEFAULT_ARMATURE
    mass_scale: float = 1.0
    urdf: Path | None = None
    flange_frame: str = "link6"

    def __post_init__(self) -> None:
        if len(self.armature) != 6 or any(a < 0 for a in self.armature):
            raise ValueError(
                f"armature must be 6 non-negative values (kg m^2), got {self.armature}"
            )
        if not self.mass_scale > 0:
            raise ValueError(f"mass_scale must be positive, got {self.mass_scale}")


@dataclass(frozen=True, eq=False)
class ArmModel:
    """Immutable arm model: a pinocchio model plus the flange frame id and limits."""

    pin_model: pin.Model
    flange_id: int
    parameters: ArmParameters = field(default_factory=ArmParameters)

    @staticmethod
    def build(parameters: ArmParameters | None = None) -> ArmModel:
        """Build the model from the URDF with armature and mass scale applied."""
        params = parameters or ArmParameters()
        urdf = params.urdf or default_urdf_path()
        model = pin.buildModelFromUrdf(str(urdf))
        if model.nq != 6:
            raise ValueError(f"{urdf}: expected a 6-joint arm, got nq={model.nq}")
        if params.mass_scale != 1.0:
            for i in range(1, model.njoints):
                inertia = model.inertias[i]
                model.inertias[i] = pin.Inertia(
                    inertia.mass * params.mass_scale,
                    inertia.lever.copy(),
                    inertia.inertia * params.mass_scale,
                )
        model.armature = np.asarray(params.armature, dtype=np.float64)
        if not model.existFrame(params.flange_frame):
            raise ValueError(f"{urdf}: no frame named {params.flange_frame!r}")
        return ArmModel(model, model.getFrameId(params.flange_frame), params)

    def create_data(self) -> pin.Data:
        """Fresh scratch data for this model."""
        return self.pin_model.createData()

    @property
    def lower_limits(self) -> FloatArray:
        """(6,) lower joint limits, rad."""
        return np.asarray(self.pin_model.lowerPositionLimit, dtype=np.float64).copy()

    @property
    def upper_limits(self) -> FloatArray:
        """(6,) upper joint limits, rad."""
        return np.asarray(self.pin_model.upperPositionLimit, dtype=np.float64).copy()

    @property
    def effort_limits(self) -> FloatArray:
        """(6,) joint torque limits, N m."""
        return np.asarray(self.pin_model.effortLimit, dtype=np.float64).copy()

    def check_joint_vector(self, q: ArrayLike, name: str = "q") -> FloatArray:
        """Validate a joint vector: 6 finite values inside the joint limits.

        Raises:
            ValueError: naming ``name``, the offending joint and the limits.
        """
        arr = np.asarray(q, dtype=np.float64).reshape(-1)
        if arr.shape != (6,):
            raise ValueError(f"{name}: expected 6 joint angles (rad), got {arr.size}")
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"{name}: joint angles must be finite, got {arr.tolist()}")
        lo, hi = self.lower_limits, self.upper_limits
        bad = np.flatnonzero((arr < lo - 1e-9) | (arr > hi + 1e-9))
        if bad.size:
            i = int(bad[0])
            raise ValueError(
                f"{name}: joint {i + 1} = {arr[i]:.4f} rad is outside its limits "
                f"[{lo[i]:.4f}, {hi[i]:.4f}]"
            )
        return arr


def forward_kinematics(model: ArmModel, data: pin.Data, q: ArrayLike) -> SE3:
    """``T_base_flange = g(q)``."""
    pin.framesForwardKinematics(model.pin_model, data, np.asarray(q, dtype=np.float64))
    return SE3(data.oMf[model.flange_id].homogeneous)


def body_jacobian(model: ArmModel, data: pin.Data, q: ArrayLike) -> FloatArray:
    """Body Jacobian ``J_b(q)`` (6x6), ``xi_b = J_b qdot`` in the flange frame, rows (v, w)."""
    return np.asarray(
        pin.computeFrameJacobian(
            model.pin_model,
            data,
            np.asarray(q, dtype=np.float64),
            model.flange_id,
            pin.ReferenceFrame.LOCAL,
        )
    ).copy()


def mass_matrix(model: ArmModel, data: pin.Data, q: ArrayLike) -> FloatArray:
    """Joint-space mass matrix ``M(q)`` (6x6, kg m^2) including the armature (eq. kinetic)."""
    M = np.asarray(pin.crba(model.pin_model, data, np.asarray(q, dtype=np.float64))).copy()
    return np.triu(M) + np.triu(M, 1).T


def gravity_torque(model: ArmModel, data: pin.Data, q: ArrayLike) -> FloatArray:
    """Generalised gravity ``G(q) = dV/dq`` (6,), N m."""
    return np.asarray(
        pin.computeGeneralizedGravity(model.pin_model, data, np.asarray(q, dtype=np.float64))
    ).copy()


def potential_energy(model: ArmModel, data: pin.Data, q: ArrayLike) -> float:
    """Gravitational potential energy ``V(q)`` (J), zero at the base height."""
    return float(pin.computePotentialEnergy(model.pin_model, data, np.asarray(q, dtype=np.float64)))


def damped_inverse(
    J: FloatArray, sigma_threshold: float = 0.02, max_damping: float = 0.05
) -> tuple[FloatArray, float]:
    """Damped least-squares inverse of a square Jacobian.

    ``J^+ = V diag(s / (s^2 + lambda^2)) U^T`` with ``lambda^2 = max_damping^2
    (1 - (s_min / sigma_threshold)^2)`` when ``s_min < sigma_threshold`` and 0
    otherwise (Nakamura & Hanafusa 1986), so the inverse is exact away from
    singularities and bounded near them.

    Returns:
        (J^+, s_min): the inverse and the smallest singular value of ``J``.
    """
    U, s, Vt = np.linalg.svd(J)
    s_min = float(s[-1])
    lam2 = 0.0
    if s_min < sigma_threshold:
        lam2 = max_damping**2 * (1.0 - (s_min / sigma_threshold) ** 2)
    inv = (Vt.T * (s / (s * s + lam2))) @ U.T
    return inv, s_min


def task_space_mass(M: FloatArray, J_inv: FloatArray) -> FloatArray:
    """Task-space mass ``Mt = J_b^-T M J_b^-1`` (eq. kinetic), symmetrised."""
    Mt = J_inv.T @ M @ J_inv
    return 0.5 * (Mt + Mt.T)


def inverse_task_space_mass(M: FloatArray, J: FloatArray) -> FloatArray:
    """``Mt^-1 = J_b M^-1 J_b^T`` (6x6), exact and bounded, symmetrised.

    Equals ``inv(Mt)`` wherever ``J_b`` is invertible (``Mt = J_b^-T M J_b^-1``),
    and stays finite at a singularity (its norm is bounded by
    ``|J_b|^2 / lambda_min(M)``), where ``inv(Mt)`` built from the damped inverse
    blows up along the singular direction. Used as the paper's metric ``G``
    (Appendix B).

    Args:
        M: (6,6) joint mass matrix (kg m^2), symmetric positive definite.
        J: (6,6) body Jacobian, rows (v, w).
    """
    G = J @ np.linalg.solve(M, J.T)
    return np.asarray(0.5 * (G + G.T), dtype=np.float64)


@dataclass(frozen=True)
class ArmTerms:
    """Everything the controller needs about the arm at one joint state.

    Attributes:
        q, qd: (6,) joint angles (rad) and velocities (rad/s).
        T_base_flange: flange pose.
        J_b: (6,6) body Jacobian.
        J_b_inv: (6,6) damped inverse of ``J_b``.
        M: (6,6) joint mass matrix (with armature).
        Mt: (6,6) task-space mass ``J_b^-T M J_b^-1``.
        Mt_inv: (6,6) its inverse in the bounded form ``J_b M^-1 J_b^T``
            (:func:`inverse_task_space_mass`), the paper's metric ``G``.
        gravity: (6,) generalised gravity torque ``G(q)``.
        xi: (6,) body twist ``J_b qd``.
        momentum: (6,) conjugate momentum ``p = Mt xi`` (eq. momenta).
        sigma_min: smallest singular value of ``J_b`` (singularity measure).
        manipulability: ``|det J_b|`` (Yoshikawa's measure for a square Jacobian).
        C_t: (6,6) task-space Coriolis matrix ``J_b^-T (C - M J_b^-1 J_b_dot) J_b^-1``
            (``Mt_dot - 2 C_t`` skew), only when asked for (``coriolis=True``), else None.
    """

    q: FloatArray
    qd: FloatArray
    T_base_flange: SE3
    J_b: FloatArray
    J_b_inv: FloatArray
    M: FloatArray
    Mt: FloatArray
    Mt_inv: FloatArray
    gravity: FloatArray
    xi: FloatArray
    momentum: FloatArray
    sigma_min: float
    manipulability: float
    C_t: FloatArray | None = None

    @property
    def kinetic_energy(self) -> float:
        """Kinetic energy (J), eq. (kinetic) / (hamil-KE).

        ``1/2 p^T Mt^-1 p = 1/2 xi^T Mt xi = 1/2 qd^T M qd`` wherever ``J_b`` is
        invertible; evaluated in the joint form, which stays exact near a
        singularity, where ``Mt`` is built from the damped inverse.
        """
        return 0.5 * float(self.qd @ self.M @ self.qd)


def compute_terms(
    model: ArmModel, data: pin.Data, q: ArrayLike, qd: ArrayLike, coriolis: bool = False
) -> ArmTerms:
    """Evaluate FK, ``J_b``, ``M``, gravity and the task-space quantities at ``(q, qd)``.

    ``coriolis=True`` also fills ``C_t`` (the integral action needs it).
    """
    qv = np.asarray(q, dtype=np.float64).reshape(6)
    qdv = np.asarray(qd, dtype=np.float64).reshape(6)
    pm = model.pin_model
    pin.computeJointJacobians(pm, data, qv)
    pin.updateFramePlacements(pm, data)
    J = np.asarray(pin.getFrameJacobian(pm, data, model.flange_id, pin.ReferenceFrame.LOCAL))
    T = SE3(data.oMf[model.flange_id].homogeneous)
    M = np.asarray(pin.crba(pm, data, qv))
    M = np.triu(M) + np.triu(M, 1).T
    G = np.asarray(pin.computeGeneralizedGravity(pm, data, qv)).copy()
    J_inv, s_min = damped_inverse(J)
    Mt = task_space_mass(M, J_inv)
    xi = J @ qdv
    C_t = None
    if coriolis:
        C = np.asarray(pin.computeCoriolisMatrix(pm, data, qv, qdv))
        pin.computeJointJacobiansTimeVariation(pm, data, qv, qdv)
        J_dot = np.asarray(
            pin.getFrameJacobianTimeVariation(pm, data, model.flange_id, pin.ReferenceFrame.LOCAL)
        )
        C_t = J_inv.T @ (C - M @ J_inv @ J_dot) @ J_inv
    return ArmTerms(
        q=qv,
        qd=qdv,
        T_base_flange=T,
        J_b=J.copy(),
        J_b_inv=J_inv,
        M=M,
        Mt=Mt,
        Mt_inv=inverse_task_space_mass(M, J),
        gravity=G,
        xi=xi,
        momentum=J_inv.T @ (M @ qdv),
        sigma_min=s_min,
        manipulability=float(abs(np.linalg.det(J))),
        C_t=C_t,
    )
