"""Live commands: teach a target and servo to it, on the simulator or the real arm.

Two functions back the ``geoservo teach`` and ``geoservo servo`` commands
(:mod:`geoservo.cli_live` parses the arguments and prints; nothing here prints):

- :func:`teach_live` connects an arm and a depth camera, reads the joint
  angles, the flange pose (the controller model's forward kinematics) and one
  depth frame, and writes a **target file** (:func:`write_target`).
- :func:`servo_live` runs Algorithm 1 through :func:`geoservo.servo.run_servo`,
  the same loop ``geoservo run`` uses, to the target file's ``pose``, with the
  arm wrapped in :class:`~geoservo.hardware.guarded.GuardedArm` (speed,
  acceleration, joint-limit and singularity limits, workspace for the flange
  and the camera, NaN stop, watchdogs, dry run) and the camera in
  :class:`GuardedCamera` (feeds the depth watchdog on every frame). On the
  xArm the ``[safety]`` settings come from :func:`resolve_safety`, the
  controller is read and commanded at ``command_rate_hz`` while the law runs
  at its own rate (:class:`~geoservo.hardware.guarded.DecimatedArm`), the
  model's FK is checked against the controller before the first command, and
  SIGTERM stops the arm like Ctrl-C. It writes
  ``summary.json``, ``trajectories.npz`` and ``figures/`` (and a recording
  of the depth frames seen, with ``record``).

Target file (npz, the reference layout plus calibration):

- ``pose`` (4, 4) flange pose in the base frame, m
- ``q_vals`` (6, 1) joint angles, rad
- ``depth_image`` (H, W) uint16 depth in units of ``depth_scale`` m
  (millimetres: ``depth_scale = 0.001``); 0 = no reading
- ``depth_m`` (H, W) float32 depth in metres, 0 = no reading
- ``fx fy cx cy`` (px), ``width height`` (px), ``depth_scale`` (m per unit),
  ``min_range max_range`` (m): the camera intrinsics
- ``T_flange_cam`` (4, 4) hand-eye transform (camera optical frame in the flange frame), m
- ``timestamp``: Unix time of the capture, s
- ``safety_<key>`` (optional): ``[safety]`` settings stored with the target
  (``teach --tcp-offset / --payload / --payload-com / --workspace``), applied
  over the scenario's and under the command line's

:func:`load_target` needs ``pose`` and one of ``depth_m`` / ``depth_image``
(the reference files ``../shared/reference/*.npz`` qualify); ``q_vals`` is
needed only to place the feature in the simulator. A target file is itself a
single-frame recording that :class:`~geoservo.hardware.replay.ReplayCamera` reads.

Camera specs: ``sim``, ``realsense``, or ``replay:PATH`` where ``PATH`` is an
npz file, a directory (its ``*.npz`` in name order) or a comma-separated list
of files / directories. A replay used by ``servo`` loops (starts again after
its last frame).

Simulated arm: the world is the scenario's (default: the paper's); the
feature is placed as :func:`geoservo.experiment.teach` places it, in front of
the camera at the target file's ``q_vals``, then moved by the scenario's
``feature_offset``. The servo starts at ``start`` if given, else at the
replay's first recorded joint angles (a replay camera whose frames carry
``q_vals`` / ``q``), else at the scenario's first initial pose (``pose1`` of
the paper).
"""

from __future__ import annotations

import logging
import os
import signal
import tempfile
import threading
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from geoservo._types import FloatArray
from geoservo.baselines import TaughtView, build_classical
from geoservo.camera_model import Z16_SATURATED, CameraIntrinsics, depth_to_metres
from geoservo.experiment import build_image_term, build_law, loop_settings, place_feature
from geoservo.hardware.errors import RecordingError
from geoservo.hardware.guarded import DecimatedArm, GuardedArm, check_startup_pose
from geoservo.hardware.interfaces import Arm, DepthCamera, DepthFrame
from geoservo.hardware.replay import ReplayCamera, save_recording
from geoservo.hardware.safety import SafetyConfig, safety_config
from geoservo.lie import SE3
from geoservo.results import summary, write_summary, write_trajectories
from geoservo.robot.model import ArmModel, body_jacobian, forward_kinematics
from geoservo.scenario import MODES, Scenario, ScenarioError, load_scenario
from geoservo.servo import Pacer, RealTimePacer, RunLog, run_servo

log = logging.getLogger(__name__)

ArmKind = Literal["sim", "xarm"]
CameraKind = Literal["sim", "realsense", "replay"]

#: Metres per unit of the ``depth_image`` a target file stores (millimetres).
TARGET_DEPTH_SCALE = 0.001
#: Frames ``teach`` discards from a RealSense before keeping one (about 1 s at 30 fps).
REALSENSE_WARMUP = 30
#: Longest wait for a RealSense frame, ms.
REALSENSE_TIMEOUT_MS = 1000.0
#: Depth frames per file of a recording written by ``servo --record``.
RECORD_CHUNK = 64
#: Prefix of the ``[safety]`` settings stored in a target file (``safety_tcp_offset``, ...).
TARGET_SAFETY_PREFIX = "safety_"


