"""What the xArm SDK's codes and units mean, and how long each SDK call may take (xarm-python-sdk 1.18).

Three tables, each read from the SDK's source (paths below are inside the
installed ``xarm`` package):

- :data:`API_CODES`, :data:`CONTROLLER_ERRORS`, :data:`CONTROLLER_WARNINGS`,
  :data:`MODE_NAMES`: the meaning of the return codes, the controller's error and
  warning codes and the modes (``xarm_api_code.md``; ``core/config/x_code.py``
  ``ControllerErrorCodeMap`` / ``ControllerWarnCodeMap``; ``wrapper/xarm_api.py``
  ``set_mode``).
- :data:`CALL_BUDGETS`: how long geoservo waits for each connect / restore
  call, derived from the waits the SDK itself makes inside that call (its
  command timeouts, ``wait_all_task_finish``'s sleep, ``motion_enable``'s reply
  time). The 100 Hz loop calls (velocity command, joint read) and the stops are
  not in it: they keep the short ``safety.call_timeout_s``.

How the SDK's return codes arise (``core/wrapper/uxbus_cmd_tcp.py``
``check_private_protocol``): every reply carries the controller's state byte;
bit 0x40 (an uncleared error) gives code 1, bit 0x20 (an uncleared warning)
code 2, bit 0x10 "not ready". The SDK's ``_check_code`` (``x3/base.py``) turns
1, 2 and 9 into 0 for read and mode / state calls and 2 into 0 for move
commands; the setters that return the raw code (``set_reduced_*``,
``set_fence_mode``, ``set_tcp_offset``, ``set_collision_sensitivity``,
``clean_error``, ``clean_warn``; ``x3/xarm.py`` / ``x3/base.py``) return 1 or 2
as they come. Code 2 thus means "executed; a warning is flagged".
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from geoservo._types import FloatArray
from geoservo.hardware.errors import XArmError
from geoservo.lie import SE3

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
    17: "servo motor 7 error",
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

#: Controller warning codes (``core/config/x_code.py`` ``ControllerWarnCodeMap``).
CONTROLLER_WARNINGS: dict[int, str] = {
    11: "controller command buffer full",
    12: "command parameter error",
    13: "command does not exist",
    14: "command has no solution",
    15: "modbus command buffer full",
}

#: The controller's modes (``wrapper/xarm_api.py`` ``set_mode``; reported in every report).
MODE_NAMES: dict[int, str] = {
    0: "position control mode",
    1: "servo motion mode",
    2: "joint teaching mode",
    3: "cartesian teaching mode",
    4: "joint velocity control mode",
    5: "cartesian velocity control mode",
    6: "joint online trajectory planning mode",
    7: "cartesian online trajectory planning mode",
}

#: Controller errors of an emergency stop: ``clean_error`` cannot clear them while the cause remains.
ESTOP_ERRORS = frozenset({1, 2, 3})
#: Servo (motor drive) errors: they need ``motion_enable(True)`` before ``clean_error``.
SERVO_ERRORS = frozenset(range(10, 18))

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
    3: "release the three-state (enabling) switch",
    22: "self-collision: jog the arm away in manual mode",
    23: "a joint is at its limit: move it back in manual mode",
    24: "lower the commanded speed ([safety] limits)",
    31: "a collision was detected: clear the obstacle and check the TCP load",
    35: "the safety boundary was hit: move back inside the fence",
}


def error_text(code: int) -> str:
    """``C31 (collision caused abnormal current)``."""
    return f"C{code} ({CONTROLLER_ERRORS.get(code, 'see xarm_api_code.md, Controller Error Code')})"


def warning_text(code: int) -> str:
    """``warning 11 (controller command buffer full)``."""
    return f"warning {code} ({CONTROLLER_WARNINGS.get(code, 'see xarm_api_code.md, Controller Warn Code')})"


def mode_text(mode: int | None) -> str:
    """``mode 2 (joint teaching mode)``."""
    return f"mode {mode} ({MODE_NAMES.get(mode, 'unknown') if mode is not None else 'unknown'})"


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


# ----- units and values at the SDK boundary --------------------------------------------------


def _to_int(value: Any) -> int | None:
    try:
        return int(value)
    except (TypeError, ValueError):
        return None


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


# ----- how long the SDK waits inside each call -------------------------------------------

#: ``XCONF.UxbusConf.SET_TIMEOUT`` (``core/config/x_config.py``): a setter's reply
#: timeout, s (``set_nu8`` / ``set_nfp32`` in ``core/wrapper/uxbus_cmd.py``).
SDK_SET_TIMEOUT_S = 2.0
#: ``XCONF.UxbusConf.GET_TIMEOUT``: a getter's reply timeout, s (``get_nu8`` / ``get_nfp32``).
SDK_GET_TIMEOUT_S = 2.0
#: ``motion_en`` waits ``max(SET_TIMEOUT, 5)`` s for its reply (``core/wrapper/uxbus_cmd.py``).
SDK_MOTION_ENABLE_TIMEOUT_S = 5.0
#: ``wait_all_task_finish`` ends in ``time.sleep(0.5)`` once the controller reports
#: every task finished (``x3/xarm.py``).
SDK_WAIT_ALL_SLEEP_S = 0.5
#: ``_wait_feedback`` / ``wait_move`` (``x3/base.py``) poll ``get_state`` every 0.05 s
#: and return after 10 idle polls: 0.5 s of sleeps, plus one slow ``get_state``.
SDK_WAIT_IDLE_S = 10 * 0.05 + SDK_GET_TIMEOUT_S
#: Host-side slack on top of the SDK's own waits (thread start, scheduling), s.
BUDGET_SLACK_S = 0.5
#: The report streams send at 5 Hz (``core/comm/base.py`` ``recv_report_proc`` counts a gap
#: over 205 ms as late) and a lost report socket is retried every 2 s
#: (``x3/base.py`` ``_report_thread_handle``): waiting for a report is bounded by this, s.
SDK_REPORT_TIMEOUT_S = 3.0


@dataclass(frozen=True)
class CallBudget:
    """How long one SDK call may take before geoservo treats the link as dead.

    Attributes:
        seconds: the SDK's own waits inside the call plus :data:`BUDGET_SLACK_S`.
        source: where in the SDK those waits are.
    """

    seconds: float
    source: str


def _budget(sdk_wait_s: float, source: str) -> CallBudget:
    return CallBudget(round(sdk_wait_s + BUDGET_SLACK_S, 3), source)


_S, _G = SDK_SET_TIMEOUT_S, SDK_GET_TIMEOUT_S
_WAIT_ALL = _S + SDK_WAIT_IDLE_S + SDK_WAIT_ALL_SLEEP_S  # check_feedback, the wait, the sleep

#: Per-call budgets of the connect / restore calls (the loop calls use ``safety.call_timeout_s``).
CALL_BUDGETS: dict[str, CallBudget] = {
    "get_version": _budget(_G, "get_nu8 with GET_TIMEOUT (x3/base.py get_version)"),
    "get_err_warn_code": _budget(_G, "get_nu8 with GET_TIMEOUT (x3/base.py get_err_warn_code)"),
    "get_reduced_states": _budget(_G, "get_nu8 with GET_TIMEOUT (x3/xarm.py get_reduced_states)"),
    "get_position": _budget(_G, "get_nfp32 with GET_TIMEOUT (x3/base.py get_position)"),
    "clean_warn": _budget(_S, "set_nu8 with SET_TIMEOUT (x3/base.py clean_warn)"),
    "clean_error": _budget(_S + _G, "set_nu8, then get_state (x3/base.py clean_error)"),
    "motion_enable": _budget(
        SDK_MOTION_ENABLE_TIMEOUT_S + _G,
        "motion_en waits max(SET_TIMEOUT, 5) s, then get_state (uxbus_cmd.py motion_en, "
        "x3/base.py motion_enable)",
    ),
    "set_mode": _budget(_S, "set_nu8 with SET_TIMEOUT (x3/base.py set_mode)"),
    "set_state": _budget(_S + _G, "set_nu8, then get_state (x3/base.py set_state)"),
    "set_tcp_offset": _budget(
        _WAIT_ALL + _S,
        "wait=True: wait_all_task_finish (check_feedback, _wait_feedback, time.sleep(0.5)) or wait_move, "
        "then set_nfp32 (x3/xarm.py set_tcp_offset)",
    ),
    "set_tcp_load": _budget(
        _S + SDK_WAIT_IDLE_S,
        "set_nfp32, then wait=True: _wait_feedback or wait_move (x3/base.py set_tcp_load)",
    ),
    "set_collision_sensitivity": _budget(
        _WAIT_ALL + _S + _S + _G,
        "always wait_all_task_finish (or wait_move), set_nu8, then set_state(0) (x3/xarm.py "
        "set_collision_sensitivity)",
    ),
    "set_self_collision_detection": _budget(_S, "set_nu8 (x3/xarm.py set_self_collision_detection)"),
    "set_reduced_max_tcp_speed": _budget(_S, "set_nfp32 (x3/xarm.py set_reduced_max_tcp_speed)"),
    "set_reduced_max_joint_speed": _budget(_S, "set_nfp32 (x3/xarm.py set_reduced_max_joint_speed)"),
    "set_reduced_tcp_boundary": _budget(_S, "set_nint32 (x3/xarm.py set_reduced_tcp_boundary)"),
    "set_reduced_joint_range": _budget(_S, "set_nfp32 (x3/xarm.py set_reduced_joint_range)"),
    "set_fence_mode": _budget(_S, "set_nu8 (x3/xarm.py set_fence_mode)"),
    "set_reduced_mode": _budget(_S, "set_nu8 (x3/xarm.py set_reduced_mode)"),
    "disconnect": _budget(
        _G, "not a command: closes the sockets and joins their reader threads (x3/base.py disconnect)"
    ),
}


# ----- the faults geoservo reports, in one line each (call, cause, fix) -------------------


def controller_fault(err: int, warn: int | None) -> XArmError:
    """The error callback (the 5 Hz report) saw controller error ``err``."""
    return XArmError(
        "controller", None, err, warn, hint_for(None, err), f"the controller reported error {error_text(err)}"
    )


def link_lost_fault(note: str) -> XArmError:
    """``connect_changed`` with ``connected: False``; ``note`` says how the arm stops."""
    return XArmError(
        "connection",
        -1,
        hint=_HINTS[-1],
        detail=f"the link to the control box was lost (connect_changed callback); {note}",
    )


def report_lost_fault() -> XArmError:
    """``connect_changed`` with ``connected: True, reported: False`` (``x3/base.py``, report thread)."""
    return XArmError(
        "report stream",
        None,
        hint="check the network link and that the control box's report port (30002) is reachable; reconnect",
        detail="report stream lost (connect_changed callback: connected=True, reported=False): the reports "
        "carry the controller's error codes, so without them a collision would go unseen",
    )


def mode_left_fault(mode: int | None) -> XArmError:
    """The mode callback saw the controller leave mode 5 mid-run (someone else switched it)."""
    return XArmError(
        "controller mode",
        None,
        hint="someone else changed the mode (xArm Studio, the teach button, another program): make sure "
        "nobody else drives the arm, then reconnect",
        detail=f"the controller left Cartesian velocity mode 5 for {mode_text(mode)} mid-run: velocity "
        "commands would be answered 0 and do nothing",
    )


def mode_readback_error(mode: int | None) -> XArmError:
    """After ``set_mode(5)``/``set_state(0)`` the reports show another mode."""
    return XArmError(
        "set_mode(5) read-back",
        None,
        hint="make sure nobody else holds the arm (xArm Studio, manual mode, a running program), then "
        "connect again",
        detail=f"after set_mode(5) and set_state(0) the controller reports {mode_text(mode)}: velocity "
        "commands would be answered 0 and do nothing (the SDK's mode check is commented out, x3/xarm.py "
        "vc_set_cartesian_velocity); refusing to start",
    )


def no_report_error(what: str) -> XArmError:
    """No report within :data:`SDK_REPORT_TIMEOUT_S`."""
    return XArmError(
        what,
        None,
        hint="check that the control box's report port (30002, the SDK's rich report) is reachable (a "
        "firewall, a second client), then reconnect",
        detail=f"no report from the controller within {SDK_REPORT_TIMEOUT_S:.1f} s (it reports at 5 Hz): "
        "the report-fed values (TCP offset, payload, collision sensitivity, mode) are unknown and a "
        "collision would go unseen",
    )


def new_warning_error(call: str, warn: int) -> XArmError:
    """Code 2 with a warning that was not there before the call: the call raised it (rejected)."""
    return XArmError(
        call,
        2,
        0,
        warn,
        hint="check the call's parameters (units: mm, mm/s, rad); clear the warning with --clear-errors",
        detail=f"the controller raised {warning_text(warn)} on this call: taken as rejected",
    )


def error_at_start(err: int, warn: int, dry_run: bool) -> XArmError:
    """A controller error on connect without ``--clear-errors``."""
    what = error_text(err) + (f" and {warning_text(warn)}" if warn else "")
    return XArmError(
        "startup check",
        None,
        err,
        warn,
        hint=hint_for(None, err)
        + "; fix the cause, then clear it (servo --clear-errors, or xArm Studio)"
        + (" (a dry run never clears)" if dry_run else ""),
        detail=f"the arm reports error {what}; refusing to start",
    )


def still_set_error(err: int, warn: int) -> XArmError:
    """``clean_error()`` did not clear ``err``: an engaged emergency stop, or a cause that remains."""
    estop = err in ESTOP_ERRORS
    return XArmError(
        "clean_error()",
        None,
        err,
        warn,
        hint=(
            "release the emergency stop (the button, the control box's emergency IO or the enabling switch), "
            "then connect again"
            if estop
            else hint_for(None, err) + "; fix the cause (xArm Studio shows it), then connect again"
        ),
        detail=f"controller error {error_text(err)} is still set after clean_error()"
        + (": an emergency stop cannot be cleared while it is engaged" if estop else ""),
    )


# ----- running SDK calls within their budgets ----------------------------------------------


class CallTimeoutError(Exception):
    """A call ran past its budget (its thread is left running; ``args[0]`` is the thread)."""


class BusyError(Exception):
    """A call was not sent: an earlier one still holds the SDK's command lock."""

    def __init__(self, call: str) -> None:
        super().__init__(call)
        self.call = call


