"""Scenario files (TOML): what to run, with every key but the poses defaulted.

Minimal file::

    [target]
    q = [2.097886, 0.724312, -0.839503, 2.169444, 1.516691, -3.031637]
    [[initial]]
    name = "pose1"
    q = [1.757546, 0.279253, -1.370084, 0.748746, 1.523672, -2.040290]

Sections and keys (defaults in :class:`Scenario` and the settings classes):
``name``, ``seed``; ``[arm] model, urdf, mjcf, flange, joint_names, gravity_by_arm, ip,
port_offset`` (which arm: ``model = "xarm6"`` (default), ``"fr3"`` or ``"PATH.urdf"``,
:mod:`geoservo.robot.description`; joint vectors below have one entry per joint of it);
``[target] q``; ``[[initial]] name, q``;
``[controller] mode, drive, Kp, KR, Kd, Ki, servo_rate_hz, camera_rate_hz,
nullspace_damping, nullspace_stiffness, posture`` (the last three: the null-space term on a
redundant arm, :mod:`geoservo.control.nullspace`) and
``[controller.limits] joint_speed, linear_speed, angular_speed``;
``[controller.classical] gain, interaction, corners, pose, dense_stride, dense_smoothing_px,
dense_max_jump`` (modes pbvs, ibvs, dense_depth);
``[controller.integral] radius, radius_rotation_deg, limit_force, limit_moment, speed,
angular_speed, Ki_rest, rest_limit_force, rest_limit_moment, rest_radius, rest_radius_rotation_deg,
rest_speed, rest_angular_speed``;
``[run] max_time, tol_geodesic, tol_position, tol_rotation_deg, snapshot_steps``;
``[scene] plate_size, hole_size, plate_thickness, plate_distance,
backing_distance, backing_size, feature_pose, feature_offset, from_depth`` (a recorded depth frame
whose simulated twin replaces the plate, :mod:`geoservo.sim.twin`);
``[camera] width, height, fx, fy, cx, cy, min_range, max_range, hand_eye, hand_eye_error,
latency_ms, noise_sigma_at_1m, dropout``;
``[plant] timestep, integrator, armature, joint_damping, frictionloss, joint_limits,
payload = { mass, com }``;
``[model] armature, mass_scale`` (the controller's model; perturb it here);
``[safety]``: the real arm's limits, workspace, tool and controller-side
settings (keys: :data:`geoservo.hardware.safety.SAFETY_KEYS`).
A transform is ``{ xyz = [x, y, z], rpy = [roll, pitch, yaw] }`` (m, rad),
``R = Rz(yaw) Ry(pitch) Rx(roll)``.
"""

from __future__ import annotations

import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from geoservo.camera_model import CameraIntrinsics
from geoservo.control.classical import ClassicalSettings, classical_settings
from geoservo.control.gains import Gains
from geoservo.control.integral import IntegralSettings
from geoservo.control.modes import (
    DRIVES,
    MODE_TRAITS,
    MODES,
    OT_UPDATES,
    Drive,
    Mode,
    ModeTraits,
    check_choice,
)
from geoservo.control.nullspace import NullSpaceSettings
from geoservo.control.servo_law import SpeedLimits
from geoservo.errors import ScenarioError
from geoservo.hardware.safety import SafetyConfig, safety_config
from geoservo.image_term import ImageServoSettings
from geoservo.lie import SE3
from geoservo.robot.description import XARM6, ArmDescription, ArmDescriptionError, arm_description
from geoservo.robot.model import ArmParameters
from geoservo.servo import RunSettings
from geoservo.sim.noise import SensorNoise
from geoservo.sim.scene import CameraMount, PlantSettings, SceneSettings
from geoservo.sim.twin import DepthScene
from geoservo.transport.image_error import ImageTermSettings


@dataclass(frozen=True)
class InitialPose:
    name: str
    q: tuple[float, ...]


