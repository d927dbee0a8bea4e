"""``geoservo servo --arm franka``: the servo law inside libfranka's 1 kHz callback.

Three places, three rates:

- **the callback** (:class:`LawController`, called by :class:`~geoservo.hardware.franka_loop.ControlLoop`
  every millisecond on its thread): reads the state libfranka hands it, evaluates the
  controller's terms and the pose law with the image term's *latest* estimate
  (``ImageTerm.advance`` / ``wrench``: a filter step and a wrench, no OT), returns the torque.
  Nothing else runs there: no camera, no OT, no logging of rows.
- **the camera thread** (:class:`~geoservo.image_worker.FrameReader`) reads or renders the depth
  frames; the **image worker process** (:class:`~geoservo.image_worker.ProcessEstimator`) solves
  the OT, holding no lock of this process.
- **the supervisor** (:func:`run_franka`, the main thread, once per camera frame): hands the
  frame to the worker, applies finished solves to the image term (``ImageTerm.apply``), records
  the trajectory row from the callback's latest step, checks the stop rule and the depth
  watchdog, and ends the motion (convergence, ``max_time``, Ctrl-C / SIGTERM, any failure).

The rows are those of :func:`geoservo.servo.run_servo` plus what the Franka itself says:
``O_T_EE`` (libfranka's kinematics, not geoservo's model), the errors of the end effector
to the taught one (``ee_position_error``, ``ee_rotation_error``: taught flange pose times
``F_T_EE``), and the callback's step and period. ``summary.json`` gets the loop's
``franka_callback`` section (:meth:`~geoservo.hardware.franka_loop.ControlLoop.summary`).
The devices and the run around it (connect, start-up check, worker, camera thread) are
:mod:`geoservo.hardware.franka_runs`.
"""

from __future__ import annotations

import contextlib
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any

import numpy as np

from geoservo._types import FloatArray
from geoservo.control.passivity import shaped_potential
from geoservo.control.servo_law import Command, LawState, ServoLaw
from geoservo.dynamics.port_hamiltonian import hamiltonian
from geoservo.errors import ScenarioError
from geoservo.hardware.errors import SafetyError, WatchdogTripped
from geoservo.hardware.franka import FrankaBackend, FrankaError
from geoservo.hardware.franka_loop import PERIOD_S, ControlLoop, LoopSettings, Sample
from geoservo.hardware.guarded import rotation_gap
from geoservo.image_term import ImageFrameInfo
from geoservo.lie import SE3
from geoservo.metrics import pose_distance
from geoservo.robot.model import ArmModel, ArmTerms, compute_terms, potential_energy
from geoservo.servo import RunLog, image_stats

if TYPE_CHECKING:
    from geoservo.image_term import ImageTerm
    from geoservo.image_worker import Estimator, FrameReader
    from geoservo.servo import LoopSettings as ServoLoopSettings

log = logging.getLogger(__name__)

#: How often the supervisor looks for a new frame, a finished solve and the loop's end, s.
POLL_S = 0.002
#: The first depth frame may take this long (the camera thread's renderer or stream starts), s.
FIRST_FRAME_S = 10.0


# ----- the callback -------------------------------------------------------------------


@dataclass(frozen=True)
class Step:
    """One callback cycle as the supervisor sees it: the sample, the terms, the law's command."""

    sample: Sample
    terms: ArmTerms
    cmd: Command
    tau: FloatArray


