"""The Franka's 1 kHz torque loop: libfranka's ``readOnce`` / ``writeOnce`` on a thread of its own.

Every cycle the loop thread

1. reads the robot state (``readOnce()``: blocks until the robot's next state, 1 ms);
2. calls the controller with it (:class:`TorqueController`: geoservo's law, or a plain
   joint PD in the tests) for the joint torque to add to the robot's gravity compensation;
3. checks the state and the torque (:class:`CycleGuard`): a non-finite torque, a joint, end
   effector or guarded point too fast, a guarded point leaving the workspace (within a short
   look-ahead), a joint past its margin: each is a *verdict* that ends the motion;
4. limits the torque's rate of change to ``torque_rate_limit`` (1000 N m/s, libfranka's
   ``kMaxTorqueRate``: the robot refuses faster changes as a torque discontinuity) and clips
   it to the joint torque limits;
5. writes it (``writeOnce()``).

It measures itself (:class:`~geoservo.hardware.franka_guard.CallbackTimer`; the verdicts are
:class:`~geoservo.hardware.franka_guard.CycleGuard`'s): the step (from ``readOnce`` returning
to ``writeOnce`` returning) and the period (between two ``readOnce`` returns), in preallocated
arrays; steps over ``step_budget_ms`` and periods over ``period_budget_ms`` are counted and
logged (at most once per ``log_interval_s``), and the robot cycles it missed are counted from libfranka's own
``Duration`` (more than 1 ms since the previous state). franky-sim never ends a motion for a
missed deadline, a real FR3 does (``communication_constraints_violation``): these numbers are
the only deadline check a rehearsal has. :meth:`ControlLoop.summary` is the
``franka_callback`` section of ``summary.json``.

The motion ends (the torque ramped to zero within the rate limit, then a last command with
``motion_finished``) on :meth:`ControlLoop.request_stop` (convergence, Ctrl-C / SIGTERM seen
by the main thread, the end of the run), on a verdict, when the controller raises
:class:`Finish` (its own stop rule) or any other exception (kept in :attr:`ControlLoop.failure`),
or after ``max_cycles``. An exception of libfranka (``ControlException`` from a reflex, a
``NetworkException``) ends it at once, as a :class:`~geoservo.hardware.franka.FrankaError`.

While the loop runs the interpreter's thread switch interval is lowered to
``switch_interval_s`` (0.1 ms; Python's default is 5 ms), so that the loop thread, woken by
``readOnce`` (which releases the GIL), gets the interpreter back quickly from a busy main
thread.
"""

from __future__ import annotations

import contextlib
import logging
import sys
import threading
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from geoservo._types import FloatArray
from geoservo.hardware.franka import (
    FR3_EFFORT,
    FR3_LOWER,
    FR3_TORQUE_RATE,
    FR3_UPPER,
    N_JOINTS,
    FrankaError,
    FrankaState,
    libfranka_error,
)
from geoservo.hardware.franka_guard import PERIOD_S, CallbackTimer, CycleGuard
from geoservo.hardware.interfaces import JointState

if TYPE_CHECKING:
    from geoservo.hardware.safety import SafetyConfig

log = logging.getLogger(__name__)


class Finish(Exception):  # noqa: N818 (an event, like StopIteration)
    """Raised by a controller to end the motion (its own stop rule): not an error."""


@dataclass
class Sample:
    """What the controller sees each cycle.

    Attributes:
        k: the cycle, from 0.
        t: ``time.monotonic()`` when the state arrived, s.
        robot_t: the robot's time stamp, s.
        q, dq: (7,) joint angles (rad) and speeds (rad/s).
        O_T_EE: (4, 4) the end effector (libfranka's kinematics).
        duration_s: robot time since the previous state, s (1 ms; more: robot cycles missed).
        state: the ``pylibfranka.RobotState`` itself.
    """

    k: int
    t: float
    robot_t: float
    q: FloatArray
    dq: FloatArray
    O_T_EE: FloatArray
    duration_s: float
    state: Any


class TorqueController(Protocol):
    """The loop's controller: a sample in, the joint torque (7,) N m out, *without* gravity
    (the robot adds its own). Raise :class:`Finish` to end the motion."""

    def __call__(self, sample: Sample, /) -> FloatArray: ...


