"""Franka FR3 backend: libfranka's 1 kHz torque control through ``pylibfranka``.

The Franka is driven the way libfranka means it to be: a control loop reads the robot
state and writes a joint torque every millisecond (``start_torque_control()``, then
``readOnce()`` / ``writeOnce()`` on a thread of their own, :mod:`geoservo.hardware.franka_loop`).
geoservo's law runs *inside* that loop (:mod:`geoservo.hardware.franka_servo`); the camera,
the image term and the run's bookkeeping run beside it at the camera rate.

Frames and units (libfranka's conventions, as ``pylibfranka`` hands them over):

- ``O`` is the robot base frame, ``F`` the flange (the FR3's ``link8``: geoservo's flange
  frame for the FR3), ``NE`` the nominal end effector set in Desk (the Franka Hand's TCP,
  0.1034 m along ``z`` and -45 deg about it), ``EE`` the end effector (``NE_T_EE`` on top,
  identity unless set).
- ``O_T_EE`` (16, column-major) is the end effector in the base frame, **including**
  ``F_T_EE = F_T_NE NE_T_EE``; the flange is ``O_T_F = O_T_EE F_T_EE^-1``. geoservo's
  forward kinematics gives the flange, so :attr:`FrankaBackend.T_flange_tcp` is ``F_T_EE``
  and :meth:`FrankaBackend.tcp_pose` is ``O_T_EE``: the start-up check compares
  ``FK(q) F_T_EE`` with ``O_T_EE`` (:func:`geoservo.pipeline.startup_check`).
- joint angles in rad, speeds in rad/s, torques in N m, 7 joints.

**Gravity.** The Franka compensates gravity itself: the commanded torque is *added* to
the robot's own gravity torque (the real FR3 and franky-sim alike). geoservo's torque
law includes ``G(q)``; the Franka path removes it (:mod:`geoservo.hardware.franka_servo`).

**Realtime.** libfranka refuses to run without a PREEMPT_RT kernel unless told
(``RealtimeConfig.kIgnore``). :attr:`FrankaConfig.realtime` ``"auto"`` ignores the
realtime requirement for a loopback address (a simulator on this host, franky-sim) and
enforces it for anything else (a real FR3).

The SDK is imported lazily: without the ``franka`` extra, connecting raises
:class:`~geoservo.hardware.errors.MissingExtraError`. Every libfranka exception becomes a
:class:`FrankaError`: one line naming the call, the cause and what to do.
"""

from __future__ import annotations

import ipaddress
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from types import ModuleType
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

from geoservo._types import FloatArray
from geoservo.hardware.errors import HardwareError, require_extra
from geoservo.hardware.interfaces import Device, JointState

if TYPE_CHECKING:
    from geoservo.hardware.franka_loop import ControlLoop, LoopSettings, TorqueController
    from geoservo.hardware.safety import SafetyConfig

log = logging.getLogger(__name__)

Realtime = Literal["auto", "ignore", "enforce"]
REALTIME_CHOICES: tuple[str, ...] = ("auto", "ignore", "enforce")

#: FR3 joint limits (Franka's datasheet, as in the FR3 URDF): lower, upper (rad).
FR3_LOWER = np.array([-2.9007, -1.8361, -2.9007, -3.0770, -2.8763, 0.4398, -3.0508])
FR3_UPPER = np.array([2.9007, 1.8361, 2.9007, -0.1169, 2.8763, 4.6216, 3.0508])
#: FR3 joint speed limits, rad/s.
FR3_SPEED = np.array([2.62, 2.62, 2.62, 2.62, 5.26, 4.18, 5.26])
#: FR3 joint torque limits, N m.
FR3_EFFORT = np.array([87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0])
#: libfranka's limit on the rate of change of the commanded torque (``kMaxTorqueRate``), N m/s.
FR3_TORQUE_RATE = 1000.0
N_JOINTS = 7


class FrankaError(HardwareError):
    """A libfranka call failed, or the robot refused or ended the motion.

    Attributes:
        call: the call, e.g. ``"Robot('127.0.0.1')"`` or ``"readOnce()"``.
        cause: what went wrong (the libfranka exception's type and message, or geoservo's).
        hint: what to check or do next.
    """

    def __init__(self, call: str, cause: str, hint: str = "") -> None:
        self.call = call
        self.cause = cause
        self.hint = hint
        msg = f"Franka call {call} failed: {' '.join(cause.split()).rstrip('.')}"
        if hint:
            msg += f". Hint: {hint}"
        super().__init__(msg)


