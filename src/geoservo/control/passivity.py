"""Energy shaping and damping injection (paper eqs. hd-desired, es-final, di-final).

With ``p* = 0`` the desired Hamiltonian is (eq. hd-desired)

    H_d = 1/2 p^T Mt^-1 p + 1/2 (x - x*)^T K_p (x - x*) + 1/2 tr(K_R (I - R*^T R)),

the geometric error is

    e(g, g*) = [ R^T K_p (x - x*) ;  1/2 (K_R R*^T R - R^T R* K_R)^vee ],

and the control (eqs. es-final, di-final, with B = I for a fully actuated arm)

    u_ES = J_b^-T G(q) - p^x xi - e(g, g*),      u_DI = -K_d xi,

applied as the joint torque ``tau = J_b^T u``. The gravity wrench is applied
exactly in joint space (``J_b^T J_b^-T G = G``), so near a singularity only
the shaped and damping terms pass through the damped inverse.
Theorem 1: along the closed loop ``dH_d/dt = -xi^T K_d xi <= 0``.

An arm that compensates gravity itself (``gravity=False``: a Franka, the description's
``gravity_by_arm``) gets ``tau = J_b^T (u_ES + u_DI)`` with ``u_ES = -p^x xi - e``: the
same closed loop, gravity cancelled once, by the arm. On a redundant arm (n > 6) the
null-space term of :mod:`geoservo.control.nullspace` is added by the servo law; ``H_d``
here is then ``1/2 qd^T M qd + V``, the task-space ``H_d`` plus the null-space kinetic energy.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from geoservo._types import FloatArray
from geoservo.control.gains import Gains
from geoservo.dynamics.port_hamiltonian import gyroscopic_matrix
from geoservo.lie import SE3, unskew
from geoservo.robot.model import ArmTerms


def geometric_error(pose: SE3, target: SE3, gains: Gains) -> FloatArray:
    """``e(g, g*)`` (6,): the body-frame gradient of the shaped potential (N, N m)."""
    R, Rs = pose.rotation, target.rotation
    e_pos = R.T @ gains.Kp @ (pose.translation - target.translation)
    A = gains.KR @ Rs.T @ R
    e_rot = 0.5 * unskew(A - A.T)  # A - A^T is skew, so unskew is exactly its vee
    return np.concatenate([e_pos, e_rot])


def shaped_potential(pose: SE3, target: SE3, gains: Gains) -> float:
    """``1/2 (x - x*)^T K_p (x - x*) + 1/2 tr(K_R (I - R*^T R))`` (J)."""
    dx = pose.translation - target.translation
    return 0.5 * float(dx @ gains.Kp @ dx) + 0.5 * float(
        np.trace(gains.KR @ (np.eye(3) - target.rotation.T @ pose.rotation))
    )


def desired_energy(terms: ArmTerms, target: SE3, gains: Gains) -> float:
    """``H_d`` (J), eq. (hd-desired) with ``p* = 0``."""
    return terms.kinetic_energy + shaped_potential(terms.T_base_flange, target, gains)


def energy_shaping(
    terms: ArmTerms, target: SE3, gains: Gains, gravity: bool = True
) -> tuple[FloatArray, FloatArray]:
    """``u_ES`` without and with its gravity part: ``(-p^x xi - e, J_b^-T G - p^x xi - e)``.

    ``gravity=False`` (the arm compensates gravity itself): the second is the first.
    """
    shaped = -gyroscopic_matrix(terms.momentum) @ terms.xi - geometric_error(
        terms.T_base_flange, target, gains
    )
    if not gravity:
        return shaped, shaped.copy()
    return shaped, terms.J_b_inv.T @ terms.gravity + shaped


def damping_injection(xi: FloatArray, gains: Gains) -> FloatArray:
    """``u_DI = -K_d xi`` (eq. di-final)."""
    return -gains.Kd @ xi


@dataclass(frozen=True)
class PoseControl:
    """One evaluation of the pose law.

    Attributes:
        u: (6,) total body wrench ``u_ES + u_DI`` (+ ``u_DC`` when added).
        u_ES, u_DI: (6,) the two parts (``u_ES`` includes the gravity wrench, unless the arm
            compensates gravity itself).
        tau: (n,) joint torque ``G + J_b^T (u - J_b^-T G)`` (``J_b^T u`` without gravity).
        H_d: desired energy (J).
        error: (6,) geometric error ``e(g, g*)``.
    """

    u: FloatArray
    u_ES: FloatArray
    u_DI: FloatArray
    tau: FloatArray
    H_d: float
    error: FloatArray


def pose_control(
    terms: ArmTerms,
    target: SE3,
    gains: Gains,
    extra_wrench: FloatArray | None = None,
    gravity: bool = True,
) -> PoseControl:
    """``u = u_ES + u_DI (+ extra)``, ``tau = J_b^T u`` (gravity applied exactly in joint space).

    ``gravity=False``: the arm compensates gravity itself; ``tau = J_b^T (u_ES + u_DI (+ extra))``
    with no gravity in ``u_ES``.
    """
    shaped, u_es = energy_shaping(terms, target, gains, gravity)
    u_di = damping_injection(terms.xi, gains)
    body = shaped + u_di
    if extra_wrench is not None:
        body = body + extra_wrench
    tau = terms.gravity + terms.J_b.T @ body if gravity else terms.J_b.T @ body
    return PoseControl(
        u=u_es + u_di + (0.0 if extra_wrench is None else extra_wrench),
        u_ES=u_es,
        u_DI=u_di,
        tau=tau,
        H_d=desired_energy(terms, target, gains),
        error=geometric_error(terms.T_base_flange, target, gains),
    )
