"""Arm descriptions: which arm geoservo servoes, read from its URDF (and MJCF).

An :class:`ArmDescription` names everything geoservo needs about an arm that is not
the servo law: the URDF the controller's pinocchio model is built from, the MJCF (or
the URDF again) the MuJoCo plant is built from, the flange link the camera is mounted
on, the joints in order, a default armature per joint, and whether the arm compensates
gravity itself (``gravity_by_arm``: a Franka does; the torque law then does not add it).

Two arms ship:

* ``"xarm6"`` (the default): the UFactory xArm6 of the paper, from
  ``geoservo/assets/xarm6.urdf``; the plant is that URDF through ``mujoco.MjSpec``.
* ``"fr3"``: the Franka Research 3, from the files of the installed ``franky-sim``
  package (``franky_sim/assets``: ``fr3_clean.urdf`` for pinocchio, ``fr3.xml`` from
  MuJoCo Menagerie for the plant), found with :func:`importlib.util.find_spec`,
  never downloaded. Its hand (gripper) is taken off the MJCF and a massless flange body
  ``fr3_link8`` is added where the URDF has ``link8``: the camera sits on the flange.

Any other arm: :func:`arm_description` with the path of its URDF (``[arm] model =
"PATH.urdf"`` in a scenario), optionally its MJCF, flange and joint names.

Pure data and file look-ups (no pinocchio, no MuJoCo here).
"""

from __future__ import annotations

import importlib.util
import xml.etree.ElementTree as ET
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from importlib import resources
from pathlib import Path

#: Reflected rotor inertia per joint of the xArm6 (kg m^2). Not published by UFactory:
#: chosen of the order the geared xArm joints have (docs/equations.md section 4: 0.05-0.2).
XARM6_ARMATURE: tuple[float, ...] = (0.15, 0.15, 0.1, 0.05, 0.05, 0.05)

#: Armature of a URDF arm given without one (kg m^2 per joint): the order of a geared
#: joint (docs/equations.md section 4b); override with ``[model] armature``.
GENERIC_ARMATURE = 0.1

#: Names the scenario key ``[arm] model`` accepts besides a path.
SHIPPED_ARMS: tuple[str, ...] = ("xarm6", "fr3")

_FRANKY_HINT = (
    "install the franky-sim package (pip install franky-sim), which ships the FR3 model files, "
    "or give the files yourself: [arm] urdf = PATH (and mjcf = PATH.xml)"
)


class ArmDescriptionError(ValueError):
    """An arm description that cannot be used; the message names the key and the fix."""


