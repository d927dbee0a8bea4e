"""``GuardedArm``: the safety layer wrapped around any :class:`Arm`.

Every velocity command goes through :class:`~geoservo.hardware.safety.SafetyMonitor`
(finite check, Cartesian and joint-speed limits, rate limit, workspace box,
watchdogs) before it reaches the arm. A refused command (non-finite, a tripped
watchdog, a failure while sending) stops the arm before the error is raised.
Leaving the ``with`` block in any way, KeyboardInterrupt included, stops the
arm and disconnects it.

In dry-run mode the arm is connected and its state read, but motion commands
are only logged with their safety verdict (logger ``geoservo.hardware.guarded``),
never forwarded, and neither is ``stop()``: nothing was commanded, and a dry
run changes no state of the arm (the xArm backend's own dry run also leaves
the mode, state, errors, TCP offset and payload alone).

A failure while stopping never replaces the error that caused the stop: it
is logged beside it and kept in :attr:`GuardedArm.stop_failures`.

:class:`DecimatedArm` splits the rates: the law reads and commands it at its
own rate, and it talks to the arm controller at ``command_rate_hz``.
"""

from __future__ import annotations

import logging
import sys
import time
from collections import Counter
from collections.abc import Callable
from types import TracebackType

import numpy as np
from numpy.typing import ArrayLike

from geoservo._types import FloatArray
from geoservo.hardware.errors import SafetyError, UnsafeCommandError
from geoservo.hardware.interfaces import Arm, CameraWrapper, DepthCamera, DepthFrame, Device, JointState
from geoservo.hardware.safety import (
    LimitedTwist,
    SafetyConfig,
    SafetyMonitor,
    check_finite,
    clip_torque,
)

log = logging.getLogger(__name__)


