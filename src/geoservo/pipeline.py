"""The one servo pipeline: a scenario, a teaching and devices in; runs and output files out.

``geoservo run`` (the paper's experiment) and ``geoservo servo`` (a taught target, on the
simulator or the xArm) are two thin front ends of this module:

1. :func:`build_controller` makes what never changes during a run from the scenario: the
   controller's pinocchio model, the law (:class:`~geoservo.control.servo_law.ServoLaw`) and
   the loop settings; :meth:`Controller.image_term` makes a fresh image term per run in the
   modes that have one.
2. A :class:`Teaching` is the taught target: made in the simulator (:meth:`SimulatedDevices.teach`,
   ``run``) or read from a target file (:func:`teaching_from_target`, ``servo``).
3. The devices give one :class:`Session` (arm, camera, pacer, clock) per run:
   :class:`SimulatedDevices` (the MuJoCo world: the plant, the renderer, the feature placed
   at the taught joint angles and moved by the scenario's ``feature_offset``) or
   :class:`RealDevices` (the xArm and a RealSense or a replay).
4. :func:`servo_runs` runs :func:`geoservo.servo.run_servo` from each start: behind the
   safety layer (:class:`~geoservo.hardware.guarded.GuardedArm`, always on the real arm;
   on the simulated arm when the scenario has a ``[safety]`` table or flags were given),
   stopping the arm on any failure and keeping the partial trajectory.
5. :func:`write_outputs` writes ``summary.json``, ``trajectories.npz`` and ``figures/``
   (a failing figure is logged and never loses the run).

The same scenario and teaching give the same trajectories through either front end.
"""

from __future__ import annotations

import logging
import signal
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import AbstractContextManager, contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from geoservo._types import FloatArray
from geoservo.control.servo_law import ServoLaw
from geoservo.errors import ScenarioError
from geoservo.files import TargetFile
from geoservo.hardware.factory import (
    CameraConfig,
    DeviceContext,
    SimCameraConfig,
    make_arm,
    make_camera,
)
from geoservo.hardware.guarded import DecimatedArm, GuardedArm, GuardedCamera, check_startup_pose
from geoservo.hardware.interfaces import Arm, DepthCamera
from geoservo.hardware.safety import SafetyConfig
from geoservo.hardware.xarm import XArmConfig
from geoservo.image_worker import Estimator, FrameReader, ProcessEstimator, ScheduledEstimator
from geoservo.lie import SE3
from geoservo.results import summary, write_summary, write_trajectories
from geoservo.robot.model import ArmModel, body_jacobian, forward_kinematics
from geoservo.scenario import Scenario
from geoservo.servo import FrameLaw, LoopSettings, Pacer, RealTimePacer, RunLog, run_servo

if TYPE_CHECKING:
    from geoservo.hardware.recorder import Recorder
    from geoservo.image_term import ImageTerm
    from geoservo.sim.simulator import Simulator

log = logging.getLogger(__name__)


# ----- the controller: what never changes during a run ------------------------------


@dataclass(frozen=True)
class Controller:
    """The controller side of the world, built once from the scenario.

    Attributes:
        scenario: the scenario it was built from.
        model: the controller's (pinocchio) arm model.
        law: the servo law.
        loop: rates and stop rule.
    """

    scenario: Scenario
    model: ArmModel
    law: ServoLaw
    loop: LoopSettings

    def image_term(self, teaching: Teaching) -> ImageTerm | None:
        """A fresh image term taught on ``teaching`` (``None`` in a mode without one)."""
        c = self.scenario.controller
        if not c.traits.image_term:
            return None
        from geoservo.image_term import ImageTerm
        from geoservo.transport.image_error import prepare_target

        target = prepare_target(teaching.depth, self.scenario.camera.intrinsics, c.image.image)
        taught = teaching.T_base_flange if c.traits.taught_prior else None
        return ImageTerm(c.image, target, self.scenario.camera.T_flange_cam_calibrated, taught)


def frame_law(controller: Controller, teaching: Teaching, session: Session) -> FrameLaw | None:
    """The classical baseline's law of the modes that have one (``None`` otherwise)."""
    if not controller.scenario.controller.traits.classical:
        return None
    from geoservo.baselines import TaughtView, build_classical

    view = TaughtView(teaching.T_base_flange, teaching.depth, session.taught_corners)
    return build_classical(controller.scenario, view, session.truth_corners)