@dataclass(frozen=True)
class ControllerSettings:
    """``[controller]``: mode, drive, gains, rates; with ``[transport]``, the image term.

    ``servo_rate_hz`` defaults to 1000 Hz in torque drive and 250 Hz in
    velocity drive (the xArm's Cartesian velocity mode limit).

    Attributes:
        mode: which terms the law applies (:data:`geoservo.control.modes.MODE_TRAITS`).
        drive: torque or velocity.
        gains: ``K_p``, ``K_R``, ``K_d``.
        servo_rate_hz: pose-law rate, Hz (``None``: the drive's default).
        camera_rate_hz: depth-frame rate, Hz.
        limits: velocity-drive speed limits (``[controller.limits]``).
        image: the image term (keys ``ot_update, horizon, trust_translation,
            trust_rotation_deg, target_rate_translation, target_rate_rotation_deg`` of
            ``[controller]``, and ``[transport]``); used in the modes that have one.
        integral: the integral action (``Ki``, ``[controller.integral]``).
        classical: the classical baselines' settings (``[controller.classical]``).
        frame_latency_s: (s) ``frame_latency``: from a depth frame's time stamp to its
            arrival at the image term (the camera's own delay); simulated runs charge it.
        image_compute_s: (s) ``image_compute``: how long one image solve takes in simulated
            time; ``None`` (``"measured"``, the default): its measured wall time, so the
            robot waits for the OT in simulation as on hardware.
        nullspace: the null-space term on a redundant arm (``nullspace_damping``,
            ``nullspace_stiffness``, ``posture``; the posture defaults to ``[target] q``).
    """

    mode: Mode = "pose"
    drive: Drive = "torque"
    gains: Gains = field(default_factory=Gains)
    servo_rate_hz: float | None = None
    camera_rate_hz: float = 30.0
    limits: SpeedLimits = field(default_factory=SpeedLimits)
    image: ImageServoSettings = field(default_factory=ImageServoSettings)
    integral: IntegralSettings = field(default_factory=IntegralSettings)
    classical: ClassicalSettings = field(default_factory=ClassicalSettings)
    frame_latency_s: float = 0.0
    image_compute_s: float | None = None
    nullspace: NullSpaceSettings = field(default_factory=NullSpaceSettings)

    @property
    def servo_rate(self) -> float:
        if self.servo_rate_hz is not None:
            return self.servo_rate_hz
        return 1000.0 if self.drive == "torque" else 250.0

    @property
    def traits(self) -> ModeTraits:
        """What :attr:`mode` applies."""
        return MODE_TRAITS[self.mode]


@dataclass(frozen=True)
class ArmConnection:
    """``[arm]``: which arm, and how the real one is reached (``--ip`` and ``--port-offset``
    override them).

    The arm's description itself (URDF, MJCF, flange, joints, ``gravity_by_arm``) is
    :attr:`Scenario.arm_description` (kept in ``Scenario.model.arm`` and ``Scenario.plant.arm``).

    Attributes:
        ip: the control box address (``None``: give ``--ip``).
        port_offset: the controller's ports shifted by this much (``geoservo xarm-emulator
            --port-offset K``); 0 for a real arm.
        model: ``[arm] model`` as given: ``"xarm6"``, ``"fr3"`` or the URDF's path.
    """

    ip: str | None = None
    port_offset: int = 0
    model: str = "xarm6"


@dataclass(frozen=True)
class Scenario:
    """A complete run description.

    Attributes:
        target_q: (n,) taught joint angles, rad (``[target] q``; n the arm's joints).
        initial: the initial poses (``[[initial]]``).
        name: the run's name in the outputs.
        seed: seeds the simulated sensor noise (a fresh generator per run).
        controller: ``[controller]`` (with ``[transport]`` in its image settings).
        run: ``[run]``: stop rule and snapshots.
        scene: ``[scene]``: the simulated feature.
        camera: ``[camera]``: intrinsics and hand-eye.
        plant: ``[plant]``: the simulated arm.
        model: ``[model]``: the controller's model of it.
        noise: ``[camera] noise_sigma_at_1m, dropout``: the simulated camera's noise.
        safety: ``[safety]``; ``None`` when the file has no such table (the real arm then
            uses the defaults, the simulated arm runs unguarded).
        arm: ``[arm]``: which arm and how the real one is reached.
        source: the file it was read from.
    """

    target_q: tuple[float, ...]
    initial: tuple[InitialPose, ...]
    name: str = "scenario"
    seed: int = 0
    controller: ControllerSettings = field(default_factory=ControllerSettings)
    run: RunSettings = field(default_factory=RunSettings)
    scene: SceneSettings = field(default_factory=SceneSettings)
    camera: CameraMount = field(default_factory=CameraMount)
    plant: PlantSettings = field(default_factory=PlantSettings)
    model: ArmParameters = field(default_factory=ArmParameters)
    noise: SensorNoise = field(default_factory=SensorNoise)
    safety: SafetyConfig | None = None
    arm: ArmConnection = field(default_factory=ArmConnection)
    source: str = "<memory>"

    def __post_init__(self) -> None:
        if not isinstance(self.noise, SensorNoise):  # a plain (sigma_at_1m, dropout) pair
            object.__setattr__(self, "noise", SensorNoise(*self.noise))

    @property
    def arm_description(self) -> ArmDescription:
        """The arm: its URDF, MJCF, flange, joints and ``gravity_by_arm`` (``[arm]``)."""
        return self.model.arm

    def with_initial(self, names: list[str]) -> Scenario:
        """The same scenario restricted to the named initial poses."""
        chosen = tuple(p for p in self.initial if p.name in names)
        missing = set(names) - {p.name for p in chosen}
        if missing:
            raise ScenarioError(f"initial: no pose named {sorted(missing)}")
        return replace(self, initial=chosen)


