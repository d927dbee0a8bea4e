"""Passivity-preserving integral action on the geometric error (torque drive).

Why: with the controller's model off the plant (masses, armature, payload,
friction), gravity compensation leaves a residual wrench ``d`` that the
spring ``K_p`` can only hold at an offset (20 % of the xArm6's weight against
``K_p = 40 N/m`` is about 0.3 m). An integrator on the error removes the offset.

The law (a PID passivity-based controller in the line of Ortega, van der
Schaft, Castanos and Astolfi; integral action on the non-passive output
``e`` made passive through a shifted velocity, cf. Donaire & Junco 2009,
Romero, Donaire & Ortega 2013). Two integrator states on the geometric error
``e = e(g, g_t)`` against the target in use ``g_t`` (the taught pose, or in
``hybrid`` the filtered target estimate ``g_hat``): the main one ``z`` (6,)
and the at-rest one ``z_r`` (6,), each with its own diagonal gain and gate:

    z_dot = sigma * e,   z_r_dot = sigma_r * e          (component-wise gates in [0, 1])
    Lambda = K_d^-1 K_i,  Lambda_r = K_d^-1 K_i,rest     (diagonal; Lambda z is a twist)
    s = Lambda z + Lambda_r z_r                          (the velocity shift)
    w = xi + s                                           (shifted twist)
    u_I = -(p^x + C_t + K_d) s - Mt s_dot                (added to u_ES + u_DI)

where ``C_t = J_b^-T (C - M J_b^-1 J_b_dot) J_b^-1`` (``ArmTerms.C_t``) is the task-space
Coriolis matrix (``Mt_dot - 2 C_t`` skew) and ``p^x`` the gyroscopic matrix
(eq. es-final). ``K_d s = K_i z + K_i,rest z_r`` is the plain integral term;
the other parts keep the energy balance exact.

Why two: the main integrator carries the whole residual wrench (gravity
model errors, payloads: up to ``limit_force``), with a gain low enough not
to ring in the heavy task directions (``Mt Lambda`` adds stiffness, not
damping). Under Coulomb joint friction the arm sticks a millimetre or a few
tenths of a degree from the target, where ``e`` is too small for that gain to
reach the breakaway torque in reasonable time. The at-rest integrator has
higher gains (by default 10x in force, 4x in moment) but winds only within ``rest_radius`` of the target and
while the arm is at rest (``rest_speed``), and it is bounded
(``rest_limit_force``, ``rest_limit_moment``: the friction it can take, and
the largest velocity kick ``K_d^-1 K_i,rest z_r`` its unwinding can give).

Energy argument. With the plant equal to the model, the extended energy

    W = 1/2 w^T Mt w + V(g, g_t) + 1/2 z^T Lambda z + 1/2 z_r^T Lambda_r z_r

(``V`` the shaped potential of eq. hd-desired; ``W = H_d`` when ``z = z_r = 0``)
obeys, along the closed loop ``Mt xi_dot + C_t xi = u_ES + u_DI + u_I`` (net of
gravity), i.e. ``Mt w_dot + C_t w = -p^x w - e - K_d w``:

    dW/dt = -w^T K_d w - sum_i (1 - sigma_i) lambda_i z_i e_i
                       - sum_i (1 - sigma_r,i) lambda_r,i z_r,i e_i  <=  -w^T K_d w  <=  0,

because each gate only ever closes (``sigma < 1``) on a component that is
growing (``z_i e_i >= 0``); a shrinking component always integrates at full
rate. So ``W`` never increases, and by LaSalle (``w = 0`` and ``z``, ``z_r``
constant imply ``e = 0``, the same argument as Theorem 1) the arm comes to rest at
``g_t``. Under a model error that leaves a constant residual wrench ``d`` near
the target, the rest point is ``e = 0`` with ``K_i z + K_i,rest z_r = d``: the
integrators, not the spring, carry ``d``. (Under model error or friction ``W``
is not exactly non-increasing: the plant's energy is not the model's.)

Anti-windup (the gates): a component stops growing while the torque command
was clipped at the previous step, while the integral wrench of its block
(force or moment) is at its limit, and outside a region around the target
(full rate within ``radius``, none beyond twice it; ``rest_radius`` for the
at-rest one); it grows slowly while the arm moves (factor
``1 / (1 + (|v| / speed)^2) / (1 + (|w| / angular_speed)^2)``, with
``rest_speed`` and ``rest_angular_speed`` for the at-rest one), so that it
winds on the offset where the arm settles, not on the transient. It keeps
shrinking freely: that is what keeps ``dW/dt <= 0`` above.

Everything here is pure numpy: arm terms and state in, wrench and state out.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from geoservo._types import FloatArray
from geoservo.control.gains import Gains
from geoservo.dynamics.port_hamiltonian import gyroscopic_matrix
from geoservo.lie import SE3
from geoservo.robot.model import ArmTerms


@dataclass(frozen=True)
class IntegralSettings:
    """``[controller]`` keys of the integral action.

    Two integrators on the same error, each with its own gain and gate (see the
    module docstring): the main one ``z`` (gains ``Ki``, the whole residual
    wrench, far and near) and the at-rest one ``z_rest`` (gains ``Ki_rest``,
    bounded by ``rest_limit_force`` / ``rest_limit_moment``), which winds only
    close to the target and while the arm is at rest: the last millimetre under
    joint friction, where the arm sticks and the error is too small for ``Ki``.

    Attributes:
        Ki: (6,) integral gains on the geometric error, 1/s (``K_i z`` is a
            wrench, ``z`` the error's integral in N s and N m s); zeros: off
            (both integrators).
        radius: (m) the integrator grows at full rate within this distance of
            the target, not at all beyond twice it.
        radius_rotation_deg: (deg) the same for the rotation error.
        limit_force: (N) largest integral force ``|K_i z|_v``.
        limit_moment: (N m) largest integral moment ``|K_i z|_w``.
        speed: (m/s) the integrator grows at rate ``1 / (1 + (|v| / speed)^2)``
            (and the same with ``angular_speed``, rad/s, on ``|w|``): it winds
            while the arm settles, not while it travels.
        angular_speed: (rad/s), see ``speed``.
        Ki_rest: (6,) gains of the at-rest integrator, 1/s; zeros: that one off.
        rest_limit_force: (N) largest at-rest integral force ``|K_i,rest z_rest|_v``.
        rest_limit_moment: (N m) largest at-rest integral moment.
        rest_radius: (m) the at-rest integrator grows at full rate within this
            distance of the target, not at all beyond twice it.
        rest_radius_rotation_deg: (deg) the same for the rotation error.
        rest_speed: (m/s) and ``rest_angular_speed`` (rad/s): its rate factor
            ``1 / (1 + (|v| / rest_speed)^2) / (1 + (|w| / rest_angular_speed)^2)``.
        rest_angular_speed: (rad/s), see ``rest_speed``.
    """

    Ki: FloatArray = field(default_factory=lambda: np.array([1.5, 1.5, 1.5, 2.0, 2.0, 2.0]))
    radius: float = 0.5
    radius_rotation_deg: float = 45.0
    limit_force: float = 40.0
    limit_moment: float = 10.0
    speed: float = 0.02
    angular_speed: float = 0.1
    Ki_rest: FloatArray = field(default_factory=lambda: np.array([15.0, 15.0, 15.0, 8.0, 8.0, 8.0]))
    rest_limit_force: float = 3.0
    rest_limit_moment: float = 0.5
    rest_radius: float = 0.01
    rest_radius_rotation_deg: float = 1.0
    rest_speed: float = 0.0005
    rest_angular_speed: float = 0.0025

    def __post_init__(self) -> None:
        for key in ("Ki", "Ki_rest"):
            raw = getattr(self, key)
            ki = np.asarray(raw, dtype=np.float64).reshape(-1)
            if ki.shape != (6,) or not np.all(np.isfinite(ki)) or np.any(ki < 0):
                name = "controller.Ki" if key == "Ki" else "controller.integral.Ki_rest"
                raise ValueError(f"{name}: expected 6 non-negative finite gains (1/s), got {raw}")
            object.__setattr__(self, key, ki)
        positive = (
            "radius",
            "radius_rotation_deg",
            "limit_force",
            "limit_moment",
            "speed",
            "angular_speed",
            "rest_limit_force",
            "rest_limit_moment",
            "rest_radius",
            "rest_radius_rotation_deg",
            "rest_speed",
            "rest_angular_speed",
        )
        for name in positive:
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"controller.integral.{name}: expected a positive number, got {v}")

    @property
    def enabled(self) -> bool:
        return bool(np.any(self.Ki > 0))

    @property
    def rest_gains(self) -> FloatArray:
        """(6,) the at-rest integrator's gains in use (zeros when the action is off)."""
        return self.Ki_rest if self.enabled else np.zeros(6)


def _kd_diagonal(settings: IntegralSettings, gains: Gains, check: bool) -> FloatArray:
    Kd = gains.Kd
    if check and settings.enabled and not np.allclose(Kd, np.diag(np.diag(Kd))):
        raise ValueError("controller.Ki: the integral action needs a diagonal Kd (give Kd as 6 values)")
    return np.asarray(np.diag(Kd), dtype=np.float64)


def integral_shift(settings: IntegralSettings, gains: Gains, check: bool = True) -> FloatArray:
    """``Lambda = K_d^-1 K_i`` (6,) as a diagonal; needs a diagonal ``K_d``.

    Raises:
        ValueError: if ``K_d`` is not diagonal while the integral action is on
            (checked unless ``check=False``: the law checks once, at construction).
    """
    return np.asarray(settings.Ki / _kd_diagonal(settings, gains, check), dtype=np.float64)


def rest_shift(settings: IntegralSettings, gains: Gains) -> FloatArray:
    """``Lambda_rest = K_d^-1 K_i,rest`` (6,), the at-rest integrator's shift."""
    return np.asarray(settings.rest_gains / _kd_diagonal(settings, gains, False), dtype=np.float64)


def _region(pose: SE3, target: SE3, radius: float, radius_deg: float) -> float:
    """1 within (radius, radius_deg) of the target, 0 beyond twice, linear between."""
    # plain floats: this runs at the servo rate
    cos_angle = 0.5 * (float(np.einsum("ij,ij->", target.rotation, pose.rotation)) - 1.0)
    angle_deg = math.degrees(math.acos(min(1.0, max(-1.0, cos_angle))))
    dx = pose.translation - target.translation
    ratio = max(math.sqrt(float(dx @ dx)) / radius, angle_deg / radius_deg)
    return min(1.0, max(0.0, 2.0 - ratio))


def _speed_factor(xi: FloatArray | None, speed: float, angular_speed: float) -> float:
    if xi is None:
        return 1.0
    v2 = float(xi[:3] @ xi[:3]) / speed**2
    w2 = float(xi[3:] @ xi[3:]) / angular_speed**2
    return 1.0 / ((1.0 + v2) * (1.0 + w2))


def _finish_gate(
    grow: float, z: FloatArray, error: FloatArray, gains: FloatArray, limit_force: float, limit_moment: float
) -> FloatArray:
    wrench = gains * z
    sigma = np.full(6, grow)
    if float(wrench[:3] @ wrench[:3]) >= limit_force**2:
        sigma[:3] = 0.0
    if float(wrench[3:] @ wrench[3:]) >= limit_moment**2:
        sigma[3:] = 0.0
    sigma[z * error < 0.0] = 1.0
    return sigma


def integral_gate(
    z: FloatArray,
    error: FloatArray,
    settings: IntegralSettings,
    pose: SE3,
    target: SE3,
    saturated: bool,
    xi: FloatArray | None = None,
) -> FloatArray:
    """Per-component rate factor ``sigma`` (6,) in [0, 1] of the main integrator (anti-windup).

    A component that shrinks (``z_i e_i < 0``) always gets 1; a growing one
    gets 0 while ``saturated``, 0 while its block's ``|K_i z|`` is at its
    limit, else a ramp from 1 (within ``radius``) to 0 (beyond ``2 radius``)
    times the speed factor of the body twist ``xi`` (6,) when given.
    """
    grow = 0.0 if saturated else _region(pose, target, settings.radius, settings.radius_rotation_deg)
    grow *= _speed_factor(xi, settings.speed, settings.angular_speed)
    return _finish_gate(grow, z, error, settings.Ki, settings.limit_force, settings.limit_moment)


def rest_gate(
    z_rest: FloatArray,
    error: FloatArray,
    settings: IntegralSettings,
    pose: SE3,
    target: SE3,
    saturated: bool,
    xi: FloatArray | None = None,
) -> FloatArray:
    """``sigma_rest`` (6,) in [0, 1] of the at-rest integrator: the rules of
    :func:`integral_gate` with the ``rest_*`` region, speeds and limits."""
    region = _region(pose, target, settings.rest_radius, settings.rest_radius_rotation_deg)
    grow = 0.0 if saturated else region
    grow *= _speed_factor(xi, settings.rest_speed, settings.rest_angular_speed)
    limits = (settings.rest_limit_force, settings.rest_limit_moment)
    return _finish_gate(grow, z_rest, error, settings.rest_gains, *limits)


@dataclass(frozen=True)
class IntegralTerm:
    """One evaluation of the integral action.

    Attributes:
        wrench: (6,) ``u_I`` body wrench (N, N m), to add to ``u_ES + u_DI``.
        rate: (6,) ``z_dot = sigma e``.
        sigma: (6,) the main integrator's anti-windup gate.
        shift: (6,) ``Lambda`` (diagonal).
        rate_rest: (6,) ``z_rest_dot = sigma_rest e``.
        sigma_rest: (6,) the at-rest integrator's gate.
        shift_rest: (6,) ``Lambda_rest`` (diagonal).
    """

    wrench: FloatArray
    rate: FloatArray
    sigma: FloatArray
    shift: FloatArray
    rate_rest: FloatArray = field(default_factory=lambda: np.zeros(6))
    sigma_rest: FloatArray = field(default_factory=lambda: np.zeros(6))
    shift_rest: FloatArray = field(default_factory=lambda: np.zeros(6))


def extended_energy(
    terms: ArmTerms,
    potential: float,
    z: FloatArray,
    shift: FloatArray,
    z_rest: FloatArray | None = None,
    shift_rest: FloatArray | None = None,
) -> float:
    """``W = 1/2 w^T Mt w + V + 1/2 z^T Lambda z (+ 1/2 z_r^T Lambda_r z_r)`` (J),
    ``w = xi + Lambda z (+ Lambda_r z_r)``.

    ``potential`` is ``V(g, g_t)``, the shaped potential against the target in use.
    Kinetic part in joint form, ``1/2 (qd + J_b^-1 s)^T M (...)``, exact near singularities.
    """
    s = shift * z
    stored = 0.5 * float(z @ s)
    if z_rest is not None and shift_rest is not None:
        s_rest = shift_rest * z_rest
        s = s + s_rest
        stored += 0.5 * float(z_rest @ s_rest)
    qd_shift = terms.qd + terms.J_b_inv @ s
    return 0.5 * float(qd_shift @ terms.M @ qd_shift) + potential + stored


def integral_term(
    terms: ArmTerms,
    target: SE3,
    error: FloatArray,
    gains: Gains,
    settings: IntegralSettings,
    z: FloatArray,
    saturated: bool,
    z_rest: FloatArray | None = None,
) -> IntegralTerm:
    """``u_I`` and the integrators' rates at the current state (see the module docstring).

    Args:
        terms: arm terms; ``terms.C_t`` (task-space Coriolis) must be set.
        target: the target in use ``g_t`` (for the gates and the energy).
        error: (6,) ``e(g, g_t)`` as the law uses it.
        z: (6,) main integrator state.
        saturated: the previous torque command was clipped.
        z_rest: (6,) at-rest integrator state (None: zeros).
    """
    if terms.C_t is None:
        raise ValueError(
            "integral action needs the task-space Coriolis matrix: compute_terms(..., coriolis=True)"
        )
    zr = np.zeros(6) if z_rest is None else z_rest
    shift = integral_shift(settings, gains, check=False)
    shift_r = rest_shift(settings, gains)
    pose = terms.T_base_flange
    sigma = integral_gate(z, error, settings, pose, target, saturated, terms.xi)
    sigma_r = rest_gate(zr, error, settings, pose, target, saturated, terms.xi)
    rate = sigma * error
    rate_r = sigma_r * error
    s = shift * z + shift_r * zr
    s_dot = shift * rate + shift_r * rate_r
    wrench = -(gyroscopic_matrix(terms.momentum) + terms.C_t + gains.Kd) @ s - terms.Mt @ s_dot
    return IntegralTerm(
        wrench=np.asarray(wrench, dtype=np.float64),
        rate=rate,
        sigma=sigma,
        shift=shift,
        rate_rest=rate_r,
        sigma_rest=sigma_r,
        shift_rest=shift_r,
    )
