"""Passivity-based control on SE(3) (paper Section 4.3) and the drives that apply it."""

from geoservo.control.gains import Gains
from geoservo.control.passivity import (
    PoseControl,
    damping_injection,
    desired_energy,
    energy_shaping,
    geometric_error,
    pose_control,
)

__all__ = [
    "Gains",
    "PoseControl",
    "damping_injection",
    "desired_energy",
    "energy_shaping",
    "geometric_error",
    "pose_control",
]
