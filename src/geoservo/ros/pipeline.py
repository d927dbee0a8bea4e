"""The ROS node's one coupling to the servo pipeline (no rclpy here).

The node feeds :class:`LatestInputs` from its subscriptions and calls :func:`servo_once`,
which runs the pipeline of ``geoservo servo`` (:func:`geoservo.pipeline.servo_runs`): the
controller of :func:`~geoservo.pipeline.build_controller` (law, image term, the classical
baselines), the arm behind :class:`~geoservo.hardware.guarded.GuardedArm` (speed,
acceleration, workspace and joint-limit limits, NaN stop, watchdogs) and
:class:`~geoservo.hardware.guarded.DecimatedArm` (twists at ``safety.command_rate_hz``),
and the camera behind :class:`~geoservo.hardware.guarded.GuardedCamera` (the depth
watchdog), on :class:`RosDevices`. The
"arm" here is :class:`RosArm`: its joint state is the latest ``JointState``, its
velocity command the published twist; the camera is :class:`RosCamera`, the latest
depth ``Image``. No second law: everything past the message conversion is the
pipeline's.

A run ends (the arm stopped: a zero twist) on stale input (:class:`StaleInputError`), a
refused message (:class:`RefusedInputError`), a tripped watchdog or safety refusal, a newly
taught target (:class:`TargetChanged`) or :meth:`LatestInputs.shutdown`; the node then
says why and starts the next run when inputs are fresh again.
"""

from __future__ import annotations

import logging
import math
import threading
import time
import tomllib
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass, replace
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from geoservo._types import FloatArray
from geoservo.camera_model import CameraIntrinsics
from geoservo.files import load_target
from geoservo.hardware.interfaces import DepthCamera, DepthFrame, Device, JointState
from geoservo.hardware.safety import SafetyConfig
from geoservo.lie import SE3
from geoservo.live import resolve_safety
from geoservo.pipeline import (
    Controller,
    Session,
    Start,
    Teaching,
    build_controller,
    servo_runs,
    teaching_from_target,
)
from geoservo.robot.model import ArmModel, forward_kinematics
from geoservo.scenario import Scenario, ScenarioError, parse_scenario
from geoservo.servo import RealTimePacer, RunLog, RunSettings

if TYPE_CHECKING:
    from geoservo.image_term import ImageTerm

log = logging.getLogger(__name__)


class StaleInputError(RuntimeError):
    """No depth frame or joint state within the input timeout."""


class RefusedInputError(RuntimeError):
    """A bad message (the text says which and why) stopped the run."""


class TargetChanged(RuntimeError):  # noqa: N818 (an event, like StopIteration)
    """A new target was taught: the run restarts towards it."""


class Shutdown(RuntimeError):  # noqa: N818 (an event)
    """The node is shutting down."""


# ----- scenario + target -------------------------------------------------------------


def scenario_data(path: str | Path | None) -> dict[str, Any]:
    """The raw TOML tables of a scenario file or shipped name (``None``: the paper's)."""
    shipped = resources.files("geoservo") / "scenarios"
    name = "paper" if path is None else str(path)
    if not Path(name).exists() and (shipped / f"{name}.toml").is_file():
        text = (shipped / f"{name}.toml").read_text()
    else:
        p = Path(name)
        if not p.is_file():
            raise ScenarioError(f"scenario file not found: {p}")
        text = p.read_text()
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{name}: not valid TOML: {exc}") from exc


def scenario_with(data: Mapping[str, Any], overrides: Mapping[str, Any], source: str) -> Scenario:
    """``data`` with ``{"section.key": value}`` overrides (the ROS parameters) applied, parsed.

    Raises:
        ScenarioError: an override that is not ``section.key``, or a bad value (the parser's
            message names the key).
    """
    tables = {k: dict(v) if isinstance(v, Mapping) else v for k, v in data.items()}
    for name, value in overrides.items():
        section, _, key = name.partition(".")
        if not key or "." in key:
            raise ScenarioError(f"parameter {name!r}: scenario parameters are named section.key")
        table = tables.setdefault(section, {})
        if not isinstance(table, dict):
            raise ScenarioError(f"parameter {name!r}: {section!r} is not a table of the scenario")
        table[key] = list(value) if isinstance(value, list | tuple) else value
    return parse_scenario(tables, source)


