"""Fakes of the vendor SDKs, mimicking their method names, arguments and returns.

- :class:`FakeXArmAPI` follows ``xarm.wrapper.XArmAPI`` (xarm-python-sdk 1.18,
  read from its sources): setters return an int code (0 = success), getters a
  ``(code, value)`` tuple, ``set_fence_mode`` the raw reply list; attributes
  ``connected``, ``error_code``, ``warn_code``, ``mode``, ``state``, ``axis``,
  ``version_number``, ``tcp_offset``, ``tcp_load``, ``collision_sensitivity``,
  ``self_collision_params``, ``realtime_joint_speeds``. Behaviour copied from the SDK:

  - a call on a disconnected arm returns -1 (``xarm_is_connected``);
  - **one command lock** (``core/wrapper/uxbus_cmd.py`` ``lock_require``): a call
    that hangs (``block=``) or waits (``delay_s=``) holds it, later calls queue;
  - **report-fed values** (``error_code``, ``warn_code``, ``mode``, ``tcp_offset``,
    ``tcp_load``, ``collision_sensitivity``, ``self_collision_params``,
    ``realtime_joint_speeds``) hold the SDK's initial zeros until the first
    report, ``first_report_s`` after construction (on the fake's clock), then
    refresh every ``report_period_s`` (5 Hz); a report calls the
    ``register_report_callback`` callbacks, the error/warn callback when the
    codes changed and the mode callback when the mode changed. The fake's
    reports are pushed when it is touched (a call, ``connected``,
    ``error_code``), so a waiter must read ``connected`` while it waits;
  - read calls turn codes 1 (error), 2 (warning) and 9 (not ready) into 0
    (``_check_code`` without ``is_move_cmd``), and so do ``set_mode``,
    ``set_state``, ``motion_enable`` and ``set_self_collision_detection``; move
    commands (``vc_set_cartesian_velocity``, ``set_tcp_load``) return 1 while the
    controller has an error, 9 unless enabled and in state 0, and count 2 as 0;
    the raw setters (``set_reduced_*``, ``set_fence_mode``, ``set_tcp_offset``,
    ``set_collision_sensitivity``, ``clean_error``, ``clean_warn``) return 1 with
    an error (and do nothing) and 2 with a warning flagged (and do it):
    ``check_private_protocol``'s state bits;
  - ``set_mode`` takes effect at the next ``set_state(0)``; a velocity command
    in another mode than 5 is answered 0 and does nothing (the SDK's mode
    check is commented out);
  - ``set_collision_sensitivity`` ends with ``set_state(0)``, as the SDK's does;
  - ``get_err_warn_code()`` asks the controller and is fresh;
  - ``clean_error`` cannot clear an emergency stop while it is engaged
    (:meth:`FakeXArmAPI.press_estop`), nor a servo error (C10-C17) before
    ``motion_enable(True)``;
  - ``duration`` of ``vc_set_cartesian_velocity`` is dropped below firmware 1.8.0;
  - ``emergency_stop()`` is ``set_state(4)`` retried, and returns ``None``.

  Faults to inject: :meth:`FakeXArmAPI.collide` (error C31, state 4),
  :meth:`~FakeXArmAPI.kill_link` (``connected: False``),
  :meth:`~FakeXArmAPI.lose_reports` (``connected: True, reported: False``),
  :meth:`~FakeXArmAPI.switch_mode` (someone else changes the mode),
  :meth:`~FakeXArmAPI.press_estop`, ``block={"name": seconds}`` (a call that
  hangs as on a dead link, once), ``delay_s={"name": seconds}`` (a call that
  always takes that long, as the SDK's own waits), ``warn_on={"name": code}``
  (the call is rejected with that warning), ``ignore_mode=True`` (the
  controller stays in its mode), ``estop=True`` (engaged at start), ``error_code=`` / ``warn_code=`` at start,
  ``version=`` of the firmware. ``latency_s`` (with ``advance``, the virtual
  clock's) is the time each blocking request takes (round trip and controller
  processing). With ``jacobian=`` the fake integrates the commanded tool twist
  into the joint angles on its clock, and raises C23 when a joint passes
  ``joint_limits``. Every call is recorded in ``calls``; :meth:`true_settings`
  is what the controller really has.
- :func:`make_fake_rs` builds a stand-in ``pyrealsense2`` module with
  ``pipeline``, ``config``, ``stream``, ``format``, ``option`` and the three
  post-processing filters, whose ``process`` records the order it ran in.
  ``wait_for_frames`` without frames left raises ``RuntimeError("Frame didn't
  arrive within N")`` after blocking ``N`` ms (through an injectable ``sleep``),
  or, with ``repeat_last``, keeps delivering the last frame (a stale stream).

Importing this module points ``GEOSERVO_STATE_DIR`` (where the xArm backend
keeps the controller's original settings) at a temporary folder, so that no
test touches the user's ``~/.local/state/geoservo``.
"""

