"""UFactory xArm backend: Cartesian velocity mode through ``xarm-python-sdk``.

This is how the paper's hardware ran: the controller's flange body twist is
sent with ``vc_set_cartesian_velocity(..., is_tool_coord=True, duration=...)``
in mode 5 (Cartesian velocity control). Units at this boundary, as the SDK
takes them:

- linear speeds in **mm/s** (geoservo uses m/s: the backend multiplies by 1000),
- angular speeds in rad/s (``is_radian=True``),
- TCP offset and payload centre of gravity in **mm** (geoservo uses m),
- joint angles / speeds read back in rad, rad/s (``is_radian=True``).

What the SDK does that the backend works around (xarm-python-sdk 1.18):

- read calls report controller errors (codes 1, 2) and "not ready" (9) as
  success, and ``error_code`` is a cached value: the backend reads fresh codes
  with ``get_err_warn_code()`` after any failed call, and registers
  ``register_error_warn_changed_callback`` / ``register_connect_changed_callback``
  so that a collision or a lost link ends the run at the next call;
- below firmware 1.8.0 ``duration`` is silently dropped (no controller-side
  auto-stop): such firmware is refused;
- a call on a dead link blocks until the SDK's socket timeout: every call runs
  with ``safety.call_timeout_s`` and a late one counts as a dead link;
- a zero-velocity command after a controller error fails (state 4): the
  fallback is the SDK's ``emergency_stop()``, and the original error is kept.

Every SDK call's return code is checked; a non-zero code becomes an
:class:`~geoservo.hardware.errors.XArmError` that names the call, the code, the
controller's ``error_code`` / ``warn_code`` and a hint. The SDK is imported
lazily: without the ``xarm`` extra, constructing the backend raises
:class:`~geoservo.hardware.errors.MissingExtraError`.

The backend saturates each twist to the linear / angular limits as a last
line of defence; the full safety layer (joint-speed limits through the body
Jacobian, acceleration limits, workspace, watchdogs) is
:class:`geoservo.hardware.guarded.GuardedArm`.
"""

from __future__ import annotations

import logging
import re
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from types import TracebackType
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from geoservo._types import FloatArray
from geoservo.hardware.errors import UnsafeCommandError, XArmError, require_extra
from geoservo.hardware.interfaces import Device, JointState
from geoservo.hardware.safety import SafetyConfig, check_finite
from geoservo.lie import SE3

log = logging.getLogger(__name__)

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
    1: "fix the cause named by error_code, then reconnect with --clear-errors",
    2: "read warn_code; reconnect with --clear-errors to clear it",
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
    24: "lower the commanded speed ([safety] limits)",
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


#: Firmware needed for the ``duration`` of velocity commands (the controller-side auto-stop).
MIN_FIRMWARE: tuple[int, int, int] = (1, 8, 0)
#: Firmware needed for ``get_joint_states`` (older: ``get_servo_angle`` + ``realtime_joint_speeds``).
JOINT_STATES_FIRMWARE: tuple[int, int, int] = (1, 9, 0)
#: The controller-side reduced-mode speeds are this factor above the host limits,
#: so that the host limiter binds first and the controller only catches a host fault.
REDUCED_SPEED_MARGIN = 1.25


@dataclass(frozen=True)
class XArmConfig:
    """How to connect to an xArm (the limits and tool settings are :class:`SafetyConfig`).

    Attributes:
        ip: IP address of the control box, e.g. ``"192.168.1.185"``.
        settle_s: pause after enabling and switching modes, s (the SDK examples wait).
        use_joint_states: read state with ``get_joint_states`` (firmware >= 1.9.0);
            ``False``: ``get_servo_angle`` plus ``realtime_joint_speeds``; ``None``:
            decided from the firmware version.
        clear_errors: on connect, clear a controller error / warning that is
            present (``--clear-errors``); without it, connect refuses.
        dry_run: connect and read only: no error clearing, no enable, no mode or
            state change, no TCP offset / payload / reduced-mode writes, no motion.
        port_offset: the controller's ports shifted by this much (control ``502 + K``,
            reports ``30000 + K`` ... ``30003 + K``); 0 for a real arm, non-zero for
            ``geoservo xarm-emulator --port-offset K`` (:mod:`geoservo.hardware.xarm_ports`).
    """

    ip: str
    settle_s: float = 0.5
    use_joint_states: bool | None = None
    clear_errors: bool = False
    dry_run: bool = False
    port_offset: int = 0

    def __post_init__(self) -> None:
        if not isinstance(self.ip, str) or not self.ip:
            raise ValueError("xarm.ip must be a non-empty string such as '192.168.1.185'")
        if not (self.settle_s >= 0):
            raise ValueError(f"xarm.settle_s must be >= 0, got {self.settle_s}")
        if not isinstance(self.port_offset, int) or not (0 <= self.port_offset <= 30000):
            raise ValueError(
                f"xarm.port_offset must be an integer in 0..30000 (0 for a real arm), got {self.port_offset!r}"
            )