def _is_loopback(ip: str) -> bool:
    if ip == "localhost":
        return True
    try:
        return ipaddress.ip_address(ip).is_loopback
    except ValueError:
        return False


@dataclass(frozen=True)
class FrankaConfig:
    """How to reach a Franka FR3 (the motion limits are :class:`~geoservo.hardware.safety.SafetyConfig`).

    Attributes:
        ip: the robot's address (FCI), e.g. ``"172.16.0.2"``; ``"127.0.0.1"`` for franky-sim.
        realtime: ``"enforce"`` (libfranka's default: a PREEMPT_RT kernel is required),
            ``"ignore"`` (any kernel: a simulator, tests), or ``"auto"``: ignore for a
            loopback address, enforce otherwise.
        clear_errors: on connect, run ``automatic_error_recovery()`` when the robot reports
            errors (``--clear-errors``); without it, connect refuses them.
        dry_run: connect and read only; no control loop is started (nothing is commanded).

    libfranka's ``Robot(ip)`` blocks, holding the interpreter, while the address accepts the
    connection but does not answer: another client holds the robot (franky-sim queues a
    second client until the first disconnects). One geoservo per robot.
    """

    ip: str
    realtime: Realtime = "auto"
    clear_errors: bool = False
    dry_run: bool = False

    def __post_init__(self) -> None:
        if not isinstance(self.ip, str) or not self.ip.strip():
            raise ValueError(
                "franka.ip must be the robot's address, e.g. '172.16.0.2' (franky-sim: '127.0.0.1')"
            )
        if self.realtime not in REALTIME_CHOICES:
            raise ValueError(f"franka.realtime must be one of {REALTIME_CHOICES}, got {self.realtime!r}")

    @property
    def enforce_realtime(self) -> bool:
        """Whether libfranka is asked to enforce a realtime kernel."""
        if self.realtime == "auto":
            return not _is_loopback(self.ip)
        return self.realtime == "enforce"

    def __str__(self) -> str:
        return f"franka@{self.ip}"


def import_pylibfranka() -> ModuleType:
    """``pylibfranka``, or :class:`~geoservo.hardware.errors.MissingExtraError` naming the extra."""
    return require_extra("pylibfranka", "the Franka backend", "franka")


# ----- libfranka exceptions in one line -------------------------------------------------

_HINTS: dict[str, str] = {
    "NetworkException": (
        "check the address and the cable, that the robot is unlocked with FCI enabled in Desk, "
        "or, for a rehearsal, that `franky-sim -s mujoco` runs and serves this address"
    ),
    "RealtimeException": (
        "libfranka needs a PREEMPT_RT kernel to enforce its 1 kHz deadlines: run on one, or "
        "use --realtime ignore (a simulator; a real FR3 then stops on missed deadlines)"
    ),
    "ControlException": (
        "the robot ended the motion (a reflex, a limit or a missed deadline): read its errors "
        "(Desk, or the robot state), then clear them with --clear-errors (automatic_error_recovery)"
    ),
    "CommandException": "the robot refused the command: check its mode in Desk (unlocked, FCI active)",
    "InvalidOperationException": (
        "another control or read operation is running on this connection; end it first"
    ),
    "IncompatibleVersionException": "the libfranka version does not match the robot's system version",
    "ModelException": "libfranka could not load the robot model library",
    "ValueError": "the command held a non-finite value (libfranka checks every command)",
}


def libfranka_error(call: str, exc: BaseException) -> FrankaError:
    """The :class:`FrankaError` of a libfranka exception raised by ``call``."""
    name = type(exc).__name__
    text = " ".join(str(exc).split())
    hint = _HINTS.get(name, "")
    if "communication_constraints_violation" in text:
        hint = (
            "the robot missed commands from this host (1 kHz deadlines): run on a realtime "
            "kernel, keep other load off the machine, see the franka_callback timing in summary.json"
        )
    elif name == "NetworkException" and "refused" in text:
        hint = _HINTS["NetworkException"]
    return FrankaError(call, f"{name}: {text}" if text else name, hint)


