"""The Franka's devices and runs: :func:`geoservo.pipeline.servo_runs` for ``--arm franka``.

:class:`FrankaDevices` gives the session (the backend, its camera: a RealSense, a replay, or
geoservo's scene rendered at the joint angles libfranka reports), :func:`franka_run` one run:
the image worker process and the camera thread started, the devices connected, the start-up
check (``FK(q) F_T_EE`` against ``O_T_EE``), then :func:`~geoservo.hardware.franka_servo.run_franka`
(the law in the 1 kHz callback); failures and signals end it with the motion ended, and
the callback's summary kept for ``summary.json`` (``franka_callback``).
"""

from __future__ import annotations

import contextlib
import logging
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from geoservo._types import FloatArray
from geoservo.errors import ScenarioError
from geoservo.hardware.franka import FrankaBackend, FrankaConfig
from geoservo.hardware.franka_loop import ControlLoop, LoopSettings
from geoservo.hardware.franka_servo import run_franka
from geoservo.hardware.guarded import GuardedCamera
from geoservo.hardware.interfaces import DepthCamera
from geoservo.pipeline import RunOutcome
from geoservo.robot.model import ArmModel, forward_kinematics
from geoservo.servo import RunLog

if TYPE_CHECKING:
    from geoservo.hardware.recorder import Recorder
    from geoservo.hardware.safety import SafetyConfig
    from geoservo.pipeline import Controller, Hooks, RunObserver, Session, Start, Teaching
    from geoservo.sim.simulator import Simulator

log = logging.getLogger(__name__)


# ----- devices and runs ---------------------------------------------------------------


@dataclass
class FrankaOutcome(RunOutcome):
    """A :class:`~geoservo.pipeline.RunOutcome` with the callback's summary (``franka_callback``
    of ``summary.json``: :meth:`~geoservo.hardware.franka_loop.ControlLoop.summary`)."""

    franka_callback: dict[str, Any] = field(default_factory=dict)


class FrankaDevices:
    """The Franka and a camera (a RealSense, a replay, or ``sim``: geoservo's scene rendered at
    the joint angles libfranka reports); one session, where the arm is.

    Args:
        config: the connection.
        camera: the depth camera's config.
        model: the controller's model.
        hooks: the stand-in camera module (tests).
        follow_sim: with ``camera`` ``sim``: the scene (feature placed where it was taught).
    """

    def __init__(
        self,
        config: FrankaConfig,
        camera: Any,
        model: ArmModel,
        hooks: Hooks | None = None,
        follow_sim: Simulator | None = None,
    ) -> None:
        self.config = config
        self.camera = camera
        self.model = model
        self.hooks = hooks
        self.follow_sim = follow_sim

    @contextmanager
    def session(self, start: Start, safety: SafetyConfig | None = None) -> Iterator[Session]:
        from geoservo.hardware.factory import DeviceContext, SimCameraConfig, make_arm, make_camera
        from geoservo.pipeline import Session
        from geoservo.servo import RealTimePacer

        pacer = RealTimePacer()
        ctx = DeviceContext(
            rs_module=None if self.hooks is None else self.hooks.rs_module,
            depth_timeout_ms=None if safety is None else safety.depth_timeout_ms,
            safety=safety,
            joint_limits=(self.model.lower_limits, self.model.upper_limits),
            clock=pacer.now,
        )
        backend = make_arm(self.config, ctx)
        assert isinstance(backend, FrankaBackend)
        camera: DepthCamera
        if isinstance(self.camera, SimCameraConfig):
            from geoservo.hardware.follow import ArmFollowingCamera

            if self.follow_sim is None:
                raise ScenarioError("--camera sim with a real arm needs the scene to render (follow_sim)")
            camera = ArmFollowingCamera(self.follow_sim, backend.last_joint_state, backend.robot_time)
        else:
            camera = make_camera(self.camera, ctx)
        # the run keeps the robot's time (franky-sim's simulated time when it is slower than real)
        yield Session(backend, camera, pacer, backend.robot_time, None, real=True, startup_check=True)

    def close(self) -> None:
        if self.follow_sim is not None:
            self.follow_sim.close()
            self.follow_sim = None


def loop_settings(safety: SafetyConfig, controller: Controller) -> LoopSettings:
    """The loop's verdicts: ``[safety]`` with the flange origin and the camera guarded, the
    controller model's joint limits."""
    X = controller.scenario.camera.T_flange_cam_calibrated
    model = controller.model
    return LoopSettings.of(
        safety,
        points_flange=[[0.0, 0.0, 0.0], list(X.translation)],
        joint_limits=(model.lower_limits, model.upper_limits),
    )


