"""Pure safety layer between the controller and a real arm.

Every function here is a pure function of its arguments (the watchdogs read an
injectable clock), so it is tested without hardware. Units: m, m/s, rad, rad/s,
seconds unless a name ends in ``_ms``. Twists are flange-frame (body) twists
``(v, w)`` as in :mod:`geoservo.hardware.interfaces`.

The order :meth:`SafetyMonitor.filter` applies them in, and why:

1. :func:`check_finite`: a NaN/inf command is refused outright (raises).
2. :func:`limit_body_velocity`: scale the whole twist (direction kept) so that
   ``|v|``, ``|w|`` and every joint speed ``qd = J_b^+ xi`` are within limits.
3. :func:`singularity_scale` and :func:`joint_limit_scale`: slow down near a
   singularity and before a joint limit (scaling only shrinks, so step 2 holds).
4. :func:`rate_limit`: move from the previous command towards the limited one
   by at most ``accel * dt`` (m/s^2, rad/s^2 times the time since the previous
   command, at most one command period). Both end points satisfy the (convex)
   limits of steps 2-3, so every point between them does too.
5. :func:`check_workspace`: zero any motion that would take the flange origin,
   the camera or the controller's TCP point out of the workspace within the
   look-ahead time (the command ``duration``: a command can last that long if
   the host dies).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace
from math import pi
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import ArrayLike

from geoservo._types import FloatArray
from geoservo.hardware.errors import UnsafeCommandError, WatchdogTripped

#: the name of the depth-frame watchdog (:attr:`WatchdogTripped.watchdog` when it trips)
DEPTH_WATCHDOG = "depth watchdog"


@dataclass(frozen=True)
class WorkspaceBox:
    """Where the guarded points (flange origin, camera) must stay: a box and a reach sphere.

    Both in the robot base frame. The default box is the xArm6's working
    volume above its mounting plane; the reach sphere (about the shoulder, the
    J2 axis, with the arm's 0.7 m reach) cuts off the box corners the arm
    cannot reach anyway.

    Attributes:
        lower: (x, y, z) lower corner, m.
        upper: (x, y, z) upper corner, m.
        reach_center: (x, y, z) centre of the reach sphere, m (``None``: no sphere).
        reach_radius: radius of the reach sphere, m.
    """

    lower: tuple[float, float, float] = (-0.65, -0.65, 0.0)
    upper: tuple[float, float, float] = (0.65, 0.65, 0.75)
    reach_center: tuple[float, float, float] | None = (0.0, 0.0, 0.267)
    reach_radius: float = 0.7

    def __post_init__(self) -> None:
        lo, hi = np.asarray(self.lower, float), np.asarray(self.upper, float)
        if lo.shape != (3,) or hi.shape != (3,) or not np.all(lo < hi):
            raise ValueError(
                f"safety.workspace needs lower < upper on every axis (3 values each, m), "
                f"got lower={self.lower}, upper={self.upper}"
            )
        if self.reach_center is not None:
            c = np.asarray(self.reach_center, float)
            if c.shape != (3,) or not np.all(np.isfinite(c)):
                raise ValueError(f"safety.reach_center needs 3 finite values (m), got {self.reach_center}")
            if not (np.isfinite(self.reach_radius) and self.reach_radius > 0):
                raise ValueError(f"safety.reach_radius must be positive (m), got {self.reach_radius}")

    def distance(self, p: ArrayLike) -> float:
        """How far (m) point ``p`` (3,) is outside: box excess plus sphere excess; 0 inside."""
        q = np.asarray(p, dtype=np.float64).reshape(3)
        lo, hi = np.asarray(self.lower), np.asarray(self.upper)
        out = np.maximum(lo - q, 0.0) + np.maximum(q - hi, 0.0)
        d = float(np.linalg.norm(out))
        if self.reach_center is not None:
            d += max(float(np.linalg.norm(q - np.asarray(self.reach_center))) - self.reach_radius, 0.0)
        return d

    def contains(self, p: ArrayLike) -> bool:
        """Whether point ``p`` (3,) (m, base frame) is inside (boundary included)."""
        return self.distance(p) == 0.0


@dataclass(frozen=True)
class SafetyConfig:
    """The ``[safety]`` settings: host-side limits, watchdogs, controller-side limits, tool.

    Every limit is in physical units and independent of the loop rate; the
    per-command quantities are derived from the rate the commands are really
    sent at (:attr:`command_period_s`).

    Attributes:
        joint_speed_limit: per-joint speed limit, rad/s (the authors' pi/20).
        linear_speed_limit: limit on the flange linear speed ``|v|``, m/s.
        angular_speed_limit: limit on the flange angular speed ``|w|``, rad/s.
        linear_accel_limit: limit on the change of ``v``, m/s^2.
        angular_accel_limit: limit on the change of ``w``, rad/s^2.
        command_rate_hz: rate commands are sent to (and state read from) the
            arm controller, Hz. The law runs at its own rate in between.
        watchdog_periods: the loop watchdog trips when no command came for
            this many command periods.
        command_duration_s: the controller stops the arm by itself when no new
            velocity command arrives within this time (the SDK's ``duration``), s.
        workspace: where the flange origin and the camera must stay (and, with a
            TCP offset, the controller's TCP point, where the xArm checks this
            box as its reduced-mode TCP boundary).
        workspace_lookahead_s: the workspace check extrapolates the motion this
            far ahead, s; ``None``: ``command_duration_s`` (a command can last that long).
        depth_timeout_ms: largest age of the latest new depth frame, ms.
        joint_margin: no motion towards a joint limit closer than this, rad.
        joint_slow_zone: joint speed towards a limit ramps down to zero over
            this distance before the margin, rad.
        singular_sigma: below this smallest singular value of ``J_b`` the
            twist is scaled by ``sigma_min / singular_sigma`` (units of ``J_b``).
        damping: damping ``lambda`` of the least-squares inverse used to estimate
            joint speeds, ``qd = J^T (J J^T + lambda^2 I)^-1 xi``. Small on
            purpose: it only keeps the inverse finite at an exact singularity.
        joint_torque_limit: per-joint torque clip for torque-driven arms, N m
            (``None``: only finiteness is checked).
        reduced_mode: set the controller's reduced mode (max TCP and joint
            speed, TCP boundary, joint ranges) from these limits on connect,
            and restore the previous settings on disconnect.
        collision_sensitivity: controller collision sensitivity 0-5 to set
            (``None``: leave it).
        self_collision_detection: turn the controller's self-collision
            detection on / off (``None``: leave it).
        tcp_offset: tool offset ``(x, y, z m, roll, pitch, yaw rad)`` to write to
            the controller (``None``: keep the controller's, read on connect).
        payload_kg: payload mass to write, kg (``None``: keep the controller's).
        payload_com: payload centre of mass in the flange frame, m (with ``payload_kg``).
        fk_tolerance_m: refuse to start when the model's forward kinematics and
            the controller's reported TCP position differ by more than this, m.
        call_timeout_s: a loop call to the arm's SDK (velocity command, joint
            read) or a stop that takes longer is treated as a dead link, s. The
            xArm's connect and restore calls wait as long as the SDK itself waits
            inside them instead (:data:`geoservo.hardware.xarm_codes.CALL_BUDGETS`).
    """

    joint_speed_limit: float = pi / 20
    linear_speed_limit: float = 0.05
    angular_speed_limit: float = 0.2
    linear_accel_limit: float = 0.25
    angular_accel_limit: float = 1.0
    command_rate_hz: float = 100.0
    watchdog_periods: float = 5.0
    command_duration_s: float = 0.5
    workspace: WorkspaceBox = field(default_factory=WorkspaceBox)
    workspace_lookahead_s: float | None = None
    depth_timeout_ms: float = 250.0
    joint_margin: float = 0.05
    joint_slow_zone: float = 0.25
    singular_sigma: float = 0.05
    damping: float = 1e-4
    joint_torque_limit: float | None = None
    reduced_mode: bool = True
    collision_sensitivity: int | None = None
    self_collision_detection: bool | None = None
    tcp_offset: tuple[float, float, float, float, float, float] | None = None
    payload_kg: float | None = None
    payload_com: tuple[float, float, float] = (0.0, 0.0, 0.0)
    fk_tolerance_m: float = 0.005
    call_timeout_s: float = 0.25

    def __post_init__(self) -> None:
        positive = {
            "joint_speed_limit": self.joint_speed_limit,
            "linear_speed_limit": self.linear_speed_limit,
            "angular_speed_limit": self.angular_speed_limit,
            "linear_accel_limit": self.linear_accel_limit,
            "angular_accel_limit": self.angular_accel_limit,
            "command_rate_hz": self.command_rate_hz,
            "watchdog_periods": self.watchdog_periods,
            "command_duration_s": self.command_duration_s,
            "depth_timeout_ms": self.depth_timeout_ms,
            "joint_slow_zone": self.joint_slow_zone,
            "fk_tolerance_m": self.fk_tolerance_m,
            "call_timeout_s": self.call_timeout_s,
        }
        for name, value in positive.items():
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"safety.{name} must be a positive finite number, got {value}")
        nonneg = {
            "joint_margin": self.joint_margin,
            "singular_sigma": self.singular_sigma,
            "damping": self.damping,
        }
        if self.workspace_lookahead_s is not None:
            nonneg["workspace_lookahead_s"] = self.workspace_lookahead_s
        for name, value in nonneg.items():
            if not (np.isfinite(value) and value >= 0):
                raise ValueError(f"safety.{name} must be >= 0 and finite, got {value}")
        if self.linear_speed_limit > 1.0:
            raise ValueError(
                f"safety.linear_speed_limit is in m/s; {self.linear_speed_limit} looks like mm/s"
            )
        if self.joint_torque_limit is not None and not self.joint_torque_limit > 0:
            raise ValueError(
                f"safety.joint_torque_limit must be positive or None, got {self.joint_torque_limit}"
            )
        if self.collision_sensitivity is not None and self.collision_sensitivity not in range(6):
            raise ValueError(
                f"safety.collision_sensitivity must be an integer 0-5, got {self.collision_sensitivity}"
            )
        if self.tcp_offset is not None and (
            len(self.tcp_offset) != 6 or not np.all(np.isfinite(self.tcp_offset))
        ):
            raise ValueError(
                "safety.tcp_offset needs 6 finite values x y z (m) roll pitch yaw (rad), "
                f"got {self.tcp_offset}"
            )
        if self.tcp_offset is not None and max(abs(c) for c in self.tcp_offset[:3]) > 1.0:
            raise ValueError(f"safety.tcp_offset x y z are in m; {self.tcp_offset[:3]} looks like mm")
        if self.payload_kg is not None and not (np.isfinite(self.payload_kg) and 0 <= self.payload_kg <= 5):
            raise ValueError(f"safety.payload_kg must be 0-5 kg (the xArm6 payload), got {self.payload_kg}")
        if len(self.payload_com) != 3 or not np.all(np.isfinite(self.payload_com)):
            raise ValueError(f"safety.payload_com needs 3 finite values (m), got {self.payload_com}")

    @property
    def command_period_s(self) -> float:
        """Nominal time between two commands to the controller, s."""
        return 1.0 / self.command_rate_hz

    @property
    def loop_timeout_ms(self) -> float:
        """The loop watchdog's limit: ``watchdog_periods`` command periods, ms."""
        return 1000.0 * self.watchdog_periods * self.command_period_s

    @property
    def lookahead_s(self) -> float:
        """Look-ahead of the workspace check, s (``command_duration_s`` unless set)."""
        if self.workspace_lookahead_s is None:
            return self.command_duration_s
        return self.workspace_lookahead_s

    def max_delta(self, dt: float) -> tuple[float, float]:
        """Largest change of ``(v m/s, w rad/s)`` allowed over ``dt`` seconds by the accel limits."""
        return (self.linear_accel_limit * dt, self.angular_accel_limit * dt)


class LimitedTwist(NamedTuple):
    """Result of :func:`limit_body_velocity`.

    Attributes:
        xi: (6,) the limited twist ``scale * xi_in`` (m/s, rad/s).
        scale: the uniform factor applied, in [0, 1].
        qd: (6,) estimated joint speeds of the limited twist, rad/s (zeros without a Jacobian).
        binding: which limit set the scale: ``"none"``, ``"linear"``, ``"angular"`` or ``"joint"``.
    """

    xi: FloatArray
    scale: float
    qd: FloatArray
    binding: str


def check_finite(cmd: ArrayLike, name: str = "command", size: int | None = 6) -> FloatArray:
    """Return ``cmd`` as a float array, or raise :class:`UnsafeCommandError`.

    Args:
        cmd: the command vector (any units).
        name: what it is, for the message (e.g. ``"body twist"``).
        size: the required number of entries (``None``: any).

    Raises:
        UnsafeCommandError: wrong size, or NaN / inf entries (their indices are named).
    """
    try:
        arr = np.asarray(cmd, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError) as exc:
        raise UnsafeCommandError(f"{name} is not a numeric vector: {exc}") from exc
    if size is not None and arr.size != size:
        raise UnsafeCommandError(f"{name} must have {size} entries, got shape {np.shape(cmd)}")
    bad = np.flatnonzero(~np.isfinite(arr))
    if bad.size:
        raise UnsafeCommandError(
            f"{name} has non-finite entries at {bad.tolist()}: {arr.tolist()}; refusing it"
        )
    return arr


def dls_inverse(J: ArrayLike, damping: float = 1e-4) -> FloatArray:
    """Damped least-squares inverse ``J^T (J J^T + damping^2 I)^-1`` of a (6, n) Jacobian."""
    Jm = np.asarray(J, dtype=np.float64)
    m = Jm.shape[0]
    A = Jm @ Jm.T + (damping**2) * np.eye(m)
    return np.asarray(Jm.T @ np.linalg.solve(A, np.eye(m)), dtype=np.float64)


def limit_body_velocity(xi: ArrayLike, J_b: ArrayLike | None, config: SafetyConfig) -> LimitedTwist:
    """Scale a body twist uniformly so that it respects the speed limits.

    The twist ``xi = (v m/s, w rad/s)`` is multiplied by the largest
    ``s`` in [0, 1] such that ``|s v| <= linear_speed_limit``,
    ``|s w| <= angular_speed_limit`` and, when the body Jacobian ``J_b``
    (6, n) is given, every joint speed ``|s qd_i| <= joint_speed_limit``
    with ``qd = J_b^+ xi`` (damped least squares, ``config.damping``). The
    direction of the twist is kept.

    Raises:
        UnsafeCommandError: ``xi`` or ``J_b`` is non-finite or of the wrong shape.
    """
    x = check_finite(xi, "body twist")
    scale = 1.0
    binding = "none"
    v_norm = float(np.linalg.norm(x[:3]))
    w_norm = float(np.linalg.norm(x[3:]))
    if v_norm > config.linear_speed_limit:
        scale, binding = config.linear_speed_limit / v_norm, "linear"
    if w_norm > 0 and config.angular_speed_limit / w_norm < scale:
        scale, binding = config.angular_speed_limit / w_norm, "angular"
    if J_b is None:
        qd = np.zeros(6)
    else:
        J = np.asarray(J_b, dtype=np.float64)
        if J.ndim != 2 or J.shape[0] != 6:
            raise UnsafeCommandError(f"body Jacobian must be (6, n), got shape {J.shape}")
        if not np.all(np.isfinite(J)):
            raise UnsafeCommandError("body Jacobian has non-finite entries; refusing the command")
        qd = dls_inverse(J, config.damping) @ x
        qd_max = float(np.max(np.abs(qd))) if qd.size else 0.0
        if qd_max > 0 and config.joint_speed_limit / qd_max < scale:
            scale, binding = config.joint_speed_limit / qd_max, "joint"
    scale = min(max(scale, 0.0), 1.0)
    return LimitedTwist(x * scale, scale, qd * scale, binding)


def rate_limit(xi: ArrayLike, xi_prev: ArrayLike, max_delta: float | tuple[float, float]) -> FloatArray:
    """Limit the change of a twist between two commands.

    Args:
        xi: (6,) the wanted twist (m/s, rad/s).
        xi_prev: (6,) the twist sent last.
        max_delta: largest change per step: one number for the norm of the
            whole 6-vector change, or ``(linear m/s, angular rad/s)`` limits on
            the norms of the linear and angular parts of the change.

    Returns:
        ``xi_prev + s (xi - xi_prev)`` with the largest ``s`` in [0, 1] that
        respects ``max_delta`` (so the result lies between the two twists).
    """
    x = check_finite(xi, "body twist")
    p = check_finite(xi_prev, "previous body twist")
    d = x - p
    if isinstance(max_delta, tuple):
        lin, ang = float(max_delta[0]), float(max_delta[1])
        if lin < 0 or ang < 0:
            raise ValueError(f"max_delta must be >= 0, got {max_delta}")
        s = 1.0
        dv, dw = float(np.linalg.norm(d[:3])), float(np.linalg.norm(d[3:]))
        if dv > lin:
            s = min(s, lin / dv)
        if dw > ang:
            s = min(s, ang / dw)
    else:
        m = float(max_delta)
        if m < 0:
            raise ValueError(f"max_delta must be >= 0, got {max_delta}")
        n = float(np.linalg.norm(d))
        s = 1.0 if n <= m else m / n
    return p + s * d


def check_workspace(
    T_base_flange: ArrayLike,
    xi: ArrayLike,
    dt: float,
    box: WorkspaceBox,
    points_flange: ArrayLike | None = None,
) -> FloatArray:
    """Zero a twist whose motion would take a guarded point out of the workspace.

    Each guarded point ``r`` (flange frame, m; default only the flange
    origin) is moved ahead by its velocity ``R (v + w x r) dt`` (``R`` the
    flange rotation, ``(v, w)`` the body twist, ``dt`` s). If a predicted
    point is outside and not closer to the workspace than it is now, the
    twist is refused (zeros are returned). Motion that stays inside, or that
    brings an outside point back towards the workspace, is returned unchanged.
    """
    T = np.asarray(T_base_flange, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise UnsafeCommandError(f"flange pose must be a finite 4x4 matrix, got shape {T.shape}")
    x = check_finite(xi, "body twist")
    pts = np.zeros((1, 3)) if points_flange is None else np.asarray(points_flange, float).reshape(-1, 3)
    R, p = T[:3, :3], T[:3, 3]
    for r in pts:
        now = p + R @ r
        nxt = now + R @ (x[:3] + np.cross(x[3:], r)) * float(dt)
        d_next = box.distance(nxt)
        if d_next > 0.0 and d_next >= box.distance(now):
            return np.zeros(6)
    return x


def joint_limit_scale(
    q: ArrayLike,
    qd: ArrayLike,
    lower: ArrayLike,
    upper: ArrayLike,
    config: SafetyConfig,
) -> tuple[float, int | None]:
    """Uniform scale in [0, 1] that slows joint motion towards a joint limit.

    A joint moving towards a limit at distance ``d`` (rad) may move at most
    ``joint_speed_limit * clip((d - joint_margin) / joint_slow_zone, 0, 1)``
    (rad/s) towards it: full speed far away, a linear ramp to zero at
    ``joint_margin`` before the limit, and no motion towards it inside the
    margin. Motion away from a limit is never slowed by it.

    Args:
        q: (n,) joint angles, rad.
        qd: (n,) joint speeds of the command, rad/s.
        lower, upper: (n,) joint limits, rad.

    Returns:
        ``(scale, joint)``: the scale and the 0-based index of the joint that
        set it (``None`` if no joint limited the motion).
    """
    qa, va = np.asarray(q, float).reshape(-1), np.asarray(qd, float).reshape(-1)
    lo, hi = np.asarray(lower, float).reshape(-1), np.asarray(upper, float).reshape(-1)
    scale, joint = 1.0, None
    for i in range(qa.size):
        if va[i] > 0:
            d = hi[i] - qa[i]
        elif va[i] < 0:
            d = qa[i] - lo[i]
        else:
            continue
        allowed = config.joint_speed_limit * float(
            np.clip((d - config.joint_margin) / config.joint_slow_zone, 0.0, 1.0)
        )
        s = allowed / abs(float(va[i]))
        if s < scale:
            scale, joint = s, i
    return max(scale, 0.0), joint


def singularity_scale(J_b: ArrayLike, config: SafetyConfig) -> tuple[float, float]:
    """Scale ``min(1, sigma_min / singular_sigma)`` and ``sigma_min`` of a (6, n) ``J_b``."""
    sigma = float(np.linalg.svd(np.asarray(J_b, float), compute_uv=False).min())
    if config.singular_sigma <= 0 or sigma >= config.singular_sigma:
        return 1.0, sigma
    return max(sigma / config.singular_sigma, 0.0), sigma


def clip_torque(tau: ArrayLike, limit: float | None) -> FloatArray:
    """Check a joint torque command (N m) for finiteness and clip it to ``+-limit``."""
    t = check_finite(tau, "joint torque", size=None)
    return t if limit is None else np.clip(t, -limit, limit)


class Watchdog:
    """Trips when it has not been fed for longer than ``timeout_ms``.

    It is armed when created: until the first :meth:`feed`, the age counts
    from construction (a source that never delivers trips it too).

    Args:
        timeout_ms: largest allowed age, ms.
        clock: monotonic clock in seconds (injectable for tests).
        name: what is watched, for the message.
    """

    def __init__(
        self,
        timeout_ms: float,
        clock: Callable[[], float] = time.monotonic,
        name: str = "watchdog",
    ) -> None:
        if not (np.isfinite(timeout_ms) and timeout_ms > 0):
            raise ValueError(f"{name} timeout_ms must be positive, got {timeout_ms}")
        self.timeout_ms = float(timeout_ms)
        self.name = name
        self._clock = clock
        self._last = clock()
        self._fed = False

    def feed(self, t: float | None = None) -> None:
        """Mark the watched event as seen at time ``t`` (s, on ``clock``; default now)."""
        self._last = self._clock() if t is None else float(t)
        self._fed = True

    @property
    def fed(self) -> bool:
        """Whether :meth:`feed` has been called at least once."""
        return self._fed

    def age_ms(self) -> float:
        """Milliseconds since the last feed (or since construction)."""
        return (self._clock() - self._last) * 1000.0

    def expired(self) -> bool:
        """Whether the age exceeds the timeout."""
        return self.age_ms() > self.timeout_ms

    def check(self) -> None:
        """Raise :class:`WatchdogTripped` if the age exceeds the timeout."""
        age = self.age_ms()
        if age > self.timeout_ms:
            what = "last fed" if self._fed else "started (never fed)"
            raise WatchdogTripped(
                f"{self.name} tripped: {what} {age:.0f} ms ago, limit {self.timeout_ms:.0f} ms", self.name
            )


class SafetyMonitor:
    """Stateful wrapper of the safety functions for one control loop.

    Holds the previous command and its time (for the acceleration limit), a
    depth-frame watchdog (armed by the first :meth:`feed_depth`, so a loop
    without a camera is not tripped by it) and a loop-period watchdog
    (``config.loop_timeout_ms``, armed by the first command).

    Args:
        config: the limits.
        clock: monotonic clock, s.
        points_flange: (k, 3) points in the flange frame (m) that must stay in
            the workspace (default: the flange origin only).
        joint_limits: ``(lower, upper)`` (n,) joint limits, rad, for the
            joint-limit slow-down (``None``: not applied).
    """

    def __init__(
        self,
        config: SafetyConfig,
        clock: Callable[[], float] = time.monotonic,
        *,
        points_flange: ArrayLike | None = None,
        joint_limits: tuple[ArrayLike, ArrayLike] | None = None,
    ) -> None:
        self.config = config
        self._clock = clock
        self.points_flange = (
            np.zeros((1, 3)) if points_flange is None else np.asarray(points_flange, float).reshape(-1, 3)
        )
        self.joint_limits = joint_limits
        self.previous = np.zeros(6)
        self._previous_t: float | None = None
        self.depth_watchdog = Watchdog(config.depth_timeout_ms, clock, name=DEPTH_WATCHDOG)
        self.loop_watchdog = Watchdog(config.loop_timeout_ms, clock, name="loop-period watchdog")
        self._commanded = False
        self._last_depth_index: int | None = None
        self.reason = ""

    def feed_depth(self, index: int | None = None, t: float | None = None) -> None:
        """Record the arrival of a depth frame (``t`` on the monitor's clock, s).

        A frame with the same ``index`` as the previous one is not new and
        does not feed the watchdog.
        """
        if index is not None and index == self._last_depth_index:
            return
        self._last_depth_index = index
        self.depth_watchdog.feed(t)

    def check_watchdogs(self) -> None:
        """Raise :class:`WatchdogTripped` if an armed watchdog has expired."""
        if self.depth_watchdog.fed:
            self.depth_watchdog.check()
        if self._commanded:
            self.loop_watchdog.check()

    def filter(
        self,
        xi: ArrayLike,
        J_b: ArrayLike | None = None,
        T_base_flange: ArrayLike | None = None,
        q: ArrayLike | None = None,
    ) -> LimitedTwist:
        """Apply the full chain to one command.

        Order: finite check, watchdogs, speed limits (Cartesian and joint,
        :func:`limit_body_velocity`), singularity slow-down, joint-limit
        slow-down (needs ``q`` and ``J_b``), acceleration limit over the time
        since the previous command (at most one command period), workspace
        (flange and camera, look-ahead :attr:`SafetyConfig.lookahead_s`).
        Records the result as the previous command and feeds the loop
        watchdog. ``scale`` of the result is ``|out| / |in|``; ``binding``
        names what limited it, and :attr:`reason` says it in words.

        Raises:
            UnsafeCommandError: non-finite or malformed command.
            WatchdogTripped: a stale depth stream or an overrun loop.
        """
        cfg = self.config
        x = check_finite(xi, "body twist")
        self.check_watchdogs()
        lim = limit_body_velocity(x, J_b, cfg)
        target = lim.xi
        bindings = [] if lim.binding == "none" else [lim.binding]
        reasons: list[str] = []
        J = None if J_b is None else np.asarray(J_b, dtype=np.float64)
        if J is not None:
            s_sing, sigma = singularity_scale(J, cfg)
            if s_sing < 1.0:
                target = target * s_sing
                bindings.append("singularity")
                reasons.append(f"near a singularity (sigma_min {sigma:.4f} < {cfg.singular_sigma})")
            if q is not None and self.joint_limits is not None:
                qd = dls_inverse(J, cfg.damping) @ target
                s_j, joint = joint_limit_scale(q, qd, *self.joint_limits, cfg)
                if s_j < 1.0 and joint is not None:
                    target = target * s_j
                    bindings.append("joint_limit")
                    reasons.append(
                        f"joint {joint + 1} near its limit (q = {float(np.asarray(q)[joint]):.4f} rad)"
                    )
        now = self._clock()
        dt = cfg.command_period_s
        if self._previous_t is not None:
            dt = min(max(now - self._previous_t, 0.0), cfg.command_period_s)
        out = rate_limit(target, self.previous, cfg.max_delta(dt))
        if not np.allclose(out, target):
            bindings.append("accel")
        if T_base_flange is not None:
            guarded = check_workspace(T_base_flange, out, cfg.lookahead_s, cfg.workspace, self.points_flange)
            if np.any(out != guarded):
                bindings = ["workspace"]
                reasons.append(f"a guarded point would leave the workspace within {cfg.lookahead_s:.2f} s")
            out = guarded
        self.previous = out
        self._previous_t = now
        self._commanded = True
        self.loop_watchdog.feed()
        self.reason = "; ".join(reasons)
        n_in = float(np.linalg.norm(x))
        scale = float(np.linalg.norm(out)) / n_in if n_in > 0 else 0.0
        qd_out = np.zeros(6) if J is None else dls_inverse(J, cfg.damping) @ out
        return LimitedTwist(out, scale, qd_out, "+".join(bindings) if bindings else "none")

    def reset(self) -> None:
        """Forget the previous command (after a stop the next ramp starts from rest)."""
        self.previous = np.zeros(6)
        self._previous_t = None
        self._commanded = False


# ----- the [safety] table --------------------------------------------------

#: Keys of the ``[safety]`` table (scenario TOML) and of :func:`safety_config`.
SAFETY_KEYS: tuple[str, ...] = (
    "joint_speed_limit",
    "linear_speed_limit",
    "angular_speed_limit",
    "linear_accel_limit",
    "angular_accel_limit",
    "command_rate_hz",
    "watchdog_periods",
    "command_duration_s",
    "workspace_lower",
    "workspace_upper",
    "reach_radius",
    "workspace_lookahead_s",
    "depth_timeout_ms",
    "joint_margin",
    "joint_slow_zone",
    "singular_sigma",
    "reduced_mode",
    "collision_sensitivity",
    "self_collision_detection",
    "tcp_offset",
    "payload_kg",
    "payload_com",
    "fk_tolerance_m",
    "call_timeout_s",
)

_VECTORS = {"workspace_lower": 3, "workspace_upper": 3, "tcp_offset": 6, "payload_com": 3}
_BOOLS = {"reduced_mode", "self_collision_detection"}


def safety_config(
    values: Mapping[str, Any], base: SafetyConfig | None = None, where: str = "safety"
) -> SafetyConfig:
    """A :class:`SafetyConfig`: ``base`` (default the defaults) with ``values`` applied.

    ``values`` uses the keys of :data:`SAFETY_KEYS` (``workspace_lower`` /
    ``workspace_upper`` set the box corners, ``reach_radius`` the sphere);
    a key whose value is ``None`` is ignored, so a source that does not give
    a setting leaves the one below it in place (defaults < scenario < target
    file < CLI flags).

    Raises:
        ValueError: an unknown key, a value of the wrong type or out of range;
            the message names ``where.key`` and what is expected.
    """
    cfg = base if base is not None else SafetyConfig()
    unknown = sorted(set(values) - set(SAFETY_KEYS))
    if unknown:
        raise ValueError(f"{where}: unknown key(s) {unknown}; known keys: {', '.join(SAFETY_KEYS)}")
    fields: dict[str, Any] = {}
    box: dict[str, Any] = {}
    for key, value in values.items():
        if value is None:
            continue
        name = f"{where}.{key}"
        if key in _BOOLS:
            if not isinstance(value, bool | np.bool_):
                raise ValueError(f"{name}: expected true or false, got {value!r}")
            v: Any = bool(value)
        elif key in _VECTORS:
            try:
                arr = np.asarray(value, dtype=np.float64).reshape(-1)
            except (TypeError, ValueError):
                raise ValueError(f"{name}: expected {_VECTORS[key]} numbers, got {value!r}") from None
            if arr.size != _VECTORS[key] or not np.all(np.isfinite(arr)):
                raise ValueError(f"{name}: expected {_VECTORS[key]} finite numbers, got {value!r}")
            v = tuple(float(a) for a in arr)
        elif key == "collision_sensitivity":
            if isinstance(value, bool) or not isinstance(value, int | np.integer) or not 0 <= int(value) <= 5:
                raise ValueError(f"{name}: expected an integer 0-5, got {value!r}")
            v = int(value)
        else:
            if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
                raise ValueError(f"{name}: expected a number, got {value!r}")
            v = float(value)
        if key == "workspace_lower":
            box["lower"] = v
        elif key == "workspace_upper":
            box["upper"] = v
        elif key == "reach_radius":
            box["reach_radius"] = v
        else:
            fields[key] = v
    try:
        if box:
            fields["workspace"] = replace(cfg.workspace, **box)
        return replace(cfg, **fields)
    except ValueError as exc:
        raise ValueError(f"{where}: {exc}") from exc