class GuardedArm(Device):
    """An :class:`Arm` that enforces :class:`SafetyConfig` on another arm.

    Args:
        arm: the arm to guard (a backend, the simulator, ...).
        config: limits and watchdogs (safe defaults).
        dry_run: connect and read state, but only log motion commands.
        log: logger for commands, refusals and stops.
        jacobian: ``q (n,) rad -> J_b (6, n)`` body Jacobian (n the arm's joints); enables the
            joint-speed limit (without it only the Cartesian limits apply). It is
            evaluated at the latest state read through :meth:`read_joint_state`
            (read once on the first command if none was), so read the state
            through the guard each step.
        forward_kinematics: ``q -> T_base_flange (4, 4)`` (m); enables the
            workspace box.
        clock: monotonic clock of the watchdogs, s.
        points_flange: (k, 3) points in the flange frame that must stay in the
            workspace, m (default the flange origin; live adds the camera). On
            connect the arm's TCP point is added when it has a TCP offset
            (``arm.T_flange_tcp``, the xArm backend's): the controller checks
            its TCP boundary (the same box) there.
        joint_limits: ``(lower, upper)`` (n,) joint limits, rad: enables the
            joint-limit slow-down (with ``jacobian``).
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
        points_flange: ArrayLike | None = None,
        joint_limits: tuple[ArrayLike, ArrayLike] | None = None,
    ) -> None:
        self.arm = arm
        self.config = config if config is not None else SafetyConfig()
        self.dry_run = bool(dry_run)
        self.log = log if log is not None else logging.getLogger(__name__)
        self._jacobian = jacobian
        self._fk = forward_kinematics
        self._clock = clock
        self._points = points_flange
        self._tcp_point: FloatArray | None = None
        self._joint_limits = joint_limits
        self.monitor = self._new_monitor()
        self.drives: frozenset[str] = frozenset(arm.drives)
        self._state: JointState | None = None
        self.last_command: LimitedTwist | None = None
        self.commands_sent = 0
        #: commands the dry run would have sent (twist, binding).
        self.dry_run_log: list[tuple[FloatArray, str]] = []
        #: failures while stopping, logged beside the error that caused the stop.
        self.stop_failures: list[BaseException] = []
        #: how often each limit bound a command ("accel", "workspace", "joint_limit", ...).
        self.limits_hit: Counter[str] = Counter()
        #: the last slow-down reason logged (empty when none).
        self.last_reason = ""
        self._last_reason = ""

    @property
    def points_flange(self) -> FloatArray:
        """(k, 3) the points the workspace check guards, flange frame, m (the TCP point once connected)."""
        pts = np.zeros((1, 3)) if self._points is None else np.asarray(self._points, float).reshape(-1, 3)
        if self._tcp_point is not None:
            pts = np.vstack([pts, self._tcp_point])
        return pts

    def _new_monitor(self) -> SafetyMonitor:
        return SafetyMonitor(
            self.config, self._clock, points_flange=self.points_flange, joint_limits=self._joint_limits
        )

    def _read_tcp_point(self) -> None:
        """The arm's TCP point (``T_flange_tcp``), guarded too: the controller's fence is checked there."""
        T = getattr(self.arm, "T_flange_tcp", None)
        self._tcp_point = None
        if T is None:
            return
        r = np.asarray(T, dtype=np.float64)[:3, 3]
        if r.shape == (3,) and np.all(np.isfinite(r)) and float(np.linalg.norm(r)) > 1e-9:
            self._tcp_point = r.copy()
            self.log.info(
                "workspace: guarding the TCP point %s m too (the controller checks its boundary at the TCP)",
                np.round(r, 4).tolist(),
            )

    # -- connection ------------------------------------------------------------

    def connect(self) -> None:
        """Connect the wrapped arm and reset the safety state."""
        self.arm.connect()
        self._read_tcp_point()
        self.monitor = self._new_monitor()
        c = self.config
        self.log.info(
            "guarded arm connected%s: |v| <= %.3f m/s, |w| <= %.3f rad/s, |qd| <= %.4f rad/s, "
            "|dv/dt| <= %.3f m/s^2, |dw/dt| <= %.3f rad/s^2, commands at %.0f Hz, loop watchdog "
            "%.0f ms, workspace look-ahead %.2f s",
            " (DRY RUN: motion commands are logged, not sent)" if self.dry_run else "",
            c.linear_speed_limit,
            c.angular_speed_limit,
            c.joint_speed_limit,
            c.linear_accel_limit,
            c.angular_accel_limit,
            c.command_rate_hz,
            c.loop_timeout_ms,
            c.lookahead_s,
        )

    def disconnect(self) -> None:
        """Stop the arm (best effort), then disconnect it; raise the first failure."""
        first: BaseException | None = None
        try:
            if not self.dry_run:
                self.arm.stop()
        except BaseException as exc:
            first = exc
            self.log.error("stop before disconnect failed: %s", exc)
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
        self._stop_beside(reason)

    def _stop_beside(self, reason: BaseException) -> None:
        """Stop; a failure is logged beside ``reason`` and kept, never raised in its place."""
        if self.dry_run:
            return
        self.monitor.reset()
        try:
            self.arm.stop()
        except BaseException as exc:
            self.stop_failures.append(exc)
            estop = getattr(self.arm, "emergency_stop", None)
            if callable(estop) and not getattr(self.arm, "estopped", False):
                estop()
            self.log.critical(
                "stopping after %s failed too: %s (%s)",
                reason,
                exc,
                "emergency stop issued" if callable(estop) else "the arm may still be moving",
            )

    def _kinematics(self) -> tuple[FloatArray | None, FloatArray | None, FloatArray | None]:
        if self._jacobian is None and self._fk is None:
            return None, None, None
        state = self._state if self._state is not None else self.read_joint_state()
        J = None if self._jacobian is None else np.asarray(self._jacobian(state.q), float)
        T = None if self._fk is None else np.asarray(self._fk(state.q), float)
        return J, T, np.asarray(state.q, float)

    def send_body_velocity(self, xi: FloatArray) -> None:
        """Limit and send a flange body twist ``(v m/s, w rad/s)``.

        Raises (after stopping the arm):
            UnsafeCommandError: non-finite or malformed twist.
            WatchdogTripped: stale depth stream or overrun loop.
            NotImplementedError: the arm has no velocity drive.
        """
        if "velocity" not in self.drives:
            raise NotImplementedError(f"the guarded arm has no velocity drive (drives={sorted(self.drives)})")
        try:
            x = check_finite(xi, "body twist")
            J, T, q = self._kinematics()
            lim = self.monitor.filter(x, J, T, q)
        except BaseException as exc:
            self._stop_after(exc)
            raise
        self.last_command = lim
        reason = self.monitor.reason
        if lim.binding != "none":
            self.limits_hit.update(lim.binding.split("+"))
        if reason:
            self.last_reason = reason
        if reason != self._last_reason:
            if reason:
                self.log.warning("slowing down: %s", reason)
            else:
                self.log.info("no longer slowed down (was: %s)", self._last_reason)
            self._last_reason = reason
        if lim.binding != "none":
            self.log.debug(
                "command limited (%s): scale %.3f, %s -> %s",
                lim.binding,
                lim.scale,
                np.round(x, 5).tolist(),
                np.round(lim.xi, 5).tolist(),
            )
        if self.dry_run:
            self.dry_run_log.append((lim.xi.copy(), lim.binding))
            self.log.info(
                "dry-run: would send body twist %s (verdict: %s%s)",
                np.round(lim.xi, 6).tolist(),
                "ok" if lim.binding == "none" else f"limited by {lim.binding}",
                f", {reason}" if reason else "",
            )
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
            raise NotImplementedError(f"the guarded arm has no torque drive (drives={sorted(self.drives)})")
        try:
            t = clip_torque(tau, self.config.joint_torque_limit)
            self.monitor.check_watchdogs()
        except BaseException as exc:
            self._stop_after(exc)
            raise
        if self.dry_run:
            self.log.info("dry-run: would send joint torque %s", np.round(t, 4).tolist())
            self.monitor.loop_watchdog.feed()
            return
        try:
            self.arm.send_joint_torque(t)
        except BaseException as exc:
            self._stop_after(exc)
            raise
        self.commands_sent += 1

    def stop(self) -> None:
        """Bring the arm to rest now and reset the rate limiter (nothing is sent in a dry run).

        Called while an exception is being handled (the servo loop's
        ``except: arm.stop(); raise``), a failure to stop is logged beside
        that exception and kept in :attr:`stop_failures` instead of replacing it.
        """
        handling = sys.exc_info()[1]
        if handling is not None:
            self._stop_beside(handling)
            return
        self.monitor.reset()
        if not self.dry_run:
            self.arm.stop()


class DecimatedArm(Device):
    """Talks to the arm controller at ``rate_hz`` while the law runs at its own rate.

    The servo loop reads the state and sends a command every law step (e.g.
    250 Hz); this wrapper reads the arm once per period of ``rate_hz`` (e.g.
    100 Hz, what the xArm controller sustains) and forwards the latest
    command once per period, in the law step after the read, so that no law
    step waits for two blocking requests (at a command rate as fast as the
    law, both go in the same step). Between two reads the state is
    predicted from the last one, ``q + qd (t - t_read)``, so the law's own
    reference model (velocity drive) keeps integrating at the law rate.
    ``stop`` and torque commands are always forwarded.

    Args:
        arm: the arm (normally a :class:`GuardedArm`).
        rate_hz: reads and commands per second towards the controller.
        clock: the loop's clock, s.
    """

    def __init__(self, arm: Arm, rate_hz: float, clock: Callable[[], float] = time.monotonic) -> None:
        if not (np.isfinite(rate_hz) and rate_hz > 0):
            raise ValueError(f"safety.command_rate_hz must be positive, got {rate_hz}")
        self.arm = arm
        self.period = 1.0 / float(rate_hz)
        self.drives: frozenset[str] = frozenset(arm.drives)
        self._clock = clock
        self._next: float | None = None
        self._read_this_step = False
        self._send_pending = False
        self._state: JointState | None = None
        self._t_read = 0.0
        self.reads = 0
        self.sends = 0

    def connect(self) -> None:
        self.arm.connect()

    def disconnect(self) -> None:
        self.arm.disconnect()

    def read_joint_state(self) -> JointState:
        """The arm's state when a controller period is due, else the predicted one."""
        now = self._clock()
        if self._state is None or self._next is None or now >= self._next - 1e-9:
            self._state = self.arm.read_joint_state()
            self._t_read = now
            self.reads += 1
            # a read while the last period's command is still unsent (the command
            # rate is as fast as the law): send in this step, not the next
            self._read_this_step = not self._send_pending
            self._send_pending = True
            if self._next is None or now - self._next > self.period:
                self._next = now + self.period  # late: restart the schedule
            else:
                self._next += self.period
            return self._state
        s = self._state
        return JointState(t=s.t + (now - self._t_read), q=s.q + s.qd * (now - self._t_read), qd=s.qd)

    def send_body_velocity(self, xi: FloatArray) -> None:
        """Forward the twist once per controller period, in the law step after the read."""
        if self._read_this_step:
            self._read_this_step = False
            return
        if self._send_pending:
            self._send_pending = False
            self.arm.send_body_velocity(xi)
            self.sends += 1

    def send_joint_torque(self, tau: FloatArray) -> None:
        self.arm.send_joint_torque(tau)

    def stop(self) -> None:
        self.arm.stop()