# ----- parsing -------------------------------------------------------------

_TOP = {
    "name",
    "seed",
    "target",
    "initial",
    "controller",
    "run",
    "scene",
    "camera",
    "plant",
    "model",
    "transport",
    "safety",
    "arm",
}


def _check_keys(table: Mapping[str, Any], allowed: set[str], where: str) -> None:
    unknown = sorted(set(table) - allowed)
    if unknown:
        raise ScenarioError(
            f"{where}: unknown key {unknown[0]!r}; allowed keys: {', '.join(sorted(allowed))}"
        )


def _table(data: Mapping[str, Any], key: str, where: str) -> Mapping[str, Any]:
    value = data.get(key, {})
    if not isinstance(value, Mapping):
        raise ScenarioError(f"{where}{key}: expected a table")
    return value


def _floats(value: Any, where: str, n: int | None = None) -> tuple[float, ...]:
    if not isinstance(value, list | tuple) or not all(
        isinstance(v, int | float) and not isinstance(v, bool) for v in value
    ):
        raise ScenarioError(f"{where}: expected a list of numbers, got {value!r}")
    out = tuple(float(v) for v in value)
    if n is not None and len(out) != n:
        raise ScenarioError(f"{where}: expected {n} values, got {len(out)}")
    if not all(np.isfinite(out)):
        raise ScenarioError(f"{where}: values must be finite")
    return out


def _number(value: Any, where: str, positive: bool = True) -> float:
    if not isinstance(value, int | float) or isinstance(value, bool):
        raise ScenarioError(f"{where}: expected a number, got {value!r}")
    if not np.isfinite(value) or (positive and value <= 0):
        raise ScenarioError(f"{where}: expected a positive finite number, got {value!r}")
    return float(value)


def _transform(value: Any, where: str) -> SE3:
    if not isinstance(value, Mapping):
        raise ScenarioError(f"{where}: expected {{ xyz = [x, y, z], rpy = [r, p, y] }}")
    _check_keys(value, {"xyz", "rpy"}, where)
    xyz = _floats(value.get("xyz", [0.0, 0.0, 0.0]), f"{where}.xyz", 3)
    rpy = _floats(value.get("rpy", [0.0, 0.0, 0.0]), f"{where}.rpy", 3)
    return SE3.from_xyz_rpy(xyz, rpy)


def _gain(value: Any, where: str, n: int) -> np.ndarray:
    if isinstance(value, int | float) and not isinstance(value, bool):
        return float(value) * np.eye(n)
    if isinstance(value, list) and value and isinstance(value[0], list):
        rows = [_floats(r, f"{where}[{i}]", n) for i, r in enumerate(value)]
        if len(rows) != n:
            raise ScenarioError(f"{where}: expected a {n}x{n} matrix")
        return np.array(rows)
    return np.diag(_floats(value, where, n))


#: ``[controller]`` keys of the image term, with their unit conversion to ImageServoSettings
_IMAGE_KEYS = {
    "ot_update": ("ot_update", None),
    "horizon": ("horizon", 1.0),
    "trust_translation": ("trust_translation", 1.0),
    "trust_rotation_deg": ("trust_rotation", float(np.radians(1.0))),
    "target_rate_translation": ("target_rate_translation", 1.0),
    "target_rate_rotation_deg": ("target_rate_rotation", float(np.radians(1.0))),
}


def _choice(t: Mapping[str, Any], key: str, choices: tuple[str, ...], default: str, where: str) -> Any:
    try:
        return check_choice(t.get(key, default), choices, where + key)
    except ValueError as exc:
        raise ScenarioError(str(exc)) from exc


_NULLSPACE_KEYS = {"nullspace_damping", "nullspace_stiffness", "posture"}


def _nullspace(t: Mapping[str, Any], n: int, target_q: tuple[float, ...]) -> NullSpaceSettings:
    """``[controller] nullspace_damping, nullspace_stiffness, posture`` for an arm of ``n`` joints."""
    d = NullSpaceSettings()
    kwargs: dict[str, Any] = {}
    for key, name in (("nullspace_damping", "damping"), ("nullspace_stiffness", "stiffness")):
        if key in t:
            v = t[key]
            if isinstance(v, int | float) and not isinstance(v, bool):
                kwargs[name] = _number(v, f"controller.{key}", positive=False)
                if kwargs[name] < 0:
                    raise ScenarioError(f"controller.{key}: expected a number >= 0, got {v!r}")
            else:
                kwargs[name] = _floats(v, f"controller.{key}", n)
    posture = _floats(t["posture"], "controller.posture", n) if "posture" in t else target_q
    try:
        settings = NullSpaceSettings(
            damping=kwargs.get("damping", d.damping),
            stiffness=kwargs.get("stiffness", d.stiffness),
            posture=posture,
        )
        settings.check(n)
    except ValueError as exc:
        raise ScenarioError(str(exc)) from exc
    return settings