def build_law(scenario: Scenario, model: ArmModel) -> ServoLaw:
    """The servo law of the scenario's ``[controller]``."""
    c = scenario.controller
    return ServoLaw(
        gains=c.gains,
        drive=c.drive,
        dt=1.0 / c.servo_rate,
        effort_limits=model.effort_limits,
        limits=c.limits,
        pose_term=c.traits.pose_term,
        integral=c.integral,
        gravity_by_arm=model.gravity_by_arm,
        nullspace=c.nullspace,
    )


def loop_settings(scenario: Scenario) -> LoopSettings:
    """Rates (``[controller]``) and stop rule (``[run]``) of the scenario."""
    c = scenario.controller
    return LoopSettings(servo_rate_hz=c.servo_rate, camera_rate_hz=c.camera_rate_hz, stop=scenario.run)


def build_controller(scenario: Scenario) -> Controller:
    """Model, law and loop settings of ``scenario``; its joint vectors are checked here.

    Raises:
        ScenarioError: a target or initial joint vector outside the joint limits.
    """
    model = ArmModel.build(scenario.model)
    try:
        model.check_joint_vector(scenario.target_q, "target.q")
        for i, pose in enumerate(scenario.initial):
            model.check_joint_vector(pose.q, f"initial[{i}].q ({pose.name})")
    except ValueError as exc:
        raise ScenarioError(str(exc)) from exc
    c = scenario.controller
    if c.traits.classical and c.drive != "velocity":
        raise ScenarioError(
            f'controller.drive: mode {c.mode} is a kinematic law and needs drive = "velocity" '
            '(it has no torque-drive form); set [controller] drive = "velocity" or --drive velocity'
        )
    return Controller(scenario, model, build_law(scenario, model), loop_settings(scenario))


# ----- the taught target --------------------------------------------------------------


@dataclass(frozen=True)
class Teaching:
    """What was taught at the target.

    Attributes:
        T_base_flange: the taught flange pose ``g*``.
        depth: (H, W) taught depth map, m (0 = no reading), float32-exact (as a target
            file stores it).
        q: (6,) joint angles at the target, rad (``None``: unknown).
        source: where it came from (``simulator`` or the target file).
        T_base_feature: the feature's pose when taught in the simulator.
    """

    T_base_flange: SE3
    depth: FloatArray
    q: FloatArray | None = None
    source: str = "simulator"
    T_base_feature: SE3 | None = None


def teaching_from_target(target: TargetFile) -> Teaching:
    """The teaching a target file holds."""
    return Teaching(target.target_pose(), target.depth_m, target.q, str(target.path))


# ----- devices: one session per run ---------------------------------------------------


@dataclass
class Session:
    """The devices of one run.

    Attributes:
        arm: the arm, connected for the session.
        camera: the depth camera.
        pacer: keeps the loop's period (simulated or wall time).
        clock: the clock of the safety layer, s.
        start_q: (6,) where a simulated arm started, rad (``None`` for the real arm).
        real: a real arm: it runs behind the safety layer, the law decimated against
            ``safety.command_rate_hz`` (:class:`~geoservo.hardware.guarded.DecimatedArm`).
        startup_check: the arm is an xArm backend: the model's FK is checked against the
            controller's TCP before the first command.
        taught_corners: (4, 3) the hole's corners in the taught camera frame, m (the
            simulator's ground truth, for IBVS with ``corners = "truth"``), or ``None``.
        truth_corners: the same in the current camera frame, live, or ``None``.
    """

    arm: Arm
    camera: DepthCamera
    pacer: Pacer
    clock: Callable[[], float]
    start_q: FloatArray | None = None
    real: bool = False
    startup_check: bool = False
    taught_corners: FloatArray | None = None
    truth_corners: Callable[[], FloatArray] | None = None


@dataclass(frozen=True)
class Start:
    """Where a run starts: a name (prefix of the trajectory keys) and joint angles.

    ``q`` is ``None`` for the real arm (it starts where it is).
    """

    name: str
    q: FloatArray | None = None