@dataclass(frozen=True)
class ServoParts:
    """What one servo run needs: built once, rebuilt when a target is taught.

    Attributes:
        controller: the pipeline's controller (model, law, loop settings) of the scenario in
            the velocity drive; its stop rule never ends a run (a node holds its target).
        teaching: the taught target (flange pose ``g*`` and depth map).
        tolerances: the scenario's stop rule, used to report convergence.
        safety: resolved ``[safety]``.
    """

    controller: Controller
    teaching: Teaching
    tolerances: RunSettings
    safety: SafetyConfig

    @property
    def scenario(self) -> Scenario:
        return self.controller.scenario

    @property
    def model(self) -> ArmModel:
        return self.controller.model

    @property
    def target(self) -> SE3:
        return self.teaching.T_base_flange

    @property
    def target_depth(self) -> FloatArray:
        return self.teaching.depth

    @property
    def intrinsics(self) -> CameraIntrinsics:
        return self.scenario.camera.intrinsics

    @property
    def T_flange_cam(self) -> SE3:
        return self.scenario.camera.T_flange_cam


def build_parts(
    scenario: Scenario, target_path: str | Path, input_timeout_ms: float | None = None
) -> ServoParts:
    """Parts for a target file (``geoservo teach`` layout) and a scenario, velocity drive.

    The target file's intrinsics and hand-eye transform, where it stores them, replace the
    scenario's. ``input_timeout_ms`` (if given) replaces ``safety.depth_timeout_ms``: one
    timeout for the depth watchdog and the node's input checks.

    Raises:
        ScenarioError / FileFormatError: bad scenario or target file (the message names it).
    """
    target_file = load_target(target_path)
    safety = resolve_safety(scenario, target_file, {}, real=True)
    assert safety is not None
    if input_timeout_ms is not None:
        if not (math.isfinite(input_timeout_ms) and input_timeout_ms > 0):
            raise ScenarioError(f"input_timeout_ms must be a positive number of ms, got {input_timeout_ms}")
        safety = replace(safety, depth_timeout_ms=float(input_timeout_ms))
    camera = scenario.camera
    if target_file.intrinsics is not None:
        camera = replace(camera, intrinsics=target_file.intrinsics)
    if target_file.T_flange_cam is not None:
        camera = replace(camera, T_flange_cam=SE3.from_matrix(target_file.T_flange_cam, project=True))
    scenario = replace(scenario, camera=camera, controller=replace(scenario.controller, drive="velocity"))
    return _parts(scenario, safety, teaching_from_target(target_file))


def _parts(scenario: Scenario, safety: SafetyConfig, teaching: Teaching) -> ServoParts:
    controller = build_controller(scenario)
    holding = RunSettings(tol_geodesic=0.0, tol_position=0.0, tol_rotation_deg=0.0, max_time=math.inf,
                          snapshot_steps=())  # fmt: skip
    controller = replace(controller, loop=replace(controller.loop, stop=holding))
    return ServoParts(controller, teaching, scenario.run, safety)


def taught_parts(parts: ServoParts, frame: DepthFrame, q: FloatArray) -> ServoParts:
    """``parts`` with the target taught from the current view: ``g* = FK(q)``, depth ``frame``."""
    T = forward_kinematics(parts.model, parts.model.create_data(), q)
    scenario = replace(parts.scenario, camera=replace(parts.scenario.camera, intrinsics=frame.intrinsics))
    teaching = Teaching(
        T, np.asarray(frame.depth, dtype=np.float64), np.asarray(q, dtype=np.float64).copy(), "ros"
    )
    return _parts(scenario, parts.safety, teaching)


# ----- inputs -------------------------------------------------------------------