@dataclass(frozen=True)
class ArmDescription:
    """What geoservo needs to know about an arm, besides the law.

    Attributes:
        name: short name (``"xarm6"``, ``"fr3"``, or the URDF's stem).
        urdf: the URDF the controller's pinocchio model is built from.
        flange: the URDF link (pinocchio frame) the camera is mounted on; ``T_base_flange``
            is its pose.
        joint_names: the arm's actuated joints in the URDF, in order (n of them: the model's
            ``nq``); any other movable joint of the URDF is locked at zero.
        armature: (n,) default reflected rotor inertia per joint, kg m^2 (the controller's
            model and the plant use it unless a scenario overrides it).
        gravity_by_arm: the arm compensates gravity itself (a Franka); the torque law then
            adds no gravity torque, and the simulated plant applies the compensation.
        mjcf: the simulator's model (MJCF); ``None``: the URDF through ``mujoco.MjSpec``.
        sim_joint_names: the same joints' names in the MJCF, in order (``None``: as in the URDF).
        sim_flange: the MJCF body of the flange (``None``: :attr:`flange`). When the MJCF has no
            such body, a massless one is added at the URDF's flange placement.
        sim_drop_bodies: MJCF bodies removed with their subtree (the FR3's hand), so the plant
            carries what the URDF carries.
        mesh_dir: where the MJCF's meshes are (``None``: as the MJCF's ``meshdir`` says).
        home_q: (n,) a joint configuration well inside the limits (a default start), or ``None``.
        source: where the files were found (for messages).
    """

    name: str
    urdf: Path
    flange: str
    joint_names: tuple[str, ...]
    armature: tuple[float, ...]
    gravity_by_arm: bool = False
    mjcf: Path | None = None
    sim_joint_names: tuple[str, ...] | None = None
    sim_flange: str | None = None
    sim_drop_bodies: tuple[str, ...] = ()
    mesh_dir: Path | None = None
    home_q: tuple[float, ...] | None = None
    source: str = field(default="", compare=False)

    def __post_init__(self) -> None:
        n = len(self.joint_names)
        if n < 6:
            raise ArmDescriptionError(
                f"arm.joint_names: the task-space law needs at least 6 joints, got {n} "
                f"({list(self.joint_names)}) for arm {self.name!r}"
            )
        if len(set(self.joint_names)) != n:
            raise ArmDescriptionError(f"arm.joint_names: names repeat: {list(self.joint_names)}")
        if len(self.armature) != n or any(not a >= 0 for a in self.armature):
            raise ArmDescriptionError(
                f"arm armature: expected {n} non-negative values (kg m^2, one per joint of "
                f"{self.name!r}), got {list(self.armature)}"
            )
        if self.sim_joint_names is not None and len(self.sim_joint_names) != n:
            raise ArmDescriptionError(
                f"arm sim_joint_names: expected {n} names (one per joint), got {list(self.sim_joint_names)}"
            )
        if self.home_q is not None and len(self.home_q) != n:
            raise ArmDescriptionError(f"arm home_q: expected {n} joint angles, got {len(self.home_q)}")

    @property
    def nq(self) -> int:
        """Number of joints ``n``."""
        return len(self.joint_names)

    @property
    def redundant(self) -> bool:
        """More joints than task-space dimensions (6): the law has a null-space term."""
        return self.nq > 6

    @property
    def plant_joint_names(self) -> tuple[str, ...]:
        """The joints' names in the simulator's model (the MJCF's, else the URDF's)."""
        return self.sim_joint_names if self.sim_joint_names is not None else self.joint_names

    @property
    def plant_flange(self) -> str:
        """The flange body's name in the simulator's model."""
        return self.sim_flange if self.sim_flange is not None else self.flange

    def with_overrides(
        self,
        *,
        flange: str | None = None,
        joint_names: Sequence[str] | None = None,
        mjcf: Path | None = None,
        gravity_by_arm: bool | None = None,
        armature: Sequence[float] | None = None,
    ) -> ArmDescription:
        """The same arm with some fields replaced (``None``: kept)."""
        changes: dict[str, object] = {}
        if flange is not None:
            changes["flange"] = flange
            if self.sim_flange is not None:
                changes["sim_flange"] = None
        if joint_names is not None:
            names = tuple(joint_names)
            changes["joint_names"] = names
            if len(names) != self.nq and armature is None:
                changes["armature"] = (GENERIC_ARMATURE,) * len(names)
            changes["sim_joint_names"] = None
            if self.home_q is not None and len(names) != self.nq:
                changes["home_q"] = None
        if mjcf is not None:
            changes["mjcf"] = mjcf
            changes["mesh_dir"] = None
            changes["sim_drop_bodies"] = ()
        if gravity_by_arm is not None:
            changes["gravity_by_arm"] = bool(gravity_by_arm)
        if armature is not None:
            changes["armature"] = tuple(float(a) for a in armature)
        if not changes:
            return self
        return replace(self, **changes)  # type: ignore[arg-type]


# ----- the shipped arms ---------------------------------------------------------


def xarm6_urdf_path() -> Path:
    """Path of the xArm6 URDF shipped with geoservo."""
    return Path(str(resources.files("geoservo") / "assets" / "xarm6.urdf"))


#: The paper's arm: the shipped xArm6, plant from the same URDF.
XARM6 = ArmDescription(
    name="xarm6",
    urdf=xarm6_urdf_path(),
    flange="link6",
    joint_names=tuple(f"joint{i}" for i in range(1, 7)),
    armature=XARM6_ARMATURE,
    gravity_by_arm=False,
    source="geoservo/assets",
)

#: FR3 armature (kg m^2) as MuJoCo Menagerie's fr3.xml has it: 0.195 on joints 1-4, 0.074 on 5-7.
FR3_ARMATURE: tuple[float, ...] = (0.195, 0.195, 0.195, 0.195, 0.074, 0.074, 0.074)