class TargetFileError(ScenarioError):
    """A target file is missing, unreadable, or lacks a key; the message names both."""


class LiveInputError(ScenarioError):
    """A bad combination of live options (one line naming the option and the fix)."""


# ----- camera specs ------------------------------------------------------------


@dataclass(frozen=True)
class CameraSpec:
    """Which depth camera to use.

    Attributes:
        kind: ``"sim"``, ``"realsense"`` or ``"replay"``.
        paths: for ``"replay"``, the npz files / directories to play, in order.
    """

    kind: CameraKind
    paths: tuple[Path, ...] = ()

    def __str__(self) -> str:
        if self.kind == "replay":
            return "replay:" + ",".join(str(p) for p in self.paths)
        return self.kind


def parse_camera_spec(text: str) -> CameraSpec:
    """Parse ``sim``, ``realsense`` or ``replay:PATH[,PATH...]``.

    Raises:
        ValueError: anything else (the message lists the accepted forms).
    """
    s = text.strip()
    if s in ("sim", "realsense"):
        return CameraSpec(s)  # type: ignore[arg-type]
    if s.startswith("replay:"):
        parts = [p.strip() for p in s[len("replay:") :].split(",") if p.strip()]
        if not parts:
            raise ValueError("replay: needs a path, e.g. replay:frames/ or replay:a.npz,b.npz")
        return CameraSpec("replay", tuple(Path(p) for p in parts))
    raise ValueError(
        f"unknown camera {text!r}: use sim, realsense, or replay:PATH "
        "(PATH an npz file, a directory of them, or a comma-separated list)"
    )


# ----- target files ------------------------------------------------------------


@dataclass(frozen=True)
class TargetFile:
    """A taught target, as read by :func:`load_target`.

    Attributes:
        path: the file.
        pose: (4, 4) flange pose in the base frame, m (as stored).
        q: (6,) joint angles at the target, rad, or ``None`` if the file has no ``q_vals``.
        depth_m: (H, W) target depth map, m (0 = no reading).
        intrinsics: the stored intrinsics, or ``None``.
        T_flange_cam: (4, 4) stored hand-eye transform, or ``None``.
        safety: ``[safety]`` settings stored with the target (keys
            ``safety_<key>``, e.g. ``safety_tcp_offset``, ``safety_workspace_lower``).
    """

    path: Path
    pose: FloatArray
    q: FloatArray | None
    depth_m: FloatArray
    intrinsics: CameraIntrinsics | None = None
    T_flange_cam: FloatArray | None = None
    safety: dict[str, Any] = field(default_factory=dict)

    def target_pose(self) -> SE3:
        """The pose as an :class:`SE3`, rotation projected onto SO(3) (rounded files)."""
        try:
            return SE3.from_matrix(self.pose, project=True)
        except ValueError as exc:
            raise TargetFileError(f"{self.path}: key 'pose' is not a rigid transform: {exc}") from exc


def _get_array(data: Any, key: str, path: Path) -> NDArray[Any]:
    if key not in data.files:
        raise TargetFileError(f"{path}: missing key '{key}' (the file has {sorted(data.files)})")
    return np.asarray(data[key])