class SimulatedDevices:
    """The MuJoCo world of a scenario: plant, renderer and feature, reused run after run.

    The feature is placed in front of the camera at ``q_taught`` (as the scenario's
    ``[scene]`` says), the taught view is rendered (:attr:`teaching`), then the feature is
    moved by ``[scene] feature_offset``. Each session resets the arm at rest to its start;
    the simulated camera draws the scenario's sensor noise from a generator seeded anew
    per run with the scenario's ``seed``.

    Args:
        scenario: the world.
        model: the controller's model (the taught pose is its FK).
        q_taught: (6,) joint angles the feature is placed from, rad.
        camera: the depth camera (default the simulated one).
        rs_module: a stand-in ``pyrealsense2`` (tests).
        sim: a simulator of the same plant and scene to reuse (its renderer too); ``None``:
            a new one, closed by :meth:`close`.

    Raises:
        ScenarioError: the feature (or the recorded scene) is not in view at ``q_taught``.
    """

    def __init__(
        self,
        scenario: Scenario,
        model: ArmModel,
        q_taught: FloatArray,
        camera: CameraConfig | None = None,
        rs_module: Any = None,
        sim: Simulator | None = None,
    ) -> None:
        from geoservo.sim.simulator import Simulator

        self.scenario = scenario
        self.camera = camera if camera is not None else SimCameraConfig()
        self.rs_module = rs_module
        self._owns_sim = sim is None
        if sim is None:
            sim = Simulator(scenario.plant, scenario.camera, scenario.scene)
        else:  # reused (a sweep worker): same plant and scene, this scenario's camera effects
            sim.camera = scenario.camera
        self.sim: Simulator = sim
        try:
            #: the teaching at ``q_taught``: the model's FK and the view rendered there
            self.teaching = teach_in_simulator(self.sim, scenario, model, q_taught)
            assert self.teaching.T_base_feature is not None
            self.T_base_feature_now = scenario.scene.feature_offset @ self.teaching.T_base_feature
            self.sim.set_feature_pose(self.T_base_feature_now)
        except BaseException:
            self.close()
            raise

    @contextmanager
    def session(self, start: Start, safety: SafetyConfig | None = None) -> Iterator[Session]:
        """The arm at rest at ``start.q``, its camera and the simulated clock (the arm and
        camera are connected by the run)."""
        from geoservo.sim.scene import feature_in_view
        from geoservo.sim.simulator import SimArm, SimCamera, SimPacer

        assert start.q is not None, "a simulated run needs its start joint angles"
        sim = self.sim
        sim.reset(np.asarray(start.q, dtype=np.float64))
        _, frac = feature_in_view(
            sim.camera_pose(), self.T_base_feature_now, self.scenario.scene, self.scenario.camera.intrinsics
        )
        if frac == 0.0:
            log.warning("%s: the feature is not in view at the initial pose", start.name)
        camera: DepthCamera
        if isinstance(self.camera, SimCameraConfig):
            camera = SimCamera(sim, noise=self.scenario.noise.sampler(self.scenario.seed))
        else:
            timeout = None if safety is None else safety.depth_timeout_ms
            ctx = DeviceContext(sim=sim, rs_module=self.rs_module, depth_timeout_ms=timeout)
            camera = make_camera(self.camera, ctx)
        corners, truth = None, None
        if self.scenario.controller.traits.classical:
            from geoservo.baselines import sim_teaching_view

            view, truth = sim_teaching_view(sim, self.scenario, self.teaching)
            corners = view.corners_cam
        q0 = np.asarray(start.q).copy()
        yield Session(
            SimArm(sim),
            camera,
            SimPacer(sim),
            lambda: sim.time,
            q0,
            taught_corners=corners,
            truth_corners=truth,
        )

    def close(self) -> None:
        """Close the simulator (unless it was given: its owner closes it)."""
        if self._owns_sim:
            self.sim.close()


@dataclass(frozen=True)
class Hooks:
    """Injection points for tests (and other front ends).

    Attributes:
        api_factory: the xArm SDK factory ``(ip, is_radian=True) -> XArmAPI``
            (default: ``xarm.wrapper.XArmAPI``, needs the ``xarm`` extra).
        rs_module: a stand-in ``pyrealsense2`` module (default: the real one).
        xarm_sleep: the xArm backend's sleep (its settle pauses on connect).
        on_frame: called after the status callback on every camera frame, ``(k, run)``.
        pacer: the real arm's loop pacer (default :class:`RealTimePacer`); its
            ``now`` is also the clock of the safety layer and the backend.
    """

    api_factory: Callable[..., Any] | None = None
    rs_module: Any = None
    xarm_sleep: Callable[[float], None] = time.sleep
    on_frame: Callable[[int, RunLog], None] | None = None
    pacer: Pacer | None = None