def _controller(
    t: Mapping[str, Any], transport: Mapping[str, Any], n: int = 6, target_q: tuple[float, ...] | None = None
) -> ControllerSettings:
    w = "controller."
    d = ControllerSettings()
    _check_keys(
        t,
        {"mode", "drive", "Kp", "KR", "Kd", "Ki", "integral", "servo_rate_hz", "camera_rate_hz", "limits"}
        | {"classical", "frame_latency", "image_compute"}
        | _NULLSPACE_KEYS
        | set(_IMAGE_KEYS),
        "controller",
    )
    mode = _choice(t, "mode", MODES, d.mode, w)
    drive = _choice(t, "drive", DRIVES, d.drive, w)
    g = d.gains
    try:
        gains = Gains(
            Kp=_gain(t["Kp"], w + "Kp", 3) if "Kp" in t else g.Kp,
            KR=_gain(t["KR"], w + "KR", 3) if "KR" in t else g.KR,
            Kd=_gain(t["Kd"], w + "Kd", 6) if "Kd" in t else g.Kd,
        )
    except ValueError as exc:
        raise ScenarioError(str(exc)) from exc
    lim_t = _table(t, "limits", w)
    _check_keys(lim_t, {"joint_speed", "linear_speed", "angular_speed"}, "controller.limits")
    limits = SpeedLimits(
        **{
            k: _number(lim_t.get(k, getattr(d.limits, k)), f"controller.limits.{k}")
            for k in ("joint_speed", "linear_speed", "angular_speed")
        }
    )
    image: dict[str, Any] = {"image": image_settings(transport)}
    for key, (name, unit) in _IMAGE_KEYS.items():
        if key in t:
            if unit is None:
                image[name] = _choice(t, key, OT_UPDATES, d.image.ot_update, w)
            else:
                image[name] = unit * _number(t[key], w + key)
    try:
        image_servo = ImageServoSettings(**image)
    except ValueError as exc:
        raise ScenarioError(str(exc)) from exc
    servo = t.get("servo_rate_hz")
    latency = _number(t.get("frame_latency", 0.0), w + "frame_latency", positive=False)
    compute = t.get("image_compute", "measured")
    if compute != "measured":
        compute = _number(compute, w + "image_compute", positive=False)
    if latency < 0 or (compute != "measured" and compute < 0):
        raise ScenarioError(
            "controller.frame_latency and controller.image_compute must be >= 0 s "
            "(image_compute may also be \"measured\")"
        )
    return ControllerSettings(
        mode=mode,
        drive=drive,
        gains=gains,
        servo_rate_hz=None if servo is None else _number(servo, w + "servo_rate_hz"),
        camera_rate_hz=_number(t.get("camera_rate_hz", d.camera_rate_hz), w + "camera_rate_hz"),
        limits=limits,
        image=image_servo,
        integral=_integral(t, gains),
        classical=_classical(_table(t, "classical", w)),
        nullspace=_nullspace(t, n, target_q) if target_q is not None else NullSpaceSettings(),
        frame_latency_s=latency,
        image_compute_s=None if compute == "measured" else float(compute),
    )


def _classical(t: Mapping[str, Any]) -> ClassicalSettings:
    """``[controller.classical]``: the baselines' settings (:mod:`geoservo.control.classical`)."""
    try:
        return classical_settings(t)
    except ValueError as exc:
        raise ScenarioError(str(exc)) from exc


def _six(value: Any, where: str) -> np.ndarray:
    """Six gains: one number for all, or a list of six."""
    if isinstance(value, int | float) and not isinstance(value, bool):
        return np.full(6, float(value))
    return np.asarray(_floats(value, where, 6))


def _integral(t: Mapping[str, Any], gains: Gains) -> IntegralSettings:
    """``[controller] Ki`` and ``[controller.integral]``: the integral action (torque drive)."""
    from geoservo.control.integral import integral_shift

    d = IntegralSettings()
    it = _table(t, "integral", "controller.")
    keys: tuple[str, ...] = ("radius", "radius_rotation_deg", "limit_force", "limit_moment", "speed")
    keys += ("angular_speed", "rest_limit_force", "rest_limit_moment", "rest_radius")
    keys += ("rest_radius_rotation_deg", "rest_speed", "rest_angular_speed")
    _check_keys(it, {*keys, "Ki_rest"}, "controller.integral")
    kwargs: dict[str, Any] = {k: _number(it[k], f"controller.integral.{k}") for k in keys if k in it}
    if "Ki_rest" in it:
        kwargs["Ki_rest"] = _six(it["Ki_rest"], "controller.integral.Ki_rest")
    kwargs["Ki"] = _six(t["Ki"], "controller.Ki") if "Ki" in t else d.Ki
    try:
        settings = IntegralSettings(**kwargs)
        integral_shift(settings, gains)
    except ValueError as exc:
        raise ScenarioError(str(exc)) from exc
    return settings