def _default_api_factory(port_offset: int = 0) -> Callable[..., Any]:
    from geoservo.hardware.xarm_ports import sdk_api_factory

    return sdk_api_factory(port_offset)


def twist_to_sdk_speeds(xi: ArrayLike) -> list[float]:
    """Convert a body twist ``(v m/s, w rad/s)`` to the SDK's ``[mm/s x3, rad/s x3]``."""
    x = np.asarray(xi, dtype=np.float64).reshape(6)
    return [float(c) for c in np.concatenate([x[:3] * 1000.0, x[3:]])]


def pose_from_sdk(pose: Sequence[float]) -> FloatArray:
    """SDK pose ``[x, y, z mm, roll, pitch, yaw rad]`` to a (4, 4) transform in m.

    The SDK's roll-pitch-yaw is ``R = Rz(yaw) Ry(pitch) Rx(roll)``, as :meth:`SE3.from_xyz_rpy`.
    """
    v = [float(c) for c in pose[:6]]
    return SE3.from_xyz_rpy(np.asarray(v[:3]) / 1000.0, v[3:]).matrix


def pose_to_sdk(T: ArrayLike) -> list[float]:
    """A (4, 4) transform (m) to the SDK's ``[x, y, z mm, roll, pitch, yaw rad]``."""
    M = np.asarray(T, dtype=np.float64)
    R = M[:3, :3]
    pitch = float(np.arcsin(np.clip(-R[2, 0], -1.0, 1.0)))
    roll = float(np.arctan2(R[2, 1], R[2, 2]))
    yaw = float(np.arctan2(R[1, 0], R[0, 0]))
    return [*(float(c) * 1000.0 for c in M[:3, 3]), roll, pitch, yaw]


def flange_to_tcp_twist(xi_flange: ArrayLike, T_flange_tcp: ArrayLike) -> FloatArray:
    """A flange body twist ``(v, w)`` as the body twist of the TCP frame (rigidly attached).

    ``xi_tcp = Ad_{T_tcp_flange} xi_flange``: the TCP origin's velocity and the
    angular velocity, both in TCP coordinates. ``vc_set_cartesian_velocity``
    with ``is_tool_coord=True`` takes the twist of the controller's TCP frame.
    """
    T = SE3.from_matrix(np.asarray(T_flange_tcp, dtype=np.float64), project=True)
    return np.asarray(T.inverse().adjoint() @ np.asarray(xi_flange, dtype=np.float64).reshape(6))


def _version_tuple(value: Any) -> tuple[int, int, int] | None:
    try:
        parts = tuple(int(v) for v in value)
    except (TypeError, ValueError):
        return None
    if len(parts) < 3 or parts[:3] == (0, 0, 0):
        return None
    return (parts[0], parts[1], parts[2])


def _version_text(v: tuple[int, int, int]) -> str:
    return ".".join(str(c) for c in v)


class _CallTimeoutError(Exception):
    pass


def _run_with_timeout(fn: Callable[..., Any], timeout: float, *args: Any, **kwargs: Any) -> Any:
    """Run ``fn`` in a daemon thread; raise :class:`_CallTimeoutError` if it takes longer than ``timeout`` s.

    A call stuck on a dead link is left behind in its thread (the SDK gives
    up on its own after its socket timeout); the caller goes on to stop.
    """
    box: dict[str, Any] = {}
    done = threading.Event()

    def target() -> None:
        try:
            box["ret"] = fn(*args, **kwargs)
        except BaseException as exc:  # handed to the caller's thread
            box["exc"] = exc
        finally:
            done.set()

    threading.Thread(target=target, daemon=True, name="xarm-sdk-call").start()
    if not done.wait(timeout):
        raise _CallTimeoutError
    if "exc" in box:
        raise box["exc"]
    return box.get("ret")