#: Largest angle (rad) between the model's TCP orientation and the controller's at the startup check.
STARTUP_TOLERANCE_RAD = 0.02


def rotation_gap(T_a: ArrayLike, T_b: ArrayLike) -> float:
    """The angle (rad) of the rotation between the orientations of two (4, 4) poses."""
    Ra = np.asarray(T_a, dtype=np.float64)[:3, :3]
    Rb = np.asarray(T_b, dtype=np.float64)[:3, :3]
    c = (float(np.trace(Ra.T @ Rb)) - 1.0) / 2.0
    return float(np.arccos(np.clip(c, -1.0, 1.0)))


def check_startup_pose(
    T_base_tcp_model: ArrayLike,
    T_base_tcp_controller: ArrayLike,
    tolerance_m: float,
    tolerance_rad: float = STARTUP_TOLERANCE_RAD,
) -> float:
    """Compare the model's TCP pose with the controller's (position, orientation); return the position gap, m.

    The orientation counts: a TCP offset that only rotates the tool leaves
    the positions equal, and a wrong one sends every twist in a wrong frame.

    Raises:
        SafetyError: the positions differ by more than ``tolerance_m`` or the
            orientations by more than ``tolerance_rad`` (the model, the TCP
            offset or the joint zero does not match the arm).
    """
    a = np.asarray(T_base_tcp_model, dtype=np.float64)
    b = np.asarray(T_base_tcp_controller, dtype=np.float64)
    gap = float(np.linalg.norm(a[:3, 3] - b[:3, 3]))
    if not gap <= tolerance_m:
        raise SafetyError(
            f"startup check: the model's forward kinematics puts the TCP {1e3 * gap:.1f} mm from where "
            f"the controller reports it (get_position), limit {1e3 * tolerance_m:.1f} mm "
            "(safety.fk_tolerance_m); check the TCP offset (safety.tcp_offset) and the arm model"
        )
    angle = rotation_gap(a, b)
    if not angle <= tolerance_rad:
        raise SafetyError(
            f"startup check: the model's TCP orientation is {np.degrees(angle):.2f} deg from the "
            f"controller's (get_position), limit {np.degrees(tolerance_rad):.2f} deg; check the TCP "
            "offset's roll, pitch, yaw (safety.tcp_offset, or the controller's own) and the arm model"
        )
    return gap