def franka_runs(
    controller: Controller,
    teaching: Teaching,
    devices: FrankaDevices,
    starts: Sequence[Start],
    *,
    safety: SafetyConfig,
    recorder: Recorder | None = None,
    on_frame: Callable[[str, int, Any], None] | None = None,
    observer: RunObserver | None = None,
) -> list[FrankaOutcome]:
    """:func:`geoservo.pipeline.servo_runs` for the Franka: one run per start (the arm starts
    where it is), each a :class:`~geoservo.pipeline.RunOutcome` with ``franka_callback``."""
    out: list[FrankaOutcome] = []
    if observer is not None:
        observer.teach(teaching)
    for start in starts:
        with devices.session(start, safety) as session:

            def cb(k: int, run: RunLog, _n: str = start.name) -> None:
                if on_frame is not None:
                    on_frame(_n, k, run)

            outcome = franka_run(controller, teaching, session, start.name, safety, recorder, cb, observer)
        out.append(outcome)
        if outcome.error is not None or outcome.interrupted:
            break
    return out


def franka_run(
    controller: Controller,
    teaching: Teaching,
    session: Session,
    name: str,
    safety: SafetyConfig,
    recorder: Recorder | None,
    on_frame: Callable[[int, RunLog], None] | None,
    observer: RunObserver | None = None,
) -> FrankaOutcome:
    """One run on the Franka (:func:`run_franka` with the devices connected, the start-up check,
    the image worker process and the camera thread); failures and signals end it with the arm
    stopped, as :func:`geoservo.pipeline.servo_runs` does."""
    from geoservo.image_worker import FrameReader, ProcessEstimator
    from geoservo.pipeline import Terminated, sigterm_stops, startup_check

    model = controller.model
    kin = model.create_data()
    backend = session.arm
    assert isinstance(backend, FrankaBackend)

    def fk(q: FloatArray) -> FloatArray:
        return forward_kinematics(model, kin, q).matrix

    source = session.camera if observer is None else observer.tap(session.camera)
    camera = GuardedCamera(source, None)  # keeps the last frame for the recorder
    holder: dict[str, Any] = {}

    def frame_cb(k: int, run: RunLog) -> None:
        holder["run"] = run
        if recorder is not None and camera.last_frame is not None:
            recorder.add(camera.last_frame, run.rows["q"][-1], run.rows["T_base_flange"][-1])
        if on_frame is not None:
            on_frame(k, run)

    outcome = FrankaOutcome(None, None)
    loop_box: list[ControlLoop] = []
    try:
        image_term = controller.image_term(teaching)
        with contextlib.ExitStack() as stack:
            # the worker process (seconds of imports) starts before anything connects
            estimator = ProcessEstimator(image_term) if image_term is not None else None
            if estimator is not None:
                stack.callback(estimator.close)
            stack.enter_context(sigterm_stops())
            stack.enter_context(camera)
            stack.enter_context(backend)
            startup_check(backend, fk, safety)
            if observer is not None:
                observer.watch(image_term)
            reader = FrameReader(camera, 1.0 / controller.loop.camera_rate_hz, session.clock).start()
            stack.callback(reader.close)
            outcome.run = run_franka(
                name,
                backend,
                reader,
                model,
                teaching.T_base_flange,
                controller.law,
                controller.loop,
                loop_settings=loop_settings(safety, controller),
                image_term=image_term,
                estimator=estimator,
                on_frame=frame_cb,
                depth_timeout_s=safety.depth_timeout_ms / 1e3,
                clock=session.clock,
                on_loop=loop_box.append,
            )
    except KeyboardInterrupt as exc:
        outcome.interrupted = True
        outcome.signal = "SIGTERM" if isinstance(exc, Terminated) else "SIGINT"
        log.warning("%s interrupted by %s; the motion was ended", name, outcome.signal)
    except Exception as exc:
        outcome.error = exc
        log.error("%s stopped by %s: %s", name, type(exc).__name__, exc)
    if outcome.run is None:
        outcome.run = holder.get("run")
        if outcome.run is not None:
            outcome.run.steps = len(outcome.run.rows.get("t", []))
    if loop_box:
        outcome.franka_callback = loop_box[0].summary()
    return outcome


__all__ = ["FrankaDevices", "FrankaOutcome", "franka_run", "franka_runs", "loop_settings"]
