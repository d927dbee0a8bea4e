"""Devices from typed configs: one small config per backend, one factory per interface.

Arms: :class:`SimArmConfig` (the MuJoCo plant of the scenario),
:class:`~geoservo.hardware.xarm.XArmConfig` (a UFactory xArm) and
:class:`~geoservo.hardware.franka.FrankaConfig` (a Franka FR3 through libfranka). Cameras:
:class:`SimCameraConfig` (the renderer riding on the simulated arm),
:class:`~geoservo.hardware.realsense.RealSenseConfig` (a connected RealSense),
:class:`~geoservo.hardware.realsense_file.RealSenseFileConfig` (a RealSense ``.db3`` / ``.bag``
recording played by librealsense) and :class:`ReplayConfig` (recorded npz files).
:func:`parse_camera` turns the command line's ``sim`` / ``realsense`` / ``file:REC.db3`` /
``replay:PATH[,PATH...]`` into one of them; :func:`make_camera` and :func:`make_arm` build
the device, looking the builder up by the config's type (a new backend is one config
class and one builder).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from numpy.typing import ArrayLike

from geoservo.errors import FileFormatError, ScenarioError
from geoservo.hardware.franka import FrankaConfig
from geoservo.hardware.interfaces import Arm, DepthCamera
from geoservo.hardware.realsense import RealSenseConfig
from geoservo.hardware.realsense_file import RECORDING_SUFFIXES, RealSenseFileConfig
from geoservo.hardware.safety import SafetyConfig
from geoservo.hardware.xarm import XArmConfig

#: Longest wait for a RealSense frame, ms.
REALSENSE_TIMEOUT_MS = 1000.0


class DeviceConfigError(ScenarioError):
    """A device option is invalid (one line naming the option and the fix)."""


@dataclass(frozen=True)
class SimArmConfig:
    """The simulated arm: the scenario's MuJoCo plant (no settings of its own)."""

    def __str__(self) -> str:
        return "sim"


@dataclass(frozen=True)
class SimCameraConfig:
    """The simulated depth camera: rendered from the simulated arm's camera mount."""

    def __str__(self) -> str:
        return "sim"


@dataclass(frozen=True)
class ReplayConfig:
    """Recorded depth frames played as a camera.

    Attributes:
        paths: npz files and / or directories (their ``*.npz`` in name order), in order.
        loop: start again after the last frame.
    """

    paths: tuple[Path, ...]
    loop: bool = True

    def __post_init__(self) -> None:
        if not self.paths:
            raise DeviceConfigError("replay: needs a path, e.g. replay:frames/ or replay:a.npz,b.npz")

    def __str__(self) -> str:
        return "replay:" + ",".join(str(p) for p in self.paths)


ArmConfig = SimArmConfig | XArmConfig | FrankaConfig
CameraConfig = SimCameraConfig | RealSenseConfig | RealSenseFileConfig | ReplayConfig


def parse_camera(text: str) -> CameraConfig:
    """``sim``, ``realsense``, ``file:REC.db3`` / ``file:REC.bag`` or ``replay:PATH[,PATH...]``
    as a camera config.

    ``file:`` plays a RealSense recording through librealsense, looping, with the live
    camera's filters (:class:`~geoservo.hardware.realsense_file.RealSenseFileConfig`).

    Raises:
        DeviceConfigError: a ``file:`` that does not exist or is not a ``.db3`` / ``.bag``, or
            anything else (the message lists the accepted forms).
    """
    s = text.strip()
    if s == "sim":
        return SimCameraConfig()
    if s == "realsense":
        return RealSenseConfig()
    if s.startswith("file:"):
        return _file_camera(s[len("file:") :].strip())
    if s.startswith("replay:"):
        parts = [p.strip() for p in s[len("replay:") :].split(",") if p.strip()]
        return ReplayConfig(tuple(Path(p) for p in parts))
    raise DeviceConfigError(
        f"unknown camera {text!r}: use sim, realsense, file:REC.db3 / file:REC.bag (a RealSense "
        "recording), or replay:PATH (PATH an npz file, a directory of them, or a comma-separated list)"
    )