def load_target(path: str | Path) -> TargetFile:
    """Read a target file (see the module docstring for the layout).

    Raises:
        TargetFileError: the file is missing or not an npz, ``pose`` or the depth
            is missing or of the wrong shape; the message names the file and the key.
    """
    p = Path(path)
    if not p.is_file():
        raise TargetFileError(f"target file {p} does not exist")
    try:
        data = np.load(p, allow_pickle=False)
    except (OSError, ValueError) as exc:
        raise TargetFileError(f"{p}: cannot read as npz: {exc}") from exc
    if not hasattr(data, "files"):
        raise TargetFileError(f"{p}: not an npz archive (a single .npy array?)")
    with data:
        pose = np.asarray(_get_array(data, "pose", p), dtype=np.float64)
        if pose.shape != (4, 4):
            raise TargetFileError(f"{p}: key 'pose' must be (4, 4), got shape {pose.shape}")
        if not np.all(np.isfinite(pose)):
            raise TargetFileError(f"{p}: key 'pose' has non-finite entries")
        q = None
        if "q_vals" in data.files:
            q = np.asarray(data["q_vals"], dtype=np.float64).reshape(-1)
            if q.shape != (6,) or not np.all(np.isfinite(q)):
                raise TargetFileError(f"{p}: key 'q_vals' must hold 6 finite values, got {q.shape}")
        scale = TARGET_DEPTH_SCALE
        if "depth_scale" in data.files:
            scale = float(np.asarray(data["depth_scale"]).reshape(-1)[0])
        key = "depth_m" if "depth_m" in data.files else "depth_image"
        if key in data.files:
            raw = np.asarray(data[key])
            if raw.ndim != 2:
                raise TargetFileError(f"{p}: key '{key}' must be (H, W), got shape {raw.shape}")
            try:
                depth = depth_to_metres(raw.astype(np.float64) if key == "depth_m" else raw, scale)
            except ValueError as exc:
                raise TargetFileError(f"{p}: key '{key}': {exc}") from exc
        else:
            raise TargetFileError(
                f"{p}: missing key 'depth_image' (or 'depth_m'); the file has {sorted(data.files)}"
            )
        intr = None
        if all(k in data.files for k in ("fx", "fy", "cx", "cy")):
            try:
                kw: dict[str, Any] = {k: float(np.asarray(data[k])) for k in ("fx", "fy", "cx", "cy")}
                kw["height"], kw["width"] = depth.shape
                for k in ("min_range", "max_range"):
                    if k in data.files:
                        kw[k] = float(np.asarray(data[k]))
                intr = CameraIntrinsics(**kw)
            except (TypeError, ValueError) as exc:
                raise TargetFileError(f"{p}: invalid intrinsics: {exc}") from exc
        hand_eye = None
        if "T_flange_cam" in data.files:
            hand_eye = np.asarray(data["T_flange_cam"], dtype=np.float64)
            if hand_eye.shape != (4, 4):
                raise TargetFileError(f"{p}: key 'T_flange_cam' must be (4, 4), got shape {hand_eye.shape}")
        stored: dict[str, Any] = {}
        for key in data.files:
            if key.startswith(TARGET_SAFETY_PREFIX):
                value = np.asarray(data[key])
                stored[key[len(TARGET_SAFETY_PREFIX) :]] = value.item() if value.ndim == 0 else value.tolist()
        try:
            safety_config(stored, where=f"{p}: safety")
        except ValueError as exc:
            raise TargetFileError(str(exc)) from exc
    return TargetFile(p, pose, q, depth, intr, hand_eye, stored)


def depth_to_z16(depth_m: ArrayLike, depth_scale: float = TARGET_DEPTH_SCALE) -> NDArray[np.uint16]:
    """Metres (0 / non-finite = no reading) to uint16 units of ``depth_scale`` m.

    Valid depths round to at least 1 unit and at most 65534 (65535 means saturated).
    """
    d = np.asarray(depth_m, dtype=np.float64)
    valid = np.isfinite(d) & (d > 0)
    units = np.clip(np.rint(np.where(valid, d, 0.0) / depth_scale), 1, Z16_SATURATED - 1)
    return np.where(valid, units, 0).astype(np.uint16)


def write_target(
    path: str | Path,
    *,
    q: ArrayLike,
    pose: ArrayLike,
    depth_m: ArrayLike,
    intrinsics: CameraIntrinsics,
    T_flange_cam: ArrayLike,
    timestamp: float | None = None,
    safety: Mapping[str, Any] | None = None,
) -> Path:
    """Write a target file atomically (temporary file in the same folder, then rename).

    ``safety`` settings given (``None`` values skipped) are stored as
    ``safety_<key>``; ``servo`` applies them over the scenario's ``[safety]``.

    Returns:
        The path written (``path`` as given; no suffix is added).
    """
    out = Path(path)
    depth = np.asarray(depth_m, dtype=np.float64)
    arrays: dict[str, Any] = {
        "pose": np.asarray(pose, dtype=np.float64).reshape(4, 4),
        "q_vals": np.asarray(q, dtype=np.float64).reshape(6, 1),
        "depth_image": depth_to_z16(depth),
        "depth_m": np.where(np.isfinite(depth) & (depth > 0), depth, 0.0).astype(np.float32),
        "fx": float(intrinsics.fx),
        "fy": float(intrinsics.fy),
        "cx": float(intrinsics.cx),
        "cy": float(intrinsics.cy),
        "width": int(intrinsics.width),
        "height": int(intrinsics.height),
        "min_range": float(intrinsics.min_range),
        "max_range": float(intrinsics.max_range),
        "depth_scale": TARGET_DEPTH_SCALE,
        "T_flange_cam": np.asarray(T_flange_cam, dtype=np.float64).reshape(4, 4),
        "timestamp": float(time.time() if timestamp is None else timestamp),
    }
    for key, value in (safety or {}).items():
        if value is not None:
            arrays[TARGET_SAFETY_PREFIX + key] = np.asarray(value)
    out.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=out.parent, prefix=f".{out.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            np.savez_compressed(fh, **arrays)
        os.replace(tmp, out)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return out


# ----- devices -----------------------------------------------------------------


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


