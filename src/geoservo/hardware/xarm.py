"""UFactory xArm backend: Cartesian velocity mode through ``xarm-python-sdk``.

This is how the paper's hardware ran: the controller's flange body twist is
sent with ``vc_set_cartesian_velocity(..., is_tool_coord=True, duration=...)``
in mode 5 (Cartesian velocity control). Units at this boundary, as the SDK
takes them:

- linear speeds in **mm/s** (geoservo uses m/s: the backend multiplies by 1000),
- angular speeds in rad/s (``is_radian=True``),
- TCP offset and payload centre of gravity in **mm** (geoservo uses m),
- joint angles / speeds read back in rad, rad/s (``is_radian=True``).

What the SDK does that the backend works around (xarm-python-sdk 1.18; paths
inside the ``xarm`` package):

- **Waits inside calls.** ``set_tcp_offset(wait=True)`` and
  ``set_collision_sensitivity`` wait for every task to finish and then sleep
  0.5 s (``x3/xarm.py`` ``wait_all_task_finish``), ``motion_enable``'s reply
  may take 5 s (``core/wrapper/uxbus_cmd.py`` ``motion_en``): the connect and
  restore calls get the budgets of :data:`~geoservo.hardware.xarm_codes.CALL_BUDGETS`,
  derived from those waits; the 100 Hz loop calls keep ``safety.call_timeout_s``.
- **One command lock.** Every SDK command holds one lock while it waits for
  its reply (``core/wrapper/uxbus_cmd.py`` ``lock_require``): a call that hangs on
  a dead link blocks every later one, the stop included. A call that times
  out (geoservo's budget, or the SDK's own code 3) is taken as a dead link:
  no further call is sent while it is pending (at most one thread is ever
  left behind), and the error says that the controller stops the arm by
  itself ``duration`` after the last velocity command.
- **Reports.** ``tcp_offset``, ``tcp_load``, ``collision_sensitivity``, ``mode``,
  ``self_collision_params`` and ``realtime_joint_speeds`` are fields of the 5 Hz
  report (``x3/base.py`` ``_handle_report_data``) and read as zeros before the
  first one; there is no command that asks for the TCP offset or the mode.
  The backend counts reports with ``register_report_callback`` and waits
  (bounded) for them before reading such a value. A lost report stream
  (``connect_changed`` with ``reported: False``, ``x3/base.py``
  ``_report_thread_handle``) ends the run: the reports carry the error codes.
- **Read calls report controller errors (codes 1, 2) and "not ready" (9) as
  success** and ``error_code`` is a cached value: the backend reads fresh codes
  with ``get_err_warn_code()`` after any failed call and before restoring.
- **Warnings.** Setters that return the raw reply code return 2 while a
  warning is flagged (``core/wrapper/uxbus_cmd_tcp.py`` ``check_private_protocol``:
  state bit 0x20); the SDK's ``_check_code`` counts 2 as success. So does the
  backend, unless the warning is new since the last fresh read (then the
  command itself raised it, e.g. warning 12, parameter error, and it failed).
- **The mode is not checked** by ``vc_set_cartesian_velocity`` (the check is
  commented out in ``x3/xarm.py``): in another mode a command is answered 0 and
  does nothing. The mode is read back (from the reports) after
  ``set_mode(5)``/``set_state(0)`` and watched during the run
  (``register_mode_changed_callback``).
- below firmware 1.8.0 ``duration`` is silently dropped (no controller-side
  auto-stop): such firmware is refused.

The controller settings a run changes are saved first (the user's originals,
:mod:`geoservo.hardware.xarm_settings`) and restored on disconnect only when a
fresh error read says the controller is clean and the link is up.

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
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from geoservo._types import FloatArray
from geoservo.hardware.errors import UnsafeCommandError, XArmError
from geoservo.hardware.interfaces import Device, JointState
from geoservo.hardware.safety import SafetyConfig, check_finite
from geoservo.hardware.xarm_codes import (
    _HINTS,
    API_CODES,
    CALL_BUDGETS,
    CONTROLLER_ERRORS,
    MODE_NAMES,
    SDK_REPORT_TIMEOUT_S,
    SERVO_ERRORS,
    BusyError,
    CallRunner,
    CallTimeoutError,
    _to_int,
    _version_text,
    _version_tuple,
    controller_fault,
    error_at_start,
    error_text,
    flange_to_tcp_twist,
    hint_for,
    link_lost_fault,
    mode_left_fault,
    mode_readback_error,
    new_warning_error,
    no_report_error,
    pose_from_sdk,
    pose_to_sdk,
    report_lost_fault,
    run_in_thread,
    still_set_error,
    twist_to_sdk_speeds,
    warning_text,
)
from geoservo.hardware.xarm_settings import (
    REDUCED_SPEED_MARGIN,
    ControllerSettings,
    ReducedState,
    SettingsStore,
    default_settings_path,
    read_settings,
    reduced_settings,
    restore_settings,
    write_reduced,
)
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
#: How often a wait for a report looks again, s.
REPORT_POLL_S = 0.02
#: When no stop can be sent, the stop waits ``duration`` after the last command plus this
#: (the command reaches the controller, and its timer starts, a little after it is sent), s.
DURATION_MARGIN_S = 0.05


#: Firmware needed for the ``duration`` of velocity commands (the controller-side auto-stop).
MIN_FIRMWARE: tuple[int, int, int] = (1, 8, 0)
#: Firmware needed for ``get_joint_states`` (older: ``get_servo_angle`` + ``realtime_joint_speeds``).
JOINT_STATES_FIRMWARE: tuple[int, int, int] = (1, 9, 0)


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
            present (``--clear-errors``); without it, connect refuses an error
            (a warning is logged: commands still execute under it).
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
                "xarm.port_offset must be an integer in 0..30000 (0 for a real arm), "
                f"got {self.port_offset!r}"
            )


def _default_api_factory(port_offset: int = 0) -> Callable[..., Any]:
    from geoservo.hardware.xarm_ports import sdk_api_factory

    return sdk_api_factory(port_offset)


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
        clock: clock for :attr:`JointState.t` and the report waits, s (default ``time.monotonic``).
        sleep: sleep function of the settle pauses and the report waits (injectable for tests).
        settings_path: the file that keeps the controller's original settings
            while a run has its own on it (default :func:`default_settings_path`).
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
        settings_path: str | Path | None = None,
    ) -> None:
        self.config = config
        self.safety = safety if safety is not None else SafetyConfig()
        self._factory = api_factory if api_factory is not None else _default_api_factory(config.port_offset)
        self._joint_limits = joint_limits
        self._clock = clock
        self._sleep = sleep
        path = (
            settings_path
            if settings_path is not None
            else default_settings_path(config.ip, config.port_offset)
        )
        #: the user's original controller settings on disk.
        self.settings_store = SettingsStore(path, config.ip)
        self._api: Any = None
        self._runner = CallRunner()
        self._callbacks: list[tuple[str, Callable[[Any], None]]] = []
        self._reset()
        #: firmware version read on connect, ``(major, minor, revision)``.
        self.firmware: tuple[int, int, int] | None = None
        #: the controller's TCP frame in the flange frame (4, 4), m, after connect.
        self.T_flange_tcp: FloatArray = np.eye(4)
        #: the reduced-mode settings read back after they were written.
        self.reduced_state: ReducedState | None = None

    def _reset(self) -> None:
        self._ready = False
        self._fault: XArmError | None = None
        self._fault_raised = False
        self._link_dead = False
        self._mode_fault = False
        self._watch_mode = False
        self._estopped = False
        self._stop_skipped = False
        self._last_command_t: float | None = None
        self._use_joint_states = True
        self._reports = 0
        self._report_counting = False
        self._last_warn = 0
        self._warn_logged: set[int] = set()
        self._cleaning_warn = False
        self._originals: ControllerSettings | None = None
        self._originals_from_file = False
        self._wrote = False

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
        """The fault that ends the run (controller error, lost link or report stream, mode change)."""
        return self._fault

    @property
    def estopped(self) -> bool:
        """Whether :meth:`emergency_stop` was issued on this connection."""
        return self._estopped

    @property
    def originals(self) -> ControllerSettings | None:
        """The user's settings this run changed (restored on disconnect), SDK units."""
        return self._originals

    def _budget(self, key: str | None) -> tuple[float, str]:
        """The time allowed for a call and where it comes from (``None``: a loop call)."""
        loop = self.safety.call_timeout_s
        if key is None:
            return loop, "safety.call_timeout_s"
        b = CALL_BUDGETS[key]
        return max(b.seconds, loop), f"the SDK's own waits in {key}: {b.source}"

    def _duration_note(self, probable: bool = True) -> str:
        if not self._ready:
            return "nothing was moving (no velocity command had been sent)"
        why = (
            "the link is probably dead, so no stop can be sent in time" if probable else "no stop can be sent"
        )
        return (
            f"{why}: the controller stops the arm by itself {self.safety.command_duration_s:.2f} s after the "
            "last velocity command (duration)"
        )

    def _set_fault(self, err: XArmError, raised: bool = False) -> XArmError:
        if self._fault is None:
            self._fault = err
            self._fault_raised = raised
        elif raised and self._fault is err:
            self._fault_raised = True
        return err

    def _dead_link(self, call: str, code: int, detail: str) -> XArmError:
        """A call that timed out or found the link closed: a probable dead link (raised by the caller)."""
        self._link_dead = True
        err = XArmError(call, code, hint=hint_for(code), detail=f"{detail}; {self._duration_note()}")
        return self._set_fault(err, raised=True)

    def _codes(self, budget: str | None = None) -> tuple[int | None, int | None]:
        """Fresh controller codes from ``get_err_warn_code()`` (not the cached attributes)."""
        api = self._api
        if api is None:
            return None, None
        try:
            code, value = self._runner.run(
                "get_err_warn_code()", api.get_err_warn_code, self._budget(budget)[0]
            )
        except CallTimeoutError:
            self._link_dead = True
            return None, None
        except Exception:  # busy, or the SDK itself failed to read them
            return None, None
        if _to_int(code) == 0:
            return _to_int(value[0]), _to_int(value[1])
        if _to_int(code) in (3, -1):
            self._link_dead = True
        return None, None

    def _error(self, call: str, code: int | None, detail: str = "") -> XArmError:
        err, warn = self._codes()
        if err:
            detail = (detail + "; " if detail else "") + f"the controller has error {error_text(err)}"
        exc = XArmError(call, code, err, warn, hint_for(code, err), detail)
        if err:  # a controller error: it has stopped the arm (state 4); leave the controller alone
            self._set_fault(exc, raised=True)
        return exc

    def _check(self, call: str, ret: Any) -> Any:
        """Check an SDK return: an int code, or a ``(code, value)`` tuple; return the value.

        ``set_fence_mode`` returns the raw reply list ``[code, ...]``: its first
        entry is taken as the code. Code 2 is success with a warning flagged
        (:meth:`_warned`); codes 3 (the SDK's reply timeout) and -1 (not
        connected) mean a dead link.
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
        if icode == 0:
            return value
        if icode == 3:
            raise self._dead_link(
                call,
                3,
                "the SDK's reply timeout expired (core/wrapper/uxbus_cmd_tcp.py recv_modbus_response)",
            )
        if icode == -1:
            raise self._dead_link(
                call, -1, "the SDK reports the link closed (x3/decorator.py xarm_is_connected)"
            )
        if icode == 2:
            return self._warned(call, value)
        raise self._error(call, icode)

    def _warned(self, call: str, value: Any) -> Any:
        """Code 2: the command ran while a warning is flagged; fail only if the command raised it."""
        err, warn = self._codes("get_err_warn_code")
        if err:
            raise XArmError(call, 2, err, warn, hint_for(2, err), "the controller reports an error")
        if warn and warn != self._last_warn:
            self._last_warn = warn
            raise new_warning_error(call, warn)
        if warn and warn not in self._warn_logged:
            self._warn_logged.add(warn)
            log.warning(
                "xArm %s returned code 2: executed with %s flagged (the SDK counts code 2 as success, "
                "x3/base.py _check_code); clear it with --clear-errors or in xArm Studio",
                call,
                warning_text(warn),
            )
        if warn and self.config.clear_errors and not self.config.dry_run and not self._cleaning_warn:
            self._clean_warn()
        return value

    def _clean_warn(self) -> None:
        self._cleaning_warn = True
        try:
            self._call("clean_warn()", self.api.clean_warn, budget="clean_warn", check_fault=False)
            self._last_warn = 0
            log.info("controller warning cleared (--clear-errors)")
        except XArmError as exc:
            log.error("%s", exc)
        finally:
            self._cleaning_warn = False

    def _call(
        self,
        call: str,
        fn: Callable[..., Any],
        *args: Any,
        budget: str | None = None,
        check_fault: bool = True,
        **kwargs: Any,
    ) -> Any:
        """One SDK call within its budget (``budget``: a :data:`CALL_BUDGETS` key; ``None``: a loop call)."""
        if check_fault:
            self._raise_fault()
        timeout, source = self._budget(budget)
        try:
            ret = self._runner.run(call, fn, timeout, *args, **kwargs)
        except XArmError:
            raise
        except BusyError as busy:
            raise self._dead_link(
                call,
                3,
                f"not sent: the SDK is still waiting for the answer to {busy.call} (all SDK commands share "
                "one lock, core/wrapper/uxbus_cmd.py lock_require)",
            ) from None
        except CallTimeoutError:
            raise self._dead_link(call, 3, f"no answer within {timeout:.3g} s ({source})") from None
        except Exception as exc:
            raise self._error(call, None, f"the SDK raised {type(exc).__name__}: {exc}") from exc
        return self._check(call, ret)

    def _raise_fault(self) -> None:
        if self._fault is not None:
            self._fault_raised = True
            raise self._fault

    # -- SDK callbacks (run on the SDK's report thread) -------------------------

    def _on_report(self, item: Any) -> None:
        self._reports += 1

    def _on_error_warn(self, item: Any) -> None:
        err = _to_int(item.get("error_code")) if isinstance(item, dict) else None
        warn = _to_int(item.get("warn_code")) if isinstance(item, dict) else None
        if err and self._fault is None:
            log.error("%s", self._set_fault(controller_fault(err, warn)))
        elif warn:
            log.warning("xArm controller %s", warning_text(warn))

    def _on_connect_changed(self, item: Any) -> None:
        connected = bool(item.get("connected", True)) if isinstance(item, dict) else True
        reported = bool(item.get("reported", True)) if isinstance(item, dict) else True
        if not connected:
            self._link_dead = True
            if self._fault is None:
                log.error("%s", self._set_fault(link_lost_fault(self._duration_note(probable=False))))
        elif not reported and self._fault is None:
            log.error("%s", self._set_fault(report_lost_fault()))

    def _on_mode_changed(self, item: Any) -> None:
        mode = _to_int(item.get("mode")) if isinstance(item, dict) else None
        if self._watch_mode and mode != MODE_CARTESIAN_VELOCITY and self._fault is None:
            self._mode_fault = True
            log.error("%s", self._set_fault(mode_left_fault(mode)))

    def _register_callbacks(self, api: Any) -> None:
        report_kwargs = {
            k: False
            for k in (
                "report_cartesian",
                "report_joints",
                "report_state",
                "report_error_code",
                "report_warn_code",
                "report_mtable",
                "report_mtbrake",
                "report_cmd_num",
            )
        }
        for name, cb, kwargs in (
            ("error_warn_changed", self._on_error_warn, {}),
            ("connect_changed", self._on_connect_changed, {}),
            ("report", self._on_report, report_kwargs),
            ("mode_changed", self._on_mode_changed, {}),
        ):
            register = getattr(api, f"register_{name}_callback", None)
            if register is None:
                log.warning("the xArm SDK has no register_%s_callback", name)
                continue
            register(cb, **kwargs)
            self._callbacks.append((name, cb))
            if name == "report":
                self._report_counting = True

    def _release_callbacks(self, api: Any) -> None:
        for name, cb in self._callbacks:
            release = getattr(api, f"release_{name}_callback", None)
            if release is not None:
                try:
                    release(cb)
                except Exception:
                    log.exception("release_%s_callback failed", name)
        self._callbacks = []

    def _wait_reports(self, n: int, what: str, *, check_fault: bool = True) -> None:
        """Wait (bounded by :data:`SDK_REPORT_TIMEOUT_S`) until ``n`` reports have come since connect.

        The SDK calls the report callback in the middle of parsing a report
        (``x3/base.py``: ``__handle_report_normal`` calls it, the rich part with
        ``self_collision_params`` and ``realtime_joint_speeds`` follows), so one
        report gives the TCP offset, load, collision sensitivity and mode, two
        give every report-fed value.
        """
        if not self._report_counting:
            return
        api = self.api
        t_end = self._clock() + SDK_REPORT_TIMEOUT_S
        real_end = time.monotonic() + SDK_REPORT_TIMEOUT_S  # bounded even on a frozen test clock
        while self._reports < n:
            if check_fault:
                self._raise_fault()
            if not bool(getattr(api, "connected", False)):
                raise self._dead_link(what, -1, "the link closed while waiting for a report")
            if self._clock() >= t_end or time.monotonic() >= real_end:
                raise no_report_error(what)
            self._sleep(REPORT_POLL_S)

    # -- Arm interface ---------------------------------------------------------

    def connect(self) -> None:
        """Connect by IP, check the arm, and (unless a dry run) prepare velocity mode.

        Checks (all runs): the link, the first report (bounded wait), the
        firmware (>= 1.8.0 for ``duration``), the axis count (6), no controller
        error (fresh ``get_err_warn_code``; cleared with ``clear_errors``, else
        refused; an emergency stop that is still pressed is refused anyway), the
        controller's TCP offset (from the report). Then, unless ``dry_run``: the
        originals of every setting the run changes are read and saved
        (:attr:`settings_store`), ``motion_enable(True)``, ``set_mode(0)``,
        ``set_state(0)``, the TCP offset and payload (only the ones given), the
        reduced mode, collision settings (only those given), ``set_mode(5)``,
        ``set_state(0)``, and the mode read back from the reports. Every code
        is checked; on a failure the settings already written are restored (if
        the controller is clean), the link is closed and the error raised.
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
        self._reset()
        try:
            if not bool(getattr(api, "connected", False)):
                raise self._error(f"XArmAPI({cfg.ip!r})", -1, "not connected after construction")
            self._register_callbacks(api)
            self._wait_reports(1, "first report", check_fault=False)
            self._check_arm(api)
            if not self._use_joint_states:
                self._wait_reports(2, "first full report")  # realtime_joint_speeds: the rich part
            self._read_tcp_offset(api)
            if cfg.dry_run:
                self._note_unrestored()
            else:
                self._prepare(api)
        except BaseException:
            self._ready = self._watch_mode = False
            if self._wrote:
                self._restore_or_keep(api)
            elif self._originals is not None and not self._originals_from_file:
                self.settings_store.clear()  # nothing was written: the controller has its own settings
            self._release_callbacks(api)
            self._api = None
            self._close(api)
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
            text = self._call("get_version()", api.get_version, budget="get_version", check_fault=False)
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
        self._check_codes_at_start(api)

    def _read_codes(self, api: Any, call: str = "get_err_warn_code()") -> tuple[int, int]:
        value = self._call(call, api.get_err_warn_code, budget="get_err_warn_code", check_fault=False)
        return _to_int(value[0]) or 0, _to_int(value[1]) or 0

    def _check_codes_at_start(self, api: Any) -> None:
        """Refuse a controller error (or clear it: servo errors after ``motion_enable``); log a warning."""
        cfg = self.config
        err, warn = self._read_codes(api)
        self._last_warn = warn  # a code 2 with this warning is not a new one
        if err and (not cfg.clear_errors or cfg.dry_run):
            raise error_at_start(err, warn, cfg.dry_run)
        if err:
            log.warning("clearing controller error %s (--clear-errors)", error_text(err))
            if err in SERVO_ERRORS:  # a servo error clears only with the motors enabled again
                self._call(
                    "motion_enable(True)",
                    api.motion_enable,
                    enable=True,
                    budget="motion_enable",
                    check_fault=False,
                )
            try:
                self._call("clean_error()", api.clean_error, budget="clean_error", check_fault=False)
            except XArmError as exc:  # 1: the error is still there; say which below
                log.debug("clean_error(): %s", exc)
            self._wait_reports(self._reports + 2, "the reports after clean_error()", check_fault=False)
            err, warn = self._read_codes(api, "get_err_warn_code() after clean_error()")
            if err:
                raise still_set_error(err, warn)
            if self._fault is not None and self._fault.error_code:
                self._fault = None  # the error just cleared, as the reports had it before
        if warn:
            if cfg.clear_errors and not cfg.dry_run:
                log.warning("clearing controller %s (--clear-errors)", warning_text(warn))
                self._call("clean_warn()", api.clean_warn, budget="clean_warn", check_fault=False)
                _, warn = self._read_codes(api)
            else:
                log.warning(
                    "the controller has %s: commands still execute under a warning (the SDK counts code 2 as "
                    "success); clear it with --clear-errors or in xArm Studio",
                    warning_text(warn),
                )
        self._last_warn = warn

    def _read_tcp_offset(self, api: Any) -> None:
        """The TCP frame: the one to be written, else the controller's (report-fed: after a report)."""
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

    def _note_unrestored(self) -> None:
        stale = self.settings_store.load()
        if stale is not None:
            log.warning(
                "the previous geoservo run on %s did not restore the controller's settings: the controller "
                "still has geoservo's; the originals (%s) are in %s (a dry run changes nothing)",
                self.config.ip,
                stale.describe(),
                self.settings_store.path,
            )

    def _capture_originals(self, api: Any) -> None:
        """Read (and save, before anything is written) the settings this run changes."""
        found = read_settings(
            api, self.safety, self._call, lambda: self._wait_reports(2, "first full report")
        )
        stale = self.settings_store.load()
        if stale is not None:
            log.warning(
                "the previous geoservo run on %s did not restore the controller's settings (%s): its saved "
                "originals (%s) are taken as the user's, not what the controller has now (%s)",
                self.config.ip,
                self.settings_store.path,
                stale.describe(),
                found.describe(),
            )
            self._originals, self._originals_from_file = stale.over(found), True
        else:
            self._originals = found
        if not self._originals.empty():
            self.settings_store.save(self._originals)

    def _prepare(self, api: Any) -> None:
        cfg, sc = self.config, self.safety
        self._capture_originals(api)
        self._call("motion_enable(True)", api.motion_enable, enable=True, budget="motion_enable")
        self._call("set_mode(0)", api.set_mode, MODE_POSITION, budget="set_mode")
        self._call("set_state(0)", api.set_state, state=STATE_READY, budget="set_state")
        self._sleep(cfg.settle_s)
        if sc.tcp_offset is not None:
            off = sc.tcp_offset
            offset = [off[0] * 1000.0, off[1] * 1000.0, off[2] * 1000.0, *off[3:]]
            self._wrote = True
            self._call(
                "set_tcp_offset",
                api.set_tcp_offset,
                offset,
                is_radian=True,
                wait=True,
                budget="set_tcp_offset",
            )
        if sc.payload_kg is not None:
            com_mm = [c * 1000.0 for c in sc.payload_com]
            self._wrote = True
            self._call(
                "set_tcp_load", api.set_tcp_load, sc.payload_kg, com_mm, wait=True, budget="set_tcp_load"
            )
        if sc.reduced_mode:
            self._set_reduced(api)
        if sc.collision_sensitivity is not None:
            self._wrote = True
            self._call(
                f"set_collision_sensitivity({sc.collision_sensitivity})",
                api.set_collision_sensitivity,
                sc.collision_sensitivity,
                budget="set_collision_sensitivity",
            )
        if sc.self_collision_detection is not None:
            self._wrote = True
            self._call(
                "set_self_collision_detection",
                api.set_self_collision_detection,
                bool(sc.self_collision_detection),
                budget="set_self_collision_detection",
            )
        self._call("set_mode(5)", api.set_mode, MODE_CARTESIAN_VELOCITY, budget="set_mode")
        self._call("set_state(0)", api.set_state, state=STATE_READY, budget="set_state")
        seen = self._reports
        self._sleep(cfg.settle_s)
        self._check_mode(api, seen)
        self._watch_mode = True

    def _check_mode(self, api: Any, seen: int) -> None:
        """The mode from the second report after ``set_state(0)`` (report ``seen``): 5, or refuse.

        There is no command that reads the mode (``wrapper/xarm_api.py``: ``mode``
        is a report field), and ``vc_set_cartesian_velocity`` does not check it.
        """
        self._wait_reports(seen + 2, "set_mode(5) read-back")
        mode = _to_int(getattr(api, "mode", None))
        if mode != MODE_CARTESIAN_VELOCITY:
            raise mode_readback_error(mode)

    def reduced_settings(self) -> ReducedState:
        """The reduced mode this run writes (:func:`~geoservo.hardware.xarm_settings.reduced_settings`).

        The TCP speed is the host's flange limits at the controller's TCP point
        (``T_flange_tcp``), where the controller checks it.
        """
        return reduced_settings(self.safety, self._joint_limits, self.T_flange_tcp)

    def _set_reduced(self, api: Any) -> None:
        want = self.reduced_settings()
        self._wrote = True
        write_reduced(api, want, "reduced mode", self._call)
        value = self._call(
            "get_reduced_states", api.get_reduced_states, is_radian=True, budget="get_reduced_states"
        )
        back = ReducedState.from_sdk(value)
        self.reduced_state = back
        prev = self._originals.reduced if self._originals is not None else None
        log.info(
            "controller reduced mode: on=%s, TCP <= %.1f mm/s, joints <= %.4f rad/s, boundary %s mm, "
            "fence=%s (the user's: %s)",
            back.on,
            back.tcp_speed,
            back.joint_speed,
            back.tcp_boundary,
            back.fence_on,
            "?" if prev is None else f"on={prev.on}, {prev.tcp_speed:.1f} mm/s",
        )
        if not back.on or abs(back.tcp_speed - want.tcp_speed) > 1.0:
            raise XArmError(
                "reduced mode read-back",
                None,
                detail=f"wrote TCP speed {want.tcp_speed} mm/s, reduced mode on, read back {back}",
            )

    # -- restoring the user's settings -----------------------------------------

    def _why_not_restore(self, api: Any) -> str | None:
        """Why the controller must be left alone now (``None``: a fresh read says it is clean)."""
        if not bool(getattr(api, "connected", False)):
            return "the link is down"
        if self._link_dead:
            return "the controller did not answer in time (a probable dead link)"
        pending = self._runner.pending()
        if pending is not None:
            return f"the SDK is still waiting for the answer to {pending}"
        if self._mode_fault:
            return "someone else changed the controller's mode"
        try:
            err, warn = self._read_codes(api, "get_err_warn_code() before restoring")
        except XArmError as exc:
            return f"the fresh error read failed ({exc})"
        if err:
            return f"the controller reports error {error_text(err)}"
        self._last_warn = warn
        return None

    def _restore_or_keep(self, api: Any) -> None:
        """Restore the user's settings if the controller is clean; else keep them on disk for the next run."""
        o = self._originals
        if o is None or o.empty():
            return
        why = self._why_not_restore(api)
        if why is None and restore_settings(api, o, self._call, lambda: self._link_dead):
            self.settings_store.clear()
            self._originals = None
            log.info("controller settings restored: %s", o.describe())
            return
        log.error(
            "the xArm's settings were left as geoservo set them (%s); the user's originals (%s) are kept in "
            "%s and the next connect takes them as the originals (restored at its end); or set them in "
            "xArm Studio",
            why or "a restore call failed",
            o.describe(),
            self.settings_store.path,
        )

    # -- state and commands ---------------------------------------------------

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
        self._raise_fault()  # a report that came in during the read
        return JointState(t=t, q=q, qd=qd)

    def tcp_pose(self) -> FloatArray:
        """The controller's TCP pose in the base frame (``get_position``), (4, 4), m."""
        value = self._call(
            "get_position(is_radian=True)", self.api.get_position, is_radian=True, budget="get_position"
        )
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

    def _send_speeds(self, speeds: Sequence[float], call: str, check_fault: bool = True) -> None:
        api = self.api
        if check_fault:
            self._raise_fault()
        if any(speeds):
            self._last_command_t = self._clock()  # it may reach the controller even if its reply does not
        self._call(
            call,
            api.vc_set_cartesian_velocity,
            list(speeds),
            is_radian=True,
            is_tool_coord=True,
            duration=self.safety.command_duration_s,
            check_fault=check_fault,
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
        """The SDK's ``emergency_stop()`` (``set_state(4)``, retried), bounded by the call timeout.

        Not sent on a link the SDK reports closed (its retry loop would only
        spin for 3 s, ``x3/xarm.py`` ``emergency_stop``) or while an earlier call
        still holds the SDK's command lock.
        """
        api = self._api
        if api is None or self.config.dry_run:
            return
        self._estopped = True
        duration = self.safety.command_duration_s
        if not bool(getattr(api, "connected", False)):
            log.error(
                "emergency_stop() not sent: the link is closed; the controller stops the arm %.2f s after "
                "the last velocity command (duration)",
                duration,
            )
            return
        try:
            self._runner.run("emergency_stop()", api.emergency_stop, self.safety.call_timeout_s)
            log.warning("xArm emergency_stop() issued")
        except BusyError as busy:
            log.error(
                "emergency_stop() not sent: the SDK is still waiting for the answer to %s (one command "
                "lock); the controller stops the arm %.2f s after the last velocity command (duration)",
                busy.call,
                duration,
            )
        except CallTimeoutError:
            self._link_dead = True
            log.error(
                "emergency_stop() did not return within %.3g s; the controller stops the arm "
                "%.2f s after the last velocity command (duration)",
                self.safety.call_timeout_s,
                duration,
            )
        except Exception:
            log.exception("emergency_stop() raised")

    def stop(self) -> None:
        """Bring the arm to rest: zero velocity; if that fails, ``emergency_stop()``.

        - After a controller error (the arm already stopped itself, state 4) the
          zero-velocity command cannot succeed: ``emergency_stop()`` is issued
          once instead and nothing is raised.
        - On a dead link (a call timed out, code 3 / -1, or the link closed)
          nothing is sent (it would queue behind the hung call on the SDK's
          lock): one error line says the controller stops the arm
          ``command_duration_s`` after the last command (``duration``), and
          the stop returns once that time has run out (the arm is at rest).
        - Otherwise zero velocity; a failure issues ``emergency_stop()`` and is
          raised, unless a fault (the cause, reported where it was met) is
          already known: a stop never raises a second error beside it.

        A dry run sends nothing.
        """
        if self._api is None or self.config.dry_run:
            return
        fault = self._fault
        if fault is not None and fault.error_code:
            if not self._estopped:
                self.emergency_stop()
            return
        if self._link_dead:
            if not self._stop_skipped:
                self._stop_skipped = True
                log.error(
                    "no stop sent: the control box is not answering (%s failed); the controller stops the "
                    "arm by itself %.2f s after the last velocity command (duration)",
                    fault.call if fault is not None else "a call",
                    self.safety.command_duration_s,
                )
                self._wait_out_duration()
            return
        try:
            self._send_speeds([0.0] * 6, "vc_set_cartesian_velocity(zero)", check_fault=False)
        except XArmError as first:
            if self._link_dead:
                self._stop_skipped = True
                self._wait_out_duration()
                if fault is None:
                    raise  # the first sign of the dead link: its message says how the arm stops
                log.error("the zero-velocity stop failed too: %s", first)
                return
            log.error("zero-velocity command failed (%s); issuing emergency_stop()", first)
            self.emergency_stop()
            if first.error_code or fault is not None:
                return  # the controller stopped the arm (state 4), or the cause is already reported
            first.hint = (first.hint + "; " if first.hint else "") + "emergency_stop() was issued"
            raise

    def _wait_out_duration(self) -> None:
        """No stop can be sent: return only once the controller's own auto-stop has run out.

        A velocity command lasts ``command_duration_s`` after it reached the
        controller (``duration``), so the arm is at rest that long after the
        last one was sent (at most one ``duration`` of waiting).
        """
        if self._last_command_t is None:
            return
        duration = self.safety.command_duration_s
        left = self._last_command_t + duration + DURATION_MARGIN_S - self._clock()
        if left > 0:
            log.warning("waiting %.2f s for the controller's own stop (duration) to run out", left)
            self._sleep(min(left, duration + DURATION_MARGIN_S))

    def _close(self, api: Any) -> BaseException | None:
        """``api.disconnect()``, bounded (it takes no command lock: it closes sockets, ``x3/base.py``)."""
        timeout, _ = self._budget("disconnect")
        try:
            ret = run_in_thread(api.disconnect, timeout, "disconnect()")
        except CallTimeoutError:
            log.error("xArm disconnect() did not return within %.3g s", timeout)
        except Exception as exc:
            log.exception("xArm disconnect raised")
            return XArmError("disconnect()", None, detail=str(exc))
        else:
            if ret not in (None, 0):
                log.warning("xArm disconnect returned %r", ret)
        return None

    def disconnect(self) -> None:
        """Stop, restore the controller settings changed on connect (if clean), close (idempotent).

        The user's settings are restored only when a fresh error read says the
        controller is clean and the link is up; otherwise they stay in
        :attr:`settings_store` for the next connect. The connection is closed
        even if the stop fails; the stop's error is raised afterwards, and so is
        a fault the callbacks reported that no call has raised yet.
        """
        api = self._api
        if api is None:
            return
        unreported = self._fault if not self._fault_raised else None
        stop_error: BaseException | None = None
        try:
            self.stop()
        except BaseException as exc:  # even on KeyboardInterrupt: still disconnect
            stop_error = exc
        self._ready = self._watch_mode = False
        if not self.config.dry_run:
            try:
                self._restore_or_keep(api)
            except Exception:
                log.exception("restoring the controller's settings raised")
        self._release_callbacks(api)
        self._api = None
        close_error = self._close(api)
        if stop_error is not None:
            raise stop_error
        if close_error is not None:
            raise close_error
        if unreported is not None:
            raise unreported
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
    "CALL_BUDGETS",
    "CONTROLLER_ERRORS",
    "MODE_NAMES",
    "REDUCED_SPEED_MARGIN",
    "ControllerSettings",
    "ReducedState",
    "XArmBackend",
    "XArmConfig",
    "XArmError",
    "default_settings_path",
    "flange_to_tcp_twist",
    "hint_for",
    "pose_from_sdk",
    "pose_to_sdk",
    "twist_to_sdk_speeds",
]
