"""The paper's port-Hamiltonian model (eq. pH-manip) simulated as its own system.

State (eq. flatten-vec) ``x = (pos, r1, r2, r3, p_v, p_w)`` (18,), dynamics

    xdot = J(g, p) grad H(x) + [0; u],      H = 1/2 p^T Mt^-1 p + V(pos, R),

with ``J`` the skew-symmetric interconnection of :func:`~geoservo.dynamics.
port_hamiltonian.state_rate`. Read literally the model is a single rigid body
on SE(3) with a constant generalised inertia ``Mt`` (6x6): ``grad H`` carries
no derivative of ``Mt`` with respect to the pose, which is exact only when
``Mt`` does not depend on the pose. So the task-space mass is held at one
value for a whole simulation (in :func:`simulate` it is an argument), and
the momentum equation is the Euler-Poincare equation
``p_dot = p^x xi - g^x^T dV/dg + u``. How far that is from a real arm, whose
``Mt(q)`` changes along the motion, is measured in :mod:`geoservo.ph_vs_arm`.

Proposition 1 on this system: with ``u = 0``, ``dH/dt = grad H^T J grad H = 0``
by the skew-symmetry of ``J`` alone; an integrator conserves ``H`` up to its
own error (fixed-step classical RK4 here: ``O(dt^4)``). The rows ``r_i`` are
integrated as plain vectors (the model's state is in R^18); the rotation is
not re-projected, and its distance from SO(3) is reported.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import ArrayLike

from geoservo._types import FloatArray
from geoservo.dynamics.port_hamiltonian import (
    PortHamiltonianState,
    flatten_state,
    state_rate,
    unflatten_state,
)
from geoservo.lie import SE3

#: The input: ``u(t, state, xi)`` (6,) body wrench (N, N m), ``xi = Mt^-1 p``.
WrenchLaw = Callable[[float, PortHamiltonianState, FloatArray], FloatArray]


class PotentialField(Protocol):
    """A potential ``V(pos, R)`` (J) and its gradient in the flattened coordinates."""

    def value(self, pose: SE3) -> float: ...

    def gradient(self, pose: SE3) -> FloatArray:
        """``dV/d(pos, r1, r2, r3)`` (12,), ``r_i`` the rows of ``R``."""
        ...


@dataclass(frozen=True)
class NoPotential:
    """``V = 0``: free motion (gravity absent, or cancelled exactly by the input)."""

    def value(self, pose: SE3) -> float:
        return 0.0

    def gradient(self, pose: SE3) -> FloatArray:
        return np.zeros(12)


@dataclass(frozen=True)
class SpringPotential:
    """The shaped potential of eq. (hd-desired) as a field on the flattened state.

    ``V = 1/2 (x - x*)^T K_p (x - x*) + 1/2 tr(K_R (I - R*^T R))``; its gradient
    mapped by ``g^x^T`` is the geometric error ``e(g, g*)``.

    Attributes:
        target: ``g*``.
        Kp: (3,3) N/m.  KR: (3,3) N m.
    """

    target: SE3
    Kp: FloatArray
    KR: FloatArray

    def value(self, pose: SE3) -> float:
        dx = pose.translation - self.target.translation
        rot = np.eye(3) - self.target.rotation.T @ pose.rotation
        return 0.5 * float(dx @ self.Kp @ dx) + 0.5 * float(np.trace(self.KR @ rot))

    def gradient(self, pose: SE3) -> FloatArray:
        dx = pose.translation - self.target.translation
        # d/dR of -1/2 tr(K_R R*^T R) = -1/2 (K_R R*^T)^T = -1/2 R* K_R; rows are d/dr_i
        dR = -0.5 * self.target.rotation @ self.KR.T
        return np.concatenate([self.Kp @ dx, dR.reshape(9)])


@dataclass(frozen=True)
class PortHamiltonianSystem:
    """Eq. (pH-manip) with a constant task-space mass.

    Attributes:
        Mt: (6,6) generalised inertia (kg, kg m, kg m^2), symmetric positive definite.
        potential: ``V``; :class:`NoPotential` by default.
    """

    Mt: FloatArray
    potential: PotentialField = NoPotential()

    def __post_init__(self) -> None:
        Mt = np.asarray(self.Mt, dtype=np.float64)
        if Mt.shape != (6, 6) or not np.allclose(Mt, Mt.T) or np.linalg.eigvalsh(Mt).min() <= 0:
            raise ValueError("Mt must be a symmetric positive definite 6x6 matrix")
        object.__setattr__(self, "Mt", 0.5 * (Mt + Mt.T))

    def twist(self, state: PortHamiltonianState) -> FloatArray:
        """``xi = dH/dp = Mt^-1 p`` (6,)."""
        return np.asarray(np.linalg.solve(self.Mt, state.momentum), dtype=np.float64)

    def hamiltonian(self, state: PortHamiltonianState) -> float:
        """``H = 1/2 p^T Mt^-1 p + V`` (J), eq. (hamil-manip)."""
        return 0.5 * float(state.momentum @ self.twist(state)) + self.potential.value(state.pose)

    def rate(self, x: ArrayLike, wrench: ArrayLike) -> FloatArray:
        """``xdot`` (18,) at the flattened state ``x`` under the body wrench ``u``."""
        state = unflatten_state(x)
        return state_rate(state, self.twist(state), self.potential.gradient(state.pose), wrench)


@dataclass(frozen=True)
class PortHamiltonianTrajectory:
    """Samples of a simulation, every integration step.

    Attributes:
        t: (N,) s.
        x: (N, 18) flattened states.
        H: (N,) Hamiltonian (J).
        u: (N, 6) the input applied over the step that starts at each sample (last row 0).
        orthogonality: (N,) ``|R^T R - I|_F``, how far the integrated rows are from SO(3).
    """

    t: FloatArray
    x: FloatArray
    H: FloatArray
    u: FloatArray
    orthogonality: FloatArray

    def pose(self, k: int) -> SE3:
        return unflatten_state(self.x[k]).pose

    def momentum(self, k: int) -> FloatArray:
        return np.asarray(self.x[k, 12:], dtype=np.float64)


def simulate(
    system: PortHamiltonianSystem,
    initial: PortHamiltonianState,
    duration: float,
    dt: float,
    law: WrenchLaw | None = None,
) -> PortHamiltonianTrajectory:
    """Integrate eq. (pH-manip) with classical RK4 at a fixed step.

    The input is evaluated once per step, at its start, and held over it
    (zero-order hold, as a digital controller applies it); ``law = None`` is ``u = 0``.

    Args:
        system: ``Mt`` and ``V``.
        initial: ``(g0, p0)``.
        duration: s.  dt: integration step, s.
    """
    if not (duration > 0 and dt > 0):
        raise ValueError(f"duration and dt must be positive, got {duration}, {dt}")
    steps = round(duration / dt)
    x = flatten_state(initial)
    xs = np.empty((steps + 1, 18))
    us = np.zeros((steps + 1, 6))
    Hs = np.empty(steps + 1)
    ortho = np.empty(steps + 1)
    for k in range(steps + 1):
        state = unflatten_state(x)
        xs[k] = x
        Hs[k] = system.hamiltonian(state)
        R = x[3:12].reshape(3, 3)
        ortho[k] = float(np.linalg.norm(R.T @ R - np.eye(3)))
        if k == steps:
            break
        u = np.zeros(6) if law is None else np.asarray(law(k * dt, state, system.twist(state)), float)
        us[k] = u
        k1 = system.rate(x, u)
        k2 = system.rate(x + 0.5 * dt * k1, u)
        k3 = system.rate(x + 0.5 * dt * k2, u)
        k4 = system.rate(x + dt * k3, u)
        x = x + dt / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    return PortHamiltonianTrajectory(
        t=dt * np.arange(steps + 1, dtype=np.float64), x=xs, H=Hs, u=us, orthogonality=ortho
    )