def make_arm(
    kind: ArmKind,
    ip: str | None,
    api_factory: Callable[..., Any] | None = None,
    *,
    sleep: Callable[[float], None] = time.sleep,
    safety: SafetyConfig | None = None,
    joint_limits: tuple[ArrayLike, ArrayLike] | None = None,
    clear_errors: bool = False,
    dry_run: bool = False,
    clock: Callable[[], float] = time.monotonic,
) -> Any:
    """The real arm backend (``kind="xarm"``): :class:`XArmBackend` at ``ip``.

    ``dry_run`` connects read-only (no mode, state, error, TCP offset, payload
    or reduced-mode change); ``clear_errors`` clears an error present at start
    (else connect refuses).

    Raises:
        LiveInputError: no ``ip``, or ``kind`` is not ``"xarm"`` (the simulated
            arm is built with its world, see :func:`servo_live`).
        MissingExtraError: the ``xarm`` extra is not installed (and no ``api_factory``).
    """
    if kind != "xarm":
        raise LiveInputError(f"make_arm builds the real arm only, got --arm {kind}")
    if not ip:
        raise LiveInputError("--arm xarm needs --ip, the control box address (e.g. 192.168.1.185)")
    from geoservo.hardware.xarm import XArmBackend, XArmConfig

    try:
        config = XArmConfig(ip=ip, clear_errors=clear_errors, dry_run=dry_run)
    except ValueError as exc:
        raise LiveInputError(f"--ip: {exc}") from exc
    return XArmBackend(
        config, api_factory, safety=safety, joint_limits=joint_limits, clock=clock, sleep=sleep
    )


def resolve_safety(scenario: Scenario, target: TargetFile | None, flags: Mapping[str, Any]) -> SafetyConfig:
    """The ``[safety]`` settings of a run: defaults < scenario < target file < CLI flags.

    A flag whose value is ``None`` was not given and overrides nothing.

    Raises:
        LiveInputError: a flag value is invalid (the message names it).
    """
    cfg = scenario.safety
    if target is not None and target.safety:
        cfg = safety_config(target.safety, cfg, where=f"{target.path}: safety")
    given = {k: v for k, v in flags.items() if v is not None}
    try:
        return safety_config(given, cfg, where="command line")
    except ValueError as exc:
        raise LiveInputError(str(exc)) from exc


def _startup_check(backend: Any, fk: Callable[[FloatArray], FloatArray], safety: SafetyConfig) -> float:
    """Refuse when the model's TCP (FK x the TCP offset) and ``get_position`` disagree."""
    js = backend.read_joint_state()
    T_model = fk(js.q) @ backend.T_flange_tcp
    gap = check_startup_pose(T_model, backend.tcp_pose(), safety.fk_tolerance_m)
    log.info("startup check: model FK and controller TCP agree within %.2f mm", 1e3 * gap)
    return gap


class Terminated(KeyboardInterrupt):
    """SIGTERM, turned into an exception in the main thread so the arm is stopped."""


@contextmanager
def _sigterm_stops() -> Iterator[None]:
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


def make_camera(
    spec: CameraSpec,
    *,
    sim: Any = None,
    loop: bool = True,
    rs_module: Any = None,
    depth_timeout_ms: float | None = None,
) -> DepthCamera:
    """The depth camera of ``spec``.

    Args:
        spec: which camera.
        sim: the :class:`~geoservo.sim.simulator.Simulator` (``spec.kind == "sim"``).
        loop: a replay starts again after its last frame.
        rs_module: stand-in ``pyrealsense2`` module (tests).
        depth_timeout_ms: a RealSense waits at most this long for a frame (and
            at most :data:`REALSENSE_TIMEOUT_MS`), so a stalled camera ends the run.

    Raises:
        LiveInputError: a sim camera without a simulator, or an unreadable replay.
        MissingExtraError: ``realsense`` without the ``realsense`` extra.
    """
    if spec.kind == "sim":
        if sim is None:
            raise LiveInputError("--camera sim needs --arm sim (the simulated camera rides on it)")
        from geoservo.sim.simulator import SimCamera

        return SimCamera(sim)
    if spec.kind == "realsense":
        from geoservo.hardware.realsense import RealSenseCamera, RealSenseConfig

        timeout = (
            REALSENSE_TIMEOUT_MS if depth_timeout_ms is None else min(REALSENSE_TIMEOUT_MS, depth_timeout_ms)
        )
        return RealSenseCamera(RealSenseConfig(timeout_ms=max(1, int(timeout))), rs_module=rs_module)
    try:
        return ReplayCamera(list(spec.paths), loop=loop)
    except (OSError, RecordingError, ValueError) as exc:
        raise LiveInputError(f"--camera {spec}: {exc}") from exc


class GuardedCamera:
    """A :class:`DepthCamera` that feeds a :class:`GuardedArm`'s depth watchdog.

    Every :meth:`read_depth` passes the frame to ``guard.feed_depth`` and then
    checks the watchdogs (stopping the arm and raising
    :class:`~geoservo.hardware.errors.WatchdogTripped` if one expired), so the
    servo loop itself needs no change. The last frame read is kept in
    :attr:`last_frame`.
    """

    def __init__(self, camera: DepthCamera, guard: GuardedArm) -> None:
        self.camera = camera
        self.guard = guard
        self.last_frame: DepthFrame | None = None
        self.frames_read = 0

    @property
    def intrinsics(self) -> CameraIntrinsics:
        return self.camera.intrinsics

    def connect(self) -> None:
        self.camera.connect()

    def disconnect(self) -> None:
        self.camera.disconnect()

    def __enter__(self) -> GuardedCamera:
        self.connect()
        return self

    def __exit__(self, exc_type: Any, exc: Any, tb: Any) -> None:
        self.disconnect()

    def read_depth(self) -> DepthFrame:
        """Read a frame, feed the depth watchdog, check the watchdogs."""
        frame = self.camera.read_depth()
        self.guard.feed_depth(frame)
        self.guard.check_watchdogs()
        self.last_frame = frame
        self.frames_read += 1
        return frame