class LatestInputs:
    """The latest depth frame and joint state, with their ages; thread-safe.

    Args:
        timeout_s: a depth frame or joint state older than this is stale.
        clock: monotonic clock, s.
    """

    def __init__(self, timeout_s: float, clock: Callable[[], float] = time.monotonic) -> None:
        if not timeout_s > 0:
            raise ValueError(f"input_timeout_ms must be positive, got {1e3 * timeout_s}")
        self.timeout_s = timeout_s
        self._clock = clock
        self._lock = threading.Condition()
        self._depth: DepthFrame | None = None
        self._depth_rx = -math.inf
        self._joints: JointState | None = None
        self._joints_rx = -math.inf
        self._index = 0
        self._refused: dict[str, str] = {}  # kind -> reason, until a good message of that kind
        self._pending: str | None = None  # a refusal the running loop has not yet stopped on
        self._interrupt: BaseException | None = None
        self._stopped_at = -math.inf  # a new run needs messages received after the last stop
        #: called with each depth frame the loop reads (instrumentation: ``geoservo bench --ros``)
        self.on_depth_read: Callable[[DepthFrame], None] | None = None

    def put_depth(self, depth_m: FloatArray, intrinsics: CameraIntrinsics, stamp: float) -> None:
        with self._lock:
            self._index += 1
            self._depth = DepthFrame(stamp, depth_m, intrinsics, self._index)
            self._depth_rx = self._clock()
            self._refused.pop("depth", None)
            self._lock.notify_all()

    def put_joints(self, q: FloatArray, qd: FloatArray | None, stamp: float) -> None:
        with self._lock:
            if qd is None:  # no velocities in the message: difference the positions
                prev = self._joints
                dt = 0.0 if prev is None else stamp - prev.t
                qd = (q - prev.q) / dt if prev is not None and dt > 1e-6 else np.zeros_like(q)
            self._joints = JointState(stamp, q, qd)
            self._joints_rx = self._clock()
            self._refused.pop("joints", None)
            self._lock.notify_all()

    def refuse(self, kind: str, reason: str) -> None:
        """A bad ``kind`` ("depth" or "joints") message: the run stops (even if a good message
        follows at once) and the next starts once a good one came."""
        with self._lock:
            self._refused[kind] = reason
            self._pending = f"refused a {kind} message: {reason}"
            self._lock.notify_all()

    def interrupt(self, reason: BaseException) -> None:
        """End the current run with ``reason`` (teach, shutdown) at its next read."""
        with self._lock:
            self._interrupt = reason
            self._lock.notify_all()

    def begin_run(self) -> None:
        """A run starts (inputs ready): refusals from before it no longer stop it."""
        with self._lock:
            self._pending = None

    def mark_stopped(self) -> None:
        """A run ended: the next one waits for a depth frame and a joint state newer than now."""
        with self._lock:
            self._stopped_at = self._clock()

    def _check(self) -> None:
        if self._interrupt is not None:
            exc, self._interrupt = self._interrupt, None
            if isinstance(exc, Shutdown):
                self._interrupt = exc  # stays: every later read fails too
            raise exc
        if self._pending is not None:
            reason, self._pending = self._pending, None
            raise RefusedInputError(reason)
        if self._refused:
            kind, reason = next(iter(self._refused.items()))
            raise RefusedInputError(f"refused a {kind} message: {reason}")

    def missing(self) -> str | None:
        """Why a run cannot start now (None: it can)."""
        with self._lock:
            now = self._clock()
            if self._refused:
                kind, reason = next(iter(self._refused.items()))
                return f"waiting for a good {kind} message (refused: {reason})"
            if now - self._depth_rx > self.timeout_s:
                return f"no depth frame within {1e3 * self.timeout_s:.0f} ms"
            if now - self._joints_rx > self.timeout_s:
                return f"no joint state within {1e3 * self.timeout_s:.0f} ms"
            if self._depth_rx <= self._stopped_at:
                return "waiting for a new depth frame since the stop"
            if self._joints_rx <= self._stopped_at:
                return "waiting for a new joint state since the stop"
            return None

    def wait_ready(self, timeout_s: float) -> str | None:
        """Wait until :meth:`missing` is None or ``timeout_s`` passed; returns :meth:`missing`."""
        end = self._clock() + timeout_s
        with self._lock:
            while True:
                if isinstance(self._interrupt, Shutdown):
                    return "shutting down"
                reason = self.missing()
                left = end - self._clock()
                if reason is None or left <= 0:
                    return reason
                self._lock.wait(min(left, 0.05))

    def _stale(self, what: str, age: float) -> str:
        if not math.isfinite(age):
            return f"no {what} received yet"
        return f"no {what} for {1e3 * age:.0f} ms (input timeout {1e3 * self.timeout_s:.0f} ms)"

    def depth(self) -> DepthFrame:
        with self._lock:
            self._check()
            age = self._clock() - self._depth_rx
            if self._depth is None or age > self.timeout_s:
                raise StaleInputError(self._stale("depth frame", age))
            frame = self._depth
        if self.on_depth_read is not None:
            self.on_depth_read(frame)
        return frame

    def joints(self) -> JointState:
        with self._lock:
            self._check()
            age = self._clock() - self._joints_rx
            if self._joints is None or age > self.timeout_s:
                raise StaleInputError(self._stale("joint state", age))
            return self._joints

    def latest(self) -> tuple[DepthFrame | None, JointState | None]:
        with self._lock:
            return self._depth, self._joints