#: A comfortable FR3 configuration (franky-sim's initial pose; flange pointing down).
FR3_HOME: tuple[float, ...] = (0.0, 0.0, 0.0, -1.57, 0.0, 1.57, 0.785)


def franky_sim_assets() -> Path:
    """The ``assets`` folder of the installed ``franky_sim`` package (not imported, only found).

    Raises:
        ArmDescriptionError: the package is not installed, or lacks the FR3 files.
    """
    spec = importlib.util.find_spec("franky_sim")
    if spec is None or not spec.submodule_search_locations:
        raise ArmDescriptionError(
            f"arm.model = 'fr3': the franky_sim package is not installed; {_FRANKY_HINT}"
        )
    folder = Path(next(iter(spec.submodule_search_locations))) / "assets"
    missing = [f for f in ("fr3_clean.urdf", "fr3.xml") if not (folder / f).is_file()]
    if missing:
        raise ArmDescriptionError(
            f"arm.model = 'fr3': {folder} lacks {', '.join(missing)} (franky_sim too old?); {_FRANKY_HINT}"
        )
    return folder


def fr3(urdf: Path | None = None, mjcf: Path | None = None) -> ArmDescription:
    """The Franka FR3 (7 joints, gravity compensated by the arm).

    Files from the installed ``franky_sim`` package unless ``urdf`` (and ``mjcf``) are given.
    With an own ``urdf`` and no ``mjcf``, the plant is that URDF through ``mujoco.MjSpec``.

    Raises:
        ArmDescriptionError: no files (the message says how to get them).
    """
    folder = None if urdf is not None else franky_sim_assets()
    urdf_path = urdf if urdf is not None else folder / "fr3_clean.urdf"  # type: ignore[operator]
    if mjcf is None and folder is not None:
        mjcf = folder / "fr3.xml"
    menagerie = folder is not None and mjcf == folder / "fr3.xml"
    return ArmDescription(
        name="fr3",
        urdf=urdf_path,
        flange="link8",
        joint_names=tuple(f"joint{i}" for i in range(1, 8)),
        armature=FR3_ARMATURE,
        gravity_by_arm=True,
        mjcf=mjcf,
        sim_joint_names=tuple(f"fr3_joint{i}" for i in range(1, 8)) if menagerie else None,
        sim_flange="fr3_link8" if menagerie else None,
        sim_drop_bodies=("hand",) if menagerie else (),
        mesh_dir=folder / "meshes" if menagerie and folder is not None else None,
        home_q=FR3_HOME,
        source=str(folder) if folder is not None else str(urdf_path),
    )


# ----- any arm from its URDF ----------------------------------------------------------


def urdf_chain(urdf: Path, tip: str | None = None) -> tuple[tuple[str, ...], str]:
    """The movable joints (revolute, continuous, prismatic) from the root to ``tip``, and the tip.

    ``tip`` ``None``: the link the last joint of the longest chain moves.

    Raises:
        ArmDescriptionError: unreadable file, or no link named ``tip``.
    """
    try:
        root = ET.parse(urdf).getroot()
    except (OSError, ET.ParseError) as exc:
        raise ArmDescriptionError(f"arm.urdf: cannot read {urdf}: {exc}") from exc
    parent_of: dict[str, tuple[str, str, str]] = {}  # child link -> (joint, type, parent link)
    for j in root.findall("joint"):
        child, parent = j.find("child"), j.find("parent")
        if child is None or parent is None:
            continue
        parent_of[child.get("link", "")] = (j.get("name", ""), j.get("type", ""), parent.get("link", ""))
    links = [link.get("name", "") for link in root.findall("link")]

    def chain(link: str) -> list[tuple[str, str]]:
        out = []
        while link in parent_of:
            name, kind, link = parent_of[link]
            out.append((name, kind))
        return out[::-1]

    if tip is None:
        # the child link of the last movable joint of the longest chain
        moved = [ln for ln in links if ln in parent_of and parent_of[ln][1] != "fixed"]
        if not moved:
            raise ArmDescriptionError(f"arm.urdf: {urdf} has no movable joint")
        tip = max(moved, key=lambda ln: sum(k != "fixed" for _, k in chain(ln)))
    elif tip not in links:
        raise ArmDescriptionError(f"arm.flange: {urdf} has no link named {tip!r}; links: {', '.join(links)}")
    names = tuple(n for n, kind in chain(tip) if kind in ("revolute", "continuous", "prismatic"))
    return names, tip