class RealDevices:
    """The real arm (an xArm) and a RealSense or a replay camera; one session, where the arm is.

    Args:
        arm: the xArm's connection settings.
        camera: the depth camera.
        model: the controller's model (its joint limits go to the controller).
        hooks: the SDK factory, the pacer and the stand-in camera module (tests).
        follow_sim: with ``camera`` ``sim``: the scene (feature placed) that
            :class:`~geoservo.hardware.follow.ArmFollowingCamera` renders at the joint angles
            the arm reports (a rehearsal against ``geoservo xarm-emulator``).
    """

    def __init__(
        self,
        arm: XArmConfig,
        camera: CameraConfig,
        model: ArmModel,
        hooks: Hooks | None = None,
        follow_sim: Simulator | None = None,
    ):
        self.arm_config = arm
        self.camera = camera
        self.model = model
        self.hooks = hooks or Hooks()
        self.follow_sim = follow_sim

    @contextmanager
    def session(self, start: Start, safety: SafetyConfig | None = None) -> Iterator[Session]:
        """Camera and arm built from their configs (connected by the run, the arm through its guard)."""
        h = self.hooks
        pacer = h.pacer if h.pacer is not None else RealTimePacer()
        ctx = DeviceContext(
            rs_module=h.rs_module,
            depth_timeout_ms=None if safety is None else safety.depth_timeout_ms,
            api_factory=h.api_factory,
            sleep=h.xarm_sleep,
            safety=safety,
            joint_limits=(self.model.lower_limits, self.model.upper_limits),
            clock=pacer.now,
        )
        arm: Arm = make_arm(self.arm_config, ctx)
        camera: DepthCamera
        if isinstance(self.camera, SimCameraConfig):
            from geoservo.hardware.follow import ArmFollowingCamera, JointTap

            if self.follow_sim is None:
                raise ScenarioError("--camera sim with a real arm needs the scene to render (follow_sim)")
            tap = JointTap(arm)
            camera, arm = ArmFollowingCamera(self.follow_sim, tap.last_joint_state, pacer.now), tap
        else:
            camera = make_camera(self.camera, ctx)
        yield Session(arm, camera, pacer, pacer.now, None, real=True, startup_check=True)

    def close(self) -> None:
        """Close the rendering scene, if any."""
        if self.follow_sim is not None:
            self.follow_sim.close()
            self.follow_sim = None


class Devices(Protocol):
    """Where the runs happen: one :class:`Session` per run (:class:`SimulatedDevices`,
    :class:`RealDevices`, the ROS node's)."""

    def session(
        self, start: Start, safety: SafetyConfig | None = None
    ) -> AbstractContextManager[Session]: ...

    def close(self) -> None: ...


def place_feature(sim: Simulator, scenario: Scenario, q: FloatArray) -> SE3:
    """Put the arm at rest at ``q`` and the feature where the scenario says, seen from there.

    Returns ``T_base_feature``.

    Raises:
        ScenarioError: if the whole plate (or recorded scene) is not in view from ``q``.
    """
    from geoservo.sim.scene import feature_in_view

    sim.reset(np.asarray(q, dtype=np.float64))
    T_cam = sim.camera_pose()
    T_feature = scenario.scene.feature_pose_for(T_cam)
    whole, frac = feature_in_view(T_cam, T_feature, scenario.scene, scenario.camera.intrinsics)
    if not whole and scenario.scene.from_depth is not None:
        raise ScenarioError(
            f"scene.from_depth: only {100 * frac:.0f} % of the recorded scene is in view at the "
            "target pose; set target.q to the recording's joint angles (its q_vals)"
        )
    if not whole:
        raise ScenarioError(
            "scene.feature_pose: the feature is not (wholly) in view of the camera at the "
            "target pose; place it in front of the target camera (or omit feature_pose)"
        )
    sim.set_feature_pose(T_feature)
    return T_feature


def teach_in_simulator(
    sim: Simulator, scenario: Scenario, model: ArmModel, q: FloatArray | None = None
) -> Teaching:
    """Move to ``q`` (default the scenario's target), place the feature, render the target depth.

    The depth is rounded to float32, as a target file stores it, so a teaching from the
    simulator and one read back from ``geoservo teach``'s file are the same.

    Raises:
        ScenarioError: if the whole plate is not in view at the target.
    """
    q_t = np.asarray(scenario.target_q if q is None else q, dtype=np.float64)
    T_feature = place_feature(sim, scenario, q_t)
    depth = sim.render_depth().astype(np.float32).astype(np.float64)
    T_target = forward_kinematics(model, model.create_data(), q_t)
    return Teaching(T_target, depth, q_t.copy(), "simulator", T_feature)