def _run(t: Mapping[str, Any]) -> RunSettings:
    d = RunSettings()
    _check_keys(
        t,
        {"max_time", "tol_geodesic", "tol_position", "tol_rotation_deg", "snapshot_steps"},
        "run",
    )
    snaps = t.get("snapshot_steps", list(d.snapshot_steps))
    if not isinstance(snaps, list) or not all(isinstance(s, int) and s >= 0 for s in snaps):
        raise ScenarioError("run.snapshot_steps: expected a list of non-negative integers")
    return RunSettings(
        max_time=_number(t.get("max_time", d.max_time), "run.max_time"),
        tol_geodesic=_number(t.get("tol_geodesic", d.tol_geodesic), "run.tol_geodesic"),
        tol_position=_number(t.get("tol_position", d.tol_position), "run.tol_position"),
        tol_rotation_deg=_number(t.get("tol_rotation_deg", d.tol_rotation_deg), "run.tol_rotation_deg"),
        snapshot_steps=tuple(sorted(set(snaps))),
    )


def _scene(t: Mapping[str, Any], camera: CameraMount, folder: Path) -> SceneSettings:
    numeric = [
        "plate_size",
        "hole_size",
        "plate_thickness",
        "plate_distance",
        "backing_distance",
        "backing_size",
    ]
    _check_keys(t, {*numeric, "feature_pose", "feature_offset", "from_depth"}, "scene")
    kwargs: dict[str, Any] = {k: _number(t[k], f"scene.{k}") for k in numeric if k in t}
    if "from_depth" in t:
        if "feature_pose" in t:
            raise ScenarioError(
                "scene.feature_pose: not with scene.from_depth (the recording places the twin); "
                "remove one of them"
            )
        kwargs["from_depth"] = depth_scene(t["from_depth"], camera, folder)
    if "feature_pose" in t:
        kwargs["feature_pose"] = _transform(t["feature_pose"], "scene.feature_pose")
    if "feature_offset" in t:
        kwargs["feature_offset"] = _transform(t["feature_offset"], "scene.feature_offset")
    try:
        return SceneSettings(**kwargs)
    except ValueError as exc:
        raise ScenarioError(str(exc)) from exc


def depth_scene(value: Any, camera: CameraMount, folder: Path) -> DepthScene:
    """``[scene] from_depth``: read the recorded frame (one reader: ``live.load_target``).

    A relative path resolves against ``folder`` (the scenario file's). The twin is
    placed by the file's flange pose and its ``T_flange_cam``, else ``camera.hand_eye``;
    its intrinsics are the file's, else ``[camera]``'s. The mesh is built here, so a
    frame with no surface fails now.

    Raises:
        ScenarioError: missing or unreadable file, no pose, wrong shapes, no valid pixel;
            the message starts with ``scene.from_depth``.
    """
    from geoservo.live import load_target
    from geoservo.sim.twin import TwinError

    w = "scene.from_depth"
    if not isinstance(value, str) or not value:
        raise ScenarioError(f"{w}: expected the path of a depth frame (.npz), got {value!r}")
    path = Path(value).expanduser()
    if not path.is_absolute():
        path = folder / path
    if not path.is_file():
        raise ScenarioError(
            f"{w}: file {path} not found (a relative path resolves against the scenario's folder {folder})"
        )
    try:
        frame = load_target(path)
        T_base_flange = frame.target_pose()
    except ValueError as exc:  # TargetFileError: the message names the file and the key
        raise ScenarioError(f"{w}: {exc}") from exc
    T_flange_cam = camera.T_flange_cam
    if frame.T_flange_cam is not None:
        try:
            T_flange_cam = SE3.from_matrix(frame.T_flange_cam, project=True)
        except ValueError as exc:
            raise ScenarioError(f"{w}: {path}: key 'T_flange_cam' is not a rigid transform: {exc}") from exc
    intrinsics = frame.intrinsics or camera.intrinsics
    if frame.depth_m.shape != intrinsics.shape:
        raise ScenarioError(
            f"{w}: {path}: the depth image is {frame.depth_m.shape[0]}x{frame.depth_m.shape[1]} (HxW) "
            f"but the camera is {intrinsics.height}x{intrinsics.width} and the file has no intrinsics; "
            "store fx, fy, cx, cy in the file or set [camera] width and height"
        )
    scene = DepthScene(path, frame.depth_m, intrinsics, T_base_flange @ T_flange_cam, frame.q)
    try:
        scene.mesh  # noqa: B018 (build it now: bad input fails at parse time)
    except TwinError as exc:
        raise ScenarioError(f"{w}: {path}: {exc}") from exc
    return scene