@dataclass(frozen=True)
class LoopSettings:
    """Limits, budgets and verdicts of the loop.

    Attributes:
        step_budget_ms: a step longer than this is an overrun (counted, logged).
        period_budget_ms: a period longer than this is an overrun.
        torque_rate_limit: largest change of the commanded torque, N m/s per joint.
        torque_limit: (7,) joint torque limits, N m (the command is clipped to them).
        joint_speed_limit: a joint faster than this ends the motion, rad/s (``None``: no check).
        linear_speed_limit: an end effector or guarded point faster than this ends it, m/s.
        angular_speed_limit: an end effector turning faster than this ends it, rad/s.
        workspace: the box (and reach sphere) the guarded points must stay in (``None``: none).
        points_flange: (k, 3) guarded points in the flange frame, m (the flange origin, the
            camera); the end effector (``F_T_EE``) is always guarded too.
        lookahead_s: the workspace check extrapolates each point's motion this far, s.
        joint_lower, joint_upper: (7,) joint limits, rad.
        joint_margin: a joint inside this margin of a limit and moving towards it ends it, rad.
        max_cycles: end the motion after this many cycles (``None``: no limit).
        stop_timeout_s: how long the loop may take to end after a stop is asked, s (then
            ``robot.stop()`` is sent).
        capacity: the timing arrays keep the last this many cycles (percentiles over them).
        switch_interval_s: the interpreter's thread switch interval while the loop runs
            (``None``: leave it).
        log_interval_s: overruns are logged at most this often, s.
        record_torques: keep every torque written (the last ``capacity``), for
            :meth:`ControlLoop.written_torques`.
    """

    step_budget_ms: float = 0.9
    period_budget_ms: float = 1.5
    torque_rate_limit: float = FR3_TORQUE_RATE
    torque_limit: tuple[float, ...] = tuple(FR3_EFFORT)
    joint_speed_limit: float | None = None
    linear_speed_limit: float | None = None
    angular_speed_limit: float | None = None
    workspace: Any = None
    points_flange: tuple[tuple[float, float, float], ...] = ((0.0, 0.0, 0.0),)
    lookahead_s: float = 0.1
    joint_lower: tuple[float, ...] = tuple(FR3_LOWER)
    joint_upper: tuple[float, ...] = tuple(FR3_UPPER)
    joint_margin: float = 0.05
    max_cycles: int | None = None
    stop_timeout_s: float = 1.0
    capacity: int = 1 << 16
    switch_interval_s: float | None = 1e-4
    log_interval_s: float = 1.0
    record_torques: bool = False

    def __post_init__(self) -> None:
        for name in ("step_budget_ms", "period_budget_ms", "torque_rate_limit", "stop_timeout_s"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"franka loop: {name} must be positive, got {v}")
        if len(self.torque_limit) != N_JOINTS or len(self.joint_lower) != N_JOINTS:
            raise ValueError("franka loop: torque_limit, joint_lower and joint_upper need 7 values")
        if self.capacity < 16:
            raise ValueError(f"franka loop: capacity must be >= 16, got {self.capacity}")

    @staticmethod
    def of(
        safety: SafetyConfig,
        *,
        speed_margin: float = 4.0,
        points_flange: Any = None,
        joint_limits: tuple[Any, Any] | None = None,
        **more: Any,
    ) -> LoopSettings:
        """The loop's verdicts from the ``[safety]`` settings.

        The ``[safety]`` speed limits are what the velocity drive clips its commands to; a
        torque law is not clipped, only checked: the motion is ended when a speed exceeds the
        limit times ``speed_margin`` (4: 0.63 rad/s per joint, 0.2 m/s and 0.8 rad/s with the
        defaults; the simulated FR3 of ``examples/fr3_square_hole.toml`` peaks at 0.46 rad/s
        and 0.12 m/s from 13 cm and 14 deg). The workspace box, the joint margin and the
        torque limit are ``safety``'s (``joint_torque_limit`` clips below the FR3's own).
        """
        tl = np.asarray(FR3_EFFORT, dtype=np.float64)
        if safety.joint_torque_limit is not None:
            tl = np.minimum(tl, safety.joint_torque_limit)
        lo, hi = (FR3_LOWER, FR3_UPPER) if joint_limits is None else joint_limits
        pts = ((0.0, 0.0, 0.0),) if points_flange is None else points_flange
        return LoopSettings(
            torque_limit=tuple(float(x) for x in tl),
            joint_speed_limit=speed_margin * safety.joint_speed_limit,
            linear_speed_limit=speed_margin * safety.linear_speed_limit,
            angular_speed_limit=speed_margin * safety.angular_speed_limit,
            workspace=safety.workspace,
            points_flange=tuple(
                (float(p[0]), float(p[1]), float(p[2])) for p in np.asarray(pts, float).reshape(-1, 3)
            ),
            joint_lower=tuple(float(x) for x in np.asarray(lo).reshape(-1)),
            joint_upper=tuple(float(x) for x in np.asarray(hi).reshape(-1)),
            joint_margin=safety.joint_margin,
            **more,
        )