def _file_camera(path: str) -> RealSenseFileConfig:
    if not path:
        raise DeviceConfigError("file: needs a RealSense recording, e.g. --camera file:session.db3")
    try:
        config = RealSenseFileConfig(Path(path))
    except ValueError as exc:
        raise DeviceConfigError(str(exc)) from exc
    _check_recording(config)
    return config


def _check_recording(config: RealSenseFileConfig) -> None:
    if not config.path.is_file():
        what = "is a directory" if config.path.is_dir() else "does not exist"
        raise DeviceConfigError(
            f"--camera {config}: {config.path} {what}; give a RealSense recording "
            f"({' or '.join(RECORDING_SUFFIXES)} file, e.g. from realsense-viewer or rs.recorder)"
        )


def camera_name(config: CameraConfig) -> str:
    """How the command line spells ``config`` (``sim``, ``realsense``, ``file:...``, ``replay:...``)."""
    return "realsense" if isinstance(config, RealSenseConfig) else str(config)


@dataclass(frozen=True)
class DeviceContext:
    """What the builders may need beside the config.

    Attributes:
        sim: the :class:`~geoservo.sim.simulator.Simulator` of a simulated arm (``None``: none).
        rs_module: a stand-in ``pyrealsense2`` module (tests).
        depth_timeout_ms: a RealSense waits at most this long for a frame (and at most
            :data:`REALSENSE_TIMEOUT_MS`), so a stalled camera ends the run.
        api_factory: the xArm SDK factory ``(ip, is_radian=True) -> XArmAPI`` (tests).
        sleep: the xArm backend's sleep (its settle pauses on connect).
        safety: the xArm's limits, tool and controller-side settings.
        joint_limits: ``(lower, upper)`` (6,) model joint limits, rad.
        clock: the xArm backend's clock, s.
    """

    sim: Any = None
    rs_module: Any = None
    depth_timeout_ms: float | None = None
    api_factory: Callable[..., Any] | None = None
    sleep: Callable[[float], None] = time.sleep
    safety: SafetyConfig | None = None
    joint_limits: tuple[ArrayLike, ArrayLike] | None = None
    clock: Callable[[], float] = time.monotonic


def _sim_camera(config: SimCameraConfig, ctx: DeviceContext) -> DepthCamera:
    if ctx.sim is None:
        raise DeviceConfigError(
            "--camera sim needs a simulated arm here (teach: --arm sim); with a real arm (xarm, franka) "
            "only servo takes it, rendering at the arm's joint angles where the target was taught"
        )
    from geoservo.sim.simulator import SimCamera

    return SimCamera(ctx.sim)


def _realsense(config: RealSenseConfig, ctx: DeviceContext) -> DepthCamera:
    from geoservo.hardware.realsense import RealSenseCamera

    timeout = min(REALSENSE_TIMEOUT_MS, float(config.timeout_ms))
    if ctx.depth_timeout_ms is not None:
        timeout = min(timeout, ctx.depth_timeout_ms)
    return RealSenseCamera(replace(config, timeout_ms=max(1, int(timeout))), rs_module=ctx.rs_module)


def _realsense_file(config: RealSenseFileConfig, ctx: DeviceContext) -> DepthCamera:
    from geoservo.hardware.realsense_file import open_recording

    _check_recording(config)
    timeout = min(REALSENSE_TIMEOUT_MS, float(config.realsense.timeout_ms))
    if ctx.depth_timeout_ms is not None:
        timeout = min(timeout, ctx.depth_timeout_ms)
    rs_config = replace(config.realsense, timeout_ms=max(1, int(timeout)))
    return open_recording(replace(config, realsense=rs_config), rs_module=ctx.rs_module)


def _replay(config: ReplayConfig, ctx: DeviceContext) -> DepthCamera:
    from geoservo.hardware.replay import ReplayCamera

    try:
        return ReplayCamera(list(config.paths), loop=config.loop)
    except (OSError, FileFormatError, ValueError) as exc:
        raise DeviceConfigError(f"--camera {config}: {exc}") from exc


def _sim_arm(config: SimArmConfig, ctx: DeviceContext) -> Arm:
    if ctx.sim is None:
        raise DeviceConfigError("the simulated arm is built with its world (geoservo.pipeline)")
    from geoservo.sim.simulator import SimArm

    return SimArm(ctx.sim)