# ----- the robot state in geoservo's terms ----------------------------------------------


def _matrix(col_major: Any) -> FloatArray:
    return np.asarray(col_major, dtype=np.float64).reshape(4, 4, order="F")


@dataclass(frozen=True)
class FrankaState:
    """One robot state, in arrays.

    Attributes:
        t: robot time, s (``RobotState.time``).
        q, dq: (7,) joint angles (rad) and speeds (rad/s).
        tau_J: (7,) measured joint torques, N m.
        O_T_EE: (4, 4) end effector in the base frame (libfranka's forward kinematics).
        F_T_EE: (4, 4) end effector in the flange frame.
        mode: the robot mode (``"Idle"``, ``"Move"``, ``"UserStopped"``, ...).
        errors: the current errors, comma-separated (empty: none).
    """

    t: float
    q: FloatArray
    dq: FloatArray
    tau_J: FloatArray
    O_T_EE: FloatArray
    F_T_EE: FloatArray
    mode: str
    errors: str

    @property
    def O_T_F(self) -> FloatArray:
        """(4, 4) the flange (``link8``) in the base frame, ``O_T_EE F_T_EE^-1``."""
        return np.asarray(self.O_T_EE @ np.linalg.inv(self.F_T_EE), dtype=np.float64)

    @staticmethod
    def of(state: Any) -> FrankaState:
        """From a ``pylibfranka.RobotState``."""
        errors = state.current_errors
        mode = state.robot_mode
        return FrankaState(
            t=float(state.time.to_sec()),
            q=np.asarray(state.q, dtype=np.float64),
            dq=np.asarray(state.dq, dtype=np.float64),
            tau_J=np.asarray(state.tau_J, dtype=np.float64),
            O_T_EE=_matrix(state.O_T_EE),
            F_T_EE=_matrix(state.F_T_EE),
            mode=getattr(mode, "name", str(mode)),
            errors=str(errors) if bool(errors) else "",
        )


_REFUSED_MODES = {
    "UserStopped": "the user stop (the external activation device) is pressed: release it",
    "Reflex": "the robot is in reflex mode after an error: clear it (--clear-errors) or in Desk",
    "Guiding": "the robot is being guided by hand: release the guiding buttons",
    "AutomaticErrorRecovery": "the robot is recovering from an error: wait and try again",
}