class RosArm(Device):
    """The arm behind ROS: state from ``JointState``, velocity commands as published twists.

    Args:
        inputs: the latest inputs.
        publish: ``(xi (6,) flange body twist m/s rad/s, T_base_flange (4, 4)) -> None``.
        fk: ``q -> T_base_flange`` (for the twist's frame).
    """

    drives = frozenset({"velocity"})

    def __init__(
        self,
        inputs: LatestInputs,
        publish: Callable[[FloatArray, FloatArray], None],
        fk: Callable[[FloatArray], FloatArray],
    ) -> None:
        self.inputs = inputs
        self.publish = publish
        self.fk = fk
        self._T = np.eye(4)

    def connect(self) -> None:
        pass

    def disconnect(self) -> None:
        pass

    def read_joint_state(self) -> JointState:
        js = self.inputs.joints()
        self._T = self.fk(js.q)
        return js

    def send_body_velocity(self, xi: FloatArray) -> None:
        self.inputs.joints()  # a refusal or stale state since the read: no command
        self.publish(np.asarray(xi, dtype=np.float64), self._T)

    def send_joint_torque(self, tau: FloatArray) -> None:
        raise NotImplementedError("the ROS node drives velocity only")

    def stop(self) -> None:
        self.publish(np.zeros(6), self._T)


class RosCamera(Device):
    """The depth camera behind ROS: the latest depth ``Image`` (repeated until a new one)."""

    def __init__(self, inputs: LatestInputs, intrinsics: CameraIntrinsics) -> None:
        self.inputs = inputs
        self._intrinsics = intrinsics

    @property
    def intrinsics(self) -> CameraIntrinsics:
        return self._intrinsics

    def connect(self) -> None:
        pass

    def disconnect(self) -> None:
        pass

    def read_depth(self) -> DepthFrame:
        return self.inputs.depth()


@dataclass
class RosDevices:
    """The pipeline's devices behind ROS: one session on the latest inputs, in real time."""

    inputs: LatestInputs
    publish: Callable[[FloatArray, FloatArray], None]
    model: ArmModel
    intrinsics: CameraIntrinsics

    @contextmanager
    def session(self, start: Start, safety: SafetyConfig | None = None) -> Iterator[Session]:
        data = self.model.create_data()

        def fk(q: FloatArray) -> FloatArray:
            return forward_kinematics(self.model, data, q).matrix

        pacer = RealTimePacer()
        arm = RosArm(self.inputs, self.publish, fk)
        yield Session(arm, RosCamera(self.inputs, self.intrinsics), pacer, pacer.now, None, real=True)

    def close(self) -> None:
        """Nothing held between sessions."""


@dataclass
class _Watcher:
    """The pipeline's observer: the recorder's camera tap, and the image term for ``on_frame``."""

    tap_with: Callable[[DepthCamera], DepthCamera] | None
    image_term: ImageTerm | None = None

    def teach(self, teaching: Teaching) -> None:
        """The node's recorder is told of a teaching by the node itself."""

    def tap(self, camera: DepthCamera) -> DepthCamera:
        return camera if self.tap_with is None else self.tap_with(camera)

    def watch(self, image_term: ImageTerm | None) -> None:
        self.image_term = image_term


def servo_once(
    parts: ServoParts,
    inputs: LatestInputs,
    publish: Callable[[FloatArray, FloatArray], None],
    on_frame: Callable[[int, RunLog, ImageTerm | None], None] | None = None,
    name: str = "ros",
    tap: Callable[[DepthCamera], DepthCamera] | None = None,
) -> RunLog:
    """One run of the ``geoservo servo`` pipeline (:func:`geoservo.pipeline.servo_runs`) on the
    ROS inputs, until an exception ends it.

    ``tap`` wraps the camera the loop reads (a recorder's, to see each depth frame).

    The exception (StaleInputError, RefusedInputError, TargetChanged, Shutdown, a safety error)
    is raised again after the pipeline stopped the arm (a zero twist published).
    """
    devices = RosDevices(inputs, publish, parts.model, parts.intrinsics)
    watcher = _Watcher(tap)

    def cb(_name: str, k: int, run: RunLog) -> None:
        if on_frame is not None:
            on_frame(k, run, watcher.image_term)

    (outcome,) = servo_runs(
        parts.controller,
        parts.teaching,
        devices,
        [Start(name)],
        safety=parts.safety,
        on_frame=cb,
        observer=watcher,
    )
    if outcome.interrupted:
        raise KeyboardInterrupt(outcome.signal)
    if outcome.error is not None:
        raise outcome.error
    assert outcome.run is not None
    return outcome.run


def trim(run: RunLog, keep: int = 2) -> None:
    """Drop all but the newest ``keep`` rows of ``run`` (a node runs for hours)."""
    for rows in run.rows.values():
        if len(rows) > keep:
            del rows[:-keep]