class LawController:
    """geoservo's law as the Franka loop's controller (a
    :class:`~geoservo.hardware.franka_loop.TorqueController`).

    Each cycle: ``compute_terms`` at the state, the image term's filter step and wrench (hybrid,
    image: the latest estimate, applied by the supervisor), ``ServoLaw.step``; the torque is the
    law's less ``G(q)`` unless the law already omits it (``gravity_by_arm``): the Franka adds its
    own gravity compensation.

    Args:
        model: the controller's model (7 joints).
        law: the servo law (torque drive; its ``dt`` is libfranka's 1 ms).
        target: the taught flange pose ``g*``.
        image_term: the image term (modes hybrid, image) or ``None``.
    """

    def __init__(
        self, model: ArmModel, law: ServoLaw, target: SE3, image_term: ImageTerm | None = None
    ) -> None:
        self.model = model
        self.law = law
        self.target = target
        self.image_term = image_term
        self.data = model.create_data()
        self.state = LawState()
        #: the latest cycle (read by the supervisor; replaced, never mutated).
        self.latest: Step | None = None
        #: energy injected by the image term's target updates, summed over the run (J).
        self.injected = 0.0
        #: cycles whose command the law clipped.
        self.saturated = 0
        self._subtract_gravity = not law.gravity_by_arm

    def warm_up(self, state: Any, cycles: int = 50) -> None:
        """Evaluate the law a few times on a state (``read_once()``) before the loop starts, then
        forget it: the first evaluations load code paths and allocate pinocchio's and numpy's
        buffers (tens of ms), which would be missed deadlines inside the loop."""
        q = np.asarray(state.q, dtype=np.float64)
        dq = np.asarray(state.dq, dtype=np.float64)
        T = np.asarray(state.O_T_EE, dtype=np.float64).reshape(4, 4, order="F")
        injected, saturated = self.injected, self.saturated
        target_in_use = None if self.image_term is None else self.image_term.target_in_use
        for k in range(cycles):
            self(Sample(k, time.monotonic(), 0.0, q, dq, T, PERIOD_S, state))
        if self.image_term is not None:
            self.image_term.target_in_use = target_in_use
        self.state = LawState()
        self.latest = None
        self.injected, self.saturated = injected, saturated

    def __call__(self, s: Sample) -> FloatArray:
        law = self.law
        terms = compute_terms(self.model, self.data, s.q, s.dq, coriolis=law.uses_integral)
        u_dc = None
        target_in_use = None
        term = self.image_term
        if term is not None:
            self.injected += term.advance(terms.T_base_flange, law.dt, law.gains)
            u_dc = term.wrench(terms, law.gains)
            target_in_use = term.target_in_use
        cmd, self.state = law.step(terms, self.target, self.state, u_dc, target_in_use)
        tau = cmd.tau - terms.gravity if self._subtract_gravity else cmd.tau
        if cmd.saturated:
            self.saturated += 1
        self.latest = Step(s, terms, cmd, tau)
        return tau


def franka_law(law: ServoLaw, model: ArmModel) -> ServoLaw:
    """The law on the Franka: torque drive, ``dt`` = libfranka's period.

    Raises:
        ScenarioError: not a 7-joint model, or the velocity drive.
    """
    if model.nq != 7:
        raise ScenarioError(
            f"--arm franka: the scenario's arm has {model.nq} joints; the FR3 has 7: use a scenario "
            'with [arm] model = "fr3" (e.g. examples/fr3_square_hole.toml)'
        )
    if law.drive != "torque":
        raise ScenarioError("--drive velocity: the Franka backend drives torque at 1 kHz; use --drive torque")
    if abs(law.dt - PERIOD_S) > 1e-12:
        log.info("franka: the law runs at libfranka's 1 kHz (servo_rate_hz %.0f -> 1000)", 1.0 / law.dt)
        law = replace(law, dt=PERIOD_S)
    return law


# ----- the supervisor -----------------------------------------------------------------


def _end(loop: ControlLoop, reason: str) -> None:
    loop.request_stop(reason)
    loop.join()


def _ended_early(loop: ControlLoop) -> BaseException:
    """The error of a motion that ended before the supervisor asked."""
    if loop.failure is not None:
        return loop.failure
    if loop.info.verdict:
        return SafetyError(f"franka safety verdict: {loop.info.verdict}")
    return FrankaError(
        "control loop", f"the motion ended by itself ({loop.info.reason or 'no reason given'})"
    )