class FrankaBackend(Device):
    """An :class:`~geoservo.hardware.interfaces.Arm` (torque drive) on a Franka FR3 through libfranka.

    ``connect`` opens the connection and reads the state (it commands nothing); the torques
    go through the 1 kHz loop of :meth:`run`, whose controller libfranka calls every cycle.
    :meth:`read_joint_state` reads the state once (no loop running) or hands the loop's
    latest. :meth:`stop` ends a running loop (the torque ramped to zero within the torque
    rate limit, then ``motion_finished``); :meth:`disconnect` stops and closes.

    Args:
        config: the connection.
        safety: the limits the loop checks every cycle (default :class:`SafetyConfig`).
        sdk: a stand-in ``pylibfranka`` module (tests); default the real one.
        clock: the clock of :attr:`JointState.t` when no loop runs, s.
    """

    drives: frozenset[str] = frozenset({"torque"})

    def __init__(
        self,
        config: FrankaConfig,
        *,
        safety: SafetyConfig | None = None,
        sdk: ModuleType | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        from geoservo.hardware.safety import SafetyConfig

        self.config = config
        self.safety = safety if safety is not None else SafetyConfig()
        self._sdk = sdk
        self._clock = clock
        self._robot: Any = None
        self._model: Any = None
        self._loop: ControlLoop | None = None
        self._lock = threading.Lock()
        #: the end effector in the flange frame, (4, 4), read on connect.
        self.T_flange_tcp: FloatArray = np.eye(4)
        #: the state read on connect.
        self.initial_state: FrankaState | None = None
        self._time_ref: tuple[float, float] | None = None  # (robot time, monotonic) of the last read
        self._last_state: FrankaState | None = None

    # -- connection --------------------------------------------------------------------

    @property
    def sdk(self) -> ModuleType:
        if self._sdk is None:
            self._sdk = import_pylibfranka()
        return self._sdk

    @property
    def robot(self) -> Any:
        """The ``pylibfranka.Robot`` of the open connection."""
        if self._robot is None:
            raise FrankaError("robot", "not connected", "call connect() first (or use `with backend:`)")
        return self._robot

    @property
    def connected(self) -> bool:
        return self._robot is not None

    def connect(self) -> None:
        """Connect, read the state, refuse (or with ``clear_errors`` recover) robot errors.

        Raises:
            MissingExtraError: ``pylibfranka`` is not installed.
            FrankaError: the connection failed, the robot reports errors or is stopped.
        """
        sdk = self.sdk
        rt = sdk.RealtimeConfig.kEnforce if self.config.enforce_realtime else sdk.RealtimeConfig.kIgnore
        call = f"Robot({self.config.ip!r}, {rt.name})"
        if not self.config.enforce_realtime and not _is_loopback(self.config.ip):
            log.warning(
                "franka: realtime ignored for %s: without a realtime kernel a real FR3 stops the "
                "motion on missed deadlines (communication_constraints_violation)",
                self.config.ip,
            )
        try:
            self._robot = sdk.Robot(self.config.ip, rt)
        except Exception as exc:
            raise libfranka_error(call, exc) from exc
        try:
            state = self.read_state()
            if state.errors:
                if not self.config.clear_errors or self.config.dry_run:
                    raise FrankaError(
                        "read_once()",
                        f"the robot reports errors: {state.errors}",
                        "clear them in Desk, or pass --clear-errors (automatic_error_recovery)"
                        + (" (not in a dry run)" if self.config.dry_run else ""),
                    )
                log.warning("franka: clearing robot errors %s (automatic_error_recovery)", state.errors)
                self._call("automatic_error_recovery()", self.robot.automatic_error_recovery)
                state = self.read_state()
            if state.mode in _REFUSED_MODES and not self.config.dry_run:
                raise FrankaError(
                    "read_once()", f"the robot is in mode {state.mode}", _REFUSED_MODES[state.mode]
                )
            self.T_flange_tcp = state.F_T_EE.copy()
            self.initial_state = state
            self._time_ref = (state.t, time.monotonic())
            log.info(
                "franka connected at %s (realtime %s): mode %s, q = %s rad, EE at %s m",
                self.config.ip,
                "enforced" if self.config.enforce_realtime else "ignored",
                state.mode,
                np.round(state.q, 4).tolist(),
                np.round(state.O_T_EE[:3, 3], 4).tolist(),
            )
        except BaseException:
            self._robot = None
            raise

    def disconnect(self) -> None:
        """Stop a running loop (best effort), then close the connection; raise the first failure."""
        first: BaseException | None = None
        try:
            self.stop()
        except BaseException as exc:
            first = exc
            log.error("franka: stop before disconnect failed: %s", exc)
        self._loop = None
        self._model = None
        self._robot = None  # libfranka closes the connection when the Robot is released
        if first is not None:
            raise first

    def _call(self, call: str, fn: Callable[[], Any]) -> Any:
        try:
            return fn()
        except Exception as exc:
            raise libfranka_error(call, exc) from exc

    # -- state -------------------------------------------------------------------------

    def read_state(self) -> FrankaState:
        """The robot state now: the loop's latest while it runs, else ``read_once()``."""
        loop = self._loop
        if loop is not None and loop.running:
            latest = loop.latest_state()
            if latest is not None:
                return latest
        state = FrankaState.of(self._call("read_once()", self.robot.read_once))
        self._time_ref = (state.t, time.monotonic())
        self._last_state = state
        return state

    def read_joint_state(self) -> JointState:
        """Joint angles and speeds (7,) (the loop's latest while it runs)."""
        loop = self._loop
        if loop is not None and loop.running:
            js = loop.latest_joint_state()
            if js is not None:
                return js
        s = self.read_state()
        return JointState(self._clock(), s.q, s.dq)

    def last_joint_state(self) -> JointState:
        """The latest joint state known, without a call to libfranka (callable from any thread:
        libfranka takes one read or control operation at a time): the loop's latest, else the
        last state read. For a camera that follows the arm
        (:class:`~geoservo.hardware.follow.ArmFollowingCamera`, on the camera thread)."""
        loop = self._loop
        if loop is not None:
            js = loop.latest_joint_state()
            if js is not None:
                return js
        last = self._last_state
        if last is None:
            raise FrankaError("last_joint_state()", "no state read yet", "connect() first")
        return JointState(self._clock(), last.q, last.dq)

    def robot_time(self) -> float:
        """The robot's clock, s: the loop's latest state time while it runs (the robot's own 1 kHz
        count; on franky-sim the simulated time), else the last read's, advanced by the wall clock.

        Reads nothing from libfranka (callable from any thread): a camera thread or the run's
        bookkeeping keep the robot's time, so on a simulator slower than real time the camera
        rate, the watchdogs and ``max_time`` stay in the simulation's time.
        """
        loop = self._loop
        if loop is not None:
            last = loop.latest()
            if last is not None:
                if not loop.done:
                    return last[0].robot_t
                self._time_ref = (last[0].robot_t, last[0].t)
        ref = self._time_ref
        if ref is None:
            return self._clock()
        return ref[0] + (time.monotonic() - ref[1])

    def tcp_pose(self) -> FloatArray:
        """``O_T_EE`` (4, 4): the end effector where libfranka's kinematics puts it, m."""
        return self.read_state().O_T_EE

    def flange_pose(self) -> FloatArray:
        """``O_T_F`` (4, 4): the flange (``link8``) from libfranka, ``O_T_EE F_T_EE^-1``."""
        return self.read_state().O_T_F

    @property
    def model(self) -> Any:
        """libfranka's robot model (``load_model()``, loaded once per connection)."""
        if self._model is None:
            self._model = self._call("load_model()", self.robot.load_model)
        return self._model

    # -- the control loop --------------------------------------------------------------

    @property
    def loop(self) -> ControlLoop | None:
        """The control loop of the current motion (``None`` before :meth:`run`)."""
        return self._loop

    def run(self, controller: TorqueController, settings: LoopSettings | None = None) -> ControlLoop:
        """Start the 1 kHz torque loop with ``controller`` (called every cycle); returns it running.

        Raises:
            FrankaError: not connected, a dry run, a loop already running, or libfranka
                refused to start torque control.
        """
        from geoservo.hardware.franka_loop import ControlLoop, LoopSettings

        if self.config.dry_run:
            raise FrankaError(
                "start_torque_control()", "a dry run commands nothing", "drop --dry-run to move"
            )
        with self._lock:
            if self._loop is not None and self._loop.running:
                raise FrankaError(
                    "start_torque_control()", "a control loop is already running", "stop it first"
                )
            loop = ControlLoop(
                self.robot,
                controller,
                settings or LoopSettings.of(self.safety),
                model=self.model,
                sdk=self.sdk,
            )
            self._loop = loop
        loop.start()
        return loop

    # -- the Arm interface -------------------------------------------------------------

    def send_joint_torque(self, tau: FloatArray) -> None:
        """Not a command path on the Franka: the torque is what the loop's controller returns."""
        raise FrankaError(
            "send_joint_torque()",
            "the Franka takes torques only inside its 1 kHz loop",
            "run the law as the loop's controller (FrankaBackend.run)",
        )

    def send_body_velocity(self, xi: FloatArray) -> None:
        raise NotImplementedError("the Franka backend drives torque (drives={'torque'})")

    def stop(self, reason: str = "stop requested") -> None:
        """End a running loop: the torque ramps to zero, then ``motion_finished``; waits for it.

        Raises:
            FrankaError: the loop did not end in time (``robot.stop()`` was then sent).
        """
        loop = self._loop
        if loop is None or not loop.running:
            return
        loop.request_stop(reason)
        loop.join()


__all__ = [
    "FR3_EFFORT",
    "FR3_LOWER",
    "FR3_SPEED",
    "FR3_TORQUE_RATE",
    "FR3_UPPER",
    "REALTIME_CHOICES",
    "FrankaBackend",
    "FrankaConfig",
    "FrankaError",
    "FrankaState",
    "import_pylibfranka",
    "libfranka_error",
]