# ----- running ------------------------------------------------------------------------


class RunObserver(Protocol):
    """What watches the runs from outside the control path (a Rerun recording)."""

    def teach(self, teaching: Teaching) -> None:
        """The taught target of the runs to come."""
        ...

    def tap(self, camera: DepthCamera) -> DepthCamera:
        """The camera the loop reads: ``camera`` itself, or a wrapper that sees each frame."""
        ...

    def watch(self, image_term: ImageTerm | None) -> None:
        """The run's image term (``None`` in a mode without one)."""
        ...


class Terminated(KeyboardInterrupt):
    """SIGTERM, turned into an exception in the main thread so the arm is stopped."""


@contextmanager
def sigterm_stops() -> Iterator[None]:
    """While active, SIGTERM raises :class:`Terminated` (main thread only)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum: int, frame: Any) -> None:
        raise Terminated("SIGTERM")

    previous = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


@dataclass
class RunOutcome:
    """One run of :func:`servo_runs`.

    Attributes:
        run: the trajectory (partial if the run ended early), ``None`` if no frame was processed.
        start_q: where a simulated arm started.
        error: the failure that ended the run (hardware, safety), the original cause.
        interrupted: ended by ``KeyboardInterrupt`` (Ctrl-C) or SIGTERM.
        signal: ``"SIGINT"`` or ``"SIGTERM"`` when interrupted.
        stop_failures: failures while stopping, beside ``error``.
        guard: the safety layer of the run, ``None`` when unguarded.
    """

    run: RunLog | None
    start_q: FloatArray | None = None
    error: BaseException | None = None
    interrupted: bool = False
    signal: str | None = None
    stop_failures: list[BaseException] = field(default_factory=list)
    guard: GuardedArm | None = None

    @property
    def converged(self) -> bool:
        return bool(
            self.run is not None and self.run.converged and self.error is None and not self.interrupted
        )


def _threaded(session: Session) -> bool:
    """Threads only for a real arm in real time: a test's virtual clock advances with the loop alone."""
    return session.real and isinstance(session.pacer, RealTimePacer)


@contextmanager
def image_estimator(
    controller: Controller, session: Session, image_term: ImageTerm | None
) -> Iterator[Estimator | None]:
    """Where the image term is solved, off the servo step (``None`` without an image term).

    A real arm in real time: a :class:`~geoservo.image_worker.ProcessEstimator` worker
    process. The simulator (and a real-arm test on a virtual clock): the solves charged in
    simulated time (:class:`~geoservo.image_worker.ScheduledEstimator`, ``[controller]
    frame_latency`` and ``image_compute``).
    """
    c = controller.scenario.controller
    estimator: Estimator | None = None
    if image_term is not None:
        if _threaded(session):
            estimator = ProcessEstimator(image_term)
        else:
            estimator = ScheduledEstimator(image_term, c.frame_latency_s, c.image_compute_s)
    try:
        yield estimator
    finally:
        if estimator is not None:
            estimator.close()


@contextmanager
def frame_reader(
    controller: Controller, session: Session, camera: DepthCamera
) -> Iterator[FrameReader | None]:
    """A real arm in real time: the camera read on a :class:`~geoservo.image_worker.FrameReader`
    thread (``None`` otherwise: the loop reads it at the camera's frame times)."""
    reader = None
    if _threaded(session):
        reader = FrameReader(camera, 1.0 / controller.loop.camera_rate_hz, session.clock).start()
    try:
        yield reader
    finally:
        if reader is not None:
            reader.close()


def startup_check(backend: Any, fk: Callable[[FloatArray], FloatArray], safety: SafetyConfig) -> float:
    """Refuse when the model's TCP (FK x the TCP offset) and ``get_position`` disagree."""
    js = backend.read_joint_state()
    T_model = fk(js.q) @ backend.T_flange_tcp
    gap = check_startup_pose(T_model, backend.tcp_pose(), safety.fk_tolerance_m)
    log.info("startup check: model FK and controller TCP agree within %.2f mm", 1e3 * gap)
    return gap


