"""Controller modes, drives and OT update policies: each spelled once, here.

A mode says which terms the law applies (docs/equations.md section 4); everything that
depends on the mode asks :data:`MODE_TRAITS` rather than comparing strings:

- ``pose``: energy shaping towards the taught pose, ``u_ES + u_DI``;
- ``hybrid``: ``u_ES + u_DI + u_DC``, the energy-shaping equilibrium a filtered image
  estimate that starts at the taught pose;
- ``image``: gravity compensation, ``u_DI`` and ``u_DC`` only (no taught pose);
- ``pbvs``, ``ibvs``, ``dense_depth``: the classical kinematic baselines
  (:mod:`geoservo.baselines`, :mod:`geoservo.control.classical`), velocity drive only.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, get_args

Mode = Literal["pose", "hybrid", "image", "pbvs", "ibvs", "dense_depth"]
Drive = Literal["torque", "velocity"]
OtUpdate = Literal["every_frame", "init"]

MODES: tuple[Mode, ...] = get_args(Mode)
DRIVES: tuple[Drive, ...] = get_args(Drive)
OT_UPDATES: tuple[OtUpdate, ...] = get_args(OtUpdate)


@dataclass(frozen=True)
class ModeTraits:
    """What a mode applies.

    Attributes:
        pose_term: energy shaping towards the taught pose (``u_ES``).
        image_term: the OT image term ``u_DC``.
        taught_prior: the image term starts from, and is bounded around, the taught pose
            (its estimate is the law's equilibrium).
        classical: a classical kinematic law makes the command itself (a frame law).
    """

    pose_term: bool
    image_term: bool
    taught_prior: bool
    classical: bool = False


MODE_TRAITS: dict[Mode, ModeTraits] = {
    "pose": ModeTraits(pose_term=True, image_term=False, taught_prior=False),
    "hybrid": ModeTraits(pose_term=True, image_term=True, taught_prior=True),
    "image": ModeTraits(pose_term=False, image_term=True, taught_prior=False),
    "pbvs": ModeTraits(pose_term=False, image_term=False, taught_prior=False, classical=True),
    "ibvs": ModeTraits(pose_term=False, image_term=False, taught_prior=False, classical=True),
    "dense_depth": ModeTraits(pose_term=False, image_term=False, taught_prior=False, classical=True),
}


def check_choice(value: object, choices: tuple[str, ...], field: str) -> str:
    """``value`` if it is one of ``choices``, else a ``ValueError`` naming ``field``."""
    if value not in choices:
        raise ValueError(f"{field}: must be one of {', '.join(choices)}, got {value!r}")
    return str(value)


__all__ = [
    "DRIVES",
    "MODES",
    "MODE_TRAITS",
    "OT_UPDATES",
    "Drive",
    "Mode",
    "ModeTraits",
    "OtUpdate",
    "check_choice",
]