def _camera(t: Mapping[str, Any]) -> CameraMount:
    numeric = ["fx", "fy", "cx", "cy", "min_range", "max_range"]
    _check_keys(
        t,
        {*numeric, "width", "height", "hand_eye", "hand_eye_error", "latency_ms"}
        | {"noise_sigma_at_1m", "dropout"},
        "camera",
    )
    d = CameraIntrinsics()
    kwargs: dict[str, Any] = {}
    for k in ("width", "height"):
        if k in t:
            if not isinstance(t[k], int) or t[k] <= 0:
                raise ScenarioError(f"camera.{k}: expected a positive integer")
            kwargs[k] = t[k]
    for k in numeric:
        if k in t:
            kwargs[k] = _number(t[k], f"camera.{k}", positive=k != "min_range")
    if ("width" in kwargs or "height" in kwargs) and "cx" not in kwargs:
        kwargs["cx"] = (kwargs.get("width", d.width) - 1) / 2
    if ("width" in kwargs or "height" in kwargs) and "cy" not in kwargs:
        kwargs["cy"] = (kwargs.get("height", d.height) - 1) / 2
    try:
        intr = CameraIntrinsics(**kwargs)
    except ValueError as exc:
        raise ScenarioError(str(exc)) from exc
    mount: dict[str, Any] = {"intrinsics": intr}
    if "hand_eye" in t:
        mount["T_flange_cam"] = _transform(t["hand_eye"], "camera.hand_eye")
    if "hand_eye_error" in t:
        mount["hand_eye_error"] = _transform(t["hand_eye_error"], "camera.hand_eye_error")
    if "latency_ms" in t:
        mount["latency_ms"] = _number(t["latency_ms"], "camera.latency_ms", positive=False)
        if mount["latency_ms"] < 0:
            raise ScenarioError(f"camera.latency_ms: expected a number >= 0, got {t['latency_ms']!r}")
    return CameraMount(**mount)


def _plant(t: Mapping[str, Any], arm: ArmDescription = XARM6) -> PlantSettings:
    _check_keys(
        t,
        {"timestep", "integrator", "armature", "joint_damping", "frictionloss", "joint_limits", "payload"},
        "plant",
    )
    kwargs: dict[str, Any] = {"arm": arm}
    if "timestep" in t:
        kwargs["timestep"] = _number(t["timestep"], "plant.timestep")
    if "integrator" in t:
        kwargs["integrator"] = str(t["integrator"])
    for k in ("armature", "joint_damping", "frictionloss"):
        if k in t:
            kwargs[k] = _floats(t[k], f"plant.{k}", arm.nq)
    if "payload" in t:
        pl = t["payload"]
        if not isinstance(pl, Mapping):
            raise ScenarioError("plant.payload: expected { mass = kg, com = [x, y, z] } (flange frame, m)")
        _check_keys(pl, {"mass", "com"}, "plant.payload")
        if "mass" not in pl:
            raise ScenarioError("plant.payload.mass: missing; give the load's mass (kg)")
        kwargs["payload_mass"] = _number(pl["mass"], "plant.payload.mass", positive=False)
        kwargs["payload_com"] = _floats(pl.get("com", [0.0, 0.0, 0.0]), "plant.payload.com", 3)
    if "joint_limits" in t:
        if not isinstance(t["joint_limits"], bool):
            raise ScenarioError("plant.joint_limits: expected true or false")
        kwargs["joint_limits"] = t["joint_limits"]
    try:
        return PlantSettings(**kwargs)
    except ValueError as exc:
        raise ScenarioError(str(exc)) from exc


def _model(t: Mapping[str, Any], arm: ArmDescription = XARM6) -> ArmParameters:
    _check_keys(t, {"armature", "mass_scale"}, "model")
    kwargs: dict[str, Any] = {"arm": arm}
    if "armature" in t:
        kwargs["armature"] = _floats(t["armature"], "model.armature", arm.nq)
    if "mass_scale" in t:
        kwargs["mass_scale"] = _number(t["mass_scale"], "model.mass_scale")
    try:
        return ArmParameters(**kwargs)
    except ValueError as exc:
        raise ScenarioError(f"model.{exc}") from exc


def _noise(t: Mapping[str, Any]) -> SensorNoise:
    sigma = t.get("noise_sigma_at_1m", 0.0)
    dropout = t.get("dropout", 0.0)
    for name, v in (("noise_sigma_at_1m", sigma), ("dropout", dropout)):
        if not isinstance(v, int | float) or isinstance(v, bool) or not 0 <= v < 1:
            raise ScenarioError(f"camera.{name}: expected a number in [0, 1), got {v!r}")
    return SensorNoise(float(sigma), float(dropout))