def run_franka(
    name: str,
    backend: FrankaBackend,
    reader: FrameReader,
    model: ArmModel,
    target: SE3,
    law: ServoLaw,
    settings: ServoLoopSettings,
    *,
    loop_settings: LoopSettings | None = None,
    image_term: ImageTerm | None = None,
    estimator: Estimator | None = None,
    on_frame: Callable[[int, RunLog], None] | None = None,
    depth_timeout_s: float = 0.25,
    clock: Callable[[], float] = time.monotonic,
    on_loop: Callable[[ControlLoop], None] | None = None,
) -> RunLog:
    """Servo the Franka to ``target`` with the law in the 1 kHz callback; returns the trajectory.

    The backend must be connected. ``on_loop`` is called with the loop once it runs (its
    summary outlives the run). On any exception (Ctrl-C included) the motion is ended (the
    torque ramped down, ``motion_finished``) before the exception propagates; a motion that
    ends by itself (a safety verdict, the law's or libfranka's error) raises its cause.
    """
    law = franka_law(law, model)
    controller = LawController(model, law, target, image_term)
    run = RunLog(name)
    stop = settings.stop
    snapshots = set(stop.snapshot_steps)
    T_ee_target = target.matrix @ backend.T_flange_tcp
    data = model.create_data()
    latest_info: ImageFrameInfo | None = None
    last_depth: FloatArray | None = None
    frame_index = 0
    injected_before = 0.0
    controller.warm_up(backend.robot.read_once())
    _first_frame(reader)
    loop = backend.run(controller, loop_settings)
    if on_loop is not None:
        on_loop(loop)
    log.info("franka: the 1 kHz loop runs (the law in libfranka's callback, thread %s)", loop.thread_ident)
    t0 = clock()
    last_frame_t: float | None = None
    try:
        while True:
            if loop.done:
                raise _ended_early(loop)
            frame = reader.take()
            now = clock()
            if estimator is not None:
                applied = estimator.poll(now)
                if applied is not None:
                    latest_info = applied
            if frame is None:
                limit = FIRST_FRAME_S if last_frame_t is None else depth_timeout_s
                age = now - (t0 if last_frame_t is None else last_frame_t)
                if age > limit:
                    raise WatchdogTripped(
                        f"depth watchdog tripped: no new depth frame for {1e3 * age:.0f} ms, limit "
                        f"{1e3 * limit:.0f} ms (safety.depth_timeout_ms)",
                        "depth watchdog",
                    )
                if now - t0 >= stop.max_time:
                    break
                loop.wait(POLL_S)
                continue
            last_frame_t = now
            step = controller.latest
            assert step is not None  # the loop ran its first cycle before run() returned
            terms, cmd = step.terms, step.cmd
            info: ImageFrameInfo | None = None
            if image_term is not None and estimator is not None:
                job = image_term.job(frame.depth, frame.intrinsics, terms.T_base_flange)
                if job is not None:
                    estimator.submit(job, now)
                else:  # "init" has its estimate: nothing more to solve
                    latest_info = ImageFrameInfo(accepted=image_term.estimate is not None)
                info = latest_info if latest_info is not None else ImageFrameInfo()
            injected = controller.injected - injected_before
            injected_before = controller.injected
            _row(run, now - t0, step, model, data, target, law, T_ee_target, loop, injected, image_term)
            remaining = None
            if image_term is not None:
                assert info is not None and estimator is not None
                remaining = image_term.remaining(terms.T_base_flange)
                latency = estimator.stats.latency_s
                run.append(
                    image_latency_ms=1e3 * latency[-1] if latency else np.nan,
                    u_DC=cmd.u_DC,
                    ot_ms=info.ot_ms,
                    ot_iterations=float(info.iterations),
                    ot_marginal_error=info.marginal_error,
                    ot_cost=info.cost,
                    image_error=info.image_error,
                    image_accepted=float(info.accepted),
                    remaining_position=np.nan if remaining is None else remaining[0],
                    remaining_rotation=np.nan if remaining is None else remaining[1],
                )
            last_depth = frame.depth
            if frame_index in snapshots:
                run.depth.append(frame.depth.astype(np.float32))
                run.depth_t.append(now - t0)
                run.depth_step.append(frame_index)
            if on_frame is not None:
                on_frame(frame_index, run)
            frame_index += 1
            run.saturated_steps = controller.saturated
            if image_term is None:
                dist = pose_distance(terms.T_base_flange, target, terms.Mt_inv)
                if stop.converged(dist):
                    run.converged = True
                    break
            elif (
                remaining is not None
                and stop.within(*remaining)
                and (not info or not info.ran or info.accepted)
            ):
                run.converged = True
                break
            if now - t0 >= stop.max_time:
                break
    except BaseException as exc:
        reason = "KeyboardInterrupt" if isinstance(exc, KeyboardInterrupt) else type(exc).__name__
        with contextlib.suppress(Exception):
            _end(loop, f"the run ended on {reason}")
        raise
    finally:
        if estimator is not None:
            run.image = image_stats(estimator.stats)
            run.image["on_callback_thread"] = loop.thread_ident in (estimator.stats.threads or set())
    _end(loop, "converged" if run.converged else "max_time")
    loop.check()
    if last_depth is not None and (not run.depth_step or run.depth_step[-1] != frame_index - 1):
        run.depth.append(last_depth.astype(np.float32))
        run.depth_t.append(float(run.rows["t"][-1]))
        run.depth_step.append(frame_index - 1)
    run.steps = frame_index
    run.saturated_steps = controller.saturated
    return run