from __future__ import annotations

import os
import tempfile
import threading
import time
import types
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from geoservo.hardware.xarm import pose_from_sdk, pose_to_sdk

os.environ["GEOSERVO_STATE_DIR"] = tempfile.mkdtemp(prefix="geoservo-test-state-")

# --------------------------------------------------------------------------- xArm

#: SDK calls that change nothing on the controller.
READ_ONLY = frozenset(
    {
        "__init__",
        "get_version",
        "get_err_warn_code",
        "get_joint_states",
        "get_servo_angle",
        "get_position",
        "get_reduced_states",
        "register_error_warn_changed_callback",
        "register_connect_changed_callback",
        "register_report_callback",
        "register_mode_changed_callback",
        "release_error_warn_changed_callback",
        "release_connect_changed_callback",
        "release_report_callback",
        "release_mode_changed_callback",
        "disconnect",
    }
)


class VirtualClock:
    """A clock that moves only when told: ``clock()`` reads it, ``advance(dt)`` / ``sleep(dt)`` move it."""

    def __init__(self, t: float = 1000.0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t

    def advance(self, dt: float) -> None:
        self.t += float(dt)

    sleep = advance


@dataclass
class Call:
    """One recorded SDK call (``t`` on the fake's clock)."""

    name: str
    args: tuple[Any, ...] = ()
    kwargs: dict[str, Any] = field(default_factory=dict)
    t: float = 0.0


#: The SDK's values of the report-fed attributes before the first report (``x3/base.py`` ``_init``).
_BEFORE_FIRST_REPORT: dict[str, Any] = {
    "error_code": 0,
    "warn_code": 0,
    "mode": 0,
    "tcp_offset": [0.0] * 6,
    "tcp_load": [0, [0, 0, 0]],
    "collision_sensitivity": 0,
    "self_collision": True,
    "qd": [0.0] * 7,
}


class FakeXArmAPI:
    """Stand-in for ``xarm.wrapper.XArmAPI`` (constructor connects, like the SDK)."""

    def __init__(
        self,
        port: str | None = None,
        is_radian: bool = False,
        do_not_open: bool = False,
        *,
        q: Sequence[float] = (0.1, 0.2, -0.3, 0.4, 0.5, -0.6),
        qd: Sequence[float] = (0.0,) * 6,
        fail: dict[str, int] | None = None,
        raise_on: dict[str, BaseException] | None = None,
        error_code: int = 0,
        warn_code: int = 0,
        reachable: bool = True,
        version: tuple[int, int, int] = (2, 3, 0),
        axis: int = 6,
        clock: Callable[[], float] = time.monotonic,
        report_period_s: float = 0.2,
        first_report_s: float = 0.0,
        block: dict[str, float] | None = None,
        delay_s: dict[str, float] | None = None,
        warn_on: dict[str, int] | None = None,
        ignore_mode: bool = False,
        estop: bool = False,
        jacobian: Callable[[np.ndarray], np.ndarray] | None = None,
        forward_kinematics: Callable[[np.ndarray], np.ndarray] | None = None,
        joint_limits: tuple[Sequence[float], Sequence[float]] | None = None,
        tcp_offset: Sequence[float] = (0.0,) * 6,
        position_offset_mm: Sequence[float] = (0.0, 0.0, 0.0),
        latency_s: float = 0.0,
        advance: Callable[[float], None] | None = None,
    ) -> None:
        self.port = port
        self.is_radian = is_radian
        self.calls: list[Call] = []
        self.fail = dict(fail or {})
        self.raise_on = dict(raise_on or {})
        self.block = dict(block or {})
        self.delay_s = dict(delay_s or {})
        self.warn_on = dict(warn_on or {})
        self.ignore_mode = ignore_mode
        self.clock = clock
        self.latency_s = latency_s
        self._advance = advance
        self.report_period_s = report_period_s
        self._lock = threading.RLock()  # the SDK's command lock
        self._true_error = error_code
        self._true_warn = warn_code
        self._estop = False
        self._enabled_since_error = False
        self._t0 = clock()
        self._first_report_at = self._t0 + first_report_s
        self._last_report: float | None = None
        self._reports_on = True
        self.reports = 0
        self._rep: dict[str, Any] = dict(_BEFORE_FIRST_REPORT)
        self._version = tuple(version)
        self._axis = axis
        self._true_mode = 0
        self._pending_mode = 0
        self.state = 4  # stopped until set_state(0)
        self.motion_enabled = False
        self._tcp_load: list[Any] = [0.82, [0.0, 0.0, 48.0]]
        self._tcp_offset = list(tcp_offset)
        self.q = [*q, 0.0]  # the SDK reports 7 joints
        self.qd = [*qd, 0.0]
        self.velocity = [0.0] * 6
        self.last_duration: float | None = None
        self._velocity_until = 0.0
        self._t_integrated = clock()
        self._jacobian = jacobian
        self._fk = forward_kinematics
        self._joint_limits = joint_limits
        self._position_offset_mm = list(position_offset_mm)
        self.reduced: list[Any] = [
            False,
            [750, -750, 750, -750, 900, -200],
            1000.0,
            3.14,
            [-6.28, 6.28, -2.06, 2.09, -3.93, 0.19, -6.28, 6.28, -1.69, 3.14, -6.28, 6.28, 0.0, 0.0],
            False,
            False,
        ]
        self._collision_sensitivity = 3
        self.self_collision = True
        self.estops = 0
        self._callbacks: dict[str, list[Callable[[Any], None]]] = {
            "error_warn": [],
            "connect": [],
            "report": [],
            "mode": [],
        }
        self._release = threading.Event()
        self._connected = False
        self.calls.append(Call("__init__", (port,), {"is_radian": is_radian}, clock()))
        if estop:
            self.press_estop()
        if not do_not_open and reachable:
            self._connected = True

    # -- properties of the real SDK (report-fed ones as the last report had them) --
    @property
    def connected(self) -> bool:
        self._tick()
        return self._connected

    @property
    def version_number(self) -> tuple[int, ...]:
        return self._version if self._connected else (0, 0, 0)

    @property
    def version(self) -> str:
        return "v" + ".".join(str(v) for v in self._version)

    @property
    def axis(self) -> int:
        return self._axis

    @property
    def error_code(self) -> int:
        self._tick()
        return int(self._rep["error_code"])

    @property
    def warn_code(self) -> int:
        self._tick()
        return int(self._rep["warn_code"])

    @property
    def mode(self) -> int:
        return int(self._rep["mode"])

    @property
    def tcp_offset(self) -> list[float]:
        return list(self._rep["tcp_offset"])

    @property
    def tcp_load(self) -> list[Any]:
        load = self._rep["tcp_load"]
        return [load[0], list(load[1])]

    @property
    def collision_sensitivity(self) -> int:
        return int(self._rep["collision_sensitivity"])

    @property
    def self_collision_params(self) -> list[Any]:
        return [self._rep["self_collision"], 0, []]

    @property
    def realtime_joint_speeds(self) -> list[float]:
        return list(self._rep["qd"])

    def true_settings(self) -> dict[str, Any]:
        """What the controller really has (not the reports): for tests."""
        return {
            "reduced": [list(v) if isinstance(v, list) else v for v in self.reduced],
            "tcp_offset": list(self._tcp_offset),
            "tcp_load": [self._tcp_load[0], list(self._tcp_load[1])],
            "collision_sensitivity": self._collision_sensitivity,
            "self_collision": self.self_collision,
            "mode": self._true_mode,
        }

    # -- the controller, simulated ------------------------------------------
    def _tick(self) -> None:
        """Integrate the motion and push a report when one is due."""
        now = self.clock()
        if self._jacobian is not None:
            dt = max(now - self._t_integrated, 0.0)
            if self._velocity_until < now:  # `duration` expired: the controller stops the arm
                moving_dt = max(self._velocity_until - self._t_integrated, 0.0)
            else:
                moving_dt = dt
            if moving_dt > 0 and any(self.velocity) and self.state == 0:
                v = np.asarray(self.velocity, float)
                xi = np.concatenate([v[:3] / 1000.0, v[3:]])
                q = np.asarray(self.q[:6], float)
                qd = np.linalg.pinv(self._jacobian(q)) @ xi
                q = q + qd * moving_dt
                self.q[:6] = [float(a) for a in q]
                self.qd[:6] = [float(a) for a in qd]
                if self._joint_limits is not None:
                    lo, hi = np.asarray(self._joint_limits[0]), np.asarray(self._joint_limits[1])
                    if np.any(q < lo) or np.any(q > hi):
                        self._fault(23)
            elif self.state != 0 or not any(self.velocity) or self._velocity_until < now:
                self.qd[:6] = [0.0] * 6
            self._t_integrated = now
        if not (self._connected and self._reports_on):
            return
        due = (
            now >= self._first_report_at
            if self._last_report is None
            else (now - self._last_report >= self.report_period_s)
        )
        if due:
            self._last_report = now
            self._push_report()

    def _push_report(self) -> None:
        """One report, as ``x3/base.py`` ``__handle_report_normal`` handles it (callbacks in its order)."""
        old = dict(self._rep)
        self._rep = {
            "error_code": self._true_error,
            "warn_code": self._true_warn,
            "mode": self._true_mode,
            "tcp_offset": list(self._tcp_offset),
            "tcp_load": [self._tcp_load[0], list(self._tcp_load[1])],
            "collision_sensitivity": self._collision_sensitivity,
            "self_collision": self.self_collision,
            "qd": list(self.qd),
        }
        self.reports += 1
        if (old["error_code"], old["warn_code"]) != (self._true_error, self._true_warn):
            for cb in list(self._callbacks["error_warn"]):
                cb({"error_code": self._true_error, "warn_code": self._true_warn})
        if old["mode"] != self._true_mode:
            for cb in list(self._callbacks["mode"]):
                cb({"mode": self._true_mode})
        for cb in list(self._callbacks["report"]):
            cb({})

    def _fault(self, code: int) -> None:
        self._true_error = code
        self._enabled_since_error = False
        self.state = 4
        self.velocity = [0.0] * 6

    def collide(self) -> None:
        """A collision: the controller raises C31 and stops (state 4); reported at the next tick."""
        self._fault(31)

    def press_estop(self) -> None:
        """The emergency stop is pushed (C1, state 4) and stays engaged until :meth:`release_estop`."""
        self._estop = True
        self._fault(1)

    def release_estop(self) -> None:
        """The emergency stop is released (C1 stays until ``clean_error``)."""
        self._estop = False

    def switch_mode(self, mode: int = 2) -> None:
        """Someone else switches the controller's mode (e.g. teach mode in xArm Studio)."""
        self._true_mode = self._pending_mode = int(mode)
        self.velocity = [0.0] * 6

    def kill_link(self) -> None:
        """The network link dies: calls return -1 and the connect callback fires."""
        self._connected = False
        for cb in list(self._callbacks["connect"]):
            cb({"connected": False, "reported": False})

    def lose_reports(self) -> None:
        """The report stream dies (the control socket still answers), as the SDK reports it."""
        self._reports_on = False
        for cb in list(self._callbacks["connect"]):
            cb({"connected": True, "reported": False})

    def velocity_at(self, t: float) -> list[float]:
        """The velocity the controller executes at time ``t``: zero once ``duration`` expired."""
        if self.state != 0 or t > self._velocity_until:
            return [0.0] * 6
        return list(self.velocity)

    def release_blocked(self) -> None:
        """Let blocked calls return (test teardown)."""
        self._release.set()

    # -- helpers --
    def _record(self, name: str, *args: Any, **kwargs: Any) -> int | None:
        with self._lock:  # the SDK's lock_require: one command at a time, a hung one blocks the rest
            self.calls.append(Call(name, args, kwargs, self.clock()))
            if self.latency_s and self._advance is not None:
                self._advance(self.latency_s)  # a blocking request: one round trip to the controller
            if name in self.block:
                self._release.wait(self.block.pop(name))
            if name in self.delay_s:
                time.sleep(self.delay_s[name])  # the SDK's own waits inside the call (real time)
            self._tick()
            if name in self.raise_on:
                raise self.raise_on[name]
            if name in self.fail:
                return self.fail[name]
            if not self._connected:
                return -1
            if name in self.warn_on:
                self._true_warn = self.warn_on.pop(name)
                return 2  # rejected: the reply carries the warning bit
            return None

    def _raw(self) -> int:
        """A raw setter's code after it ran: the reply's state bits (2 with a warning flagged)."""
        return 2 if self._true_warn else 0

    def names(self) -> list[str]:
        """Names of the recorded calls, in order."""
        return [c.name for c in self.calls]

    def velocity_calls(self) -> list[Call]:
        """The recorded ``vc_set_cartesian_velocity`` calls."""
        return [c for c in self.calls if c.name == "vc_set_cartesian_velocity"]

    def _set_ok(self) -> bool:
        """Whether a setting may change now (the controller refuses while it has an error)."""
        return self._true_error == 0

    # -- SDK methods (names and arguments as in xarm/wrapper/xarm_api.py) --
    def connect(
        self,
        port: str | None = None,
        baudrate: int | None = None,
        timeout: float | None = None,
        axis: int | None = None,
        **kwargs: Any,
    ) -> None:
        self.calls.append(Call("connect", (), {"port": port}, self.clock()))
        self._connected = True

    def disconnect(self) -> None:
        self.calls.append(Call("disconnect", (), {}, self.clock()))
        self._connected = False

    def _register(self, kind: str, name: str, callback: Any) -> bool:
        self.calls.append(Call(name, (callback,)))
        self._callbacks[kind].append(callback)
        return True

    def _release_cb(self, kind: str, name: str, callback: Any) -> bool:
        self.calls.append(Call(name, (callback,)))
        if callback in self._callbacks[kind]:
            self._callbacks[kind].remove(callback)
        return True

    def register_error_warn_changed_callback(self, callback: Any = None) -> bool:
        return self._register("error_warn", "register_error_warn_changed_callback", callback)

    def register_connect_changed_callback(self, callback: Any = None) -> bool:
        return self._register("connect", "register_connect_changed_callback", callback)

    def register_mode_changed_callback(self, callback: Any = None) -> bool:
        return self._register("mode", "register_mode_changed_callback", callback)

    def register_report_callback(
        self,
        callback: Any = None,
        report_cartesian: bool = True,
        report_joints: bool = True,
        report_state: bool = True,
        report_error_code: bool = True,
        report_warn_code: bool = True,
        report_mtable: bool = True,
        report_mtbrake: bool = True,
        report_cmd_num: bool = True,
    ) -> bool:
        return self._register("report", "register_report_callback", callback)

    def release_error_warn_changed_callback(self, callback: Any = None) -> bool:
        return self._release_cb("error_warn", "release_error_warn_changed_callback", callback)

    def release_connect_changed_callback(self, callback: Any = None) -> bool:
        return self._release_cb("connect", "release_connect_changed_callback", callback)

    def release_mode_changed_callback(self, callback: Any = None) -> bool:
        return self._release_cb("mode", "release_mode_changed_callback", callback)

    def release_report_callback(self, callback: Any = None) -> bool:
        return self._release_cb("report", "release_report_callback", callback)

    def get_version(self) -> tuple[int, str]:
        code = self._record("get_version")
        if code is not None:
            return code, "xArm is not connect"
        return 0, self.version

    def clean_error(self) -> int:
        code = self._record("clean_error")
        if code is not None:
            return code
        stuck = self._estop or (self._true_error in range(10, 18) and not self._enabled_since_error)
        if not stuck:
            self._true_error = 0
        return 1 if self._true_error else self._raw()

    def clean_warn(self) -> int:
        code = self._record("clean_warn")
        if code is not None:
            return code
        self._true_warn = 0
        return 1 if self._true_error else 0

    def motion_enable(self, enable: bool = True, servo_id: int | None = None) -> int:
        code = self._record("motion_enable", enable=enable, servo_id=servo_id)
        if code is not None:
            return 0 if code in (1, 2, 9) else code
        self.motion_enabled = bool(enable)
        self._enabled_since_error = bool(enable)
        return 0

    def set_mode(self, mode: int = 0, detection_param: int = 0) -> int:
        code = self._record("set_mode", mode, detection_param=detection_param)
        if code is not None:
            return 0 if code in (1, 2, 9) else code
        if not self.ignore_mode:
            self._pending_mode = int(mode)  # takes effect at set_state(0)
        return 0

    def _apply_state(self, state: int) -> None:
        if state == 0 and self._true_error:
            return  # refused (state 4 stays); the SDK's _check_code still says 0
        self.state = state
        if state == 0:
            self._true_mode = self._pending_mode
        if state == 4:
            self.velocity = [0.0] * 6

    def set_state(self, state: int = 0) -> int:
        code = self._record("set_state", state=state)
        if code is not None:
            return 0 if code in (1, 2, 9) else code
        self._apply_state(state)
        return 0

    def set_tcp_load(
        self, weight: float, center_of_gravity: Sequence[float], wait: bool = False, **kwargs: Any
    ) -> int:
        code = self._record("set_tcp_load", weight, list(center_of_gravity), wait=wait, **kwargs)
        if code is not None:
            return 0 if code == 2 else code
        if self._true_error:
            return 1
        if not self.motion_enabled or self.state != 0:
            return 9  # a move command (x3/base.py set_tcp_load: _check_code(is_move_cmd=True))
        self._tcp_load = [weight, list(center_of_gravity)]
        return 0

    def set_tcp_offset(
        self,
        offset: Sequence[float],
        is_radian: bool | None = None,
        wait: bool = True,
        **kwargs: Any,
    ) -> int:
        code = self._record("set_tcp_offset", list(offset), is_radian=is_radian, wait=wait)
        if code is not None:
            return code
        if not self._set_ok():
            return 1
        self._tcp_offset = list(offset)
        return self._raw()

    def get_joint_states(
        self, is_radian: bool | None = None, num: int = 3
    ) -> tuple[int, list[list[float]] | str]:
        code = self._record("get_joint_states", is_radian=is_radian, num=num)
        if code is not None and code not in (1, 2, 9):
            return code, "xArm is not connect"
        if self._version < (1, 9, 0):
            return -4, "command does not exist"
        return 0, [list(self.q), list(self.qd), [0.0] * 7]  # codes 1, 2, 9 read as 0

    def get_servo_angle(
        self, servo_id: int | None = None, is_radian: bool | None = None, is_real: bool = False
    ) -> tuple[int, list[float] | str]:
        code = self._record("get_servo_angle", servo_id=servo_id, is_radian=is_radian)
        if code is not None and code not in (1, 2, 9):
            return code, "xArm is not connect"
        return 0, list(self.q)

    def get_position(self, is_radian: bool | None = None) -> tuple[int, list[float] | str]:
        code = self._record("get_position", is_radian=is_radian)
        if code is not None and code not in (1, 2, 9):
            return code, "xArm is not connect"
        if self._fk is None:
            return 0, [300.0, 0.0, 300.0, np.pi, 0.0, 0.0]
        T = self._fk(np.asarray(self.q[:6], float)) @ pose_from_sdk(self._tcp_offset)
        pose = pose_to_sdk(T)
        return 0, [pose[i] + (self._position_offset_mm[i] if i < 3 else 0.0) for i in range(6)]

    def get_err_warn_code(self, show: bool = False, lang: str = "en") -> tuple[int, list[int]]:
        code = self._record("get_err_warn_code")
        if code is not None and code not in (1, 2, 9):
            return code, [int(self._rep["error_code"]), int(self._rep["warn_code"])]
        return 0, [self._true_error, self._true_warn]

    def vc_set_cartesian_velocity(
        self,
        speeds: Sequence[float],
        is_radian: bool | None = None,
        is_tool_coord: bool = False,
        check_mode: bool = True,
        duration: float = -1,
    ) -> int:
        code = self._record(
            "vc_set_cartesian_velocity",
            list(speeds),
            is_radian=is_radian,
            is_tool_coord=is_tool_coord,
            duration=duration,
        )
        if code is not None:
            return 0 if code == 2 else code
        if self._true_error:
            return 1  # HAS_ERROR: move commands report it
        if not self.motion_enabled or self.state != 0:
            return 9  # STATE_NOT_READY, as the SDK's _check_code gives for move commands
        if self._true_mode != 5:
            return 0  # the SDK's mode check is commented out: answered 0, nothing happens
        self.velocity = [float(s) for s in speeds]
        self.last_duration = duration if self._version >= (1, 8, 0) else -1
        hold = self.last_duration if self.last_duration and self.last_duration > 0 else float("inf")
        self._velocity_until = self.clock() + hold
        return 0

    def emergency_stop(self) -> None:
        with self._lock:
            self.calls.append(Call("emergency_stop", (), {}, self.clock()))
            self.estops += 1
            if self._connected:
                self.state = 4
                self.velocity = [0.0] * 6

    # -- reduced mode and collision settings (xarm/x3/xarm.py) --
    def get_reduced_states(self, is_radian: bool | None = None) -> tuple[int, list[Any]]:
        code = self._record("get_reduced_states", is_radian=is_radian)
        if code is not None and code not in (1, 2, 9):
            return code, []
        r = self.reduced
        return 0, [r[0], list(r[1]), r[2], r[3], list(r[4]), r[5], r[6]]

    def _setter(self, name: str, index: int, value: Any, *args: Any, **kwargs: Any) -> int:
        code = self._record(name, value, *args, **kwargs)
        if code is not None:
            return code
        if not self._set_ok():
            return 1
        self.reduced[index] = value
        return self._raw()

    def set_reduced_mode(self, on: bool) -> int:
        return self._setter("set_reduced_mode", 0, bool(on))

    def set_reduced_max_tcp_speed(self, speed: float) -> int:
        return self._setter("set_reduced_max_tcp_speed", 2, float(speed))

    def set_reduced_max_joint_speed(self, speed: float, is_radian: bool | None = None) -> int:
        return self._setter("set_reduced_max_joint_speed", 3, float(speed), is_radian=is_radian)

    def set_reduced_tcp_boundary(self, boundary: Sequence[float]) -> int:
        return self._setter("set_reduced_tcp_boundary", 1, [int(b) for b in boundary])

    def set_reduced_joint_range(self, joint_range: Sequence[float], is_radian: bool | None = None) -> int:
        return self._setter(
            "set_reduced_joint_range", 4, [float(j) for j in joint_range], is_radian=is_radian
        )

    def set_fence_mode(self, on: bool) -> list[int]:
        return [self._setter("set_fence_mode", 5, bool(on))]  # the SDK returns the reply list

    def set_collision_sensitivity(self, value: int, wait: bool = True) -> int:
        code = self._record("set_collision_sensitivity", value, wait=wait)
        if code is not None:
            return code
        if not self._set_ok():
            return 1
        self._collision_sensitivity = int(value)
        self._apply_state(0)  # the SDK ends it with set_state(0) (x3/xarm.py)
        return self._raw()

    def set_self_collision_detection(self, on_off: bool) -> int:
        code = self._record("set_self_collision_detection", on_off)
        if code is not None:
            return 0 if code in (1, 2, 9) else code
        self.self_collision = bool(on_off)
        return 0


def fake_factory(**kwargs: Any) -> tuple[list[FakeXArmAPI], Any]:
    """A factory ``(ip, is_radian=...) -> FakeXArmAPI`` and the list of APIs it made."""
    made: list[FakeXArmAPI] = []

    def factory(ip: str, is_radian: bool = False, **kw: Any) -> FakeXArmAPI:
        api = FakeXArmAPI(ip, is_radian=is_radian, **kwargs)
        made.append(api)
        return api

    return made, factory


# ------------------------------------------------------------------- pyrealsense2


class FakeFrame:
    """A depth frame: ``get_data``, ``get_timestamp`` (ms), ``get_frame_number``."""

    def __init__(self, data: np.ndarray, timestamp_ms: float, number: int) -> None:
        self.data = data
        self.timestamp_ms = timestamp_ms
        self.number = number
        self.history: list[str] = []

    def get_data(self) -> np.ndarray:
        return self.data

    def get_timestamp(self) -> float:
        return self.timestamp_ms

    def get_frame_number(self) -> int:
        return self.number

    def __bool__(self) -> bool:
        return True


class FakeFrameset:
    def __init__(self, depth: FakeFrame | None) -> None:
        self._depth = depth

    def get_depth_frame(self) -> Any:
        return self._depth if self._depth is not None else _EmptyFrame()


class _EmptyFrame:
    def __bool__(self) -> bool:
        return False


class _Filter:
    kind = "filter"

    def __init__(self, log: list[str]) -> None:
        self.options: dict[Any, float] = {}
        self._log = log

    def set_option(self, option: Any, value: float) -> None:
        self.options[option] = float(value)

    def get_option(self, option: Any) -> float:
        return self.options[option]

    def process(self, frame: FakeFrame) -> FakeFrame:
        out = FakeFrame(frame.data.copy(), frame.timestamp_ms, frame.number)
        out.history = [*frame.history, self.kind]
        self._log.append(self.kind)
        return out


@dataclass
class FakeRealSense:
    """State shared by the fake module's objects (what the tests inspect)."""

    frames: list[FakeFrame]
    depth_scale: float = 0.001
    intrinsics: Any = None
    filter_log: list[str] = field(default_factory=list)
    enabled_streams: list[tuple[Any, ...]] = field(default_factory=list)
    enabled_devices: list[str] = field(default_factory=list)
    started: int = 0
    stopped: int = 0
    fail_start: str | None = None
    wait_timeouts: list[int] = field(default_factory=list)
    last_processed: FakeFrame | None = None
    filters: list[_Filter] = field(default_factory=list)
    repeat_last: bool = False
    sleep: Callable[[float], None] = time.sleep
    blocked_ms: float = 0.0
    delivered: int = 0
    _last: FakeFrame | None = None


def make_fake_rs(
    frames: Sequence[FakeFrame],
    *,
    depth_scale: float = 0.001,
    width: int = 640,
    height: int = 480,
    fx: float = 383.2,
    fy: float = 384.1,
    ppx: float = 321.7,
    ppy: float = 238.4,
    fail_start: str | None = None,
    repeat_last: bool = False,
    sleep: Callable[[float], None] = time.sleep,
) -> tuple[types.SimpleNamespace, FakeRealSense]:
    """A fake ``pyrealsense2`` module and its shared state.

    When ``frames`` run out, ``wait_for_frames(timeout_ms)`` blocks for
    ``timeout_ms`` (through ``sleep``) and raises ``RuntimeError`` as
    librealsense does (a camera that stopped delivering); with
    ``repeat_last`` it returns the last frame again, same frame number (a
    stale stream).
    """
    st = FakeRealSense(
        repeat_last=repeat_last,
        sleep=sleep,
        frames=list(frames),
        depth_scale=depth_scale,
        intrinsics=types.SimpleNamespace(
            width=width, height=height, fx=fx, fy=fy, ppx=ppx, ppy=ppy, model=None, coeffs=[0] * 5
        ),
        fail_start=fail_start,
    )

    stream = types.SimpleNamespace(depth="stream.depth", color="stream.color")
    fmt = types.SimpleNamespace(z16="format.z16", bgr8="format.bgr8")
    option = types.SimpleNamespace(
        filter_magnitude="option.filter_magnitude",
        filter_smooth_alpha="option.filter_smooth_alpha",
        filter_smooth_delta="option.filter_smooth_delta",
        holes_fill="option.holes_fill",
    )

    class config:  # noqa: N801 (the SDK's class names are lower case)
        def enable_stream(self, stream_type: Any, *args: Any) -> None:
            st.enabled_streams.append((stream_type, *args))

        def enable_device(self, serial: str) -> None:
            st.enabled_devices.append(serial)

    class _Sensor:
        def get_depth_scale(self) -> float:
            return st.depth_scale

    class _Device:
        def first_depth_sensor(self) -> _Sensor:
            return _Sensor()

    class _VideoProfile:
        def get_intrinsics(self) -> Any:
            return st.intrinsics

    class _StreamProfile:
        def as_video_stream_profile(self) -> _VideoProfile:
            return _VideoProfile()

    class _Profile:
        def get_device(self) -> _Device:
            return _Device()

        def get_stream(self, stream_type: Any, stream_index: int = -1) -> _StreamProfile:
            assert stream_type == stream.depth
            return _StreamProfile()

    class pipeline:  # noqa: N801
        def __init__(self) -> None:
            self._running = False

        def start(self, cfg: Any = None) -> _Profile:
            if st.fail_start:
                raise RuntimeError(st.fail_start)
            self._running = True
            st.started += 1
            return _Profile()

        def wait_for_frames(self, timeout_ms: int = 5000) -> FakeFrameset:
            st.wait_timeouts.append(timeout_ms)
            if not self._running:
                raise RuntimeError("wait_for_frames cannot be called before start()")
            if not st.frames:
                if st.repeat_last and st._last is not None:
                    return FakeFrameset(st._last)
                st.sleep(timeout_ms / 1000.0)
                st.blocked_ms += timeout_ms
                raise RuntimeError(f"Frame didn't arrive within {timeout_ms}")
            st._last = st.frames.pop(0)
            st.delivered += 1
            return FakeFrameset(st._last)

        def stop(self) -> None:
            self._running = False
            st.stopped += 1

    def _make_filter(kind: str) -> type[_Filter]:
        class F(_Filter):
            def __init__(self) -> None:
                super().__init__(st.filter_log)
                self.kind = kind
                st.filters.append(self)

        F.__name__ = kind
        return F

    module = types.SimpleNamespace(
        pipeline=pipeline,
        config=config,
        stream=stream,
        format=fmt,
        option=option,
        spatial_filter=_make_filter("spatial"),
        temporal_filter=_make_filter("temporal"),
        hole_filling_filter=_make_filter("hole_filling"),
        decimation_filter=_make_filter("decimation"),
    )
    return module, st
