"""Passivity-preserving integral action on the geometric error (torque drive).

Why: with the controller's model off the plant (masses, armature, payload,
friction), gravity compensation leaves a residual wrench ``d`` that the
spring ``K_p`` can only hold at an offset (20 % of the xArm6's weight against
``K_p = 40 N/m`` is about 0.3 m). An integrator on the error removes the offset.

The law (a PID passivity-based controller in the line of Ortega, van der
Schaft, Castanos and Astolfi; integral action on the non-passive output
``e`` made passive through a shifted velocity, cf. Donaire & Junco 2009,
Romero, Donaire & Ortega 2013). State ``z`` (6,), the integral of the
geometric error ``e = e(g, g_t)`` against the target in use ``g_t``
(the taught pose, or in ``hybrid`` the filtered target estimate ``g_hat``):

    z_dot = sigma * e                                   (component-wise gate sigma in [0, 1])
    Lambda = K_d^-1 K_i                                 (diagonal; Lambda z is a twist)
    w = xi + Lambda z                                   (shifted twist)
    u_I = -(p^x + C_t + K_d) Lambda z - Mt Lambda z_dot  (added to u_ES + u_DI)

where ``C_t = J_b^-T (C - M J_b^-1 J_b_dot) J_b^-1`` (``ArmTerms.C_t``) is the task-space
Coriolis matrix (``Mt_dot - 2 C_t`` skew) and ``p^x`` the gyroscopic matrix
(eq. es-final). ``K_d Lambda z = K_i z`` is the plain integral term; the
other parts keep the energy balance exact.

Energy argument. With the plant equal to the model, the extended energy

    W = 1/2 w^T Mt w + V(g, g_t) + 1/2 z^T Lambda z

(``V`` the shaped potential of eq. hd-desired; ``W = H_d`` when ``z = 0``)
obeys, along the closed loop ``Mt xi_dot + C_t xi = u_ES + u_DI + u_I`` (net of
gravity):

    dW/dt = -w^T K_d w - sum_i (1 - sigma_i) lambda_i z_i e_i  <=  -w^T K_d w  <=  0,

because the gate only ever closes (``sigma_i < 1``) on a component that is
growing (``z_i e_i >= 0``); a shrinking component always integrates at full
rate. So ``W`` never increases, and by LaSalle (``w = 0`` and ``z`` constant
imply ``e = 0``, the same argument as Theorem 1) the arm comes to rest at
``g_t`` with ``z`` constant. Under a model error that leaves a constant
residual wrench ``d`` near the target, the rest point is ``e = 0`` with
``K_i z = d``: the integrator, not the spring, carries ``d``.

Anti-windup (the gate): a component stops growing while the torque command
was clipped at the previous step, while the integral wrench ``K_i z`` of its
block (force or moment) is at its limit, and outside a region around the
target (full rate within ``radius``, none beyond twice it); it grows slowly
while the arm moves fast (factor ``1 / (1 + (|v| / speed)^2)``), so that it
winds on the offset where the arm settles, not on the transient. It keeps
shrinking freely: that is what keeps ``dW/dt <= 0`` above.

Everything here is pure numpy: arm terms and state in, wrench and state out.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from geoservo.control.gains import Gains
from geoservo.dynamics.port_hamiltonian import gyroscopic_matrix
from geoservo.lie import SE3
from geoservo.robot.model import ArmTerms

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class IntegralSettings:
    """``[controller]`` keys of the integral action.

    Attributes:
        Ki: (6,) integral gains on the geometric error, 1/s (``K_i z`` is a
            wrench, ``z`` the error's integral in N s and N m s); zeros: off.
        radius: (m) the integrator grows at full rate within this distance of
            the target, not at all beyond twice it.
        radius_rotation_deg: (deg) the same for the rotation error.
        limit_force: (N) largest integral force ``|K_i z|_v``.
        limit_moment: (N m) largest integral moment ``|K_i z|_w``.
        speed: (m/s) the integrator grows at rate ``1 / (1 + (|v| / speed)^2)``
            (and the same with ``angular_speed``, rad/s, on ``|w|``): it winds
            while the arm settles, not while it travels.
        angular_speed: (rad/s), see ``speed``.
    """

    Ki: FloatArray = field(default_factory=lambda: np.array([1.5, 1.5, 1.5, 0.5, 0.5, 0.5]))
    radius: float = 0.5
    radius_rotation_deg: float = 45.0
    limit_force: float = 40.0
    limit_moment: float = 10.0
    speed: float = 0.02
    angular_speed: float = 0.1

    def __post_init__(self) -> None:
        ki = np.asarray(self.Ki, dtype=np.float64).reshape(-1)
        if ki.shape != (6,) or not np.all(np.isfinite(ki)) or np.any(ki < 0):
            raise ValueError(f"controller.Ki: expected 6 non-negative finite gains (1/s), got {self.Ki}")
        object.__setattr__(self, "Ki", ki)
        positive = ("radius", "radius_rotation_deg", "limit_force", "limit_moment", "speed", "angular_speed")
        for name in positive:
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"controller.integral.{name}: expected a positive number, got {v}")

    @property
    def enabled(self) -> bool:
        return bool(np.any(self.Ki > 0))


def integral_shift(settings: IntegralSettings, gains: Gains, check: bool = True) -> FloatArray:
    """``Lambda = K_d^-1 K_i`` (6,) as a diagonal; needs a diagonal ``K_d``.

    Raises:
        ValueError: if ``K_d`` is not diagonal while the integral action is on
            (checked unless ``check=False``: the law checks once, at construction).
    """
    Kd = gains.Kd
    if check and settings.enabled and not np.allclose(Kd, np.diag(np.diag(Kd))):
        raise ValueError("controller.Ki: the integral action needs a diagonal Kd (give Kd as 6 values)")
    return np.asarray(settings.Ki / np.diag(Kd), dtype=np.float64)


def integral_gate(
    z: FloatArray,
    error: FloatArray,
    settings: IntegralSettings,
    pose: SE3,
    target: SE3,
    saturated: bool,
    xi: FloatArray | None = None,
) -> FloatArray:
    """Per-component rate factor ``sigma`` (6,) in [0, 1] (anti-windup).

    A component that shrinks (``z_i e_i < 0``) always gets 1; a growing one
    gets 0 while ``saturated``, 0 while its block's ``|K_i z|`` is at its
    limit, else a ramp from 1 (within ``radius``) to 0 (beyond ``2 radius``)
    times the speed factor of the body twist ``xi`` (6,) when given.
    """
    # plain floats: this runs at the servo rate
    cos_angle = 0.5 * (float(np.einsum("ij,ij->", target.rotation, pose.rotation)) - 1.0)
    angle_deg = math.degrees(math.acos(min(1.0, max(-1.0, cos_angle))))
    dx = pose.translation - target.translation
    ratio = max(math.sqrt(float(dx @ dx)) / settings.radius, angle_deg / settings.radius_rotation_deg)
    grow = min(1.0, max(0.0, 2.0 - ratio))
    if saturated:
        grow = 0.0
    if xi is not None:
        v2 = float(xi[:3] @ xi[:3]) / settings.speed**2
        w2 = float(xi[3:] @ xi[3:]) / settings.angular_speed**2
        grow /= (1.0 + v2) * (1.0 + w2)
    wrench = settings.Ki * z
    sigma = np.full(6, grow)
    if float(wrench[:3] @ wrench[:3]) >= settings.limit_force**2:
        sigma[:3] = 0.0
    if float(wrench[3:] @ wrench[3:]) >= settings.limit_moment**2:
        sigma[3:] = 0.0
    sigma[z * error < 0.0] = 1.0
    return sigma


@dataclass(frozen=True)
class IntegralTerm:
    """One evaluation of the integral action.

    Attributes:
        wrench: (6,) ``u_I`` body wrench (N, N m), to add to ``u_ES + u_DI``.
        rate: (6,) ``z_dot = sigma e``.
        sigma: (6,) the anti-windup gate.
        shift: (6,) ``Lambda`` (diagonal).
    """

    wrench: FloatArray
    rate: FloatArray
    sigma: FloatArray
    shift: FloatArray


def extended_energy(
    terms: ArmTerms, potential: float, z: FloatArray, shift: FloatArray
) -> float:
    """``W = 1/2 w^T Mt w + V + 1/2 z^T Lambda z`` with ``w = xi + Lambda z`` (J).

    ``potential`` is ``V(g, g_t)``, the shaped potential against the target in use.
    Kinetic part in joint form, ``1/2 (qd + J_b^-1 Lambda z)^T M (...)``, exact near singularities.
    """
    qd_shift = terms.qd + terms.J_b_inv @ (shift * z)
    return 0.5 * float(qd_shift @ terms.M @ qd_shift) + potential + 0.5 * float(z @ (shift * z))


def integral_term(
    terms: ArmTerms,
    target: SE3,
    error: FloatArray,
    gains: Gains,
    settings: IntegralSettings,
    z: FloatArray,
    saturated: bool,
) -> IntegralTerm:
    """``u_I`` and ``z_dot`` at the current state (see the module docstring).

    Args:
        terms: arm terms; ``terms.C_t`` (task-space Coriolis) must be set.
        target: the target in use ``g_t`` (for the gate and the energy).
        error: (6,) ``e(g, g_t)`` as the law uses it.
        z: (6,) integrator state.
        saturated: the previous torque command was clipped.
    """
    if terms.C_t is None:
        raise ValueError(
            "integral action needs the task-space Coriolis matrix: compute_terms(..., coriolis=True)"
        )
    shift = integral_shift(settings, gains, check=False)
    sigma = integral_gate(z, error, settings, terms.T_base_flange, target, saturated, terms.xi)
    rate = sigma * error
    lz = shift * z
    wrench = -(gyroscopic_matrix(terms.momentum) + terms.C_t + gains.Kd) @ lz - terms.Mt @ (shift * rate)
    return IntegralTerm(wrench=np.asarray(wrench, dtype=np.float64), rate=rate, sigma=sigma, shift=shift)