def _first_frame(reader: FrameReader) -> None:
    """Wait (before the loop starts) until the camera thread has a frame: its start (a renderer's
    GL context, a stream's first frame) holds the interpreter for tens of ms at times."""
    t_end = time.monotonic() + FIRST_FRAME_S
    while reader.reads == 0:
        if time.monotonic() > t_end:
            raise WatchdogTripped(
                f"depth watchdog tripped: no first depth frame within {FIRST_FRAME_S:.0f} s (nothing moved)",
                "depth watchdog",
            )
        reader.take()  # no frame yet (reads == 0): raises the camera's error, if any
        time.sleep(POLL_S)


def _row(
    run: RunLog,
    t: float,
    step: Step,
    model: ArmModel,
    data: Any,
    target: SE3,
    law: ServoLaw,
    T_ee_target: FloatArray,
    loop: ControlLoop,
    injected: float,
    image_term: ImageTerm | None,
) -> None:
    """The trajectory row of one camera frame (run_servo's keys, plus the Franka's own)."""
    s, terms, cmd = step.sample, step.terms, step.cmd
    dist = pose_distance(terms.T_base_flange, target, terms.Mt_inv)
    T_ee = s.O_T_EE
    i = (loop.timer.cycles - 1) % loop.timer.capacity
    j = (loop.timer.periods - 1) % loop.timer.capacity
    run.append(
        t=t,
        q=s.q,
        qd=s.dq,
        T_base_flange=terms.T_base_flange.matrix.copy(),
        u=cmd.u,
        u_ES=cmd.u_ES,
        u_DI=cmd.u_DI,
        u_gravity=cmd.u_gravity,
        H=hamiltonian(terms, potential_energy(model, data, s.q)),
        H_d=cmd.H_d
        + (0.0 if image_term is None else image_term.energy_offset(terms.T_base_flange, law.gains)),
        H_d_taught=cmd.H_d
        if law.pose_term
        else cmd.H_d + shaped_potential(terms.T_base_flange, target, law.gains),
        energy_injected=injected,
        H_ext=cmd.H_ext,
        u_I=cmd.u_I,
        geodesic=dist.geodesic,
        delta_p=dist.delta_p,
        delta_R=dist.delta_R,
        position_error=dist.position_error,
        rotation_error=dist.rotation_error,
        kinetic=terms.kinetic_energy,
        sigma_min=terms.sigma_min,
        loop_ms=float(loop.timer.step_ms[i]),
        read_ms=0.0,
        compute_ms=float(loop.timer.step_ms[i]),
        tau=step.tau.copy(),
        O_T_EE=T_ee.copy(),
        ee_position_error=float(np.linalg.norm(T_ee[:3, 3] - T_ee_target[:3, 3])),
        ee_rotation_error=rotation_gap(T_ee, T_ee_target),
        callback_step_ms=float(loop.timer.step_ms[i]),
        callback_period_ms=float(loop.timer.period_ms[j]) if loop.timer.periods else np.nan,
    )


__all__ = [
    "LawController",
    "Step",
    "franka_law",
    "run_franka",
]