class Recorder:
    """Saves depth frames (with the joint angles and flange pose at each) to a folder.

    Frames are written in files ``recording_0000.npz``, ``recording_0001.npz``, ...
    of :data:`RECORD_CHUNK` frames each (the :func:`save_recording` stack
    layout), so memory stays bounded; ``replay:DIR`` plays the folder back.

    Raises:
        LiveInputError: the folder already holds npz files (a replay of it would mix runs).
    """

    def __init__(self, folder: str | Path, chunk: int = RECORD_CHUNK) -> None:
        self.folder = Path(folder)
        if self.folder.is_dir() and any(self.folder.glob("*.npz")):
            raise LiveInputError(
                f"--record {self.folder}: the folder already holds .npz files; "
                "record into an empty or new folder"
            )
        self.chunk = int(chunk)
        self.paths: list[Path] = []
        self.count = 0
        self._frames: list[DepthFrame] = []
        self._q: list[FloatArray] = []
        self._poses: list[FloatArray] = []

    def add(self, frame: DepthFrame, q: ArrayLike, pose: ArrayLike) -> None:
        """Keep one frame with the joint angles (6,) rad and flange pose (4, 4) m at it."""
        self._frames.append(frame)
        self._q.append(np.asarray(q, dtype=np.float64).reshape(6))
        self._poses.append(np.asarray(pose, dtype=np.float64).reshape(4, 4))
        self.count += 1
        if len(self._frames) >= self.chunk:
            self.flush()

    def flush(self) -> None:
        """Write the frames kept so far (if any) to the next file."""
        if not self._frames:
            return
        path = self.folder / f"recording_{len(self.paths):04d}.npz"
        self.paths.append(save_recording(path, self._frames, q=self._q, poses=self._poses))
        self._frames, self._q, self._poses = [], [], []


# ----- simulated world ------------------------------------------------------------