def _one_run(
    controller: Controller,
    teaching: Teaching,
    session: Session,
    name: str,
    safety: SafetyConfig | None,
    *,
    dry_run: bool,
    recorder: Recorder | None,
    on_frame: Callable[[int, RunLog], None] | None,
    observer: RunObserver | None = None,
) -> RunOutcome:
    model = controller.model
    kin = model.create_data()

    def fk(q: FloatArray) -> FloatArray:
        return forward_kinematics(model, kin, q).matrix

    guard: GuardedArm | None = None
    loop_arm: Arm = session.arm
    X = controller.scenario.camera.T_flange_cam_calibrated
    if safety is not None:
        guard = GuardedArm(
            session.arm,
            safety,
            dry_run=dry_run,
            jacobian=lambda q: body_jacobian(model, kin, q),
            forward_kinematics=fk,
            clock=session.clock,
            points_flange=[[0.0, 0.0, 0.0], list(X.translation)],
            joint_limits=(model.lower_limits, model.upper_limits),
        )
        loop_arm = DecimatedArm(guard, safety.command_rate_hz, session.clock) if session.real else guard
    source = session.camera if observer is None else observer.tap(session.camera)
    camera = GuardedCamera(source, guard)  # feeds the depth watchdog; keeps the last frame
    holder: dict[str, RunLog] = {}

    def frame_cb(k: int, run: RunLog) -> None:
        holder["run"] = run
        if recorder is not None and camera.last_frame is not None:
            recorder.add(camera.last_frame, run.rows["q"][-1], run.rows["T_base_flange"][-1])
        if dry_run and guard is not None and guard.dry_run_log:
            xi, binding = guard.dry_run_log[-1]
            log.warning(
                "dry run, frame %d: would send v = %s mm/s, w = %s rad/s (%s)",
                k,
                np.round(1e3 * xi[:3], 2).tolist(),
                np.round(xi[3:], 4).tolist(),
                "ok" if binding == "none" else f"limited by {binding}",
            )
        if on_frame is not None:
            on_frame(k, run)

    classical = frame_law(controller, teaching, session)  # bad settings raise before anything moves
    outcome = RunOutcome(None, session.start_q, guard=guard)
    try:
        image_term = controller.image_term(teaching)
        # the estimator (a worker process on a real arm: seconds of imports) starts before the
        # devices connect, so its start-up counts against no watchdog and moves nothing
        with (
            image_estimator(controller, session, image_term) as estimator,
            sigterm_stops(),
            camera,
            guard if guard is not None else session.arm,
        ):
            if session.startup_check:
                assert safety is not None
                startup_check(session.arm, fk, safety)
            if observer is not None:
                observer.watch(image_term)
            with frame_reader(controller, session, camera) as reader:
                outcome.run = run_servo(
                    name,
                    loop_arm,
                    camera,
                    session.pacer,
                    model,
                    teaching.T_base_flange,
                    controller.law,
                    controller.loop,
                    on_frame=frame_cb,
                    image_term=image_term,
                    frame_law=classical,
                    estimator=estimator,
                    reader=reader,
                )
    except KeyboardInterrupt as exc:
        outcome.interrupted = True
        outcome.signal = "SIGTERM" if isinstance(exc, Terminated) else "SIGINT"
        log.warning("%s interrupted by %s; the arm was stopped", name, outcome.signal)
    except Exception as exc:
        outcome.error = exc
        log.error("%s stopped by %s: %s", name, type(exc).__name__, exc)
    if outcome.run is None:
        outcome.run = holder.get("run")
        if outcome.run is not None:  # ended early: run_servo did not get to count the frames
            outcome.run.steps = len(outcome.run.rows.get("t", []))
    if guard is not None:
        outcome.stop_failures = list(guard.stop_failures)
        if outcome.stop_failures:
            log.error(
                "failures while stopping (beside the cause): %s", "; ".join(map(str, outcome.stop_failures))
            )
        if outcome.error is None and not outcome.interrupted and outcome.stop_failures:
            outcome.error = outcome.stop_failures[0]
    return outcome


