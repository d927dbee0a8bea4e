"""Build the MuJoCo plant: the arm (URDF or MJCF) + actuators + camera + square-hole scene.

The arm comes from its description (:mod:`geoservo.robot.description`, ``PlantSettings.arm``):
by default the same URDF as the controller's pinocchio model (the shipped
``geoservo/assets/xarm6.urdf``) through ``mujoco.MjSpec``; an arm with an MJCF (the FR3:
MuJoCo Menagerie's ``fr3.xml`` from ``franky-sim``) is loaded from it, its own actuators,
tendons, equality constraints, contact exclusions and keyframes removed, and the bodies the
description drops (the FR3's hand) taken off. Joint armature, damping, friction, torque
actuators on the description's joints, the eye-in-hand camera on the flange body (added,
massless, at the URDF's flange placement when the MJCF has none) and the feature are added
here. An arm that compensates gravity itself (``gravity_by_arm``, a Franka) gets MuJoCo's
gravity compensation on its links (``body.gravcomp = 1``: the plant applies ``G(q)`` of its
own model as a passive force, outside the actuators), as the real arm does; a payload the
controller does not know is not compensated.

The feature (a plate with a square through-hole and a backing wall
behind it) is one mocap body, so it can be placed in front of the taught
target view and displaced after teaching without recompiling.

Feature frame: origin at the centre of the plate's front face, ``z`` into the
plate (away from a camera that faces it), ``x``/``y`` along the plate edges.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path

import mujoco
import numpy as np

from geoservo.camera_model import CameraIntrinsics, in_view
from geoservo.lie import SE3
from geoservo.robot.description import XARM6, ArmDescription
from geoservo.sim.twin import DepthScene, add_twin, view_fraction

log = logging.getLogger(__name__)

_FALSE = mujoco.mjtLimited.mjLIMITED_FALSE
FEATURE_BODY = "feature"
CAMERA_NAME = "eye_in_hand"
#: The xArm6's flange body (the default arm's); another arm's is ``PlantSettings.arm.plant_flange``.
FLANGE_BODY = "link6"
#: A twin counts as in view when at least this fraction of its vertices is.
TWIN_MIN_IN_VIEW = 0.5

#: Rotation from the optical frame (z forward, y down) to MuJoCo's camera frame
#: (looks along -z, y up): a half turn about x.
R_OPTICAL_MUJOCO = np.diag([1.0, -1.0, -1.0])


@dataclass(frozen=True)
class PlantSettings:
    """Physics of the simulated arm.

    ``n`` is the arm's number of joints (``arm.nq``); the per-joint tuples default per arm
    and are resolved on construction (always tuples of ``n`` afterwards).

    Attributes:
        timestep: physics step (s), at most 2 ms.
        integrator: MuJoCo integrator name: "RK4", "implicitfast", "Euler".
        armature: (n,) reflected rotor inertia, kg m^2 (``None``: the arm description's, the
            same default as the controller model).
        joint_damping: (n,) viscous joint friction, N m s / rad (``None``: zeros).
        joint_limits: enforce the model's joint limits.
        gravity: enable gravity (-9.81 m/s^2 along base z).
        frictionloss: (n,) Coulomb (dry) joint friction, N m (MuJoCo ``frictionloss``;
            ``None``: zeros).
        payload_mass: (kg) a point-like load rigidly fixed to the flange, which the
            controller's model does not know; 0: none.
        payload_com: (3,) its centre of mass in the flange frame (m).
        arm: the arm description the plant is built from (default the shipped xArm6).
    """

    timestep: float = 0.001
    integrator: str = "RK4"
    armature: tuple[float, ...] | None = None
    joint_damping: tuple[float, ...] | None = None
    joint_limits: bool = True
    gravity: bool = True
    frictionloss: tuple[float, ...] | None = None
    payload_mass: float = 0.0
    payload_com: tuple[float, ...] = (0.0, 0.0, 0.0)
    arm: ArmDescription = XARM6

    def __post_init__(self) -> None:
        n = self.arm.nq
        defaults = {"armature": self.arm.armature, "joint_damping": (0.0,) * n, "frictionloss": (0.0,) * n}
        for name, default in defaults.items():
            value = getattr(self, name)
            object.__setattr__(self, name, tuple(default if value is None else value))
        if not 0 < self.timestep <= 0.002:
            raise ValueError(f"plant.timestep must be in (0, 0.002] s, got {self.timestep}")
        if self.integrator not in _INTEGRATORS:
            raise ValueError(
                f"plant.integrator must be one of {sorted(_INTEGRATORS)}, got {self.integrator!r}"
            )
        for name in ("armature", "joint_damping", "frictionloss"):
            v = getattr(self, name)
            if len(v) != n or any(not x >= 0 for x in v):
                raise ValueError(
                    f"plant.{name} must be {n} non-negative values (one per joint of arm "
                    f"{self.arm.name!r}), got {v}"
                )
        if not (np.isfinite(self.payload_mass) and self.payload_mass >= 0):
            raise ValueError(f"plant.payload.mass must be >= 0 kg, got {self.payload_mass}")
        if len(self.payload_com) != 3 or not np.all(np.isfinite(self.payload_com)):
            raise ValueError(f"plant.payload.com must be 3 finite values (m), got {self.payload_com}")


_INTEGRATORS = {
    "RK4": mujoco.mjtIntegrator.mjINT_RK4,
    "Euler": mujoco.mjtIntegrator.mjINT_EULER,
    "implicitfast": mujoco.mjtIntegrator.mjINT_IMPLICITFAST,
    "implicit": mujoco.mjtIntegrator.mjINT_IMPLICIT,
}


@dataclass(frozen=True)
class CameraMount:
    """The eye-in-hand depth camera: intrinsics and hand-eye transform ``T_flange_cam``.

    ``T_flange_cam`` is the optical frame (z forward, x right, y down) in the
    flange frame; the default puts the optical axis along the flange z axis.

    Attributes:
        intrinsics: the pinhole model.
        T_flange_cam: the true mount (where the simulated camera is).
        hand_eye_error: ``E``, the calibration error: the controller believes the mount is
            ``T_flange_cam E`` (:attr:`T_flange_cam_calibrated`); identity by default.
        latency_ms: the simulated camera delivers the view of the arm's pose this long ago.
    """

    intrinsics: CameraIntrinsics = field(default_factory=CameraIntrinsics)
    T_flange_cam: SE3 = field(default_factory=lambda: SE3.from_rt(np.eye(3), [0.0, 0.0, 0.02]))
    hand_eye_error: SE3 = field(default_factory=SE3.identity)
    latency_ms: float = 0.0

    def __post_init__(self) -> None:
        if not (np.isfinite(self.latency_ms) and self.latency_ms >= 0):
            raise ValueError(f"camera.latency_ms must be >= 0, got {self.latency_ms}")

    @property
    def T_flange_cam_calibrated(self) -> SE3:
        """The hand-eye transform the controller uses (the true one times the calibration error)."""
        return self.T_flange_cam @ self.hand_eye_error


@dataclass(frozen=True)
class SceneSettings:
    """The square-hole feature (docs/equations.md section 5).

    Attributes:
        plate_size: side of the square plate (m).
        hole_size: side of the square through-hole (m).
        plate_thickness: (m).
        plate_distance: distance from the camera to the plate along the optical axis
            at the target pose (m), used when ``feature_pose`` is None.
        backing_distance: distance from the plate to the wall behind it (m).
        backing_size: side of the square backing wall (m).
        feature_pose: explicit ``T_base_feature``; None places the plate
            ``plate_distance`` ahead of the camera at the target, facing it.
        feature_offset: rigid transform ``D`` applied after teaching:
            ``T_base_feature <- D T_base_feature``.
        from_depth: a recorded depth frame whose twin (:mod:`geoservo.sim.twin`) replaces
            the plate and the wall; the feature frame is then the recording camera's
            optical frame, fixed in the base frame by the recording.
    """

    plate_size: float = 0.24
    hole_size: float = 0.08
    plate_thickness: float = 0.01
    plate_distance: float = 0.30
    backing_distance: float = 0.5
    backing_size: float = 2.0
    feature_pose: SE3 | None = None
    feature_offset: SE3 = field(default_factory=SE3.identity)
    from_depth: DepthScene | None = None

    def __post_init__(self) -> None:
        if not 0 < self.hole_size < self.plate_size:
            raise ValueError(
                "scene.hole_size must be positive and smaller than scene.plate_size, got "
                f"{self.hole_size} and {self.plate_size}"
            )
        for name in ("plate_thickness", "plate_distance", "backing_distance", "backing_size"):
            if not getattr(self, name) > 0:
                raise ValueError(f"scene.{name} must be positive, got {getattr(self, name)}")

    def feature_pose_for(self, T_base_cam_target: SE3) -> SE3:
        """``T_base_feature`` as taught: the recording camera (twin), explicit, or ahead of the target."""
        if self.from_depth is not None:
            return self.from_depth.T_base_cam
        if self.feature_pose is not None:
            return self.feature_pose
        return T_base_cam_target @ SE3.from_rt(np.eye(3), [0.0, 0.0, self.plate_distance])

    def plate_corners(self) -> np.ndarray:
        """(8, 3) outer and hole corners of the plate front face, feature frame (m)."""
        a, b = self.plate_size / 2, self.hole_size / 2
        sq = np.array([[1, 1], [1, -1], [-1, -1], [-1, 1]], dtype=float)
        return np.vstack([np.c_[sq * a, np.zeros(4)], np.c_[sq * b, np.zeros(4)]])


def _add_feature(spec: mujoco.MjSpec, scene: SceneSettings) -> None:
    body = spec.worldbody.add_body(name=FEATURE_BODY, mocap=True)
    if scene.from_depth is not None:
        T = scene.from_depth.T_base_cam
        quat = np.zeros(4)
        mujoco.mju_mat2Quat(quat, T.rotation.reshape(-1))
        body.pos, body.quat = T.translation.tolist(), quat.tolist()
        add_twin(spec, body, scene.from_depth.mesh)
        return
    a, b, t = scene.plate_size / 2, scene.hole_size / 2, scene.plate_thickness / 2
    w = (a - b) / 2  # half-width of each frame bar
    rgba = [0.75, 0.55, 0.3, 1.0]
    bars = [
        ([0.0, b + w, t], [a, w, t]),
        ([0.0, -(b + w), t], [a, w, t]),
        ([b + w, 0.0, t], [w, b, t]),
        ([-(b + w), 0.0, t], [w, b, t]),
    ]
    for i, (pos, size) in enumerate(bars):
        body.add_geom(
            name=f"plate_{i}",
            type=mujoco.mjtGeom.mjGEOM_BOX,
            pos=pos,
            size=size,
            rgba=rgba,
            contype=0,
            conaffinity=0,
        )
    s = scene.backing_size / 2
    body.add_geom(
        name="backing",
        type=mujoco.mjtGeom.mjGEOM_BOX,
        pos=[0.0, 0.0, scene.backing_distance + 0.01],
        size=[s, s, 0.01],
        rgba=[0.6, 0.6, 0.65, 1.0],
        contype=0,
        conaffinity=0,
    )


def _add_payload(spec: mujoco.MjSpec, plant: PlantSettings) -> None:
    """A small solid sphere (2 cm radius) of ``payload_mass`` welded to the flange at ``payload_com``."""
    inertia = 0.4 * plant.payload_mass * 0.02**2
    body = spec.body(plant.arm.plant_flange).add_body(name="payload")
    # the inertial frame, not pos: a body given only pos gets its mass misplaced (MuJoCo 4.1, measured)
    body.ipos = list(plant.payload_com)
    body.iquat = [1.0, 0.0, 0.0, 0.0]
    body.mass = plant.payload_mass
    body.inertia = [inertia, inertia, inertia]
    body.explicitinertial = True


def _load_arm(arm: ArmDescription) -> mujoco.MjSpec:
    """The arm's MuJoCo spec: its URDF through ``MjSpec``, or its MJCF cleaned for geoservo.

    From an MJCF, its actuators, tendons, equality constraints, contact exclusions, sensors
    and keyframes are removed (geoservo adds its own torque motors; a keyframe would not
    fit the reduced joint set), and ``arm.sim_drop_bodies`` are taken off with their subtree.

    Raises:
        ValueError: a body to drop that the MJCF does not have.
    """
    if arm.mjcf is None:
        return mujoco.MjSpec.from_file(str(arm.urdf))
    spec = mujoco.MjSpec.from_file(str(arm.mjcf))
    if arm.mesh_dir is not None:
        spec.meshdir = str(Path(arm.mesh_dir).resolve())
    for group in (spec.actuators, spec.tendons, spec.equalities, spec.excludes, spec.sensors, spec.keys):
        for element in list(group):
            spec.delete(element)
    for name in arm.sim_drop_bodies:
        body = spec.body(name)
        if body is None:
            raise ValueError(f"arm: {arm.mjcf} has no body {name!r} to drop")
        spec.delete(body)
    return spec


def _arm_joints(spec: mujoco.MjSpec, arm: ArmDescription) -> list[mujoco.MjsJoint]:
    """The spec's joints of the arm, in the description's order; any other joint is removed
    (its body welded to its parent at the joint's zero, as pinocchio locks it).

    Raises:
        ValueError: a joint of the description missing, or the joints out of order.
    """
    wanted = list(arm.plant_joint_names)
    where = arm.mjcf if arm.mjcf is not None else arm.urdf
    have = [j.name for j in spec.joints]
    missing = [n for n in wanted if n not in have]
    if missing:
        raise ValueError(
            f"arm.joint_names: the simulator's model {where} has no joint {missing[0]!r}; its joints: "
            f"{', '.join(have)}"
        )
    for joint in list(spec.joints):
        if joint.name not in wanted:
            log.info("%s: joint %r is not one of the arm's; welded at its zero", where, joint.name)
            spec.delete(joint)
    joints = list(spec.joints)
    if [j.name for j in joints] != wanted:
        raise ValueError(
            f"arm.joint_names: give the joints in the simulator model's order: "
            f"{', '.join(j.name for j in joints)}"
        )
    return joints


def _flange_body(spec: mujoco.MjSpec, arm: ArmDescription, joints: list[mujoco.MjsJoint]) -> mujoco.MjsBody:
    """The flange body; added (massless) where the URDF puts the flange frame when missing
    (an MJCF without that body, or a fixed URDF link MuJoCo fused into its parent)."""
    body = spec.body(arm.plant_flange)
    if body is not None:
        return body
    import pinocchio as pin

    from geoservo.robot.model import _arm_joints_model

    pm = _arm_joints_model(Path(arm.urdf), arm)
    if not pm.existFrame(arm.flange):
        raise ValueError(f"arm.flange: {arm.urdf} has no frame named {arm.flange!r}")
    frame = pm.frames[pm.getFrameId(arm.flange)]
    parent_joint = int(frame.parentJoint)  # 1-based: joint k moves body of joints[k - 1]
    placement: pin.SE3 = frame.placement
    holder = joints[parent_joint - 1].parent
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, np.asarray(placement.rotation, dtype=np.float64).reshape(-1))
    return holder.add_body(
        name=arm.plant_flange, pos=np.asarray(placement.translation).tolist(), quat=quat.tolist()
    )


def build_plant(
    plant: PlantSettings | None = None,
    camera: CameraMount | None = None,
    scene: SceneSettings | None = None,
) -> mujoco.MjModel:
    """Compile the MuJoCo model of the arm (``plant.arm``), its camera and the feature.

    Raises:
        ValueError: the arm's simulator model lacks a joint or body of its description.
    """
    plant = plant or PlantSettings()
    camera = camera or CameraMount()
    scene = scene or SceneSettings()
    arm = plant.arm
    spec = _load_arm(arm)
    spec.compiler.discardvisual = False  # our geoms are visual-only (no contacts)
    spec.option.timestep = plant.timestep
    spec.option.integrator = _INTEGRATORS[plant.integrator]
    spec.option.gravity = [0.0, 0.0, -9.81 if plant.gravity else 0.0]
    spec.option.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_CONTACT)
    if not plant.joint_limits:
        spec.option.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_LIMIT)
    spec.visual.global_.offwidth = max(camera.intrinsics.width, 640)
    spec.visual.global_.offheight = max(camera.intrinsics.height, 480)
    spec.visual.map.znear = 0.005
    spec.visual.map.zfar = 20.0
    for geom in spec.geoms:
        geom.contype = 0
        geom.conaffinity = 0
    joints = _arm_joints(spec, arm)
    assert plant.armature is not None and plant.joint_damping is not None and plant.frictionloss is not None
    for i, joint in enumerate(joints):
        joint.armature = plant.armature[i]
        joint.damping = [plant.joint_damping[i], 0.0, 0.0]  # MuJoCo 4: polynomial coefficients
        joint.frictionloss = plant.frictionloss[i]
        joint.limited = (
            mujoco.mjtLimited.mjLIMITED_TRUE
            if plant.joint_limits
            else mujoco.mjtLimited.mjLIMITED_FALSE
        )
    if arm.gravity_by_arm:
        for body in spec.bodies:
            if body.name != "world":
                body.gravcomp = 1.0  # passive force G(q) of the plant's own model, as the arm does
    effort = _effort_limits(arm)
    for i, joint in enumerate(joints):
        act = spec.add_actuator(name=f"motor{i + 1}", target=joint.name)
        act.trntype = mujoco.mjtTrn.mjTRN_JOINT
        act.gainprm[0] = 1.0
        act.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
        act.ctrlrange = [-effort[i], effort[i]]
    flange = _flange_body(spec, arm, joints)
    if flange.name not in {j.parent.name for j in joints}:
        # a body without a joint of its own (a fixed flange link) would be fused into its
        # parent by the URDF importer's fusestatic, and the simulator needs it by name
        spec.compiler.fusestatic = False
    T = camera.T_flange_cam
    R_mj = T.rotation @ R_OPTICAL_MUJOCO
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, R_mj.reshape(-1))
    flange.add_camera(
        name=CAMERA_NAME,
        pos=T.translation.tolist(),
        quat=quat.tolist(),
        fovy=camera.intrinsics.fovy_deg,
    )
    if plant.payload_mass > 0:
        _add_payload(spec, plant)
    spec.worldbody.add_light(pos=[0.0, 0.0, 3.0], dir=[0.0, 0.0, -1.0])
    _add_feature(spec, scene)
    return spec.compile()


def _effort_limits(arm: ArmDescription = XARM6) -> np.ndarray:
    """(n,) the URDF's effort limits of the arm's joints (N m), in order (inf where none)."""
    import xml.etree.ElementTree as ET

    root = ET.parse(arm.urdf).getroot()
    by_name = {}
    for j in root.findall("joint"):
        lim = j.find("limit")
        if j.get("type") in ("revolute", "continuous", "prismatic") and lim is not None:
            by_name[j.get("name", "")] = float(lim.get("effort", "inf"))
    return np.array([by_name.get(n, np.inf) for n in arm.joint_names])


def feature_in_view(
    T_base_cam: SE3, T_base_feature: SE3, scene: SceneSettings, intrinsics: CameraIntrinsics
) -> tuple[bool, float]:
    """Whether the whole plate is in view, and the fraction of its corners in view.

    A corner is in view when it lies in front of the camera within range and
    projects inside the image. For a twin (``scene.from_depth``) the fraction is
    that of the mesh vertices, and "in view" means at least :data:`TWIN_MIN_IN_VIEW` of them.
    """
    if scene.from_depth is not None:
        frac = view_fraction(T_base_cam, T_base_feature, scene.from_depth.mesh, intrinsics)
        return frac >= TWIN_MIN_IN_VIEW, frac
    corners = T_base_feature.apply(scene.plate_corners())
    ok = in_view(T_base_cam.inverse().apply(corners), intrinsics)
    return bool(ok.all()), float(ok.mean())


__all__ = [
    "CAMERA_NAME",
    "FEATURE_BODY",
    "FLANGE_BODY",
    "CameraMount",
    "PlantSettings",
    "SceneSettings",
    "build_plant",
    "feature_in_view",
]