@dataclass
class ReducedState:
    """The controller's reduced-mode settings (``get_reduced_states``), SDK units.

    Attributes:
        on: reduced mode on.
        tcp_boundary: ``[x_max, x_min, y_max, y_min, z_max, z_min]``, mm.
        tcp_speed: max TCP speed, mm/s.
        joint_speed: max joint speed, rad/s.
        joint_ranges: ``[j1_min, j1_max, ..., j7_min, j7_max]``, rad.
        fence_on: safety boundary (fence) on.
    """

    on: bool
    tcp_boundary: list[float]
    tcp_speed: float
    joint_speed: float
    joint_ranges: list[float] | None
    fence_on: bool | None

    @staticmethod
    def from_sdk(states: Sequence[Any]) -> ReducedState:
        return ReducedState(
            on=bool(states[0]),
            tcp_boundary=[float(c) for c in states[1]],
            tcp_speed=float(states[2]),
            joint_speed=float(states[3]),
            joint_ranges=[float(c) for c in states[4]] if len(states) > 4 else None,
            fence_on=bool(states[5]) if len(states) > 5 else None,
        )


class XArmBackend(Device):
    """An :class:`~geoservo.hardware.interfaces.Arm` on a UFactory xArm (velocity drive).

    Args:
        config: connection.
        safety: limits, command ``duration``, call timeout, tool and
            reduced-mode settings (:class:`SafetyConfig`).
        api_factory: callable ``(ip, is_radian=True) -> XArmAPI``; default the
            SDK's ``xarm.wrapper.XArmAPI`` (imported here: raises
            :class:`MissingExtraError` without the ``xarm`` extra). Tests pass a fake.
        joint_limits: ``(lower, upper)`` (6,) joint limits of the model, rad:
            the controller's reduced joint ranges are set to them less half
            ``safety.joint_margin`` (``None``: joint ranges left alone).
        clock: clock for :attr:`JointState.t`, s (default ``time.monotonic``).
        sleep: sleep function used for ``settle_s`` (injectable for tests).
    """

    drives: frozenset[str] = frozenset({"velocity"})

    def __init__(
        self,
        config: XArmConfig,
        api_factory: Callable[..., Any] | None = None,
        *,
        safety: SafetyConfig | None = None,
        joint_limits: tuple[ArrayLike, ArrayLike] | None = None,
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        self.config = config
        self.safety = safety if safety is not None else SafetyConfig()
        self._factory = api_factory if api_factory is not None else _default_api_factory(config.port_offset)
        self._joint_limits = joint_limits
        self._clock = clock
        self._sleep = sleep
        self._api: Any = None
        self._ready = False
        self._fault: XArmError | None = None
        self._estopped = False
        self._use_joint_states = True
        self._previous_reduced: ReducedState | None = None
        self._previous_collision_sensitivity: int | None = None
        self._previous_self_collision: bool | None = None
        self._callbacks: list[tuple[str, Callable[[Any], None]]] = []
        #: firmware version read on connect, ``(major, minor, revision)``.
        self.firmware: tuple[int, int, int] | None = None
        #: the controller's TCP frame in the flange frame (4, 4), m, after connect.
        self.T_flange_tcp: FloatArray = np.eye(4)
        #: the reduced-mode settings read back after they were written.
        self.reduced_state: ReducedState | None = None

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

    @property
    def fault(self) -> XArmError | None:
        """The fault the SDK's callbacks reported (controller error, lost link), if any."""
        return self._fault

    @property
    def estopped(self) -> bool:
        """Whether :meth:`emergency_stop` was issued on this connection."""
        return self._estopped

    def _codes(self) -> tuple[int | None, int | None]:
        """Fresh controller codes from ``get_err_warn_code()`` (not the cached attributes)."""
        api = self._api
        if api is None:
            return None, None
        try:
            ret = _run_with_timeout(api.get_err_warn_code, self.safety.call_timeout_s)
            code, value = ret
            if _to_int(code) == 0:
                return _to_int(value[0]), _to_int(value[1])
        except Exception:  # the SDK may itself fail to read them (dead link)
            pass
        return None, None

    def _error(self, call: str, code: int | None, detail: str = "") -> XArmError:
        err, warn = self._codes()
        return XArmError(call, code, err, warn, hint_for(code, err), detail)

    def _check(self, call: str, ret: Any) -> Any:
        """Check an SDK return: an int code, or a ``(code, value)`` tuple; return the value.

        ``set_fence_mode`` returns the raw reply list ``[code, ...]``: its first
        entry is taken as the code.
        """
        if isinstance(ret, tuple | list) and len(ret) == 2:
            code, value = ret
        elif isinstance(ret, list) and ret:
            code, value = ret[0], None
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
            ret = _run_with_timeout(fn, self.safety.call_timeout_s, *args, **kwargs)
        except XArmError:
            raise
        except _CallTimeoutError:
            raise XArmError(
                call,
                3,
                hint=hint_for(3),
                detail=f"no answer within {self.safety.call_timeout_s:.3g} s (safety.call_timeout_s)",
            ) from None
        except Exception as exc:
            raise self._error(call, None, f"the SDK raised {type(exc).__name__}: {exc}") from exc
        return self._check(call, ret)

    def _raise_fault(self) -> None:
        if self._fault is not None:
            raise self._fault

    # -- SDK callbacks (run on the SDK's report thread) -------------------------

    def _on_error_warn(self, item: Any) -> None:
        err = _to_int(item.get("error_code")) if isinstance(item, dict) else None
        warn = _to_int(item.get("warn_code")) if isinstance(item, dict) else None
        if err and self._fault is None:
            meaning = CONTROLLER_ERRORS.get(err, "see xarm_api_code.md")
            self._fault = XArmError(
                "controller",
                None,
                err,
                warn,
                hint_for(None, err),
                f"the controller reported error C{err} ({meaning})",
            )
            log.error("%s", self._fault)
        elif warn:
            log.warning("xArm controller warning %s", warn)

    def _on_connect_changed(self, item: Any) -> None:
        connected = bool(item.get("connected", True)) if isinstance(item, dict) else True
        if not connected and self._fault is None:
            self._fault = XArmError(
                "connection",
                -1,
                hint=_HINTS[-1],
                detail="the link to the control box was lost (connect_changed callback)",
            )
            log.error("%s", self._fault)

    def _register_callbacks(self, api: Any) -> None:
        for name, cb in (
            ("error_warn_changed", self._on_error_warn),
            ("connect_changed", self._on_connect_changed),
        ):
            register = getattr(api, f"register_{name}_callback", None)
            if register is None:
                log.warning("the xArm SDK has no register_%s_callback", name)
                continue
            register(cb)
            self._callbacks.append((name, cb))

    def _release_callbacks(self, api: Any) -> None:
        for name, cb in self._callbacks:
            release = getattr(api, f"release_{name}_callback", None)
            if release is not None:
                try:
                    release(cb)
                except Exception:
                    log.exception("release_%s_callback failed", name)
        self._callbacks = []

    # -- Arm interface ---------------------------------------------------------

    def connect(self) -> None:
        """Connect by IP, check the arm, and (unless a dry run) prepare velocity mode.

        Checks (all runs): the link, the firmware (>= 1.8.0 for ``duration``),
        the axis count (6), no controller error or warning (fresh
        ``get_err_warn_code``; cleared with ``clear_errors``, else refused),
        the controller's TCP offset. Then, unless ``dry_run``: ``clean_warn``,
        ``clean_error`` (only with ``clear_errors``), ``motion_enable(True)``,
        ``set_mode(0)``, ``set_state(0)``, the TCP offset and payload (only the
        ones given), the reduced mode (previous settings saved for
        :meth:`disconnect`), collision settings (only those given),
        ``set_mode(5)``, ``set_state(0)``. Every code is checked; on a failure
        the link is closed and the error raised.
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
        self._fault = None
        self._estopped = False
        try:
            if not bool(getattr(api, "connected", False)):
                raise self._error(f"XArmAPI({cfg.ip!r})", -1, "not connected after construction")
            self._register_callbacks(api)
            self._check_arm(api)
            self._read_tcp_offset(api)
            if not cfg.dry_run:
                self._prepare(api)
        except BaseException:
            self._release_callbacks(api)
            self._api = None
            try:
                api.disconnect()
            except Exception:
                log.exception("xArm disconnect after a failed connect also failed")
            raise
        self._ready = not cfg.dry_run
        log.info(
            "xArm %s connected (firmware %s)%s",
            cfg.ip,
            _version_text(self.firmware) if self.firmware else "?",
            " read-only (dry run)" if cfg.dry_run else " in Cartesian velocity mode",
        )

    def _check_arm(self, api: Any) -> None:
        version = _version_tuple(getattr(api, "version_number", None))
        if version is None:
            text = self._call("get_version()", api.get_version)
            found = re.findall(r"[vV]?(\d+)\.(\d+)\.(\d+)", str(text))  # "...,v2.3.0" as the SDK parses
            version = _version_tuple(found[-1]) if found else None
        if version is None:
            raise XArmError("get_version()", None, detail="could not read the firmware version")
        self.firmware = version
        if version < MIN_FIRMWARE:
            raise XArmError(
                "firmware check",
                None,
                hint=f"update the controller firmware to {_version_text(MIN_FIRMWARE)} or later",
                detail=(
                    f"firmware {_version_text(version)} is too old: velocity commands need "
                    f"{_version_text(MIN_FIRMWARE)} or later for `duration` (the controller-side "
                    "auto-stop); below it the SDK silently drops it"
                ),
            )
        want = self.config.use_joint_states
        if want and version < JOINT_STATES_FIRMWARE:
            raise XArmError(
                "firmware check",
                None,
                hint="leave use_joint_states unset to read with get_servo_angle",
                detail=f"get_joint_states needs firmware {_version_text(JOINT_STATES_FIRMWARE)}, "
                f"the arm has {_version_text(version)}",
            )
        self._use_joint_states = version >= JOINT_STATES_FIRMWARE if want is None else bool(want)
        axis = _to_int(getattr(api, "axis", None))
        if axis != 6:
            raise XArmError(
                "axis check",
                None,
                hint="geoservo drives the xArm6 only",
                detail=f"the arm reports {axis} axes, geoservo's model has 6",
            )
        value = self._call("get_err_warn_code()", api.get_err_warn_code)
        err, warn = _to_int(value[0]) or 0, _to_int(value[1]) or 0
        if err or warn:
            if not self.config.clear_errors or self.config.dry_run:
                what = f"error C{err} ({CONTROLLER_ERRORS.get(err, 'see xarm_api_code.md')})" if err else ""
                if warn:
                    what += (" and " if what else "") + f"warning {warn}"
                raise XArmError(
                    "startup check",
                    None,
                    err,
                    warn,
                    hint=(hint_for(None, err) + "; " if err else "")
                    + "fix the cause, then clear it (servo --clear-errors, or xArm Studio)"
                    + (" (a dry run never clears)" if self.config.dry_run else ""),
                    detail=f"the arm reports {what}; refusing to start",
                )
            log.warning("clearing controller error %s / warning %s (--clear-errors)", err, warn)
            self._call("clean_warn()", api.clean_warn)
            self._call("clean_error()", api.clean_error)

    def _read_tcp_offset(self, api: Any) -> None:
        offset = getattr(api, "tcp_offset", None)
        if self.safety.tcp_offset is not None and self.config.dry_run:
            log.info("dry run: would write the TCP offset %s (m, rad)", self.safety.tcp_offset)
        if self.safety.tcp_offset is not None and not self.config.dry_run:
            off = self.safety.tcp_offset
            self.T_flange_tcp = SE3.from_xyz_rpy(off[:3], off[3:]).matrix
        elif offset is not None and len(offset) >= 6:
            self.T_flange_tcp = pose_from_sdk(offset)
            if not np.allclose(self.T_flange_tcp, np.eye(4)):
                log.info("keeping the controller's TCP offset %s (mm, rad)", list(offset)[:6])

    def _prepare(self, api: Any) -> None:
        cfg, sc = self.config, self.safety
        self._call("motion_enable(True)", api.motion_enable, enable=True)
        self._call("set_mode(0)", api.set_mode, MODE_POSITION)
        self._call("set_state(0)", api.set_state, state=STATE_READY)
        self._sleep(cfg.settle_s)
        if sc.tcp_offset is not None:
            off = sc.tcp_offset
            offset = [off[0] * 1000.0, off[1] * 1000.0, off[2] * 1000.0, *off[3:]]
            self._call("set_tcp_offset", api.set_tcp_offset, offset, is_radian=True, wait=True)
        if sc.payload_kg is not None:
            com_mm = [c * 1000.0 for c in sc.payload_com]
            self._call("set_tcp_load", api.set_tcp_load, sc.payload_kg, com_mm, wait=True)
        if sc.reduced_mode:
            self._set_reduced(api)
        if sc.collision_sensitivity is not None:
            self._previous_collision_sensitivity = _to_int(getattr(api, "collision_sensitivity", None))
            self._call(
                f"set_collision_sensitivity({sc.collision_sensitivity})",
                api.set_collision_sensitivity,
                sc.collision_sensitivity,
            )
        if sc.self_collision_detection is not None:
            params = getattr(api, "self_collision_params", None)
            if isinstance(params, list | tuple) and params:
                self._previous_self_collision = bool(params[0])
            self._call(
                "set_self_collision_detection",
                api.set_self_collision_detection,
                bool(sc.self_collision_detection),
            )
        self._call("set_mode(5)", api.set_mode, MODE_CARTESIAN_VELOCITY)
        self._call("set_state(0)", api.set_state, state=STATE_READY)
        self._sleep(cfg.settle_s)

    def reduced_settings(self) -> ReducedState:
        """The reduced-mode settings geoservo writes: speeds above the host limits, the box, joints."""
        sc = self.safety
        lo, hi = sc.workspace.lower, sc.workspace.upper
        boundary = [hi[0], lo[0], hi[1], lo[1], hi[2], lo[2]]
        ranges = None
        if self._joint_limits is not None:
            jlo = np.asarray(self._joint_limits[0], float) + 0.5 * sc.joint_margin
            jhi = np.asarray(self._joint_limits[1], float) - 0.5 * sc.joint_margin
            ranges = [float(v) for pair in zip(jlo, jhi, strict=True) for v in pair] + [0.0, 0.0]
        return ReducedState(
            on=True,
            tcp_boundary=[round(1000.0 * b) for b in boundary],
            tcp_speed=round(1000.0 * sc.linear_speed_limit * REDUCED_SPEED_MARGIN, 3),
            joint_speed=sc.joint_speed_limit * REDUCED_SPEED_MARGIN,
            joint_ranges=ranges,
            fence_on=True,
        )

    def _write_reduced(self, api: Any, st: ReducedState, what: str) -> None:
        self._call(f"{what}: set_reduced_max_tcp_speed", api.set_reduced_max_tcp_speed, st.tcp_speed)
        self._call(
            f"{what}: set_reduced_max_joint_speed",
            api.set_reduced_max_joint_speed,
            st.joint_speed,
            is_radian=True,
        )
        self._call(f"{what}: set_reduced_tcp_boundary", api.set_reduced_tcp_boundary, st.tcp_boundary)
        if st.joint_ranges is not None:
            self._call(
                f"{what}: set_reduced_joint_range",
                api.set_reduced_joint_range,
                st.joint_ranges,
                is_radian=True,
            )
        if st.fence_on is not None:
            self._call(f"{what}: set_fence_mode", api.set_fence_mode, st.fence_on)
        self._call(f"{what}: set_reduced_mode", api.set_reduced_mode, st.on)

    def _set_reduced(self, api: Any) -> None:
        prev = self._call("get_reduced_states", api.get_reduced_states, is_radian=True)
        self._previous_reduced = ReducedState.from_sdk(prev)
        want = self.reduced_settings()
        self._write_reduced(api, want, "reduced mode")
        back = ReducedState.from_sdk(self._call("get_reduced_states", api.get_reduced_states, is_radian=True))
        self.reduced_state = back
        log.info(
            "controller reduced mode: on=%s, TCP <= %.1f mm/s, joints <= %.4f rad/s, boundary %s mm, "
            "fence=%s (previous: on=%s, %.1f mm/s)",
            back.on,
            back.tcp_speed,
            back.joint_speed,
            back.tcp_boundary,
            back.fence_on,
            self._previous_reduced.on,
            self._previous_reduced.tcp_speed,
        )
        if not back.on or abs(back.tcp_speed - want.tcp_speed) > 1.0:
            raise XArmError(
                "reduced mode read-back",
                None,
                detail=f"wrote TCP speed {want.tcp_speed} mm/s, reduced mode on, read back {back}",
            )

    def _restore(self, api: Any) -> None:
        """Put back the reduced-mode and collision settings found on connect (best effort)."""
        prev, self._previous_reduced = self._previous_reduced, None
        if prev is not None:
            try:
                self._write_reduced(api, prev, "restore")
                log.info("controller reduced mode restored (on=%s, %.1f mm/s)", prev.on, prev.tcp_speed)
            except XArmError as exc:
                log.error("restoring the controller's reduced mode failed: %s", exc)
        cs, self._previous_collision_sensitivity = self._previous_collision_sensitivity, None
        if cs is not None:
            try:
                self._call("restore: set_collision_sensitivity", api.set_collision_sensitivity, cs)
            except XArmError as exc:
                log.error("restoring the collision sensitivity failed: %s", exc)
        sc, self._previous_self_collision = self._previous_self_collision, None
        if sc is not None:
            try:
                self._call("restore: set_self_collision_detection", api.set_self_collision_detection, sc)
            except XArmError as exc:
                log.error("restoring the self-collision detection failed: %s", exc)

    def read_joint_state(self) -> JointState:
        """Latest joint angles (rad) and velocities (rad/s) of the 6 joints.

        ``t`` is the backend clock (s) at the time of the read. A fault the
        SDK's callbacks reported is raised here first (read calls report
        controller errors as success).
        """
        api = self.api
        self._raise_fault()
        t = self._clock()
        if self._use_joint_states:
            value = self._call("get_joint_states(is_radian=True)", api.get_joint_states, is_radian=True)
            try:
                q = np.asarray(value[0], dtype=np.float64)[:6]
                qd = np.asarray(value[1], dtype=np.float64)[:6]
            except (TypeError, IndexError, ValueError) as exc:
                raise self._error(
                    "get_joint_states(is_radian=True)", 0, f"malformed value {value!r}"
                ) from exc
        else:
            value = self._call("get_servo_angle(is_radian=True)", api.get_servo_angle, is_radian=True)
            q = np.asarray(value, dtype=np.float64)[:6]
            qd = np.asarray(api.realtime_joint_speeds, dtype=np.float64)[:6]
        if q.shape != (6,) or qd.shape != (6,):
            raise self._error("read_joint_state", 0, f"expected 6 joints, got {q.shape}")
        if not (np.all(np.isfinite(q)) and np.all(np.isfinite(qd))):
            raise self._error("read_joint_state", 0, f"non-finite joint state q={q}, qd={qd}")
        return JointState(t=t, q=q, qd=qd)

    def tcp_pose(self) -> FloatArray:
        """The controller's TCP pose in the base frame (``get_position``), (4, 4), m."""
        value = self._call("get_position(is_radian=True)", self.api.get_position, is_radian=True)
        try:
            return pose_from_sdk(value)
        except (TypeError, IndexError, ValueError) as exc:
            raise self._error("get_position(is_radian=True)", 0, f"malformed value {value!r}") from exc

    def send_joint_torque(self, tau: FloatArray) -> None:
        """Not supported: the xArm backend drives velocity only."""
        raise NotImplementedError(
            "the xArm backend accepts velocity commands only (drives={'velocity'}); use drive='velocity'"
        )

    def saturate(self, xi: ArrayLike) -> FloatArray:
        """Scale a twist (m/s, rad/s) uniformly to the linear / angular speed limits."""
        x = check_finite(xi, "body twist")
        s = 1.0
        v, w = float(np.linalg.norm(x[:3])), float(np.linalg.norm(x[3:]))
        if v > self.safety.linear_speed_limit:
            s = self.safety.linear_speed_limit / v
        if w > self.safety.angular_speed_limit:
            s = min(s, self.safety.angular_speed_limit / w)
        return x * s

    def _send_speeds(self, speeds: Sequence[float], call: str) -> None:
        api = self.api
        self._call(
            call,
            api.vc_set_cartesian_velocity,
            list(speeds),
            is_radian=True,
            is_tool_coord=True,
            duration=self.safety.command_duration_s,
        )

    def send_body_velocity(self, xi: FloatArray) -> None:
        """Command the flange body twist ``(v m/s, w rad/s)``.

        Saturated to the speed limits, turned into the twist of the
        controller's TCP frame (:func:`flange_to_tcp_twist`), converted to the
        SDK's mm/s and sent in the tool frame with ``duration``. A non-finite
        twist stops the arm and raises :class:`UnsafeCommandError`. In a dry
        run nothing is sent (the command is logged).
        """
        try:
            x = self.saturate(xi)
        except UnsafeCommandError:
            self.stop()
            raise
        if self.config.dry_run:
            log.debug("dry run: not sending %s", np.round(x, 6).tolist())
            return
        self._raise_fault()
        if not np.allclose(self.T_flange_tcp, np.eye(4)):
            x = flange_to_tcp_twist(x, self.T_flange_tcp)
        self._send_speeds(twist_to_sdk_speeds(x), "vc_set_cartesian_velocity")

    def emergency_stop(self) -> None:
        """The SDK's ``emergency_stop()`` (``set_state(4)``, retried), bounded by the call timeout."""
        api = self._api
        if api is None or self.config.dry_run:
            return
        self._estopped = True
        try:
            _run_with_timeout(api.emergency_stop, self.safety.call_timeout_s)
            log.warning("xArm emergency_stop() issued")
        except _CallTimeoutError:
            log.error(
                "emergency_stop() did not return within %.3g s; the controller stops the arm "
                "%.2f s after the last command (duration)",
                self.safety.call_timeout_s,
                self.safety.command_duration_s,
            )
        except Exception:
            log.exception("emergency_stop() raised")

    def stop(self) -> None:
        """Bring the arm to rest: zero velocity; if that fails, ``emergency_stop()`` and raise.

        After a controller error (the arm already stopped itself, state 4) the
        zero-velocity command cannot succeed: ``emergency_stop()`` is issued
        once instead and nothing is raised (the controller error is the cause,
        reported where it was met). A dry run sends nothing.
        """
        if self._api is None or self.config.dry_run:
            return
        fault = self._fault
        if fault is not None and fault.error_code:
            if not self._estopped:
                self.emergency_stop()
            return
        if fault is not None and not self.connected:
            if self._estopped:
                return  # already tried and reported once
            self.emergency_stop()
            raise XArmError(
                "stop",
                -1,
                detail="the link is down: no stop could be sent; the controller stops the arm "
                f"{self.safety.command_duration_s:.2f} s after the last command (duration)",
            )
        try:
            self._send_speeds([0.0] * 6, "vc_set_cartesian_velocity(zero)")
        except XArmError as first:
            log.error("zero-velocity command failed (%s); issuing emergency_stop()", first)
            self.emergency_stop()
            if first.error_code:  # a controller error: the controller has stopped the arm (state 4)
                return
            first.hint = (first.hint + "; " if first.hint else "") + "emergency_stop() was issued"
            raise

    def disconnect(self) -> None:
        """Stop, restore the controller settings changed on connect, close (idempotent).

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
        if not self.config.dry_run and self._fault is None:
            self._restore(api)
        elif self._previous_reduced is not None:
            log.error(
                "the controller's reduced mode was not restored (%s); previous settings: %s",
                self._fault,
                self._previous_reduced,
            )
        self._release_callbacks(api)
        self._api = None
        self._ready = False
        try:
            ret = _run_with_timeout(api.disconnect, self.safety.call_timeout_s)
        except _CallTimeoutError:
            log.error("xArm disconnect() did not return within %.3g s", self.safety.call_timeout_s)
        except Exception as exc:
            log.exception("xArm disconnect raised")
            if stop_error is None:
                stop_error = XArmError("disconnect()", None, detail=str(exc))
        else:
            if ret not in (None, 0):
                log.warning("xArm disconnect returned %r", ret)
        if stop_error is not None:
            raise stop_error
        log.info("xArm %s disconnected", self.config.ip)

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
            log.exception("xArm stop/disconnect failed while handling %r", exc)


__all__ = [
    "API_CODES",
    "CONTROLLER_ERRORS",
    "XArmBackend",
    "XArmConfig",
    "XArmError",
    "flange_to_tcp_twist",
    "hint_for",
    "pose_from_sdk",
    "pose_to_sdk",
    "twist_to_sdk_speeds",
]
