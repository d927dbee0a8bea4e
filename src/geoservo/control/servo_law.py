"""The servo law as a pure step: state and measurement in, command out.

Modes (docs/equations.md section 4): ``pose`` applies ``u_ES + u_DI``; the image term
``u_DC`` (``hybrid``, ``image``) is added by the caller as ``extra_wrench``.

Drives:

* ``torque``: joint torques ``tau = G + J_b^T (u - J_b^-T G)`` (= ``J_b^T u``),
  clipped to the actuator limits; without ``G`` on an arm that compensates gravity
  itself (``ServoLaw.gravity_by_arm``, a Franka), and on a redundant arm (n > 6 joints)
  plus the null-space term ``N (-D_n qd_n - K_n (q - q_0))`` of
  :mod:`geoservo.control.nullspace` (damping of the self-motion, optional posture spring,
  through the dynamically consistent projector: no work in the task space);
* ``velocity``: the xArm's Cartesian velocity mode. The same law drives an
  internal reference model of the closed-loop task-space dynamics,
  ``Mt xi_dot + 1/2 Mt_dot xi = -p^x xi - e(g, g*) - K_d xi (+ u_DC)`` (gravity is
  the arm's own business in this mode; the ``Mt_dot`` term, a backward difference
  over the servo period, makes the model's ``H_d = 1/2 xi^T Mt xi + V`` obey
  Theorem 1: ``dH_d/dt = -xi^T K_d xi`` while the arm follows the twist),
  integrated semi-implicitly at the servo period; its twist is sent as the
  command, scaled down uniformly so that
  every joint speed ``|J_b^-1 xi|`` (``|J_b^+ xi|``, the pseudo-inverse, on a redundant
  arm) and the linear and angular speeds stay
  within the limits (the reference state is clipped too, anti-windup).

Integral action (torque drive, modes pose and hybrid, ``ServoLaw.integral``):
``u_I`` of :mod:`geoservo.control.integral` is added to the wrench, its
state ``z`` (the integral of ``e(g, g_t)`` against the target in use) is
carried in :class:`LawState`; the velocity drive leaves gravity and friction
to the arm's own servo and does not use it.

Every command is checked finite; a non-finite one is replaced by a safe
command (zero twist, or gravity torque) and flagged.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

from geoservo._types import FloatArray
from geoservo.control.gains import Gains
from geoservo.control.integral import (
    IntegralSettings,
    IntegralTerm,
    extended_energy,
    integral_shift,
    integral_term,
)
from geoservo.control.modes import DRIVES, Drive
from geoservo.control.nullspace import NullSpaceSettings, null_space_torque
from geoservo.control.passivity import PoseControl, geometric_error, pose_control, shaped_potential
from geoservo.dynamics.port_hamiltonian import gyroscopic_matrix
from geoservo.lie import SE3
from geoservo.robot.model import ArmTerms

log = logging.getLogger(__name__)



@dataclass(frozen=True)
class SpeedLimits:
    """Limits applied to velocity-drive commands.

    Attributes:
        joint_speed: max |qd_i| (rad/s); the authors used pi/20.
        linear_speed: max |v| (m/s).
        angular_speed: max |w| (rad/s).
    """

    joint_speed: float = float(np.pi / 20)
    linear_speed: float = 0.25
    angular_speed: float = 1.0

    def __post_init__(self) -> None:
        for name in ("joint_speed", "linear_speed", "angular_speed"):
            if not getattr(self, name) > 0:
                raise ValueError(f"controller.limits.{name} must be positive")


@dataclass(frozen=True)
class LawState:
    """Internal state of the law.

    Attributes:
        xi_ref: (6,) the reference model's twist (velocity drive).
        Mt_prev: the task-space mass of the previous step (velocity drive; ``None``
            before the first step).
        z: (6,) the integral of the geometric error (torque drive, N s and N m s).
        saturated: the previous torque command was clipped (anti-windup).
        z_rest: (6,) the at-rest integrator (torque drive, N s and N m s).
        posture: (n,) the null-space posture in use on a redundant arm (rad): the settings',
            or latched from the first step's joint angles; ``None`` before.
    """

    xi_ref: FloatArray = field(default_factory=lambda: np.zeros(6))
    Mt_prev: FloatArray | None = None
    z: FloatArray = field(default_factory=lambda: np.zeros(6))
    saturated: bool = False
    z_rest: FloatArray = field(default_factory=lambda: np.zeros(6))
    posture: FloatArray | None = None


@dataclass(frozen=True)
class Command:
    """What one step of the law sends to the arm, and what it computed on the way.

    Attributes:
        drive: "torque" or "velocity".
        tau: (n,) joint torque (torque drive) or zeros (6,) (velocity drive).
        twist: (6,) flange body twist command (velocity drive) or zeros.
        u: (6,) the body wrench ``u_ES + u_DI + u_DC``.
        u_ES, u_DI, u_DC: (6,) its parts.
        u_gravity: (6,) the gravity part of ``u_ES``: what the law added for gravity
            (``J_b^-T G`` in torque drive; zero in velocity drive, where gravity is the arm's
            own business, and on an arm that compensates gravity itself).
        H_d: desired energy at this state (J): ``1/2 qd^T M qd + V`` (on a redundant arm the
            task-space ``H_d`` plus the null-space kinetic energy), plus the posture
            potential when a posture spring is set.
        saturated: the command was clipped or scaled to a limit.
        safe_fallback: the raw command was not finite and was replaced.
        u_I: (6,) the integral action's wrench (part of ``u``), zeros when off.
        H_ext: the energy that never increases between target updates, against the
            target in use: ``H_d``, or with the integral action on, its extended
            energy ``W`` (J).
        tau_null: (n,) the null-space torque (part of ``tau``), zeros on a 6-joint arm.
        null_dissipation: ``-qd_n^T D_n qd_n`` (W), the null-space damping's power.
    """

    drive: str
    tau: FloatArray
    twist: FloatArray
    u: FloatArray
    u_ES: FloatArray
    u_DI: FloatArray
    u_DC: FloatArray
    u_gravity: FloatArray
    H_d: float
    saturated: bool
    safe_fallback: bool
    u_I: FloatArray = field(default_factory=lambda: np.zeros(6))
    H_ext: float = float("nan")
    tau_null: FloatArray | None = None
    null_dissipation: float = 0.0


@dataclass(frozen=True)
class ServoLaw:
    """Gains, drive, servo period and limits of the law.

    Attributes:
        gains: ``K_p``, ``K_R``, ``K_d``.
        drive: "torque" or "velocity".
        dt: servo period (s).
        effort_limits: (n,) joint torque limits (N m), torque drive; ``None``: unlimited.
        limits: speed limits, velocity drive.
        singular_sigma: warn when the smallest singular value of ``J_b`` falls below.
        pose_term: apply the energy shaping towards the taught pose (modes pose,
            hybrid); False for ``image`` mode: gravity compensation + ``u_DI`` + ``u_DC``.
        integral: integral action (torque drive with ``pose_term``); off when ``Ki = 0``.
        gravity_by_arm: the arm compensates gravity itself: the torque drive adds no ``G``
            (and records ``u_gravity = 0``).
        nullspace: the null-space term on a redundant arm (torque drive).
    """

    gains: Gains = field(default_factory=Gains)
    drive: Drive = "torque"
    dt: float = 0.001
    effort_limits: FloatArray | None = None
    limits: SpeedLimits = field(default_factory=SpeedLimits)
    singular_sigma: float = 0.02
    pose_term: bool = True
    integral: IntegralSettings = field(default_factory=IntegralSettings)
    gravity_by_arm: bool = False
    nullspace: NullSpaceSettings = field(default_factory=NullSpaceSettings)
    uses_integral: bool = field(init=False, default=False)
    """The integral action runs (the servo loop then asks for ``ArmTerms.C_t``)."""

    def __post_init__(self) -> None:
        if self.drive not in DRIVES:
            raise ValueError(f"controller.drive must be one of {DRIVES}, got {self.drive!r}")
        if not self.dt > 0:
            raise ValueError(f"servo period must be positive, got {self.dt}")
        integral_shift(self.integral, self.gains)  # validates Kd against Ki
        uses = self.integral.enabled and self.drive == "torque" and self.pose_term
        object.__setattr__(self, "uses_integral", uses)

    def step(
        self,
        terms: ArmTerms,
        target: SE3,
        state: LawState,
        u_dc: FloatArray | None = None,
        target_in_use: SE3 | None = None,
    ) -> tuple[Command, LawState]:
        """One servo step. Pure: returns the command and the next law state.

        ``target_in_use`` is the equilibrium the law holds when ``u_DC`` moves it
        off ``target`` (hybrid: the filtered estimate ``g_hat``); the integral action
        integrates the error to it. None: ``target``.
        """
        if terms.sigma_min < self.singular_sigma:
            log.warning(
                "near a singularity: smallest singular value of J_b = %.4f (< %.3f); "
                "the command goes through the damped inverse and is bounded",
                terms.sigma_min,
                self.singular_sigma,
            )
        dc = np.zeros(6) if u_dc is None else np.asarray(u_dc, dtype=np.float64)
        if self.drive == "torque":
            return self._torque(terms, target, state, dc, target_in_use or target)
        return self._velocity(terms, target, state, dc, target_in_use or target)

    def _posture(self, terms: ArmTerms, state: LawState) -> FloatArray:
        """The null-space posture ``q_0``: the state's, the settings', or the current ``q``."""
        if state.posture is not None:
            return state.posture
        if self.nullspace.posture is not None:
            return np.asarray(self.nullspace.posture, dtype=np.float64)
        return terms.q.copy()

    def _torque(
        self, terms: ArmTerms, target: SE3, state: LawState, dc: FloatArray, target_in_use: SE3
    ) -> tuple[Command, LawState]:
        u_i = np.zeros(6)
        z_next, zr_next = state.z, state.z_rest
        it: IntegralTerm | None = None
        gravity = not self.gravity_by_arm
        if self.uses_integral:
            error = geometric_error(terms.T_base_flange, target_in_use, self.gains)
            it = integral_term(
                terms, target_in_use, error, self.gains, self.integral, state.z, state.saturated, state.z_rest
            )
            u_i = it.wrench
            z_next = state.z + self.dt * it.rate
            zr_next = state.z_rest + self.dt * it.rate_rest
        if self.pose_term:
            pc = pose_control(terms, target, self.gains, extra_wrench=dc + u_i, gravity=gravity)
        else:
            u_di = -self.gains.Kd @ terms.xi
            u_g = terms.J_b_inv.T @ terms.gravity if gravity else np.zeros(6)
            pc = PoseControl(
                u=u_g + u_di + dc,
                u_ES=u_g,
                u_DI=u_di,
                tau=(terms.gravity + terms.J_b.T @ (u_di + dc)) if gravity else terms.J_b.T @ (u_di + dc),
                H_d=terms.kinetic_energy,
                error=np.zeros(6),
            )
        tau = pc.tau
        posture = state.posture
        tau_null = None
        null_diss = 0.0
        posture_energy = 0.0
        if terms.redundant:
            posture = self._posture(terms, state)
            null = null_space_torque(terms, self.nullspace, posture)
            tau = tau + null.tau
            tau_null, null_diss, posture_energy = null.tau, null.dissipation, null.posture_energy
        safe = terms.gravity if gravity else np.zeros(terms.nq)
        fallback = not np.all(np.isfinite(tau))
        if fallback:
            log.error(
                "non-finite torque command replaced by %s",
                "gravity compensation" if gravity else "zero (the arm compensates gravity)",
            )
            tau = safe.copy() if np.all(np.isfinite(safe)) else np.zeros(terms.nq)
        limit = np.full(terms.nq, np.inf) if self.effort_limits is None else self.effort_limits
        clipped = np.clip(tau, -limit, limit)
        saturated = bool(np.any(clipped != tau))
        energy = pc.H_d
        if self.pose_term and target_in_use is not target:
            energy = terms.kinetic_energy + shaped_potential(terms.T_base_flange, target_in_use, self.gains)
        if it is not None:
            potential = energy - terms.kinetic_energy
            energy = extended_energy(terms, potential, state.z, it.shift, state.z_rest, it.shift_rest)
        cmd = Command(
            drive="torque",
            tau=clipped,
            twist=np.zeros(6),
            u=pc.u,
            u_ES=pc.u_ES,
            u_DI=pc.u_DI,
            u_DC=dc,
            u_gravity=terms.J_b_inv.T @ terms.gravity if gravity else np.zeros(6),
            H_d=pc.H_d + posture_energy,
            saturated=saturated,
            safe_fallback=fallback,
            u_I=u_i,
            H_ext=energy + posture_energy,
            tau_null=tau_null,
            null_dissipation=null_diss,
        )
        if fallback or not (np.all(np.isfinite(z_next)) and np.all(np.isfinite(zr_next))):
            z_next = state.z if np.all(np.isfinite(state.z)) else np.zeros(6)
            zr_next = state.z_rest if np.all(np.isfinite(state.z_rest)) else np.zeros(6)
        return cmd, LawState(state.xi_ref, state.Mt_prev, z_next, saturated, zr_next, posture)

    def _velocity(
        self, terms: ArmTerms, target: SE3, state: LawState, dc: FloatArray, target_in_use: SE3
) -> tuple[Command, LawState]:
        g = self.gains
        Mt = terms.Mt
        xi = state.xi_ref
        p = Mt @ xi
        if self.pose_term:
            e = geometric_error(terms.T_base_flange, target, g)
            u_es = -gyroscopic_matrix(p) @ xi - e
        else:
            u_es = np.zeros(6)
        u_di = -g.Kd @ xi
        # semi-implicit, with the rate of change of Mt (issue 9): the reference model is
        # Mt xi' + 1/2 Mt' xi = -p^x xi - e - Kd xi (+ u_DC), so that d/dt 1/2 xi^T Mt xi
        # = -xi^T Kd xi - <e, xi> (+ <u_DC, xi>) exactly; with a backward difference of Mt:
        # (Mt + dt Kd) xi+ = 1/2 (Mt + Mt_prev) xi + dt (-p^x xi - e + u_DC)
        Mt_prev = Mt if state.Mt_prev is None else state.Mt_prev
        rhs = 0.5 * (Mt + Mt_prev) @ xi + self.dt * (u_es + dc)
        xi_new = np.asarray(np.linalg.solve(Mt + self.dt * g.Kd, rhs), dtype=np.float64)
        fallback = not np.all(np.isfinite(xi_new))
        if fallback:
            log.error("non-finite twist command replaced by zero")
            xi_new = np.zeros(6)
        scale = self._speed_scale(xi_new, terms.joint_speed_inverse)
        twist = np.asarray(scale * xi_new, dtype=np.float64)
        kinetic = 0.5 * float(xi @ Mt @ xi)
        potential = shaped_potential(terms.T_base_flange, target, g) if self.pose_term else 0.0
        cmd = Command(
            drive="velocity",
            tau=np.zeros(terms.nq),
            twist=twist,
            u=u_es + u_di + dc,
            u_ES=u_es,
            u_DI=u_di,
            u_DC=dc,
            u_gravity=np.zeros(6),
            H_d=kinetic + potential,
            saturated=scale < 1.0,
            safe_fallback=fallback,
            H_ext=kinetic
            + (
                potential
                if target_in_use is target or not self.pose_term
                else shaped_potential(terms.T_base_flange, target_in_use, g)
            ),
        )
        return cmd, LawState(twist, Mt, posture=state.posture)

    def _speed_scale(self, xi: FloatArray, J_inv: FloatArray) -> float:
        return speed_scale(xi, J_inv, self.limits)


def speed_scale(xi: FloatArray, J_inv: FloatArray, limits: SpeedLimits) -> float:
    """The factor in (0, 1] that brings a twist within the velocity drive's limits.

    Scaling ``xi`` (6,) (flange body twist, m/s and rad/s) by it keeps every joint speed
    ``|J_b^-1 xi|`` (``J_inv`` (n, 6): the inverse, or on a redundant arm the pseudo-inverse
    ``ArmTerms.joint_speed_inverse``) and the linear and angular speeds within ``limits``;
    uniform, so the direction of the twist is kept. 1 when already within them.
    """
    qd = J_inv @ xi
    ratios = [
        float(np.abs(qd).max()) / limits.joint_speed,
        float(np.linalg.norm(xi[:3])) / limits.linear_speed,
        float(np.linalg.norm(xi[3:])) / limits.angular_speed,
    ]
    worst = max(ratios)
    return 1.0 if worst <= 1.0 else 1.0 / worst
