"""``GuardedArm``: the safety layer wrapped around any :class:`Arm`.

Every velocity command goes through :class:`~geoservo.hardware.safety.SafetyMonitor`
(finite check, Cartesian and joint-speed limits, rate limit, workspace box,
watchdogs) before it reaches the arm. A refused command (non-finite, a tripped
watchdog, a failure while sending) stops the arm before the error is raised.
Leaving the ``with`` block in any way, KeyboardInterrupt included, stops the
arm and disconnects it.

In dry-run mode the arm is connected and its state read, but motion commands
are only logged (logger ``geoservo.hardware.guarded``), never forwarded;
``stop()`` is still forwarded, since it only brings the arm to rest.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from types import TracebackType

import numpy as np
from numpy.typing import NDArray

from geoservo.hardware.errors import SafetyError, UnsafeCommandError
from geoservo.hardware.interfaces import Arm, DepthFrame, Device, JointState
from geoservo.hardware.safety import (
    LimitedTwist,
    SafetyConfig,
    SafetyMonitor,
    check_finite,
    clip_torque,
)

FloatArray = NDArray[np.float64]

_LOG = logging.getLogger(__name__)


class GuardedArm(Device):
    """An :class:`Arm` that enforces :class:`SafetyConfig` on another arm.

    Args:
        arm: the arm to guard (a backend, the simulator, ...).
        config: limits and watchdogs (safe defaults).
        dry_run: connect and read state, but only log motion commands.
        log: logger for commands, refusals and stops.
        jacobian: ``q (6,) rad -> J_b (6, 6)`` body Jacobian; enables the
            joint-speed limit (without it only the Cartesian limits apply). It is
            evaluated at the latest state read through :meth:`read_joint_state`
            (read once on the first command if none was), so read the state
            through the guard each step.
        forward_kinematics: ``q -> T_base_flange (4, 4)`` (m); enables the
            workspace box.
        clock: monotonic clock of the watchdogs, s.
    """

    def __init__(
        self,
        arm: Arm,
        config: SafetyConfig | None = None,
        dry_run: bool = False,
        log: logging.Logger | None = None,
        *,
        jacobian: Callable[[FloatArray], FloatArray] | None = None,
        forward_kinematics: Callable[[FloatArray], FloatArray] | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.arm = arm
        self.config = config if config is not None else SafetyConfig()
        self.dry_run = bool(dry_run)
        self.log = log if log is not None else _LOG
        self._jacobian = jacobian
        self._fk = forward_kinematics
        self._clock = clock
        self.monitor = SafetyMonitor(self.config, clock)
        self.drives: frozenset[str] = frozenset(arm.drives)
        self._state: JointState | None = None
        self.last_command: LimitedTwist | None = None
        self.commands_sent = 0

    # -- connection ------------------------------------------------------------

    def connect(self) -> None:
        """Connect the wrapped arm and reset the safety state."""
        self.arm.connect()
        self.monitor = SafetyMonitor(self.config, self._clock)
        self.log.info(
            "guarded arm connected%s: |v| <= %.3f m/s, |w| <= %.3f rad/s, |qd| <= %.4f rad/s",
            " (DRY RUN: motion commands are logged, not sent)" if self.dry_run else "",
            self.config.linear_speed_limit,
            self.config.angular_speed_limit,
            self.config.joint_speed_limit,
        )

    def disconnect(self) -> None:
        """Stop the arm (best effort), then disconnect it; raise the first failure."""
        first: BaseException | None = None
        try:
            self.arm.stop()
        except BaseException as exc:
            first = exc
            self.log.error("stop before disconnect failed: %r", exc)
        try:
            self.arm.disconnect()
        except BaseException as exc:
            self.log.error("disconnect failed: %r", exc)
            if first is None:
                first = exc
        self.monitor.reset()
        if first is not None:
            raise first

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if exc is not None:
            self.log.warning("leaving the guarded block on %s: stopping the arm", exc_type)
        try:
            self.disconnect()
        except BaseException:
            if exc is None:
                raise
            self.log.exception("stop/disconnect failed while handling %r", exc)

    # -- state -----------------------------------------------------------------

    def read_joint_state(self) -> JointState:
        """Read the wrapped arm's joint state (also used for the Jacobian / workspace)."""
        self._state = self.arm.read_joint_state()
        return self._state

    def feed_depth(self, frame: DepthFrame | None = None) -> None:
        """Tell the depth watchdog a frame arrived (a repeated ``index`` does not count).

        The first call arms the watchdog: from then on a command is refused
        (and the arm stopped) if no new frame came within ``depth_timeout_ms``.
        """
        self.monitor.feed_depth(None if frame is None else frame.index)

    def check_watchdogs(self) -> None:
        """Stop the arm and raise :class:`WatchdogTripped` if a watchdog expired."""
        try:
            self.monitor.check_watchdogs()
        except SafetyError as exc:
            self._stop_after(exc)
            raise

    # -- commands --------------------------------------------------------------

    def _stop_after(self, reason: BaseException) -> None:
        self.log.error("stopping the arm: %s", reason)
        try:
            self.stop()
        except BaseException as exc:
            self.log.critical("stop after %r failed: %r; the arm may be moving", reason, exc)

    def _kinematics(self) -> tuple[FloatArray | None, FloatArray | None]:
        if self._jacobian is None and self._fk is None:
            return None, None
        state = self._state if self._state is not None else self.read_joint_state()
        J = None if self._jacobian is None else np.asarray(self._jacobian(state.q), float)
        T = None if self._fk is None else np.asarray(self._fk(state.q), float)
        return J, T

    def send_body_velocity(self, xi: FloatArray) -> None:
        """Limit and send a flange body twist ``(v m/s, w rad/s)``.

        Raises (after stopping the arm):
            UnsafeCommandError: non-finite or malformed twist.
            WatchdogTripped: stale depth stream or overrun loop.
            NotImplementedError: the arm has no velocity drive.
        """
        if "velocity" not in self.drives:
            raise NotImplementedError(
                f"the guarded arm has no velocity drive (drives={sorted(self.drives)})"
            )
        try:
            x = check_finite(xi, "body twist")
            J, T = self._kinematics()
            lim = self.monitor.filter(x, J, T)
        except BaseException as exc:
            self._stop_after(exc)
            raise
        self.last_command = lim
        if lim.binding != "none":
            self.log.debug(
                "command limited (%s): scale %.3f, %s -> %s",
                lim.binding,
                lim.scale,
                np.round(x, 5).tolist(),
                np.round(lim.xi, 5).tolist(),
            )
        if self.dry_run:
            self.log.info("dry-run: would send body twist %s", np.round(lim.xi, 6).tolist())
            return
        try:
            self.arm.send_body_velocity(lim.xi)
        except BaseException as exc:
            self._stop_after(exc)
            raise
        self.commands_sent += 1

    def send_joint_torque(self, tau: FloatArray) -> None:
        """Check (finite), clip to ``joint_torque_limit`` N m and send joint torques."""
        if "torque" not in self.drives:
            raise NotImplementedError(
                f"the guarded arm has no torque drive (drives={sorted(self.drives)})"
            )
        try:
            t = clip_torque(tau, self.config.joint_torque_limit)
            self.monitor.check_watchdogs()
        except BaseException as exc:
            self._stop_after(exc)
            raise
        if self.dry_run:
            self.log.info("dry-run: would send joint torque %s", np.round(t, 4).tolist())
            return
        try:
            self.arm.send_joint_torque(t)
        except BaseException as exc:
            self._stop_after(exc)
            raise
        self.commands_sent += 1

    def stop(self) -> None:
        """Bring the arm to rest now (forwarded even in dry-run) and reset the rate limiter."""
        self.monitor.reset()
        self.arm.stop()


__all__ = ["GuardedArm", "UnsafeCommandError"]
