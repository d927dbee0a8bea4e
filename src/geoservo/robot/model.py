"""The arm model on pinocchio: FK ``g(q)``, body Jacobian ``J_b(q)``, ``M(q)``, gravity.

Model (what never changes) is separate from data (scratch state), as in
pinocchio: :class:`ArmModel` wraps a ``pinocchio.Model`` built from the URDF of
an arm description (:mod:`geoservo.robot.description`: the shipped xArm6 by
default, the Franka FR3, or any URDF); every function takes the model and a
``pinocchio.Data`` created by :meth:`ArmModel.create_data` explicitly.

Frames: ``T_base_flange`` is the pose of the description's flange frame (the
xArm6's ``link6``, the FR3's ``link8``) in the arm base frame. Twists are body
(flange-frame) twists ``(v, w)``. Joint vectors have ``n = model.nq`` entries
(6 for the xArm6, 7 for the FR3); the body Jacobian is (6, n).

Redundant arms (``n > 6``): the task-space quantities use the dynamically
consistent inverse ``Jbar = M^-1 J^T (J M^-1 J^T)^-1`` in place of ``J^-1``
(Khatib 1987), so ``Mt = Jbar^T M Jbar = (J M^-1 J^T)^-1`` and ``p = Jbar^T M qd``
are the task-space mass and momentum, and the joint kinetic energy splits into
the task part and the null-space part (see :class:`ArmTerms`). For ``n = 6``,
``Jbar = J^-1`` and every formula is the square one.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pinocchio as pin
from numpy.typing import ArrayLike

from geoservo._types import FloatArray
from geoservo.lie import SE3
from geoservo.robot.description import XARM6, XARM6_ARMATURE, ArmDescription, xarm6_urdf_path

#: Reflected rotor inertia per joint of the xArm6 (kg m^2), see
#: :data:`geoservo.robot.description.XARM6_ARMATURE`.
DEFAULT_ARMATURE: tuple[float, ...] = XARM6_ARMATURE


def default_urdf_path() -> Path:
    """Path of the xArm6 URDF shipped with geoservo."""
    return xarm6_urdf_path()


@dataclass(frozen=True)
class ArmParameters:
    """Settings of the controller's arm model: which arm, and what its URDF does not carry.

    Attributes:
        armature: (n,) reflected rotor inertia added to each joint, kg m^2 (``None``: the
            arm description's default; resolved on construction, so always a tuple after).
        mass_scale: factor on every link mass and inertia (model perturbation).
        urdf: path of the URDF; ``None``: the arm description's (for the shipped xArm6 it
            stays ``None``; for another arm it is resolved to the description's URDF).
        flange_frame: name of the flange frame in the URDF (``None``: the description's).
        arm: the arm description (default the shipped xArm6).
    """

    armature: tuple[float, ...] | None = None
    mass_scale: float = 1.0
    urdf: Path | None = None
    flange_frame: str | None = None
    arm: ArmDescription = XARM6

    def __post_init__(self) -> None:
        n = self.arm.nq
        if self.armature is None:
            object.__setattr__(self, "armature", tuple(self.arm.armature))
        armature = tuple(float(a) for a in self.armature)  # type: ignore[union-attr]
        object.__setattr__(self, "armature", armature)
        if len(armature) != n or any(not a >= 0 for a in armature):
            raise ValueError(
                f"armature must be {n} non-negative values (kg m^2, one per joint of arm "
                f"{self.arm.name!r}), got {armature}"
            )
        if not self.mass_scale > 0:
            raise ValueError(f"mass_scale must be positive, got {self.mass_scale}")
        if self.flange_frame is None:
            object.__setattr__(self, "flange_frame", self.arm.flange)
        if self.urdf is None and self.arm != XARM6:
            object.__setattr__(self, "urdf", self.arm.urdf)


def _arm_joints_model(urdf: Path, arm: ArmDescription) -> pin.Model:
    """The URDF's pinocchio model reduced to the description's joints (others locked at 0).

    Raises:
        ValueError: a joint of the description missing from the URDF, joints out of
            order, or a joint that is not one-dimensional (``nq != nv``: a continuous joint).
    """
    model = pin.buildModelFromUrdf(str(urdf))
    names = list(model.names)[1:]
    missing = [j for j in arm.joint_names if j not in names]
    if missing:
        raise ValueError(
            f"arm.joint_names: {urdf} has no joint {missing[0]!r}; its movable joints are "
            f"{', '.join(names)}"
        )
    extra = [j for j in names if j not in arm.joint_names]
    if extra:
        lock = [model.getJointId(j) for j in extra]
        model = pin.buildReducedModel(model, lock, pin.neutral(model))
    order = list(model.names)[1:]
    if order != list(arm.joint_names):
        raise ValueError(
            f"arm.joint_names: give the joints in the URDF's kinematic order: {', '.join(order)}"
        )
    if model.nq != model.nv:
        raise ValueError(
            f"{urdf}: joints with more than one position coordinate (continuous joints) are not "
            "supported; make them revolute with limits"
        )
    return model


@dataclass(frozen=True, eq=False)
class ArmModel:
    """Immutable arm model: a pinocchio model plus the flange frame id and limits."""

    pin_model: pin.Model
    flange_id: int
    parameters: ArmParameters = field(default_factory=ArmParameters)

    @staticmethod
    def build(parameters: ArmParameters | None = None) -> ArmModel:
        """Build the model from the arm's URDF with armature and mass scale applied.

        Raises:
            ValueError: the URDF lacks a joint or the flange frame of the description.
        """
        params = parameters or ArmParameters()
        urdf = params.urdf or params.arm.urdf
        model = _arm_joints_model(Path(urdf), params.arm)
        if params.mass_scale != 1.0:
            for i in range(1, model.njoints):
                inertia = model.inertias[i]
                model.inertias[i] = pin.Inertia(
                    inertia.mass * params.mass_scale,
                    inertia.lever.copy(),
                    inertia.inertia * params.mass_scale,
                )
        model.armature = np.asarray(params.armature, dtype=np.float64)
        flange = str(params.flange_frame)
        if not model.existFrame(flange):
            raise ValueError(f"arm.flange: {urdf} has no frame named {flange!r}")
        return ArmModel(model, model.getFrameId(flange), params)

    def create_data(self) -> pin.Data:
        """Fresh scratch data for this model."""
        return self.pin_model.createData()

    @property
    def arm(self) -> ArmDescription:
        """The arm description the model was built from."""
        return self.parameters.arm

    @property
    def nq(self) -> int:
        """Number of joints ``n`` (joint vectors are (n,))."""
        return int(self.pin_model.nq)

    @property
    def redundant(self) -> bool:
        """More than 6 joints: the law has a null-space term."""
        return self.nq > 6

    @property
    def gravity_by_arm(self) -> bool:
        """The arm compensates gravity itself: the torque law adds no ``G(q)``."""
        return self.parameters.arm.gravity_by_arm

    @property
    def lower_limits(self) -> FloatArray:
        """(n,) lower joint limits, rad."""
        return np.asarray(self.pin_model.lowerPositionLimit, dtype=np.float64).copy()

    @property
    def upper_limits(self) -> FloatArray:
        """(n,) upper joint limits, rad."""
        return np.asarray(self.pin_model.upperPositionLimit, dtype=np.float64).copy()

    @property
    def effort_limits(self) -> FloatArray:
        """(n,) joint torque limits, N m."""
        return np.asarray(self.pin_model.effortLimit, dtype=np.float64).copy()

    def check_joint_vector(self, q: ArrayLike, name: str = "q") -> FloatArray:
        """Validate a joint vector: ``n`` finite values inside the joint limits.

        Raises:
            ValueError: naming ``name``, the offending joint and the limits.
        """
        arr = np.asarray(q, dtype=np.float64).reshape(-1)
        n = self.nq
        if arr.shape != (n,):
            raise ValueError(
                f"{name}: expected {n} joint angles (rad) for arm {self.arm.name!r}, got {arr.size}"
            )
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
    """Body Jacobian ``J_b(q)`` (6, n), ``xi_b = J_b qdot`` in the flange frame, rows (v, w)."""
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
    """Joint-space mass matrix ``M(q)`` (n, n), kg m^2, including the armature (eq. kinetic)."""
    M = np.asarray(pin.crba(model.pin_model, data, np.asarray(q, dtype=np.float64))).copy()
    return np.triu(M) + np.triu(M, 1).T


def gravity_torque(model: ArmModel, data: pin.Data, q: ArrayLike) -> FloatArray:
    """Generalised gravity ``G(q) = dV/dq`` (n,), N m."""
    return np.asarray(
        pin.computeGeneralizedGravity(model.pin_model, data, np.asarray(q, dtype=np.float64))
    ).copy()


def potential_energy(model: ArmModel, data: pin.Data, q: ArrayLike) -> float:
    """Gravitational potential energy ``V(q)`` (J), zero at the base height."""
    return float(pin.computePotentialEnergy(model.pin_model, data, np.asarray(q, dtype=np.float64)))


def _damping(s_min: float, sigma_threshold: float, max_damping: float) -> float:
    """``lambda^2 = max_damping^2 (1 - (s_min / sigma_threshold)^2)`` below the threshold, else 0."""
    if s_min < sigma_threshold:
        return max_damping**2 * (1.0 - (s_min / sigma_threshold) ** 2)
    return 0.0


def damped_inverse(
    J: FloatArray, sigma_threshold: float = 0.02, max_damping: float = 0.05
) -> tuple[FloatArray, float]:
    """Damped least-squares (pseudo-)inverse of a (6, n) Jacobian, ``n >= 6``.

    ``J^+ = V diag(s / (s^2 + lambda^2)) U^T`` with ``lambda^2 = max_damping^2
    (1 - (s_min / sigma_threshold)^2)`` when ``s_min < sigma_threshold`` and 0
    otherwise (Nakamura & Hanafusa 1986), so the inverse is exact away from
    singularities and bounded near them. For ``n > 6`` it is the (minimum-norm)
    Moore-Penrose pseudo-inverse away from singularities, (n, 6).

    Returns:
        (J^+, s_min): the inverse and the smallest singular value of ``J``.
    """
    square = J.shape[0] == J.shape[1]
    U, s, Vt = np.linalg.svd(J) if square else np.linalg.svd(J, full_matrices=False)
    s_min = float(s[-1])
    lam2 = _damping(s_min, sigma_threshold, max_damping)
    inv = (Vt.T * (s / (s * s + lam2))) @ U.T
    return inv, s_min


def dynamically_consistent_inverse(
    J: FloatArray, M: FloatArray, sigma_threshold: float = 0.02, max_damping: float = 0.05
) -> tuple[FloatArray, float]:
    """``Jbar = M^-1 J^T (J M^-1 J^T)^-1`` (n, 6) of a (6, n) Jacobian (Khatib 1987).

    The inverse that is consistent with the dynamics: a wrench ``F`` applied as the joint
    torque ``J^T F`` moves the arm only through ``Jbar``, and ``J Jbar = I``. It is the
    inverse of ``J`` weighted by the mass matrix ``M`` (n, n) (kinetic-energy-minimising).
    Near a singularity it is damped like :func:`damped_inverse`: ``(J M^-1 J^T + lambda^2
    m^-1 I)^-1`` with ``m^-1 = tr(M^-1) / n`` (the mean inverse joint inertia, which gives
    ``lambda^2`` the units of ``J M^-1 J^T``), so it stays bounded.

    Returns:
        (Jbar, s_min): the inverse and the smallest singular value of ``J``.
    """
    s_min = float(np.linalg.svd(J, compute_uv=False)[-1])
    M_inv = np.linalg.inv(M)
    M_inv = 0.5 * (M_inv + M_inv.T)
    Minv_JT = M_inv @ J.T
    G = J @ Minv_JT
    lam2 = _damping(s_min, sigma_threshold, max_damping)
    if lam2 > 0:
        G = G + lam2 * (float(np.trace(M_inv)) / M.shape[0]) * np.eye(J.shape[0])
    Jbar = np.linalg.solve(0.5 * (G + G.T), Minv_JT.T).T
    return np.asarray(Jbar, dtype=np.float64), s_min


def null_space_projector(J: FloatArray, J_bar: FloatArray) -> FloatArray:
    """``N = I - J^T Jbar^T`` (n, n): the dynamically consistent torque null-space projector.

    A joint torque ``N tau_0`` gives the flange no acceleration (``J M^-1 N = 0`` when ``Jbar``
    is the dynamically consistent inverse), and its power is ``qd^T N tau_0 = qd_n^T tau_0``
    with the null-space joint velocity ``qd_n = N^T qd = qd - Jbar J qd``. Zero for a square,
    invertible ``J``.
    """
    n = J.shape[1]
    return np.asarray(np.eye(n) - J.T @ J_bar.T, dtype=np.float64)


def task_space_mass(M: FloatArray, J_inv: FloatArray) -> FloatArray:
    """Task-space mass ``Mt = J_b^-T M J_b^-1`` (eq. kinetic), symmetrised.

    With the dynamically consistent inverse of a redundant arm's Jacobian in place of
    ``J_b^-1`` this is ``(J M^-1 J^T)^-1``, the task-space mass of a redundant arm.
    """
    Mt = J_inv.T @ M @ J_inv
    return 0.5 * (Mt + Mt.T)


def inverse_task_space_mass(M: FloatArray, J: FloatArray) -> FloatArray:
    """``Mt^-1 = J_b M^-1 J_b^T`` (6x6), exact and bounded, symmetrised.

    Equals ``inv(Mt)`` wherever ``J_b`` is invertible (``Mt = J_b^-T M J_b^-1``),
    and stays finite at a singularity (its norm is bounded by
    ``|J_b|^2 / lambda_min(M)``), where ``inv(Mt)`` built from the damped inverse
    blows up along the singular direction. Used as the paper's metric ``G``
    (Appendix B).

    For a redundant arm (``J`` (6, n), n > 6) it is the inverse of the task-space mass
    ``(J M^-1 J^T)^-1`` directly.

    Args:
        M: (n, n) joint mass matrix (kg m^2), symmetric positive definite.
        J: (6, n) body Jacobian, rows (v, w).
    """
    G = J @ np.linalg.solve(M, J.T)
    return np.asarray(0.5 * (G + G.T), dtype=np.float64)


@dataclass(frozen=True)
class ArmTerms:
    """Everything the controller needs about the arm at one joint state.

    ``n`` is the number of joints (``model.nq``).

    Attributes:
        q, qd: (n,) joint angles (rad) and velocities (rad/s).
        T_base_flange: flange pose.
        J_b: (6, n) body Jacobian.
        J_b_inv: (n, 6) damped inverse of ``J_b``; for ``n > 6`` the dynamically consistent
            inverse ``Jbar = M^-1 J^T (J M^-1 J^T)^-1`` (:func:`dynamically_consistent_inverse`).
        M: (n, n) joint mass matrix (with armature).
        Mt: (6,6) task-space mass ``J_b^-T M J_b^-1`` (``(J M^-1 J^T)^-1`` for ``n > 6``).
        Mt_inv: (6,6) its inverse in the bounded form ``J_b M^-1 J_b^T``
            (:func:`inverse_task_space_mass`), the paper's metric ``G``.
        gravity: (n,) generalised gravity torque ``G(q)``.
        xi: (6,) body twist ``J_b qd``.
        momentum: (6,) conjugate momentum ``p = Mt xi`` (eq. momenta; ``Jbar^T M qd``).
        sigma_min: smallest singular value of ``J_b`` (singularity measure).
        manipulability: ``|det J_b|`` (Yoshikawa's measure; ``sqrt(det J_b J_b^T)`` for ``n > 6``).
        C_t: (6,6) task-space Coriolis matrix ``J_b^-T (C - M J_b^-1 J_b_dot) J_b^-1``
            (``Mt_dot - 2 C_t`` skew), only when asked for (``coriolis=True``), else None.
        J_b_pinv: (n, 6) the damped Moore-Penrose pseudo-inverse of ``J_b`` for ``n > 6`` (the
            minimum-norm joint speeds of a twist: velocity drive, speed limits); ``None`` for
            a square ``J_b`` (it is :attr:`J_b_inv`).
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
    J_b_pinv: FloatArray | None = None

    @property
    def nq(self) -> int:
        """Number of joints ``n``."""
        return int(self.q.shape[0])

    @property
    def redundant(self) -> bool:
        """More than 6 joints (a null space)."""
        return self.nq > 6

    @property
    def joint_speed_inverse(self) -> FloatArray:
        """(n, 6) the inverse that maps a body twist to joint speeds ``qd = J^+ xi``
        (``J_b^-1`` for a square ``J_b``, the damped pseudo-inverse for ``n > 6``)."""
        return self.J_b_inv if self.J_b_pinv is None else self.J_b_pinv

    @property
    def null_projector(self) -> FloatArray:
        """(n, n) ``N = I - J_b^T Jbar^T`` (:func:`null_space_projector`); zero for ``n = 6``."""
        if not self.redundant:
            return np.zeros((self.nq, self.nq))
        return null_space_projector(self.J_b, self.J_b_inv)

    @property
    def qd_null(self) -> FloatArray:
        """(n,) null-space joint velocity ``qd_n = qd - Jbar J_b qd`` (rad/s); zero for ``n = 6``."""
        if not self.redundant:
            return np.zeros(self.nq)
        return np.asarray(self.qd - self.J_b_inv @ self.xi, dtype=np.float64)

    @property
    def kinetic_energy(self) -> float:
        """Kinetic energy (J), eq. (kinetic) / (hamil-KE).

        ``1/2 p^T Mt^-1 p = 1/2 xi^T Mt xi = 1/2 qd^T M qd`` wherever ``J_b`` is
        invertible; evaluated in the joint form, which stays exact near a
        singularity, where ``Mt`` is built from the damped inverse. For ``n > 6`` the
        joint form is the task part plus the null-space part,
        ``1/2 qd^T M qd = 1/2 xi^T Mt xi + 1/2 qd_n^T M qd_n`` (the cross term vanishes
        because ``J Jbar = I``).
        """
        return 0.5 * float(self.qd @ self.M @ self.qd)

    @property
    def null_kinetic_energy(self) -> float:
        """The null-space kinetic energy ``1/2 qd_n^T M qd_n`` (J); zero for ``n = 6``."""
        qn = self.qd_null
        return 0.5 * float(qn @ self.M @ qn)


def compute_terms(
    model: ArmModel, data: pin.Data, q: ArrayLike, qd: ArrayLike, coriolis: bool = False
) -> ArmTerms:
    """Evaluate FK, ``J_b``, ``M``, gravity and the task-space quantities at ``(q, qd)``.

    ``coriolis=True`` also fills ``C_t`` (the integral action needs it).

    Args:
        q, qd: (n,) joint angles (rad) and velocities (rad/s), ``n = model.nq``.
    """
    n = model.nq
    qv = np.asarray(q, dtype=np.float64).reshape(n)
    qdv = np.asarray(qd, dtype=np.float64).reshape(n)
    pm = model.pin_model
    pin.computeJointJacobians(pm, data, qv)
    pin.updateFramePlacements(pm, data)
    J = np.asarray(pin.getFrameJacobian(pm, data, model.flange_id, pin.ReferenceFrame.LOCAL))
    T = SE3(data.oMf[model.flange_id].homogeneous)
    M = np.asarray(pin.crba(pm, data, qv))
    M = np.triu(M) + np.triu(M, 1).T
    G = np.asarray(pin.computeGeneralizedGravity(pm, data, qv)).copy()
    J_pinv: FloatArray | None = None
    if n == 6:
        J_inv, s_min = damped_inverse(J)
        manipulability = float(abs(np.linalg.det(J)))
    else:
        J_inv, s_min = dynamically_consistent_inverse(J, M)
        J_pinv, _ = damped_inverse(J)
        manipulability = float(np.sqrt(max(np.linalg.det(J @ J.T), 0.0)))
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
        manipulability=manipulability,
        C_t=C_t,
        J_b_pinv=J_pinv,
    )
