"""Port-Hamiltonian task-space dynamics (paper eqs. hamil-manip, flatten-vec, pH-manip).

State (eq. flatten-vec): ``x = (pos, r1, r2, r3, p_v, p_w)`` (18,), where
``pos`` is the flange position (the paper's bold p), ``r_i`` the rows of
``R`` (``R = [r1, r2, r3]^T``), and ``p = (p_v, p_w) = Mt xi`` the conjugate
momentum (eq. momenta). The Hamiltonian (eq. hamil-manip) is
``H = 1/2 p^T Mt^-1 p + V(q)``, and the dynamics (eq. pH-manip) are

    xdot = [[0, g^x], [-g^x^T, p^x]] grad H + [0; B] u

with ``g^x = [[R, 0], [0, r1^], [0, r2^], [0, r3^]]`` (12x6) and
``p^x = [[0, p_v^], [p_v^, p_w^]]`` (6x6); ``p^x xi = ad*_xi p`` and
``xi^T p^x xi = 0``, so ``dH/dt = <xi, u>`` (Proposition 1).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin
from numpy.typing import ArrayLike

from geoservo._types import FloatArray
from geoservo.lie import SE3, skew
from geoservo.robot.model import ArmModel, ArmTerms, compute_terms, potential_energy


@dataclass(frozen=True)
class PortHamiltonianState:
    """Task-space phase-space state ``(g, p)``.

    Attributes:
        pose: ``T_base_flange``.
        momentum: (6,) ``p = (p_v, p_w) = Mt xi`` (N s, N m s).
    """

    pose: SE3
    momentum: FloatArray


def flatten_state(state: PortHamiltonianState) -> FloatArray:
    """``(pos, r1, r2, r3, p_v, p_w)`` (18,) (eq. flatten-vec)."""
    R = state.pose.rotation
    return np.concatenate([state.pose.translation, R[0], R[1], R[2], state.momentum])


def unflatten_state(x: ArrayLike) -> PortHamiltonianState:
    """Inverse of :func:`flatten_state`; the rotation is taken as given (not re-projected)."""
    v = np.asarray(x, dtype=np.float64).reshape(18)
    m = np.eye(4)
    m[:3, :3] = v[3:12].reshape(3, 3)
    m[:3, 3] = v[:3]
    return PortHamiltonianState(SE3(m), v[12:].copy())


def gyroscopic_matrix(momentum: ArrayLike) -> FloatArray:
    """``p^x = [[0, p_v^], [p_v^, p_w^]]`` (6x6); ``p^x xi = ad*_xi p``."""
    p = np.asarray(momentum, dtype=np.float64).reshape(6)
    out = np.zeros((6, 6))
    Pv = skew(p[:3])
    out[:3, 3:] = Pv
    out[3:, :3] = Pv
    out[3:, 3:] = skew(p[3:])
    return out


def pose_coupling(pose: SE3) -> FloatArray:
    """``g^x = [[R, 0], [0, r1^], [0, r2^], [0, r3^]]`` (12x6).

    ``d/dt (pos, r1, r2, r3) = g^x xi``.
    """
    R = pose.rotation
    out = np.zeros((12, 6))
    out[:3, :3] = R
    for i in range(3):
        out[3 + 3 * i : 6 + 3 * i, 3:] = skew(R[i])
    return out


def interconnection(state: PortHamiltonianState) -> FloatArray:
    """The skew-symmetric interconnection ``J(g, p)`` (18x18) of eq. (pH-manip)."""
    gx = pose_coupling(state.pose)
    out = np.zeros((18, 18))
    out[:12, 12:] = gx
    out[12:, :12] = -gx.T
    out[12:, 12:] = gyroscopic_matrix(state.momentum)
    return out


def hamiltonian(terms: ArmTerms, potential: float) -> float:
    """``H = 1/2 p^T Mt^-1 p + V`` (J), eq. (hamil-manip); ``1/2 p^T Mt^-1 p = 1/2 xi^T Mt xi``."""
    return terms.kinetic_energy + potential


def state_from_joints(
    model: ArmModel, data: pin.Data, q: ArrayLike, qd: ArrayLike
) -> tuple[PortHamiltonianState, ArmTerms]:
    """Joint state ``(q, qd)`` -> task-space ``(g, p)`` with ``p = Mt J_b qd``."""
    terms = compute_terms(model, data, q, qd)
    return PortHamiltonianState(terms.T_base_flange, terms.momentum), terms


def state_rate(
    state: PortHamiltonianState,
    xi: ArrayLike,
    potential_gradient: ArrayLike,
    wrench: ArrayLike,
) -> FloatArray:
    """``xdot = J(g, p) grad H + [0; u]`` (18,).

    Args:
        state: current ``(g, p)``.
        xi: ``dH/dp = Mt^-1 p`` (6,), the body twist.
        potential_gradient: ``dH/d(pos, r1, r2, r3)`` (12,).
        wrench: ``B u`` (6,), body wrench.
    """
    grad = np.concatenate([np.asarray(potential_gradient, float), np.asarray(xi, float)])
    return interconnection(state) @ grad + np.concatenate([np.zeros(12), np.asarray(wrench, float)])


def joint_hamiltonian(model: ArmModel, data: pin.Data, q: ArrayLike, qd: ArrayLike) -> float:
    """``H`` evaluated from a joint state (J)."""
    terms = compute_terms(model, data, q, qd)
    return hamiltonian(terms, potential_energy(model, data, q))