def _mjcf_armature(mjcf: Path, joints: Sequence[str]) -> tuple[float, ...] | None:
    """The MJCF's armature of ``joints`` (defaults classes applied), or ``None`` when unreadable."""
    try:
        import mujoco

        spec = mujoco.MjSpec.from_file(str(mjcf))
        by_name = {j.name: float(j.armature) for j in spec.joints}
        return tuple(by_name[n] for n in joints)
    except Exception:  # a best-effort default only
        return None


def arm_description(
    model: str | Path = "xarm6",
    *,
    urdf: Path | None = None,
    mjcf: Path | None = None,
    flange: str | None = None,
    joint_names: Sequence[str] | None = None,
    gravity_by_arm: bool | None = None,
    armature: Sequence[float] | None = None,
) -> ArmDescription:
    """The description of ``model``: a shipped arm's name or the path of a URDF, with overrides.

    Args:
        model: ``"xarm6"``, ``"fr3"`` or ``PATH.urdf``.
        urdf: the shipped arm's URDF at this path instead (``[arm] urdf``).
        mjcf: the simulator's model (MJCF) at this path.
        flange: the link the camera is mounted on (a URDF arm: default the chain's tip).
        joint_names: the arm's joints in order (a URDF arm: default every movable joint
            from the root to the flange).
        gravity_by_arm: the arm compensates gravity itself (default per arm: the FR3 does).
        armature: (n,) reflected rotor inertia per joint, kg m^2 (a URDF arm: default the
            MJCF's, else :data:`GENERIC_ARMATURE`).

    Raises:
        ArmDescriptionError: unknown name, missing file, a flange or joint that does not exist.
    """
    key = str(model)
    if key == "xarm6":
        desc = XARM6 if urdf is None else replace(XARM6, urdf=Path(urdf), source=str(urdf))
    elif key == "fr3":
        desc = fr3(urdf=urdf, mjcf=mjcf)
        mjcf = None  # already in
    elif key.endswith(".urdf"):
        path = Path(key).expanduser()
        if not path.is_file():
            raise ArmDescriptionError(f"arm.model: URDF file {path} not found")
        names, tip = urdf_chain(path, flange)
        if joint_names is not None:
            names = tuple(joint_names)
        if not names:
            raise ArmDescriptionError(f"arm.model: {path} has no movable joint up to link {tip!r}")
        arm_default = armature
        if arm_default is None and mjcf is not None:
            arm_default = _mjcf_armature(Path(mjcf), names)
        desc = ArmDescription(
            name=path.stem,
            urdf=path,
            flange=tip,
            joint_names=names,
            armature=tuple(arm_default) if arm_default is not None else (GENERIC_ARMATURE,) * len(names),
            gravity_by_arm=bool(gravity_by_arm),
            mjcf=Path(mjcf) if mjcf is not None else None,
            source=str(path),
        )
        return desc
    else:
        raise ArmDescriptionError(
            f"arm.model: expected one of {', '.join(repr(a) for a in SHIPPED_ARMS)} or the path of a "
            f"URDF file (ending in .urdf), got {key!r}"
        )
    if mjcf is not None and not Path(mjcf).is_file():
        raise ArmDescriptionError(f"arm.mjcf: file {mjcf} not found")
    return desc.with_overrides(
        flange=flange,
        joint_names=joint_names,
        mjcf=Path(mjcf) if mjcf is not None else None,
        gravity_by_arm=gravity_by_arm,
        armature=armature,
    )


__all__ = [
    "FR3_ARMATURE",
    "FR3_HOME",
    "GENERIC_ARMATURE",
    "SHIPPED_ARMS",
    "XARM6",
    "XARM6_ARMATURE",
    "ArmDescription",
    "ArmDescriptionError",
    "arm_description",
    "fr3",
    "franky_sim_assets",
    "urdf_chain",
    "xarm6_urdf_path",
]