def image_settings(transport: Mapping[str, Any]) -> ImageTermSettings:
    """``ImageTermSettings`` from a ``[transport]`` table (measure keys and solver keys)."""
    from dataclasses import fields

    from geoservo.transport.measure import MeasureSettings

    measure_keys = {f.name for f in fields(MeasureSettings)} - {"roi_mask"}
    solver_keys = {f.name for f in fields(ImageTermSettings)} - {"measure"}
    _check_keys(transport, measure_keys | solver_keys, "transport")
    m: dict[str, Any] = {
        k: tuple(v) if isinstance(v, list) else v for k, v in transport.items() if k in measure_keys
    }
    o: dict[str, Any] = {k: v for k, v in transport.items() if k in solver_keys}
    try:
        return ImageTermSettings(measure=MeasureSettings(**m), **o)
    except (TypeError, ValueError) as exc:
        raise ScenarioError(f"transport: {exc}") from exc


def parse_scenario(data: Mapping[str, Any], source: str = "<memory>") -> Scenario:
    """Validate a parsed TOML document into a :class:`Scenario` (clear errors by field)."""
    _check_keys(data, _TOP, "scenario")
    folder = Path(source).parent if not source.startswith("<") else Path.cwd()
    connection, arm = _arm(_table(data, "arm", ""), folder)
    n = arm.nq
    target = _table(data, "target", "")
    if "q" not in target:
        raise ScenarioError(f"target.q: missing; give the {n} target joint angles (rad) of arm {arm.name!r}")
    _check_keys(target, {"q"}, "target")
    target_q = _floats(target["q"], "target.q", n)
    initial_raw = data.get("initial")
    if not isinstance(initial_raw, list) or not initial_raw:
        raise ScenarioError("initial: missing; add at least one [[initial]] table with name and q")
    initial = []
    for i, item in enumerate(initial_raw):
        where = f"initial[{i}]"
        if not isinstance(item, Mapping):
            raise ScenarioError(f"{where}: expected a table with name and q")
        _check_keys(item, {"name", "q"}, where)
        name = item.get("name", f"pose{i + 1}")
        if not isinstance(name, str) or not name.isidentifier():
            raise ScenarioError(f"{where}.name: expected a simple name (letters, digits, _)")
        if "q" not in item:
            raise ScenarioError(f"{where}.q: missing; give {n} joint angles (rad)")
        initial.append(InitialPose(name, _floats(item["q"], f"{where}.q", n)))
    names = [p.name for p in initial]
    if len(set(names)) != len(names):
        raise ScenarioError("initial: pose names must be unique")
    seed = data.get("seed", 0)
    if not isinstance(seed, int):
        raise ScenarioError("seed: expected an integer")
    camera = _camera(_table(data, "camera", ""))
    return Scenario(
        target_q=target_q,
        initial=tuple(initial),
        name=str(data.get("name", Path(source).stem)),
        seed=seed,
        controller=_controller(_table(data, "controller", ""), _table(data, "transport", ""), n, target_q),
        run=_run(_table(data, "run", "")),
        scene=_scene(_table(data, "scene", ""), camera, folder),
        camera=camera,
        plant=_plant(_table(data, "plant", ""), arm),
        model=_model(_table(data, "model", ""), arm),
        noise=_noise(_table(data, "camera", "")),
        safety=_safety(_table(data, "safety", "") if "safety" in data else None),
        arm=connection,
        source=source,
    )


_ARM_KEYS = {"ip", "port_offset", "model", "urdf", "mjcf", "flange", "joint_names", "gravity_by_arm"}


def _path(value: Any, where: str, folder: Path, suffix: str) -> Path:
    """A file path from the scenario (relative: against the scenario's folder); must exist."""
    if not isinstance(value, str) or not value:
        raise ScenarioError(f"{where}: expected the path of a {suffix} file, got {value!r}")
    path = Path(value).expanduser()
    if not path.is_absolute():
        path = folder / path
    if not path.is_file():
        raise ScenarioError(
            f"{where}: file {path} not found (a relative path resolves against the scenario's "
            f"folder {folder})"
        )
    return path


