"""Live commands: teach a target and servo to it, on the simulator or the real arm.

Two functions back the ``geoservo teach`` and ``geoservo servo`` commands
(:mod:`geoservo.cli_live` parses the arguments and prints; nothing here prints):

- :func:`teach_live` connects an arm and a depth camera, reads the joint angles, the
  flange pose (the controller model's forward kinematics) and one depth frame, and writes
  a target file (:func:`geoservo.files.write_target`).
- :func:`servo_live` is :mod:`geoservo.pipeline` from a target file: the same controller,
  devices, runs and outputs as ``geoservo run``. On the xArm the arm is always behind the
  safety layer (settings from :func:`resolve_safety`), the controller is read and
  commanded at ``command_rate_hz`` while the law runs at its own rate, the model's FK is
  checked against the controller before the first command, and SIGTERM stops the arm like
  Ctrl-C. The simulated arm is guarded when the scenario has a ``[safety]`` table, the
  target file stores safety settings, or safety flags are given.

Target files: :mod:`geoservo.files`. Camera and arm configs: :mod:`geoservo.hardware.factory`.

Simulated arm: the world is the scenario's (default: the paper's); the feature is placed
in front of the camera at the target file's ``q_vals``, then moved by the scenario's
``feature_offset``. The servo starts at ``start`` if given, else at the replay's first
recorded joint angles (a replay camera whose frames carry ``q_vals`` / ``q``), else at the
scenario's first initial pose (``pose1`` of the paper).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike

from geoservo._types import FloatArray
from geoservo.camera_model import CameraIntrinsics
from geoservo.errors import FileFormatError, ScenarioError
from geoservo.files import TargetFile, load_target, read_frames, write_target
from geoservo.hardware.factory import (
    CameraConfig,
    DeviceContext,
    ReplayConfig,
    SimCameraConfig,
    camera_name,
    franka_config,
    make_arm,
    make_camera,
    xarm_config,
)
from geoservo.hardware.franka_runs import FrankaDevices, franka_runs
from geoservo.hardware.franka_servo import franka_law
from geoservo.hardware.interfaces import Arm
from geoservo.hardware.realsense import RealSenseConfig
from geoservo.hardware.recorder import Recorder
from geoservo.hardware.safety import SafetyConfig, safety_config
from geoservo.lie import SE3
from geoservo.pipeline import (
    Hooks,
    RealDevices,
    RunOutcome,
    SimulatedDevices,
    Start,
    build_controller,
    guard_summary,
    place_feature,
    servo_runs,
    startup_check,
    teaching_from_target,
    write_outputs,
)
from geoservo.robot.model import ArmModel, forward_kinematics
from geoservo.scenario import Scenario, load_scenario, with_overrides
from geoservo.servo import RunLog

log = logging.getLogger(__name__)

ArmKind = Literal["sim", "xarm", "franka"]

#: Frames ``teach`` discards from a RealSense before keeping one (about 1 s at 30 fps).
REALSENSE_WARMUP = 30


class LiveInputError(ScenarioError):
    """A bad combination of live options (one line naming the option and the fix)."""


def resolve_safety(
    scenario: Scenario, target: TargetFile | None, flags: Mapping[str, Any], *, real: bool = True
) -> SafetyConfig | None:
    """The ``[safety]`` settings of a run: defaults < scenario < target file < CLI flags.

    A flag whose value is ``None`` was not given and overrides nothing. The real arm always
    gets settings (the defaults at least); the simulated arm gets ``None`` (unguarded, as
    ``geoservo run``) unless one of the three layers gives some.

    Raises:
        LiveInputError: a flag value is invalid (the message names it).
    """
    given = {k: v for k, v in flags.items() if v is not None}
    stored = target.safety if target is not None else {}
    if scenario.safety is None and not stored and not given and not real:
        return None
    cfg = scenario.safety or SafetyConfig()
    if stored:
        assert target is not None
        cfg = safety_config(stored, cfg, where=f"{target.path}: safety")
    try:
        return safety_config(given, cfg, where="command line")
    except ValueError as exc:
        raise LiveInputError(str(exc)) from exc


def _connection(opts: TeachOptions | ServoOptions, scenario: Scenario) -> tuple[str | None, int]:
    """The xArm's address and port offset: the command line's, else the scenario's ``[arm]``."""
    ip = opts.ip if opts.ip else scenario.arm.ip
    k = opts.port_offset if opts.port_offset is not None else scenario.arm.port_offset
    return ip, k


