"""Pure safety layer between the controller and a real arm.

Every function here is a pure function of its arguments (the watchdogs read an
injectable clock), so it is tested without hardware. Units: m, m/s, rad, rad/s,
seconds unless a name ends in ``_ms``. Twists are flange-frame (body) twists
``(v, w)`` as in :mod:`geoservo.hardware.interfaces`.

The order :meth:`SafetyMonitor.filter` applies them in, and why:

1. :func:`check_finite`: a NaN/inf command is refused outright (raises).
2. :func:`limit_body_velocity`: scale the whole twist (direction kept) so that
   ``|v|``, ``|w|`` and every joint speed ``qd = J_b^+ xi`` are within limits.
3. :func:`rate_limit`: move from the previous command towards the limited one
   by at most ``max_delta``. Both end points satisfy the (convex) limits of
   step 2, so every point between them does too.
4. :func:`check_workspace`: zero any motion whose flange origin would leave the
   workspace box within the look-ahead time (motion back into it is allowed).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from math import pi
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from geoservo.hardware.errors import UnsafeCommandError, WatchdogTripped

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class WorkspaceBox:
    """Axis-aligned box in the robot base frame that the flange origin must stay in.

    Attributes:
        lower: (x, y, z) lower corner, m.
        upper: (x, y, z) upper corner, m.
    """

    lower: tuple[float, float, float] = (-0.8, -0.8, -0.2)
    upper: tuple[float, float, float] = (0.8, 0.8, 0.9)

    def __post_init__(self) -> None:
        lo, hi = np.asarray(self.lower, float), np.asarray(self.upper, float)
        if lo.shape != (3,) or hi.shape != (3,) or not np.all(lo < hi):
            raise ValueError(
                f"workspace box needs lower < upper on every axis (3 values each, m), "
                f"got lower={self.lower}, upper={self.upper}"
            )

    def distance(self, p: ArrayLike) -> float:
        """Euclidean distance (m) from point ``p`` (3,) to the box; 0 inside it."""
        q = np.asarray(p, dtype=np.float64).reshape(3)
        lo, hi = np.asarray(self.lower), np.asarray(self.upper)
        out = np.maximum(lo - q, 0.0) + np.maximum(q - hi, 0.0)
        return float(np.linalg.norm(out))

    def contains(self, p: ArrayLike) -> bool:
        """Whether point ``p`` (3,) (m, base frame) is inside the box (boundary included)."""
        return self.distance(p) == 0.0


@dataclass(frozen=True)
class SafetyConfig:
    """Limits and watchdog settings of the safety layer (safe defaults).

    Attributes:
        joint_speed_limit: per-joint speed limit, rad/s (the authors' pi/20).
        linear_speed_limit: limit on the flange linear speed ``|v|``, m/s.
        angular_speed_limit: limit on the flange angular speed ``|w|``, rad/s.
        workspace: box in the base frame the flange origin must stay in.
        workspace_lookahead_s: the workspace check extrapolates the motion this
            far ahead, s (a velocity command persists until the next one).
        max_linear_delta: largest change of ``v`` between two commands, m/s per step.
        max_angular_delta: largest change of ``w`` between two commands, rad/s per step.
        depth_timeout_ms: largest age of the latest depth frame, ms.
        loop_period_ms: nominal period between two commands, ms.
        max_overrun_ms: how far past ``loop_period_ms`` a command may come, ms.
        damping: damping ``lambda`` of the least-squares inverse used to estimate
            joint speeds, ``qd = J^T (J J^T + lambda^2 I)^-1 xi`` (units of ``J``).
            Small on purpose: damping underestimates joint speeds by
            ``lambda^2 / sigma^2`` along a singular value ``sigma``, so a large
            value would let fast joint motion through near singularities; it
            only keeps the inverse finite at an exact singularity.
        joint_torque_limit: per-joint torque clip for torque-driven arms, N m
            (``None``: only finiteness is checked).
    """

    joint_speed_limit: float = pi / 20
    linear_speed_limit: float = 0.05
    angular_speed_limit: float = 0.2
    workspace: WorkspaceBox = field(default_factory=WorkspaceBox)
    workspace_lookahead_s: float = 0.1
    max_linear_delta: float = 0.01
    max_angular_delta: float = 0.05
    depth_timeout_ms: float = 500.0
    loop_period_ms: float = 100.0
    max_overrun_ms: float = 400.0
    damping: float = 1e-4
    joint_torque_limit: float | None = None

    def __post_init__(self) -> None:
        positive = {
            "joint_speed_limit": self.joint_speed_limit,
            "linear_speed_limit": self.linear_speed_limit,
            "angular_speed_limit": self.angular_speed_limit,
            "max_linear_delta": self.max_linear_delta,
            "max_angular_delta": self.max_angular_delta,
            "depth_timeout_ms": self.depth_timeout_ms,
            "loop_period_ms": self.loop_period_ms,
        }
        for name, value in positive.items():
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"safety.{name} must be a positive finite number, got {value}")
        nonneg = {
            "workspace_lookahead_s": self.workspace_lookahead_s,
            "max_overrun_ms": self.max_overrun_ms,
            "damping": self.damping,
        }
        for name, value in nonneg.items():
            if not (np.isfinite(value) and value >= 0):
                raise ValueError(f"safety.{name} must be >= 0 and finite, got {value}")
        if self.joint_torque_limit is not None and not self.joint_torque_limit > 0:
            raise ValueError(
                f"safety.joint_torque_limit must be positive or None, got {self.joint_torque_limit}"
            )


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


def rate_limit(
    xi: ArrayLike, xi_prev: ArrayLike, max_delta: float | tuple[float, float]
) -> FloatArray:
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
    T_base_flange: ArrayLike, xi: ArrayLike, dt: float, box: WorkspaceBox
) -> FloatArray:
    """Zero a twist whose motion would take the flange out of the workspace box.

    The flange origin ``p`` (base frame, m) is moved ahead by ``R v dt``
    (``R`` the flange rotation, ``v`` the body linear velocity, ``dt`` s). If
    the predicted point is outside the box and not closer to it than ``p``
    is, the twist is refused (zeros are returned). Motion that stays inside,
    or that brings an outside flange back towards the box, is returned
    unchanged. Only the flange origin is checked, not the tool or the links.
    """
    T = np.asarray(T_base_flange, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise UnsafeCommandError(f"flange pose must be a finite 4x4 matrix, got shape {T.shape}")
    x = check_finite(xi, "body twist")
    p = T[:3, 3]
    p_next = p + T[:3, :3] @ x[:3] * float(dt)
    d_next = box.distance(p_next)
    if d_next > 0.0 and d_next >= box.distance(p):
        return np.zeros(6)
    return x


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
                f"{self.name} tripped: {what} {age:.0f} ms ago, limit {self.timeout_ms:.0f} ms"
            )


class SafetyMonitor:
    """Stateful wrapper of the safety functions for one control loop.

    Holds the previous command (for :func:`rate_limit`), a depth-frame
    watchdog (armed by the first :meth:`feed_depth`, so a loop without a
    camera is not tripped by it) and a loop-period watchdog (armed by the
    first command).
    """

    def __init__(self, config: SafetyConfig, clock: Callable[[], float] = time.monotonic) -> None:
        self.config = config
        self._clock = clock
        self.previous = np.zeros(6)
        self.depth_watchdog = Watchdog(config.depth_timeout_ms, clock, name="depth watchdog")
        self.loop_watchdog = Watchdog(
            config.loop_period_ms + config.max_overrun_ms, clock, name="loop-period watchdog"
        )
        self._commanded = False
        self._last_depth_index: int | None = None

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
    ) -> LimitedTwist:
        """Apply the full chain (finite, limits, rate limit, workspace) to one command.

        Checks the watchdogs first, records the result as the previous
        command and feeds the loop watchdog. ``scale`` of the result is
        ``|out| / |in|`` (0 for a refused or zero command).

        Raises:
            UnsafeCommandError: non-finite or malformed command.
            WatchdogTripped: a stale depth stream or an overrun loop.
        """
        cfg = self.config
        x = check_finite(xi, "body twist")
        self.check_watchdogs()
        lim = limit_body_velocity(x, J_b, cfg)
        out = rate_limit(lim.xi, self.previous, (cfg.max_linear_delta, cfg.max_angular_delta))
        binding = lim.binding
        if not np.allclose(out, lim.xi):
            binding = "rate" if binding == "none" else binding + "+rate"
        if T_base_flange is not None:
            guarded = check_workspace(T_base_flange, out, cfg.workspace_lookahead_s, cfg.workspace)
            if np.any(out != guarded):
                binding = "workspace"
            out = guarded
        self.previous = out
        self._commanded = True
        self.loop_watchdog.feed()
        n_in = float(np.linalg.norm(x))
        scale = float(np.linalg.norm(out)) / n_in if n_in > 0 else 0.0
        qd = np.zeros(6) if J_b is None else dls_inverse(J_b, cfg.damping) @ out
        return LimitedTwist(out, scale, qd, binding)

    def reset(self) -> None:
        """Forget the previous command (after a stop the next ramp starts from rest)."""
        self.previous = np.zeros(6)
        self._commanded = False