def _xarm(config: XArmConfig, ctx: DeviceContext) -> Arm:
    from geoservo.hardware.xarm import XArmBackend

    return XArmBackend(
        config,
        ctx.api_factory,
        safety=ctx.safety,
        joint_limits=ctx.joint_limits,
        clock=ctx.clock,
        sleep=ctx.sleep,
    )


def _franka(config: FrankaConfig, ctx: DeviceContext) -> Arm:
    from geoservo.hardware.franka import FrankaBackend

    return FrankaBackend(config, safety=ctx.safety, clock=ctx.clock)


_CAMERAS: dict[type, Callable[[Any, DeviceContext], DepthCamera]] = {
    SimCameraConfig: _sim_camera,
    RealSenseConfig: _realsense,
    RealSenseFileConfig: _realsense_file,
    ReplayConfig: _replay,
}
_ARMS: dict[type, Callable[[Any, DeviceContext], Arm]] = {
    SimArmConfig: _sim_arm,
    XArmConfig: _xarm,
    FrankaConfig: _franka,
}


def make_camera(config: CameraConfig, ctx: DeviceContext | None = None) -> DepthCamera:
    """The depth camera of ``config``.

    Raises:
        DeviceConfigError: a sim camera without a simulator, an unreadable replay.
        MissingExtraError: ``realsense`` without the ``realsense`` extra.
    """
    return _CAMERAS[type(config)](config, ctx or DeviceContext())


def make_arm(config: ArmConfig, ctx: DeviceContext | None = None) -> Arm:
    """The arm of ``config`` (the xArm and the Franka connect on ``connect()`` / ``with``).

    Raises:
        MissingExtraError: the ``xarm`` extra is not installed (and no ``api_factory``); the
            Franka's ``franka`` extra is checked on connect.
    """
    return _ARMS[type(config)](config, ctx or DeviceContext())


def xarm_config(
    ip: str | None, port_offset: int = 0, *, clear_errors: bool = False, dry_run: bool = False
) -> XArmConfig:
    """The xArm config of the command line's ``--ip``, ``--port-offset``, ``--clear-errors``, ``--dry-run``.

    Raises:
        DeviceConfigError: no or an invalid ``ip``, an invalid ``port_offset``.
    """
    if not ip:
        raise DeviceConfigError("--arm xarm needs --ip, the control box address (e.g. 192.168.1.185)")
    try:
        return XArmConfig(ip=ip, clear_errors=clear_errors, dry_run=dry_run, port_offset=port_offset)
    except ValueError as exc:
        option = "--port-offset" if "port_offset" in str(exc) else "--ip"
        raise DeviceConfigError(f"{option}: {exc}") from exc


def franka_config(
    ip: str | None, *, realtime: str | None = None, clear_errors: bool = False, dry_run: bool = False
) -> FrankaConfig:
    """The Franka config of the command line's ``--ip``, ``--realtime``, ``--clear-errors``, ``--dry-run``.

    Raises:
        DeviceConfigError: no or an invalid ``ip``, an unknown ``realtime``.
    """
    if not ip:
        raise DeviceConfigError(
            "--arm franka needs --ip, the robot's FCI address (e.g. 172.16.0.2; franky-sim: 127.0.0.1)"
        )
    try:
        return FrankaConfig(
            ip=ip,
            realtime=realtime or "auto",  # type: ignore[arg-type]
            clear_errors=clear_errors,
            dry_run=dry_run,
        )
    except ValueError as exc:
        option = "--realtime" if "realtime" in str(exc) else "--ip"
        raise DeviceConfigError(f"{option}: {exc}") from exc


__all__ = [
    "REALSENSE_TIMEOUT_MS",
    "ArmConfig",
    "CameraConfig",
    "DeviceConfigError",
    "DeviceContext",
    "FrankaConfig",
    "RealSenseConfig",
    "RealSenseFileConfig",
    "ReplayConfig",
    "SimArmConfig",
    "SimCameraConfig",
    "camera_name",
    "franka_config",
    "make_arm",
    "make_camera",
    "parse_camera",
    "xarm_config",
]