def _following_scene(scenario: Scenario, target: TargetFile, model: ArmModel) -> Any:
    """``--camera sim`` with a real arm: the scene, the feature placed as taught (the target's ``q_vals``)."""
    from geoservo.sim.simulator import Simulator

    if target.q is None:
        raise FileFormatError(
            f"{target.path}: missing key 'q_vals' (--camera sim places the feature where it was taught)"
        )
    q_taught = _check_q(model, target.q, f"{target.path}: q_vals")
    sim = Simulator(scenario.plant, scenario.camera, scenario.scene)
    place_feature(sim, scenario, q_taught)
    return sim


def _check_q(model: ArmModel, q: ArrayLike, name: str) -> FloatArray:
    try:
        return model.check_joint_vector(q, name)
    except ValueError as exc:
        raise LiveInputError(str(exc)) from exc


def _hand_eye(xyz_rpy: Sequence[float] | None, default: SE3) -> SE3:
    if xyz_rpy is None:
        return default
    v = [float(x) for x in xyz_rpy]
    if len(v) != 6 or not np.all(np.isfinite(v)):
        raise LiveInputError("--hand-eye needs 6 finite numbers: x y z (m) roll pitch yaw (rad)")
    return SE3.from_xyz_rpy(v[:3], v[3:])


# ----- teach -------------------------------------------------------------------