# ----- the loop -------------------------------------------------------------------------


@dataclass
class StopInfo:
    """Why and how the motion ended."""

    reason: str = ""
    verdict: str = ""
    finished: bool = False
    ramp_cycles: int = 0
    limited_cycles: int = 0
    extra: dict[str, Any] = field(default_factory=dict)


class ControlLoop:
    """libfranka's torque loop on a thread of its own, with ``controller`` called every cycle.

    Args:
        robot: the connected ``pylibfranka.Robot``.
        controller: the torque each cycle (:class:`TorqueController`).
        settings: limits, budgets, verdicts.
        model: libfranka's ``Model`` (the Cartesian verdicts), or ``None``.
        sdk: the ``pylibfranka`` module (its ``Torques``).
    """

    def __init__(
        self, robot: Any, controller: TorqueController, settings: LoopSettings, *, model: Any, sdk: Any
    ) -> None:
        self.robot = robot
        self.controller = controller
        self.settings = settings
        self.sdk = sdk
        self.guard = CycleGuard(settings, model)
        self.timer = CallbackTimer(settings.capacity, settings.step_budget_ms, settings.period_budget_ms)
        self.info = StopInfo()
        #: the exception that ended the motion (the controller's, or libfranka's as FrankaError).
        self.failure: BaseException | None = None
        #: ``threading.get_ident()`` of the loop thread (once started).
        self.thread_ident: int | None = None
        self._stop = threading.Event()
        self._stop_reason = ""
        self._started = threading.Event()
        self._done = threading.Event()
        self._thread = threading.Thread(target=self._main, name="geoservo-franka-1khz", daemon=True)
        self._latest: tuple[Sample, FloatArray] | None = None
        self._tau_max = np.asarray(settings.torque_limit, dtype=np.float64)
        self._dtau = settings.torque_rate_limit * PERIOD_S
        self._switch_before: float | None = None
        self._written = np.zeros((settings.capacity, N_JOINTS)) if settings.record_torques else None

    # -- control from other threads ----------------------------------------------------

    @property
    def running(self) -> bool:
        return self._started.is_set() and not self._done.is_set()

    @property
    def done(self) -> bool:
        return self._done.is_set()

    def start(self, timeout: float = 5.0) -> None:
        """Start the thread; returns once the first cycle ran.

        Raises:
            FrankaError: libfranka refused to start torque control, or no state came.
        """
        if self.settings.switch_interval_s is not None:
            self._switch_before = sys.getswitchinterval()
            sys.setswitchinterval(self.settings.switch_interval_s)
        self._thread.start()
        if not self._started.wait(timeout):
            self.request_stop("no first cycle")
            raise FrankaError(
                "start_torque_control()", f"no robot state within {timeout:.1f} s", "check the link"
            )
        if self._done.is_set() and self.failure is not None and self.timer.cycles == 0:
            self._restore_switch()
            raise self.failure

    def request_stop(self, reason: str) -> None:
        """Ask the loop to end the motion (ramp, then ``motion_finished``); returns at once."""
        if not self._stop.is_set():
            self._stop_reason = reason
            self._stop.set()

    def join(self, timeout: float | None = None) -> None:
        """Wait for the loop to end (``stop_timeout_s`` after a stop request, then ``robot.stop()``).

        Interruptible: waits in short slices, so Ctrl-C reaches the main thread.

        Raises:
            FrankaError: the loop did not end even after ``robot.stop()``.
        """
        limit = self.settings.stop_timeout_s if timeout is None else timeout
        t_end = time.monotonic() + limit
        while self._thread.is_alive() and time.monotonic() < t_end:
            self._thread.join(0.05)
        if self._thread.is_alive():
            log.error("franka: the loop did not end within %.1f s: sending robot.stop()", limit)
            try:
                self.robot.stop()
            except Exception as exc:
                log.error("franka: robot.stop() failed: %s", exc)
            self._thread.join(2.0)
            if self._thread.is_alive():
                raise FrankaError(
                    "robot.stop()",
                    "the control loop did not end",
                    "the robot may still be in motion: press the user stop",
                )

    def wait(self, timeout: float) -> bool:
        """Wait up to ``timeout`` s for the loop to end; whether it did."""
        return self._done.wait(timeout)

    def latest(self) -> tuple[Sample, FloatArray] | None:
        """The last cycle's sample and the torque written (``None`` before the first)."""
        return self._latest

    def latest_state(self) -> FrankaState | None:
        last = self._latest
        return None if last is None else FrankaState.of(last[0].state)

    def latest_joint_state(self) -> JointState | None:
        last = self._latest
        return None if last is None else JointState(last[0].t, last[0].q, last[0].dq)

    def written_torques(self) -> FloatArray:
        """(n, 7) the torques written, oldest first (the last ``capacity``; ``record_torques``)."""
        if self._written is None:
            raise ValueError("franka loop: written_torques needs LoopSettings(record_torques=True)")
        n, cap = self.timer.cycles, self.settings.capacity
        if n <= cap:
            return self._written[:n].copy()
        i = n % cap
        return np.concatenate([self._written[i:], self._written[:i]])

    def check(self) -> None:
        """Raise the failure that ended the motion, if any."""
        if self.failure is not None:
            raise self.failure

    def summary(self) -> dict[str, Any]:
        """The ``franka_callback`` section of ``summary.json``: timing, overruns, why it ended."""
        out = self.timer.summary()
        out.update(
            {
                "stop_reason": self.info.reason,
                "verdict": self.info.verdict or None,
                "finished": self.info.finished,
                "torque_rate_limited_cycles": self.info.limited_cycles,
                "stop_ramp_cycles": self.info.ramp_cycles,
                "torque_rate_limit_nm_per_s": self.settings.torque_rate_limit,
                "failure": None if self.failure is None else f"{type(self.failure).__name__}: {self.failure}",
                "switch_interval_s": self.settings.switch_interval_s,
            }
        )
        out.update(self.info.extra)
        return out

    # -- the thread --------------------------------------------------------------------

    def _restore_switch(self) -> None:
        if self._switch_before is not None:
            sys.setswitchinterval(self._switch_before)
            self._switch_before = None

    def _fail(self, exc: BaseException) -> None:
        """Keep the first failure, without its traceback: its frames hold this loop (and the robot
        connection) in a reference cycle that would keep the connection open until the next
        garbage collection (the traceback goes to the debug log)."""
        if exc.__traceback__ is not None:
            log.debug("franka: the failure that ends the motion", exc_info=exc)
            exc.__traceback__ = None
        if self.failure is None:
            self.failure = exc

    def _main(self) -> None:
        self.thread_ident = threading.get_ident()
        try:
            try:
                ctrl = self.robot.start_torque_control()
            except Exception as exc:
                self._fail(libfranka_error("start_torque_control()", exc))
                self.info.reason = "libfranka refused to start"
                return
            self._cycles(ctrl)
        except BaseException as exc:  # never leave the thread with an exception unseen
            self._fail(exc)
            log.error("franka: the control loop ended on %s: %s", type(exc).__name__, exc)
            with contextlib.suppress(Exception):
                self.robot.stop()
        finally:
            self.robot = None  # the connection is the backend's: hold no reference past the motion
            self._started.set()
            self._done.set()
            self._restore_switch()

    def _cycles(self, ctrl: Any) -> None:
        s = self.settings
        torques = self.sdk.Torques
        zeros = np.zeros(N_JOINTS)
        last = zeros.copy()
        t_prev: float | None = None
        stopping = False
        k = 0
        t_log = time.monotonic()
        logged = (0, 0, 0.0, 0.0)  # step overruns, period overruns, worst step, worst period since
        while True:
            try:
                state, duration = ctrl.readOnce()
            except Exception as exc:
                self._fail(libfranka_error("readOnce()", exc))
                self.info.reason = "libfranka error"
                return
            t0 = time.perf_counter()
            t_mono = time.monotonic()
            period_ms = None if t_prev is None else 1e3 * (t0 - t_prev)
            t_prev = t0
            dur = float(duration.to_sec())
            sample = Sample(
                k,
                t_mono,
                float(state.time.to_sec()),
                np.asarray(state.q, dtype=np.float64),
                np.asarray(state.dq, dtype=np.float64),
                np.asarray(state.O_T_EE, dtype=np.float64).reshape(4, 4, order="F"),
                dur,
                state,
            )
            if not stopping:
                desired, reason = self._desired(sample)
                if reason:
                    stopping = True
                    self.info.reason = reason
                    desired = zeros
            else:
                desired = zeros
            if not stopping and self._stop.is_set():
                stopping = True
                self.info.reason = self._stop_reason
                desired = zeros
            if not stopping and s.max_cycles is not None and k + 1 >= s.max_cycles:
                stopping = True
                self.info.reason = f"max_cycles ({s.max_cycles})"
                desired = zeros
            delta = np.clip(desired - last, -self._dtau, self._dtau)
            if not stopping and not np.array_equal(delta, desired - last):
                self.info.limited_cycles += 1
            tau = np.clip(last + delta, -self._tau_max, self._tau_max)
            finished = stopping and bool(np.all(np.abs(tau) <= 1e-12))
            if stopping:
                self.info.ramp_cycles += 1
            cmd = torques(tau.tolist())
            if finished:
                cmd.motion_finished = True
            try:
                ctrl.writeOnce(cmd)
            except Exception as exc:
                self._fail(libfranka_error("writeOnce()", exc))
                self.info.reason = "libfranka error"
                return
            last = tau
            self._latest = (sample, tau)
            if self._written is not None:
                self._written[self.timer.cycles % s.capacity] = tau
            if k == 0:
                self._started.set()
            self.timer.record(1e3 * (time.perf_counter() - t0), period_ms, dur)
            k += 1
            if finished:
                self.info.finished = True
                log.info("franka: motion finished after %d cycles (%s)", k, self.info.reason)
                return
            if t_mono - t_log >= s.log_interval_s:
                logged = self._log_overruns(logged, t_mono - t_log)
                t_log = t_mono

    def _desired(self, sample: Sample) -> tuple[FloatArray, str]:
        """The controller's torque and the verdict on it ("" to go on)."""
        try:
            desired = np.asarray(self.controller(sample), dtype=np.float64).reshape(-1)
        except Finish as exc:
            return np.zeros(N_JOINTS), str(exc) or "the controller finished"
        except Exception as exc:
            self._fail(exc)
            log.error("franka: the controller raised %s: %s; ending the motion", type(exc).__name__, exc)
            return np.zeros(N_JOINTS), f"the controller raised {type(exc).__name__}"
        verdict = self.guard.check(sample, desired)
        if verdict:
            self.info.verdict = verdict
            log.error("franka: safety verdict, ending the motion: %s", verdict)
            return np.zeros(N_JOINTS), f"safety: {verdict}"
        return desired, ""

    def _log_overruns(
        self, logged: tuple[int, int, float, float], window: float
    ) -> tuple[int, int, float, float]:
        t = self.timer
        steps, periods = t.step_overruns - logged[0], t.period_overruns - logged[1]
        if steps or periods:
            log.warning(
                "franka loop: %d steps over %.2f ms and %d periods over %.2f ms in the last %.1f s "
                "(worst step %.2f ms, worst period %.2f ms so far)",
                steps,
                t.step_budget_ms,
                periods,
                t.period_budget_ms,
                window,
                t.step_max_ms,
                t.period_max_ms,
            )
        return (t.step_overruns, t.period_overruns, t.step_max_ms, t.period_max_ms)


__all__ = [
    "PERIOD_S",
    "CallbackTimer",
    "ControlLoop",
    "CycleGuard",
    "Finish",
    "LoopSettings",
    "Sample",
    "StopInfo",
    "TorqueController",
]