def run_in_thread(fn: Callable[..., Any], timeout: float, name: str, *args: Any, **kwargs: Any) -> Any:
    """Run ``fn`` in a daemon thread; raise :class:`CallTimeoutError` after ``timeout`` s."""
    box: dict[str, Any] = {}
    done = threading.Event()

    def target() -> None:
        try:
            box["ret"] = fn(*args, **kwargs)
        except BaseException as exc:  # handed to the caller's thread
            box["exc"] = exc
        finally:
            done.set()

    thread = threading.Thread(target=target, daemon=True, name=f"xarm-sdk {name}")
    thread.start()
    if not done.wait(timeout):
        raise CallTimeoutError(thread)
    if "exc" in box:
        raise box["exc"]
    return box.get("ret")


class CallRunner:
    """SDK commands with a deadline, never more than one left hanging.

    The SDK serialises its commands on one lock (``core/wrapper/uxbus_cmd.py``
    ``lock_require``): a call sent while an earlier one still hangs would only
    queue behind it, so it is refused at once (:class:`BusyError`) instead of
    starting another thread. At most one thread is ever left behind.
    """

    def __init__(self) -> None:
        self._left: tuple[str, threading.Thread] | None = None

    def pending(self) -> str | None:
        """The call still waiting for the controller, if one timed out and has not returned."""
        left = self._left
        if left is None:
            return None
        if left[1].is_alive():
            return left[0]
        self._left = None
        return None

    def run(self, name: str, fn: Callable[..., Any], timeout: float, *args: Any, **kwargs: Any) -> Any:
        """``fn(*args, **kwargs)`` within ``timeout`` s (or :class:`BusyError`, :class:`CallTimeoutError`)."""
        busy = self.pending()
        if busy is not None:
            raise BusyError(busy)
        try:
            return run_in_thread(fn, timeout, name, *args, **kwargs)
        except CallTimeoutError as exc:
            self._left = (name, exc.args[0])
            raise


__all__ = [
    "API_CODES",
    "BUDGET_SLACK_S",
    "CALL_BUDGETS",
    "CONTROLLER_ERRORS",
    "CONTROLLER_WARNINGS",
    "ESTOP_ERRORS",
    "MODE_NAMES",
    "SDK_GET_TIMEOUT_S",
    "SDK_MOTION_ENABLE_TIMEOUT_S",
    "SDK_REPORT_TIMEOUT_S",
    "SDK_SET_TIMEOUT_S",
    "SDK_WAIT_ALL_SLEEP_S",
    "SDK_WAIT_IDLE_S",
    "SERVO_ERRORS",
    "BusyError",
    "CallBudget",
    "CallRunner",
    "CallTimeoutError",
    "controller_fault",
    "error_at_start",
    "error_text",
    "flange_to_tcp_twist",
    "hint_for",
    "link_lost_fault",
    "mode_left_fault",
    "mode_readback_error",
    "mode_text",
    "new_warning_error",
    "no_report_error",
    "pose_from_sdk",
    "pose_to_sdk",
    "report_lost_fault",
    "run_in_thread",
    "still_set_error",
    "twist_to_sdk_speeds",
    "warning_text",
]