class GuardedCamera(CameraWrapper):
    """A :class:`DepthCamera` that feeds a :class:`GuardedArm`'s depth watchdog.

    Every :meth:`read_depth` passes the frame to ``guard.feed_depth`` and then
    checks the watchdogs (stopping the arm and raising
    :class:`~geoservo.hardware.errors.WatchdogTripped` if one expired), so the
    servo loop itself needs no change. The last frame read is kept in
    :attr:`last_frame` (with ``guard=None`` that is all it does: an unguarded run
    that records its frames).
    """

    def __init__(self, camera: DepthCamera, guard: GuardedArm | None = None) -> None:
        super().__init__(camera)
        self.guard = guard
        self.last_frame: DepthFrame | None = None
        self.frames_read = 0

    def read_depth(self) -> DepthFrame:
        """Read a frame, feed the depth watchdog, check the watchdogs."""
        frame = self.camera.read_depth()
        if self.guard is not None:
            self.guard.feed_depth(frame)
            self.guard.check_watchdogs()
        self.last_frame = frame
        self.frames_read += 1
        return frame


__all__ = [
    "STARTUP_TOLERANCE_RAD",
    "DecimatedArm",
    "GuardedArm",
    "GuardedCamera",
    "UnsafeCommandError",
    "check_startup_pose",
    "rotation_gap",
]