@dataclass(frozen=True)
class TeachOptions:
    """Options of ``geoservo teach``.

    Attributes:
        out: target file to write.
        arm: ``"sim"``, ``"xarm"`` or ``"franka"``.
        camera: the depth camera.
        ip: xArm control box address (``arm="xarm"``), the Franka's FCI address (``arm="franka"``).
        realtime: the Franka's libfranka realtime setting (``"auto"``, ``"ignore"``, ``"enforce"``;
            ``None``: auto, :class:`~geoservo.hardware.franka.FrankaConfig`).
        port_offset: the xArm's ports shifted by this much (``geoservo xarm-emulator``; 0: a real
            arm; ``None``: the scenario's ``[arm] port_offset``).
        q: joint angles to teach at in the simulator, rad (default: the scenario's target).
        scenario: scenario TOML of the simulated world and the controller model
            (default: the paper's).
        hand_eye: ``(x, y, z m, roll, pitch, yaw rad)`` of ``T_flange_cam``
            (default: the scenario's camera mount).
        warmup: depth frames to read and discard before the one kept; ``None``:
            :data:`REALSENSE_WARMUP` for a RealSense (its auto-exposure and
            temporal filter settle), 0 otherwise.
        safety: ``[safety]`` settings from the command line (``None``: not given);
            the given ones are stored in the target file for ``servo``.
    """

    out: Path
    arm: ArmKind = "sim"
    camera: CameraConfig = field(default_factory=SimCameraConfig)
    ip: str | None = None
    port_offset: int | None = None
    realtime: str | None = None
    q: tuple[float, ...] | None = None
    scenario: Path | None = None
    hand_eye: tuple[float, ...] | None = None
    warmup: int | None = None
    safety: Mapping[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class TeachResult:
    """What :func:`teach_live` wrote."""

    path: Path
    q: FloatArray
    pose: SE3
    depth_m: FloatArray
    intrinsics: CameraIntrinsics


def teach_live(opts: TeachOptions, hooks: Hooks | None = None) -> TeachResult:
    """Read the arm's joint angles, its flange pose and one depth frame; write a target file.

    The flange pose is the controller model's forward kinematics of the joint
    angles read (``ArmModel.build`` of the scenario's model). With
    ``arm="sim"`` the simulated arm is put at rest at ``opts.q`` (default the
    scenario's target) and the feature placed in front of its camera. The
    xArm is connected read-only (it changes nothing on the controller), is
    refused when it reports an error, and its TCP position must match the
    model's forward kinematics.

    Raises:
        ScenarioError (``LiveInputError``, ``FileFormatError``): bad options.
        MissingExtraError: a vendor SDK is not installed.
        HardwareError: the arm or camera failed.
    """
    hooks = hooks or Hooks()
    scenario = load_scenario(opts.scenario)
    model = ArmModel.build(scenario.model)
    T_flange_cam = _hand_eye(opts.hand_eye, scenario.camera.T_flange_cam)
    warmup = opts.warmup
    if warmup is None:
        warmup = REALSENSE_WARMUP if isinstance(opts.camera, RealSenseConfig) else 0
    if warmup < 0:
        raise LiveInputError(f"--warmup must be >= 0, got {warmup}")
    camera_config = replace(opts.camera, loop=False) if isinstance(opts.camera, ReplayConfig) else opts.camera
    sim = None
    arm: Arm
    try:
        if opts.arm == "sim":
            if opts.ip:
                log.warning("--ip is ignored with --arm sim")
            from geoservo.sim.simulator import SimArm, Simulator

            q0 = _check_q(model, opts.q if opts.q is not None else scenario.target_q, "--q")
            sim = Simulator(scenario.plant, scenario.camera, scenario.scene)
            place_feature(sim, scenario, q0)
            arm = SimArm(sim)
            safety = None
        else:
            if opts.q is not None:
                raise LiveInputError("--q applies to --arm sim only (the real arm is where it is)")
            safety = resolve_safety(scenario, None, opts.safety, real=True)
            ctx = DeviceContext(api_factory=hooks.api_factory, sleep=hooks.xarm_sleep, safety=safety)
            if opts.arm == "franka":  # read only: connects and reads, starts no motion
                arm = make_arm(
                    franka_config(_connection(opts, scenario)[0], realtime=opts.realtime, dry_run=True), ctx
                )
            else:
                arm = make_arm(xarm_config(*_connection(opts, scenario), dry_run=True), ctx)
        camera = make_camera(camera_config, DeviceContext(sim=sim, rs_module=hooks.rs_module))
        with camera, arm:
            if safety is not None:
                kin = model.create_data()
                startup_check(arm, lambda q: forward_kinematics(model, kin, q).matrix, safety)
            for _ in range(warmup):
                camera.read_depth()
            js = arm.read_joint_state()
            frame = camera.read_depth()
        q = np.asarray(js.q, dtype=np.float64).copy()
        pose = forward_kinematics(model, model.create_data(), q)
        path = write_target(
            opts.out,
            q=q,
            pose=pose.matrix,
            depth_m=frame.depth,
            intrinsics=frame.intrinsics,
            T_flange_cam=T_flange_cam.matrix,
            safety={k: v for k, v in opts.safety.items() if v is not None},
        )
        log.info("taught target written to %s (q = %s)", path, np.round(q, 6).tolist())
        return TeachResult(path, q, pose, np.asarray(frame.depth), frame.intrinsics)
    finally:
        if sim is not None:
            sim.close()


# ----- servo -------------------------------------------------------------------


@dataclass(frozen=True)
class ServoOptions:
    """Options of ``geoservo servo``; an option left ``None`` keeps the scenario's value.

    Attributes:
        target: the target file (:mod:`geoservo.files`).
        arm: ``"sim"``, ``"xarm"`` or ``"franka"``.
        camera: the depth camera.
        mode: controller mode (default: the scenario's).
        drive: ``"torque"`` or ``"velocity"`` (default: the scenario's; the xArm drives
            velocity only, the Franka torque only).
        start: initial joint angles of the simulated arm, rad (see the module docstring).
        ip: xArm control box address; the Franka's FCI address.
        realtime: the Franka's libfranka realtime setting (``None``: auto).
        port_offset: the xArm's ports shifted by this much (``geoservo xarm-emulator``; 0: a real
            arm; ``None``: the scenario's ``[arm] port_offset``).
        record: folder to save the depth frames seen in (replayable).
        out: output folder (``summary.json``, ``trajectories.npz``, ``figures/``).
        max_time: stop after this many seconds (default: the scenario's).
        dry_run: connect and read, but only log motion commands.
        scenario: scenario TOML: gains, rates, tolerances and the simulated world.
        figures: write ``figures/``.
        name: run name (prefix of the trajectory keys).
        clear_errors: clear an error / warning the xArm reports at start (else refused).
        safety: ``[safety]`` settings from the command line (``None``: not given),
            applied over the target file's and the scenario's.
        rerun: also record the run to this ``.rrd`` file (``geoservo view``).
    """

    target: Path
    arm: ArmKind = "sim"
    camera: CameraConfig = field(default_factory=SimCameraConfig)
    mode: str | None = None
    drive: str | None = None
    start: tuple[float, ...] | None = None
    ip: str | None = None
    port_offset: int | None = None
    realtime: str | None = None
    record: Path | None = None
    out: Path = Path("runs/servo")
    max_time: float | None = None
    dry_run: bool = False
    scenario: Path | None = None
    figures: bool = True
    name: str = "servo"
    clear_errors: bool = False
    safety: Mapping[str, Any] = field(default_factory=dict)
    rerun: Path | None = None


@dataclass
class ServoOutcome:
    """The result of :func:`servo_live`.

    Attributes:
        run: the trajectory (partial if the run was interrupted or failed), or
            ``None`` if no camera frame was processed.
        converged: whether the stop rule was met.
        out: the output folder.
        content: what ``summary.json`` holds.
        written: files written (summary, trajectories, figures).
        start_q: where the simulated arm started (``None`` for the real arm).
        error: the failure that ended the run early (hardware, safety), if any:
            the original cause; a failure while stopping is in ``stop_failures``.
        interrupted: the run was stopped by ``KeyboardInterrupt`` (Ctrl-C) or SIGTERM.
        recording: the recording files written.
        signal: ``"SIGINT"`` or ``"SIGTERM"`` when interrupted.
        stop_failures: failures while stopping, logged beside ``error``.
        safety: the resolved safety settings of the run (``None``: unguarded).
    """

    run: RunLog | None
    converged: bool
    out: Path
    content: dict[str, Any]
    written: list[Path] = field(default_factory=list)
    start_q: FloatArray | None = None
    error: BaseException | None = None
    interrupted: bool = False
    recording: list[Path] = field(default_factory=list)
    signal: str | None = None
    stop_failures: list[BaseException] = field(default_factory=list)
    safety: SafetyConfig | None = None


def servo_scenario(opts: ServoOptions) -> Scenario:
    """The scenario of a servo run: the file's, with the options given.

    Raises:
        LiveInputError: torque drive asked of the xArm, or an invalid option.
    """
    scenario = load_scenario(opts.scenario)
    drive = opts.drive
    if opts.arm == "xarm":
        if drive == "torque":
            raise LiveInputError(
                "--drive torque: the xArm backend drives velocity only; use --drive velocity"
            )
        drive = "velocity"
    if opts.arm == "franka":
        if drive == "velocity":
            raise LiveInputError(
                "--drive velocity: the Franka backend drives torque at 1 kHz; use --drive torque"
            )
        drive = "torque"
    try:
        return with_overrides(scenario, mode=opts.mode, drive=drive, max_time=opts.max_time)
    except ScenarioError as exc:
        raise LiveInputError(str(exc)) from exc


def _replay_first_q(camera: CameraConfig) -> FloatArray | None:
    if not isinstance(camera, ReplayConfig):
        return None
    from geoservo.hardware.replay import _expand

    try:
        paths = _expand(list(camera.paths))
        frames = read_frames(paths[0], CameraIntrinsics()) if paths else []
    except (OSError, FileFormatError, ValueError) as exc:
        raise LiveInputError(f"--camera {camera}: {exc}") from exc
    return frames[0].q if frames else None


def _start_q(opts: ServoOptions, scenario: Scenario, model: ArmModel) -> FloatArray:
    if opts.start is not None:
        return _check_q(model, opts.start, "--start")
    q = _replay_first_q(opts.camera)
    if q is not None:
        return _check_q(model, q, f"--camera {opts.camera} (first recorded q)")
    return _check_q(model, scenario.initial[0].q, f"initial[0].q ({scenario.initial[0].name})")


def servo_live(
    opts: ServoOptions,
    hooks: Hooks | None = None,
    on_status: Callable[[int, RunLog], None] | None = None,
) -> ServoOutcome:
    """Servo to a target file's pose (:mod:`geoservo.pipeline`), and write the results.

    Bad input raises before anything moves. Once connected, a failure of the arm, the
    camera or the safety layer, ``KeyboardInterrupt`` and SIGTERM end the run with the arm
    stopped and disconnected; the partial trajectory is written and the failure returned in
    :attr:`ServoOutcome.error` / :attr:`ServoOutcome.interrupted`.

    Args:
        opts: the options.
        hooks: injection points (tests).
        on_status: called on every camera frame with ``(k, run)`` (the CLI's status line).

    Raises:
        ScenarioError (``LiveInputError``, ``FileFormatError``): bad options or target file.
        MissingExtraError: a vendor SDK is not installed.
    """
    hooks = hooks or Hooks()
    scenario = servo_scenario(opts)
    target_file = load_target(opts.target)
    teaching = teaching_from_target(target_file)
    real = opts.arm in ("xarm", "franka")
    safety = resolve_safety(scenario, target_file, opts.safety, real=real)
    controller = build_controller(scenario)
    model = controller.model
    recorder = Recorder(opts.record) if opts.record is not None else None
    devices: SimulatedDevices | RealDevices | FrankaDevices
    follow = opts.camera == SimCameraConfig()
    if opts.arm == "franka":
        if opts.start is not None:
            raise LiveInputError("--start applies to --arm sim only (the real arm starts where it is)")
        if opts.dry_run:
            raise LiveInputError(
                "--dry-run: the Franka's 1 kHz torque loop has no dry form (libfranka commands every "
                "cycle); `geoservo teach --arm franka` connects and reads without moving"
            )
        controller = replace(controller, law=franka_law(controller.law, model))  # 7 joints, 1 kHz
        config = franka_config(
            _connection(opts, scenario)[0], realtime=opts.realtime, clear_errors=opts.clear_errors
        )
        scene = _following_scene(scenario, target_file, model) if follow else None
        devices = FrankaDevices(config, opts.camera, model, hooks, follow_sim=scene)
        start = Start(opts.name, None)
    elif real:
        if opts.start is not None:
            raise LiveInputError("--start applies to --arm sim only (the real arm starts where it is)")
        devices = RealDevices(
            xarm_config(*_connection(opts, scenario), clear_errors=opts.clear_errors, dry_run=opts.dry_run),
            opts.camera,
            model,
            hooks,
            follow_sim=_following_scene(scenario, target_file, model) if follow else None,
        )
        start = Start(opts.name, None)
    else:
        if opts.ip:
            log.warning("--ip is ignored with --arm sim")
        if target_file.q is None:
            raise FileFormatError(
                f"{target_file.path}: missing key 'q_vals' (needed to place the feature in the simulator)"
            )
        q_taught = _check_q(model, target_file.q, f"{target_file.path}: q_vals")
        if isinstance(opts.camera, RealSenseConfig):
            raise LiveInputError("--camera realsense needs --arm xarm (a real camera sees the real arm)")
        start = Start(opts.name, _start_q(opts, scenario, model))
        if target_file.T_flange_cam is not None and not np.allclose(
            target_file.T_flange_cam, scenario.camera.T_flange_cam.matrix, atol=1e-6
        ):
            log.warning("%s: T_flange_cam differs from the simulated camera mount", target_file.path)
        devices = SimulatedDevices(scenario, model, q_taught, opts.camera, hooks.rs_module)

    observer = None
    if opts.rerun is not None:
        from geoservo.recording.rerun_recorder import recorder_for

        observer = recorder_for(opts.rerun, scenario)

    def on_frame(name: str, k: int, run: RunLog) -> None:
        if on_status is not None:
            on_status(k, run)
        if observer is not None:
            observer.on_frame(k, run)
        if hooks.on_frame is not None:
            hooks.on_frame(k, run)

    log.info(
        "servo: arm %s%s, camera %s, drive %s, target %s",
        opts.arm,
        " (dry run)" if opts.dry_run else "",
        camera_name(opts.camera),
        scenario.controller.drive,
        target_file.path,
    )
    wall0 = time.perf_counter()
    outcomes: Sequence[RunOutcome]
    try:
        if isinstance(devices, FrankaDevices):  # the law in libfranka's 1 kHz callback
            assert safety is not None
            outcomes = franka_runs(
                controller, teaching, devices, [start], safety=safety, recorder=recorder,
                on_frame=on_frame, observer=observer,
            )  # fmt: skip
        else:
            outcomes = servo_runs(
                controller, teaching, devices, [start], safety=safety, dry_run=opts.dry_run,
                recorder=recorder, on_frame=on_frame, observer=observer,
            )  # fmt: skip
    finally:
        devices.close()
        if observer is not None:
            observer.close()
    wall = time.perf_counter() - wall0
    outcome = outcomes[0] if outcomes else RunOutcome(None)
    error = outcome.error
    if recorder is not None:
        try:
            recorder.flush()
        except Exception as exc:
            log.error("writing the recording failed: %s", exc)
            if error is None:
                error = exc
    return _write(opts, scenario, target_file, outcome, error, safety, wall, recorder, controller.loop)


def _write(
    opts: ServoOptions,
    scenario: Scenario,
    target_file: TargetFile,
    outcome: RunOutcome,
    error: BaseException | None,
    safety: SafetyConfig | None,
    wall: float,
    recorder: Recorder | None,
    loop: Any,
) -> ServoOutcome:
    converged = outcome.converged and error is None
    extra: dict[str, Any] = {
        "wall_time_s": wall,
        "mode": scenario.controller.mode,
        "drive": scenario.controller.drive,
        "arm": opts.arm,
        "camera": camera_name(opts.camera),
        "target": str(target_file.path),
        "dry_run": bool(opts.dry_run),
        "start_q": None if outcome.start_q is None else [float(x) for x in outcome.start_q],
        "converged": converged,
        "interrupted": outcome.interrupted,
        "error": None if error is None else f"{type(error).__name__}: {error}",
        "recording": [] if recorder is None else [str(p) for p in recorder.paths],
        "signal": outcome.signal,
        "stop_failures": [f"{type(e).__name__}: {e}" for e in outcome.stop_failures],
    }
    extra.update(guard_summary([outcome], safety, loop))
    callback = getattr(outcome, "franka_callback", None)  # the Franka's 1 kHz loop, timed
    if callback:
        extra["franka_callback"] = callback
    arrays: dict[str, np.ndarray] = {}
    guard = outcome.guard
    if opts.dry_run and guard is not None:
        bindings = [b for _, b in guard.dry_run_log]
        extra["dry_run_commands"] = len(bindings)
        extra["dry_run_limited"] = sum(b != "none" for b in bindings)
        if bindings:
            arrays["dry_run_twist"] = np.asarray([xi for xi, _ in guard.dry_run_log])
            arrays["dry_run_binding"] = np.asarray(bindings)
    teaching = teaching_from_target(target_file)
    content, written = write_outputs(
        Path(opts.out), f"live-{opts.arm}", teaching, [outcome], extra, figures=opts.figures, arrays=arrays
    )
    return ServoOutcome(
        run=outcome.run,
        converged=converged,
        out=Path(opts.out),
        content=content,
        written=written,
        start_q=outcome.start_q,
        error=error,
        interrupted=outcome.interrupted,
        recording=[] if recorder is None else list(recorder.paths),
        signal=outcome.signal,
        stop_failures=outcome.stop_failures,
        safety=safety,
    )


__all__ = [
    "REALSENSE_WARMUP",
    "Hooks",
    "LiveInputError",
    "ServoOptions",
    "ServoOutcome",
    "TeachOptions",
    "TeachResult",
    "resolve_safety",
    "servo_live",
    "servo_scenario",
    "teach_live",
]