def _arm(t: Mapping[str, Any], folder: Path | None = None) -> tuple[ArmConnection, ArmDescription]:
    """``[arm]``: ``ip`` (a string), ``port_offset`` (an integer 0..30000), and which arm:
    ``model`` (``"xarm6"``, ``"fr3"`` or ``"PATH.urdf"``), ``urdf``, ``mjcf``, ``flange``,
    ``joint_names``, ``gravity_by_arm``."""
    folder = folder if folder is not None else Path.cwd()
    _check_keys(t, _ARM_KEYS, "arm")
    ip = t.get("ip")
    if ip is not None and (not isinstance(ip, str) or not ip):
        raise ScenarioError("arm.ip: expected the control box address as a string, e.g. '192.168.1.185'")
    k = t.get("port_offset", 0)
    if not isinstance(k, int) or isinstance(k, bool) or not 0 <= k <= 30000:
        raise ScenarioError(f"arm.port_offset: expected an integer in 0..30000 (0 for a real arm), got {k!r}")
    model = t.get("model", "xarm6")
    if not isinstance(model, str) or not model:
        raise ScenarioError(
            f"arm.model: expected \"xarm6\", \"fr3\" or the path of a URDF file, got {model!r}"
        )
    if model.endswith(".urdf"):
        model = str(_path(model, "arm.model", folder, "URDF"))
    urdf = _path(t["urdf"], "arm.urdf", folder, "URDF") if "urdf" in t else None
    mjcf = _path(t["mjcf"], "arm.mjcf", folder, "MJCF (.xml)") if "mjcf" in t else None
    flange = t.get("flange")
    if flange is not None and (not isinstance(flange, str) or not flange):
        raise ScenarioError(f"arm.flange: expected the name of the link the camera is on, got {flange!r}")
    names = t.get("joint_names")
    if names is not None and (
        not isinstance(names, list) or not names or not all(isinstance(x, str) and x for x in names)
    ):
        raise ScenarioError(f"arm.joint_names: expected a list of joint names, in order, got {names!r}")
    gravity = t.get("gravity_by_arm")
    if gravity is not None and not isinstance(gravity, bool):
        raise ScenarioError("arm.gravity_by_arm: expected true (the arm compensates gravity itself) or false")
    try:
        desc = arm_description(
            model, urdf=urdf, mjcf=mjcf, flange=flange, joint_names=names, gravity_by_arm=gravity
        )
        if desc != XARM6:  # a file or an override: check that the model builds, here
            from geoservo.robot.model import ArmModel

            ArmModel.build(ArmParameters(arm=desc))
    except ArmDescriptionError as exc:
        raise ScenarioError(str(exc)) from exc
    except ValueError as exc:
        msg = str(exc)
        raise ScenarioError(msg if msg.startswith("arm") else f"arm: {msg}") from exc
    return ArmConnection(ip=ip, port_offset=k, model=str(t.get("model", "xarm6"))), desc


def _safety(t: Mapping[str, Any] | None) -> SafetyConfig | None:
    """``[safety]``: parsed by :func:`geoservo.hardware.safety.safety_config` (its errors name the
    key); ``None`` when the scenario has no ``[safety]`` table."""
    if t is None:
        return None
    try:
        return safety_config(t, where="safety")
    except ValueError as exc:
        raise ScenarioError(str(exc)) from exc


def load_scenario(path: str | Path | None = None) -> Scenario:
    """Read a scenario file; ``None`` loads the paper's (shipped as ``paper.toml``).

    A bare name of a shipped scenario (``"paper"``, ``"disturbance"``) loads it.
    """
    shipped = resources.files("geoservo") / "scenarios"
    if path is not None and not Path(path).exists() and (shipped / f"{path}.toml").is_file():
        text = (shipped / f"{path}.toml").read_text()
        source = f"{path}.toml"
    elif path is None:
        text = (shipped / "paper.toml").read_text()
        source = "paper.toml"
    else:
        p = Path(path)
        if not p.is_file():
            raise ScenarioError(f"scenario file not found: {p}")
        text = p.read_text()
        source = str(p)
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{source}: not valid TOML: {exc}") from exc
    return parse_scenario(data, source)


def with_overrides(
    scenario: Scenario,
    *,
    mode: str | None = None,
    drive: str | None = None,
    max_time: float | None = None,
    poses: Sequence[str] | None = None,
) -> Scenario:
    """The scenario with the command line's overrides; an option not given (``None``) changes nothing.

    Raises:
        ScenarioError: an invalid value (the message names the option).
    """
    c = scenario.controller
    try:
        if mode is not None:
            c = replace(c, mode=check_choice(mode, MODES, "--mode"))  # type: ignore[arg-type]
        if drive is not None:
            c = replace(c, drive=check_choice(drive, DRIVES, "--drive"))  # type: ignore[arg-type]
    except ValueError as exc:
        raise ScenarioError(str(exc)) from exc
    scenario = replace(scenario, controller=c)
    if max_time is not None:
        if not (np.isfinite(max_time) and max_time > 0):
            raise ScenarioError(f"--max-time must be a positive number of seconds, got {max_time}")
        scenario = replace(scenario, run=replace(scenario.run, max_time=float(max_time)))
    if poses:
        scenario = scenario.with_initial(list(poses))
    return scenario