def servo_runs(
    controller: Controller,
    teaching: Teaching,
    devices: Devices,
    starts: Sequence[Start],
    *,
    safety: SafetyConfig | None = None,
    dry_run: bool = False,
    recorder: Recorder | None = None,
    on_frame: Callable[[str, int, RunLog], None] | None = None,
    observer: RunObserver | None = None,
) -> list[RunOutcome]:
    """Algorithm 1 from each start, to ``teaching.T_base_flange``; stops after a failed run.

    Args:
        controller: model, law and loop settings.
        teaching: the taught target.
        devices: the simulated world or the real devices.
        starts: the runs to make, in order.
        safety: the safety layer's settings (``None``: unguarded; the real arm needs them).
        dry_run: the guard only logs the motion commands.
        recorder: keeps the depth frames seen.
        on_frame: called on every camera frame with ``(run name, k, run)``.
        observer: sees each run's camera and image term (a Rerun recording).
    """
    out: list[RunOutcome] = []
    if observer is not None:
        observer.teach(teaching)
    for start in starts:
        with devices.session(start, safety) as session:
            if session.real and safety is None:
                raise ScenarioError("the real arm runs behind the safety layer: give its [safety] settings")

            def cb(k: int, run: RunLog, _n: str = start.name) -> None:
                if on_frame is not None:
                    on_frame(_n, k, run)

            outcome = _one_run(
                controller,
                teaching,
                session,
                start.name,
                safety,
                dry_run=dry_run,
                recorder=recorder,
                on_frame=cb,
                observer=observer,
            )
        out.append(outcome)
        if outcome.error is not None or outcome.interrupted:
            break
    return out


# ----- outputs ------------------------------------------------------------------------


def trajectories(teaching: Teaching, runs: Sequence[RunLog]) -> dict[str, np.ndarray]:
    """All arrays in the ``trajectories.npz`` layout: ``target_depth``, ``T_base_flange_target``
    and every run's ``{name}_{key}`` arrays."""
    out: dict[str, np.ndarray] = {"target_depth": teaching.depth.astype(np.float32)}
    out["T_base_flange_target"] = teaching.T_base_flange.matrix
    for run in runs:
        out.update(run.arrays())
    return out


def guard_summary(
    outcomes: Sequence[RunOutcome], safety: SafetyConfig | None, loop: LoopSettings
) -> dict[str, Any]:
    """The safety layer's part of ``summary.json`` (empty when unguarded)."""
    guards = [o.guard for o in outcomes if o.guard is not None]
    if safety is None or not guards:
        return {}
    limits: dict[str, int] = {}
    for g in guards:
        for k, v in g.limits_hit.items():
            limits[k] = limits.get(k, 0) + int(v)
    return {
        "limits_hit": limits,
        "last_limit_reason": guards[-1].last_reason or None,
        "safety": {
            "command_rate_hz": safety.command_rate_hz,
            "servo_rate_hz": loop.servo_rate_hz,
            "linear_speed_limit": safety.linear_speed_limit,
            "linear_accel_limit": safety.linear_accel_limit,
            "loop_timeout_ms": safety.loop_timeout_ms,
            "lookahead_s": safety.lookahead_s,
        },
    }


def write_outputs(
    out: Path,
    name: str,
    teaching: Teaching,
    outcomes: Sequence[RunOutcome],
    extra: dict[str, Any],
    *,
    figures: bool = True,
    arrays: dict[str, np.ndarray] | None = None,
) -> tuple[dict[str, Any], list[Path]]:
    """Write ``summary.json``, and with at least one frame ``trajectories.npz`` and ``figures/``.

    A figure that fails is logged and skipped: the run is never lost for it.

    Returns:
        The summary's content and the files written.
    """
    runs = [o.run for o in outcomes if o.run is not None and o.run.rows]
    content = summary(name, runs, extra)
    written = [out / "summary.json"]
    write_summary(out / "summary.json", content)
    if runs:
        traj = trajectories(teaching, runs)
        traj.update(arrays or {})
        write_trajectories(out / "trajectories.npz", traj)
        written.append(out / "trajectories.npz")
        if figures:
            from geoservo.plots import write_all_figures

            try:
                written.extend(write_all_figures(traj, out / "figures"))
            except Exception as exc:  # figures are a convenience; never lose the run for them
                log.warning("writing the figures failed: %s", exc)
    return content, written


__all__ = [
    "Controller",
    "Devices",
    "Hooks",
    "RealDevices",
    "RunObserver",
    "RunOutcome",
    "Session",
    "SimulatedDevices",
    "Start",
    "Teaching",
    "Terminated",
    "build_controller",
    "build_law",
    "guard_summary",
    "loop_settings",
    "place_feature",
    "servo_runs",
    "sigterm_stops",
    "startup_check",
    "teach_in_simulator",
    "teaching_from_target",
    "trajectories",
    "write_outputs",
]