def _place_feature(sim: Any, scenario: Scenario, q_taught: ArrayLike) -> SE3:
    """Place the feature as :func:`geoservo.experiment.teach` does, seen from ``q_taught``."""
    return place_feature(sim, scenario, q_taught)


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
        arm: ``"sim"`` or ``"xarm"``.
        camera: the depth camera.
        ip: xArm control box address (``arm="xarm"``).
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
    camera: CameraSpec = field(default_factory=lambda: CameraSpec("sim"))
    ip: str | None = None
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
    model's forward kinematics (:func:`_startup_check`).

    Raises:
        ScenarioError (``LiveInputError``, ``TargetFileError``): bad options.
        MissingExtraError: a vendor SDK is not installed.
        HardwareError: the arm or camera failed.
    """
    hooks = hooks or Hooks()
    scenario = load_scenario(opts.scenario)
    safety = resolve_safety(scenario, None, opts.safety)
    model = ArmModel.build(scenario.model)
    T_flange_cam = _hand_eye(opts.hand_eye, scenario.camera.T_flange_cam)
    warmup = opts.warmup
    if warmup is None:
        warmup = REALSENSE_WARMUP if opts.camera.kind == "realsense" else 0
    if warmup < 0:
        raise LiveInputError(f"--warmup must be >= 0, got {warmup}")
    sim = None
    arm: Arm
    try:
        if opts.arm == "sim":
            if opts.ip:
                log.warning("--ip is ignored with --arm sim")
            from geoservo.sim.simulator import SimArm, Simulator

            q0 = _check_q(model, opts.q if opts.q is not None else scenario.target_q, "--q")
            sim = Simulator(scenario.plant, scenario.camera, scenario.scene)
            _place_feature(sim, scenario, q0)
            arm = SimArm(sim)
        else:
            if opts.q is not None:
                raise LiveInputError("--q applies to --arm sim only (the real arm is where it is)")
            arm = make_arm(
                opts.arm, opts.ip, hooks.api_factory, sleep=hooks.xarm_sleep, safety=safety, dry_run=True
            )
        camera = make_camera(opts.camera, sim=sim, loop=False, rs_module=hooks.rs_module)
        with camera, arm:
            if opts.arm == "xarm":
                kin = model.create_data()
                _startup_check(arm, lambda q: forward_kinematics(model, kin, q).matrix, safety)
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
    """Options of ``geoservo servo``.

    Attributes:
        target: the target file (see the module docstring).
        arm: ``"sim"`` or ``"xarm"``.
        camera: the depth camera.
        mode: controller mode: pose, hybrid or image.
        drive: ``"torque"`` or ``"velocity"``; default the scenario's for the
            simulator (torque in the paper's), velocity for the xArm (its only drive).
        start: initial joint angles of the simulated arm, rad (see the module docstring).
        ip: xArm control box address.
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
    """

    target: Path
    arm: ArmKind = "sim"
    camera: CameraSpec = field(default_factory=lambda: CameraSpec("sim"))
    mode: str = "pose"
    drive: str | None = None
    start: tuple[float, ...] | None = None
    ip: str | None = None
    record: Path | None = None
    out: Path = Path("runs/servo")
    max_time: float | None = None
    dry_run: bool = False
    scenario: Path | None = None
    figures: bool = True
    name: str = "servo"
    clear_errors: bool = False
    safety: Mapping[str, Any] = field(default_factory=dict)


@dataclass
class ServoOutcome:
    """The result of :func:`servo_live`.

    Attributes:
        run: the trajectory (partial if the run was interrupted or failed), or
            ``None`` if no camera frame was processed.
        converged: whether the stop rule was met.
        out: the output folder.
        content: what ``summary.json`` holds.
        written: files written (summary, trajectories, recording, figures).
        start_q: where the simulated arm started (``None`` for the real arm).
        error: the failure that ended the run early (hardware, safety), if any:
            the original cause; a failure while stopping is in ``stop_failures``.
        interrupted: the run was stopped by ``KeyboardInterrupt`` (Ctrl-C) or SIGTERM.
        signal: ``"SIGINT"`` or ``"SIGTERM"`` when interrupted.
        stop_failures: failures while stopping, logged beside ``error``.
        safety: the resolved safety settings of the run.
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


def check_mode(mode: str) -> None:
    """Raise :class:`LiveInputError` unless ``mode`` is a controller mode."""
    if mode not in MODES:
        raise LiveInputError(f"--mode must be one of {', '.join(MODES)}, got {mode!r}")


def _servo_scenario(opts: ServoOptions) -> Scenario:
    scenario = load_scenario(opts.scenario)
    if opts.arm == "xarm":
        if opts.drive == "torque":
            raise LiveInputError(
                "--drive torque: the xArm backend drives velocity only; use --drive velocity"
            )
        drive = "velocity"
    else:
        drive = opts.drive or scenario.controller.drive
    if drive not in ("torque", "velocity"):
        raise LiveInputError(f"--drive must be torque or velocity, got {drive!r}")
    if drive != scenario.controller.drive:
        scenario = replace(scenario, controller=replace(scenario.controller, drive=drive))
    if opts.mode != scenario.controller.mode:
        scenario = replace(scenario, controller=replace(scenario.controller, mode=opts.mode))
    if opts.max_time is not None:
        if not (np.isfinite(opts.max_time) and opts.max_time > 0):
            raise LiveInputError(f"--max-time must be a positive number of seconds, got {opts.max_time}")
        scenario = replace(scenario, run=replace(scenario.run, max_time=float(opts.max_time)))
    return scenario


def _start_q(opts: ServoOptions, scenario: Scenario, camera: DepthCamera, model: ArmModel) -> FloatArray:
    if opts.start is not None:
        return _check_q(model, opts.start, "--start")
    if isinstance(camera, ReplayCamera):
        q = camera.first_q()
        if q is not None:
            return _check_q(model, q, f"--camera {opts.camera} (first recorded q)")
    return _check_q(model, scenario.initial[0].q, f"initial[0].q ({scenario.initial[0].name})")


def servo_live(
    opts: ServoOptions,
    hooks: Hooks | None = None,
    on_status: Callable[[int, RunLog], None] | None = None,
) -> ServoOutcome:
    """Servo to a target file's pose with Algorithm 1 (:func:`run_servo`), and write the results.

    Bad input raises before anything moves. Once connected, a failure of the
    arm, the camera or the safety layer, ``KeyboardInterrupt`` and SIGTERM end
    the run with the arm stopped and disconnected; the partial trajectory is
    written and the failure returned in :attr:`ServoOutcome.error` /
    :attr:`ServoOutcome.interrupted`.

    The real arm: safety settings from :func:`resolve_safety`; the backend
    connects read-only in a dry run; the model's FK is checked against the
    controller's TCP position before the first command; the law runs at the
    scenario's servo rate and the controller is read and commanded at
    ``safety.command_rate_hz`` (:class:`DecimatedArm`).

    Args:
        opts: the options.
        hooks: injection points (tests).
        on_status: called on every camera frame with ``(k, run)`` (the CLI's status line).

    Raises:
        ScenarioError (``LiveInputError``, ``TargetFileError``): bad options or target file.
        MissingExtraError: a vendor SDK is not installed.
    """
    hooks = hooks or Hooks()
    check_mode(opts.mode)
    scenario = _servo_scenario(opts)
    target_file = load_target(opts.target)
    target = target_file.target_pose()
    safety = resolve_safety(scenario, target_file, opts.safety)
    model = ArmModel.build(scenario.model)
    law = build_law(scenario, model)
    frame_law = build_classical(scenario, TaughtView(target, target_file.depth_m))  # pbvs, ibvs, dense_depth
    settings = loop_settings(scenario)
    recorder = Recorder(opts.record) if opts.record is not None else None

    sim = None
    start_q: FloatArray | None = None
    arm: Arm
    pacer: Pacer
    clock: Callable[[], float] = time.monotonic
    try:
        if opts.arm == "sim":
            if opts.ip:
                log.warning("--ip is ignored with --arm sim")
            from geoservo.sim.simulator import SimArm, SimPacer, Simulator

            if target_file.q is None:
                raise TargetFileError(
                    f"{target_file.path}: missing key 'q_vals' (needed to place the feature in the simulator)"
                )
            q_taught = _check_q(model, target_file.q, f"{target_file.path}: q_vals")
            sim = Simulator(scenario.plant, scenario.camera, scenario.scene)
            camera = make_camera(opts.camera, sim=sim, loop=True, rs_module=hooks.rs_module)
            start_q = _start_q(opts, scenario, camera, model)
            T_feature = _place_feature(sim, scenario, q_taught)
            sim.set_feature_pose(scenario.scene.feature_offset @ T_feature)
            sim.reset(start_q)
            if target_file.T_flange_cam is not None and not np.allclose(
                target_file.T_flange_cam, scenario.camera.T_flange_cam.matrix, atol=1e-6
            ):
                log.warning("%s: T_flange_cam differs from the simulated camera mount", target_file.path)
            arm = SimArm(sim)
            pacer = SimPacer(sim)
            sim_ref = sim

            def sim_clock() -> float:
                return sim_ref.time

            clock = sim_clock
        else:
            if opts.start is not None:
                raise LiveInputError("--start applies to --arm sim only (the real arm starts where it is)")
            camera = make_camera(
                opts.camera, loop=True, rs_module=hooks.rs_module, depth_timeout_ms=safety.depth_timeout_ms
            )
            pacer = hooks.pacer if hooks.pacer is not None else RealTimePacer()
            clock = pacer.now
            arm = make_arm(
                opts.arm,
                opts.ip,
                hooks.api_factory,
                sleep=hooks.xarm_sleep,
                safety=safety,
                joint_limits=(model.lower_limits, model.upper_limits),
                clear_errors=opts.clear_errors,
                dry_run=opts.dry_run,
                clock=clock,
            )

        kin_data = model.create_data()

        def jac(q: FloatArray) -> FloatArray:
            return body_jacobian(model, kin_data, q)

        def fk(q: FloatArray) -> FloatArray:
            return forward_kinematics(model, kin_data, q).matrix

        guard = GuardedArm(
            arm,
            safety,
            dry_run=opts.dry_run,
            jacobian=jac,
            forward_kinematics=fk,
            clock=clock,
            points_flange=[[0.0, 0.0, 0.0], list(scenario.camera.T_flange_cam.translation)],
            joint_limits=(model.lower_limits, model.upper_limits),
        )
        loop_arm: Arm = guard if opts.arm == "sim" else DecimatedArm(guard, safety.command_rate_hz, clock)
        gcam = GuardedCamera(camera, guard)
        holder: dict[str, RunLog] = {}

        def on_frame(k: int, run: RunLog) -> None:
            holder["run"] = run
            if recorder is not None and gcam.last_frame is not None:
                recorder.add(gcam.last_frame, run.rows["q"][-1], run.rows["T_base_flange"][-1])
            if on_status is not None:
                on_status(k, run)
            if opts.dry_run and guard.dry_run_log:
                xi, binding = guard.dry_run_log[-1]
                log.warning(
                    "dry run, frame %d: would send v = %s mm/s, w = %s rad/s (%s)",
                    k,
                    np.round(1e3 * xi[:3], 2).tolist(),
                    np.round(xi[3:], 4).tolist(),
                    "ok" if binding == "none" else f"limited by {binding}",
                )
            if hooks.on_frame is not None:
                hooks.on_frame(k, run)

        error: BaseException | None = None
        interrupted = False
        signal_name: str | None = None
        run: RunLog | None = None
        wall0 = time.perf_counter()
        log.info(
            "servo: arm %s%s, camera %s, drive %s, target %s",
            opts.arm,
            " (dry run)" if opts.dry_run else "",
            opts.camera,
            scenario.controller.drive,
            target_file.path,
        )
        try:
            with _sigterm_stops(), gcam, guard:
                if opts.arm != "sim":
                    _startup_check(arm, fk, safety)
                run = run_servo(
                    opts.name,
                    loop_arm,
                    gcam,
                    pacer,
                    model,
                    target,
                    law,
                    settings,
                    on_frame=on_frame,
                    image_term=build_image_term(scenario, target_file.depth_m, target),
                    frame_law=frame_law,
                )
        except KeyboardInterrupt as exc:
            interrupted = True
            signal_name = "SIGTERM" if isinstance(exc, Terminated) else "SIGINT"
            log.warning("servo interrupted by %s; the arm was stopped and disconnected", signal_name)
        except Exception as exc:
            error = exc
            log.error("servo stopped by %s: %s", type(exc).__name__, exc)
        if run is None:
            run = holder.get("run")
            if run is not None:  # ended early: run_servo did not get to count the frames
                run.steps = len(run.rows.get("t", []))
        wall = time.perf_counter() - wall0
        stop_failures = list(guard.stop_failures)
        if stop_failures:
            log.error("failures while stopping (beside the cause): %s", "; ".join(map(str, stop_failures)))
        if error is None and not interrupted and stop_failures:
            error = stop_failures[0]
    finally:
        if sim is not None:
            sim.close()

    if recorder is not None:
        try:
            recorder.flush()
        except Exception as exc:
            log.error("writing the recording failed: %s", exc)
            if error is None:
                error = exc
    more: dict[str, Any] = {
        "signal": signal_name,
        "stop_failures": [f"{type(e).__name__}: {e}" for e in stop_failures],
        "limits_hit": dict(guard.limits_hit),
        "last_limit_reason": guard.last_reason or None,
        "safety": {
            "command_rate_hz": safety.command_rate_hz,
            "servo_rate_hz": settings.servo_rate_hz,
            "linear_speed_limit": safety.linear_speed_limit,
            "linear_accel_limit": safety.linear_accel_limit,
            "loop_timeout_ms": safety.loop_timeout_ms,
            "lookahead_s": safety.lookahead_s,
        },
    }
    arrays: dict[str, np.ndarray] = {}
    if opts.dry_run:
        bindings = [b for _, b in guard.dry_run_log]
        more["dry_run_commands"] = len(bindings)
        more["dry_run_limited"] = sum(b != "none" for b in bindings)
        if bindings:
            arrays["dry_run_twist"] = np.asarray([xi for xi, _ in guard.dry_run_log])
            arrays["dry_run_binding"] = np.asarray(bindings)
    outcome = _write_outputs(
        opts, scenario, target_file, run, start_q, error, interrupted, wall, recorder, more, arrays
    )
    outcome.signal = signal_name
    outcome.stop_failures = stop_failures
    outcome.safety = safety
    return outcome


def _write_outputs(
    opts: ServoOptions,
    scenario: Scenario,
    target_file: TargetFile,
    run: RunLog | None,
    start_q: FloatArray | None,
    error: BaseException | None,
    interrupted: bool,
    wall: float,
    recorder: Recorder | None,
    more: dict[str, Any] | None = None,
    arrays: dict[str, np.ndarray] | None = None,
) -> ServoOutcome:
    out = Path(opts.out)
    converged = bool(run is not None and run.converged and error is None and not interrupted)
    extra: dict[str, Any] = {
        "wall_time_s": wall,
        "mode": opts.mode,
        "drive": scenario.controller.drive,
        "arm": opts.arm,
        "camera": str(opts.camera),
        "target": str(target_file.path),
        "dry_run": bool(opts.dry_run),
        "start_q": None if start_q is None else [float(x) for x in start_q],
        "converged": converged,
        "interrupted": interrupted,
        "error": None if error is None else f"{type(error).__name__}: {error}",
        "recording": [] if recorder is None else [str(p) for p in recorder.paths],
    }
    extra.update(more or {})
    runs = [run] if run is not None and run.rows else []
    content = summary(f"live-{opts.arm}", runs, extra)
    written: list[Path] = []
    write_summary(out / "summary.json", content)
    written.append(out / "summary.json")
    if runs:
        assert run is not None
        traj: dict[str, np.ndarray] = {"target_depth": target_file.depth_m.astype(np.float32)}
        traj["T_base_flange_target"] = target_file.target_pose().matrix
        traj.update(run.arrays())
        traj.update(arrays or {})
        write_trajectories(out / "trajectories.npz", traj)
        written.append(out / "trajectories.npz")
        if opts.figures:
            from geoservo.plots import write_all_figures

            try:
                written.extend(write_all_figures(traj, out / "figures"))
            except Exception as exc:  # figures are a convenience; never lose the run for them
                log.warning("writing the figures failed: %s", exc)
    return ServoOutcome(
        run=run,
        converged=converged,
        out=out,
        content=content,
        written=written,
        start_q=start_q,
        error=error,
        interrupted=interrupted,
        recording=[] if recorder is None else list(recorder.paths),
    )


__all__ = [
    "REALSENSE_WARMUP",
    "RECORD_CHUNK",
    "TARGET_DEPTH_SCALE",
    "CameraSpec",
    "GuardedCamera",
    "Hooks",
    "LiveInputError",
    "Recorder",
    "ServoOptions",
    "ServoOutcome",
    "TargetFile",
    "TargetFileError",
    "TeachOptions",
    "TeachResult",
    "Terminated",
    "check_mode",
    "depth_to_z16",
    "load_target",
    "make_arm",
    "make_camera",
    "parse_camera_spec",
    "resolve_safety",
    "servo_live",
    "teach_live",
    "write_target",
]
