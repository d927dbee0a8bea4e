"""UFactory xArm backend: Cartesian velocity mode through ``xarm-python-sdk``.

This is how the paper's hardware ran: the controller's flange body twist is
sent with ``vc_set_cartesian_velocity(..., is_tool_coord=True)`` in mode 5
(Cartesian velocity control). Units at this boundary, as the SDK takes them:

- linear speeds in **mm/s** (geoservo uses m/s: the backend multiplies by 1000),
- angular speeds in rad/s (``is_radian=True``),
- TCP load centre of gravity in **mm** (geoservo uses m),
- joint angles / speeds read back in rad, rad/s (``is_radian=True``).

Every SDK call's return code is checked; a non-zero code becomes an
:class:`~geoservo.hardware.errors.XArmError` that names the call, the code, the
controller's ``error_code`` / ``warn_code`` and a hint. The SDK is imported
lazily: without the ``xarm`` extra, constructing the backend raises
:class:`~geoservo.hardware.errors.MissingExtraError`.

The backend saturates each twist to its own linear / angular limits as a last
line of defence; the full safety layer (joint-speed limits through the body
Jacobian, rate limits, workspace, watchdogs) is
:class:`geoservo.hardware.guarded.GuardedArm`.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from math import pi
from types import TracebackType
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from geoservo.hardware.errors import UnsafeCommandError, XArmError, require_extra
from geoservo.hardware.interfaces import Device, JointState
from geoservo.hardware.safety import SafetyConfig, check_finite

FloatArray = NDArray[np.float64]

logger = logging.getLogger(__name__)

#: SDK mode number of Cartesian velocity control.
MODE_CARTESIAN_VELOCITY = 5
#: SDK mode number of position control.
MODE_POSITION = 0
#: SDK state number "ready to move" (``set_state(0)``).
STATE_READY = 0
#: SDK state number "stop" (``set_state(4)``), used as a fallback stop.
STATE_STOP = 4

#: Meaning of the SDK's API return codes (xarm_api_code.md, "API Code").
API_CODES: dict[int, str] = {
    -9: "emergency stop",
    -8: "out of range",
    -7: "joint angle limit",
    -6: "cartesian position limit",
    -4: "command does not exist",
    -2: "xArm is not ready (motion not enabled or state not set)",
    -1: "xArm is disconnected or not connected",
    1: "there are controller errors that have not been cleared",
    2: "there are controller warnings that have not been cleared",
    3: "response timeout",
    4: "tcp reply length error",
    5: "tcp reply number error",
    6: "tcp protocol flag error",
    7: "tcp reply command does not match the sent command",
    8: "send command error (network)",
    9: "state is not ready to move",
    10: "the result is invalid",
    11: "other error",
    12: "parameter error",
    51: "mode is not correct",
}

#: Meaning of common controller error codes (xarm_api_code.md, "Controller Error Code").
CONTROLLER_ERRORS: dict[int, str] = {
    1: "emergency stop button pushed",
    2: "emergency IO of the control box triggered",
    3: "emergency stop of the three-state switch pressed",
    10: "servo motor error",
    11: "servo motor 1 error",
    12: "servo motor 2 error",
    13: "servo motor 3 error",
    14: "servo motor 4 error",
    15: "servo motor 5 error",
    16: "servo motor 6 error",
    21: "kinematic error",
    22: "self-collision error",
    23: "joint angle exceeds limit",
    24: "speed exceeds limit",
    25: "planning error",
    30: "feedback speed exceeds limit",
    31: "collision caused abnormal current",
    35: "safety boundary limit",
    38: "abnormal joint angle",
    40: "no IK solution",
}

_HINTS: dict[int, str] = {
    -9: "release the emergency stop, then reconnect (clean_error, motion_enable, set_state(0))",
    -2: "the arm is not enabled: reconnect so that motion_enable(True) and set_state(0) run",
    -1: "check the IP address, the network cable and that the control box is powered on",
    1: "fix the cause named by error_code, then reconnect (connect() clears errors)",
    2: "read warn_code; connect() clears warnings",
    3: "the controller did not answer in time: check the network link",
    8: "network send failed: check the link to the control box",
    9: "the arm is not in the motion state: call connect() (set_state(0)) and check error_code",
    12: "a parameter was rejected: check units (linear mm/s, angular rad/s) and limits",
    51: "the arm is not in Cartesian velocity mode 5: call connect() again",
}

_CONTROLLER_HINTS: dict[int, str] = {
    1: "release the emergency stop button",
    2: "check the control box emergency IO",
    22: "self-collision: jog the arm away in manual mode",
    23: "a joint is at its limit: move it back in manual mode",
    24: "lower the commanded speed (SafetyConfig / XArmConfig limits)",
    31: "a collision was detected: clear the obstacle and check the TCP load",
    35: "the safety boundary was hit: move back inside the fence",
}


def _to_int(value: Any) -> int | None:
    try:
        return int(value)
    except (TypeError, ValueError):
        return None


def hint_for(code: int | None, error_code: int | None = None) -> str:
    """A one-line hint for an SDK API ``code`` and a controller ``error_code``."""
    parts = []
    if code is not None:
        meaning = API_CODES.get(code)
        if meaning:
            parts.append(f"code {code}: {meaning}")
        if code in _HINTS:
            parts.append(_HINTS[code])
    if error_code:
        meaning = CONTROLLER_ERRORS.get(error_code, "see xarm_api_code.md, Controller Error Code")
        parts.append(f"controller error {error_code}: {meaning}")
        if error_code in _CONTROLLER_HINTS:
            parts.append(_CONTROLLER_HINTS[error_code])
    return "; ".join(parts)


@dataclass(frozen=True)
class XArmConfig:
    """Connection and limits of an xArm in Cartesian velocity mode.

    Attributes:
        ip: IP address of the control box, e.g. ``"192.168.1.185"``.
        tcp_load_kg: payload at the flange, kg (the paper's camera mount: 0.028).
        tcp_load_com: payload centre of mass in the flange frame, m (sent in mm).
        tcp_offset: tool-frame offset ``(x, y, z m, roll, pitch, yaw rad)`` set on
            connect. The default zero makes the SDK's tool frame the flange frame,
            which is what geoservo's body twists are expressed in; ``None`` leaves
            the controller's setting alone (then the twists are in that TCP frame).
        joint_speed_limit: per-joint speed limit, rad/s (the authors' pi/20); the
            backend has no kinematic model, so it is enforced by the safety layer:
            pass :meth:`safety_config` to :class:`~geoservo.hardware.guarded.GuardedArm`.
        linear_speed_limit: the backend saturates ``|v|`` to this, m/s.
        angular_speed_limit: the backend saturates ``|w|`` to this, rad/s.
        command_duration_s: the SDK's ``duration`` of each velocity command, s:
            the controller itself sets the speed to zero if no new command
            arrives within it (firmware >= 1.8.0). ``0`` disables that.
        settle_s: pause after enabling and switching modes, s (the SDK examples wait).
        use_joint_states: read state with ``get_joint_states`` (firmware >= 1.9.0);
            ``False``: ``get_servo_angle`` plus ``realtime_joint_speeds``.
    """

    ip: str
    tcp_load_kg: float = 0.028
    tcp_load_com: tuple[float, float, float] = (0.0, 0.0, 0.0)
    tcp_offset: tuple[float, float, float, float, float, float] | None = (0.0,) * 6
    joint_speed_limit: float = pi / 20
    linear_speed_limit: float = 0.05
    angular_speed_limit: float = 0.2
    command_duration_s: float = 0.5
    settle_s: float = 0.5
    use_joint_states: bool = True

    def __post_init__(self) -> None:
        if not isinstance(self.ip, str) or not self.ip:
            raise ValueError("xarm.ip must be a non-empty string such as '192.168.1.185'")
        for name in ("joint_speed_limit", "linear_speed_limit", "angular_speed_limit"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"xarm.{name} must be positive and finite, got {value}")
        if self.linear_speed_limit > 1.0:
            raise ValueError(
                f"xarm.linear_speed_limit is in m/s; {self.linear_speed_limit} looks like mm/s"
            )
        if not (self.tcp_load_kg >= 0):
            raise ValueError(f"xarm.tcp_load_kg must be >= 0, got {self.tcp_load_kg}")
        if len(self.tcp_load_com) != 3:
            raise ValueError(f"xarm.tcp_load_com needs 3 values (m), got {self.tcp_load_com}")
        if self.tcp_offset is not None and len(self.tcp_offset) != 6:
            raise ValueError(f"xarm.tcp_offset needs 6 values, got {self.tcp_offset}")
        if not (self.command_duration_s >= 0):
            raise ValueError(f"xarm.command_duration_s must be >= 0, got {self.command_duration_s}")

    def safety_config(self, **overrides: Any) -> SafetyConfig:
        """A :class:`SafetyConfig` with this arm's joint / linear / angular speed limits.

        ``overrides`` are further :class:`SafetyConfig` fields (workspace, watchdogs, ...).
        """
        fields: dict[str, Any] = {
            "joint_speed_limit": self.joint_speed_limit,
            "linear_speed_limit": self.linear_speed_limit,
            "angular_speed_limit": self.angular_speed_limit,
        }
        fields.update(overrides)
        return SafetyConfig(**fields)


def _default_api_factory() -> Callable[..., Any]:
    module = require_extra("xarm.wrapper", "the xArm backend", "xarm")
    factory: Callable[..., Any] = module.XArmAPI
    return factory


def twist_to_sdk_speeds(xi: ArrayLike) -> list[float]:
    """Convert a body twist ``(v m/s, w rad/s)`` to the SDK's ``[mm/s x3, rad/s x3]``."""
    x = np.asarray(xi, dtype=np.float64).reshape(6)
    return [float(c) for c in np.concatenate([x[:3] * 1000.0, x[3:]])]


class XArmBackend(Device):
    """An :class:`~geoservo.hardware.interfaces.Arm` on a UFactory xArm (velocity drive).

    Args:
        config: connection and limits.
        api_factory: callable ``(ip, is_radian=True) -> XArmAPI``; default the
            SDK's ``xarm.wrapper.XArmAPI`` (imported here: raises
            :class:`MissingExtraError` without the ``xarm`` extra). Tests pass a fake.
        clock: clock for :attr:`JointState.t`, s (default ``time.monotonic``).
        sleep: sleep function used for ``settle_s`` (injectable for tests).
    """

    drives: frozenset[str] = frozenset({"velocity"})

    def __init__(
        self,
        config: XArmConfig,
        api_factory: Callable[..., Any] | None = None,
        *,
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        self.config = config
        self._factory = api_factory if api_factory is not None else _default_api_factory()
        self._clock = clock
        self._sleep = sleep
        self._api: Any = None
        self._ready = False

    # -- helpers -----------------------------------------------------------

    @property
    def api(self) -> Any:
        """The SDK object (``XArmAPI``) of the open connection."""
        if self._api is None:
            raise XArmError("api", None, hint="call connect() first (or use `with backend:`)")
        return self._api

    @property
    def connected(self) -> bool:
        """Whether the SDK reports an open connection."""
        return self._api is not None and bool(getattr(self._api, "connected", False))

    def _codes(self) -> tuple[int | None, int | None]:
        api = self._api
        if api is None:
            return None, None
        try:
            return _to_int(api.error_code), _to_int(api.warn_code)
        except Exception:  # the SDK may itself fail to read them
            return None, None

    def _error(self, call: str, code: int | None, detail: str = "") -> XArmError:
        err, warn = self._codes()
        return XArmError(call, code, err, warn, hint_for(code, err), detail)

    def _check(self, call: str, ret: Any) -> Any:
        """Check an SDK return: an int code, or a ``(code, value)`` tuple; return the value."""
        if isinstance(ret, tuple | list) and len(ret) == 2:
            code, value = ret
        else:
            code, value = ret, None
        icode = _to_int(code)
        if icode is None:
            raise self._error(call, None, f"unexpected return {ret!r}")
        if icode != 0:
            raise self._error(call, icode)
        return value

    def _call(self, call: str, fn: Callable[..., Any], *args: Any, **kwargs: Any) -> Any:
        try:
            ret = fn(*args, **kwargs)
        except XArmError:
            raise
        except Exception as exc:
            raise self._error(call, None, f"the SDK raised {type(exc).__name__}: {exc}") from exc
        return self._check(call, ret)

    # -- Arm interface ---------------------------------------------------------

    def connect(self) -> None:
        """Connect by IP and prepare Cartesian velocity mode.

        Sequence: ``XArmAPI(ip, is_radian=True)``, ``clean_warn()``,
        ``clean_error()``, ``motion_enable(True)``, ``set_mode(0)``,
        ``set_state(0)``, ``set_tcp_offset`` (if configured), ``set_tcp_load``,
        ``set_mode(5)``, ``set_state(0)``. Every code is checked.
        """
        if self._api is not None:
            return
        cfg = self.config
        try:
            api = self._factory(cfg.ip, is_radian=True)
        except Exception as exc:
            raise XArmError(
                f"XArmAPI({cfg.ip!r})",
                None,
                hint=_HINTS[-1],
                detail=f"{type(exc).__name__}: {exc}",
            ) from exc
        self._api = api
        try:
            if not bool(getattr(api, "connected", False)):
                raise self._error(f"XArmAPI({cfg.ip!r})", -1, "not connected after construction")
            self._call("clean_warn()", api.clean_warn)
            self._call("clean_error()", api.clean_error)
            self._call("motion_enable(True)", api.motion_enable, enable=True)
            self._call("set_mode(0)", api.set_mode, MODE_POSITION)
            self._call("set_state(0)", api.set_state, state=STATE_READY)
            self._sleep(cfg.settle_s)
            if cfg.tcp_offset is not None:
                off = cfg.tcp_offset
                offset = [off[0] * 1000.0, off[1] * 1000.0, off[2] * 1000.0, *off[3:]]
                self._call("set_tcp_offset", api.set_tcp_offset, offset, is_radian=True, wait=True)
            com_mm = [c * 1000.0 for c in cfg.tcp_load_com]
            self._call("set_tcp_load", api.set_tcp_load, cfg.tcp_load_kg, com_mm, wait=True)
            self._call("set_mode(5)", api.set_mode, MODE_CARTESIAN_VELOCITY)
            self._call("set_state(0)", api.set_state, state=STATE_READY)
            self._sleep(cfg.settle_s)
        except BaseException:
            self._api = None
            try:
                api.disconnect()
            except Exception:
                logger.exception("xArm disconnect after a failed connect also failed")
            raise
        self._ready = True
        logger.info("xArm %s connected in Cartesian velocity mode", cfg.ip)

    def read_joint_state(self) -> JointState:
        """Latest joint angles (rad) and velocities (rad/s) of the 6 joints.

        ``t`` is the backend clock (s) at the time of the read.
        """
        api = self.api
        t = self._clock()
        if self.config.use_joint_states:
            value = self._call(
                "get_joint_states(is_radian=True)", api.get_joint_states, is_radian=True
            )
            try:
                q = np.asarray(value[0], dtype=np.float64)[:6]
                qd = np.asarray(value[1], dtype=np.float64)[:6]
            except (TypeError, IndexError, ValueError) as exc:
                raise self._error(
                    "get_joint_states(is_radian=True)", 0, f"malformed value {value!r}"
                ) from exc
        else:
            value = self._call(
                "get_servo_angle(is_radian=True)", api.get_servo_angle, is_radian=True
            )
            q = np.asarray(value, dtype=np.float64)[:6]
            qd = np.asarray(api.realtime_joint_speeds, dtype=np.float64)[:6]
        if q.shape != (6,) or qd.shape != (6,):
            raise self._error("read_joint_state", 0, f"expected 6 joints, got {q.shape}")
        if not (np.all(np.isfinite(q)) and np.all(np.isfinite(qd))):
            raise self._error("read_joint_state", 0, f"non-finite joint state q={q}, qd={qd}")
        return JointState(t=t, q=q, qd=qd)

    def send_joint_torque(self, tau: FloatArray) -> None:
        """Not supported: the xArm backend drives velocity only."""
        raise NotImplementedError(
            "the xArm backend accepts velocity commands only (drives={'velocity'}); "
            "use drive='velocity'"
        )

    def saturate(self, xi: ArrayLike) -> FloatArray:
        """Scale a twist (m/s, rad/s) uniformly to the backend's linear / angular limits."""
        x = check_finite(xi, "body twist")
        s = 1.0
        v, w = float(np.linalg.norm(x[:3])), float(np.linalg.norm(x[3:]))
        if v > self.config.linear_speed_limit:
            s = self.config.linear_speed_limit / v
        if w > self.config.angular_speed_limit:
            s = min(s, self.config.angular_speed_limit / w)
        return x * s

    def _send_speeds(self, speeds: Sequence[float], call: str) -> None:
        api = self.api
        self._call(
            call,
            api.vc_set_cartesian_velocity,
            list(speeds),
            is_radian=True,
            is_tool_coord=True,
            duration=self.config.command_duration_s,
        )

    def send_body_velocity(self, xi: FloatArray) -> None:
        """Command the flange body twist ``(v m/s, w rad/s)``.

        Saturated to the configured linear / angular limits, converted to the
        SDK's mm/s, sent in the tool frame. A non-finite twist stops the arm
        and raises :class:`UnsafeCommandError`.
        """
        try:
            x = self.saturate(xi)
        except UnsafeCommandError:
            self.stop()
            raise
        self._send_speeds(twist_to_sdk_speeds(x), "vc_set_cartesian_velocity")

    def stop(self) -> None:
        """Send zero velocity; if that fails, fall back to ``set_state(4)`` (stop) and raise."""
        if self._api is None:
            return
        try:
            self._send_speeds([0.0] * 6, "vc_set_cartesian_velocity(zero)")
        except XArmError as first:
            logger.error("zero-velocity command failed (%s); trying set_state(4)", first)
            try:
                self._api.set_state(state=STATE_STOP)
            except Exception:
                logger.exception("set_state(4) fallback also failed")
            raise

    def disconnect(self) -> None:
        """Send zero velocity, then close the connection (idempotent).

        The connection is closed even if the stop fails; the stop's error is
        raised afterwards.
        """
        api = self._api
        if api is None:
            return
        stop_error: BaseException | None = None
        try:
            self.stop()
        except BaseException as exc:  # even on KeyboardInterrupt: still disconnect
            stop_error = exc
        self._api = None
        self._ready = False
        try:
            ret = api.disconnect()
        except Exception as exc:
            logger.exception("xArm disconnect raised")
            if stop_error is None:
                stop_error = XArmError("disconnect()", None, detail=str(exc))
        else:
            if ret not in (None, 0):
                logger.warning("xArm disconnect returned %r", ret)
        if stop_error is not None:
            raise stop_error
        logger.info("xArm %s disconnected", self.config.ip)

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        try:
            self.disconnect()
        except BaseException:
            if exc is None:
                raise
            logger.exception("xArm stop/disconnect failed while handling %r", exc)


__all__ = [
    "API_CODES",
    "CONTROLLER_ERRORS",
    "XArmBackend",
    "XArmConfig",
    "XArmError",
    "hint_for",
    "twist_to_sdk_speeds",
]
