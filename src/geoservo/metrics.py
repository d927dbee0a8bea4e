"""Distances reported in the paper's Fig. 5 (Appendix B, eqs. geodesic, delta-R, delta-p).

The paper's run-time distance between poses ``g0`` and ``g1`` is

    d = sqrt(delta_R + delta_p),
    delta_R = ||G_R||_F arccos((tr(R0^T R1) - 1) / 2),
    delta_p = ||G_p (p0 - p1)||_2,

with the metric ``G = Mt^-1`` (the inverse task-space mass, Appendix B),
``G_p`` its upper-left (translational) and ``G_R`` its lower-right
(rotational) 3x3 block. ``G`` is evaluated in the bounded form
``J_b M^-1 J_b^T`` (``geoservo.robot.inverse_task_space_mass``, ``ArmTerms.Mt_inv``):
exactly ``inv(Mt)`` away from singularities, finite and continuous through
them (``inv(Mt)`` with the damped inverse is not: it grows without bound
along the singular direction). It is reported as the paper reports it, beside the
plain position error (m) and rotation angle (rad).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from geoservo._types import FloatArray
from geoservo.lie import SE3


@dataclass(frozen=True)
class PoseDistance:
    """Distances between a pose and the target.

    Attributes:
        geodesic: the paper's ``d``.
        delta_p: the paper's ``delta_p``.
        delta_R: the paper's ``delta_R``.
        position_error: ``|p0 - p1|`` (m).
        rotation_error: rotation angle of ``R0^T R1`` (rad).
    """

    geodesic: float
    delta_p: float
    delta_R: float
    position_error: float
    rotation_error: float


def rotation_angle(R0: FloatArray, R1: FloatArray) -> float:
    """Angle (rad) of the relative rotation ``R0^T R1``."""
    return float(np.arccos(np.clip((np.trace(R0.T @ R1) - 1.0) / 2.0, -1.0, 1.0)))


def pose_distance(pose: SE3, target: SE3, metric: ArrayLike) -> PoseDistance:
    """The paper's distance with metric ``G`` (6x6, usually ``ArmTerms.Mt_inv``), plus plain errors."""
    G = np.asarray(metric, dtype=np.float64)
    dp = pose.translation - target.translation
    angle = rotation_angle(pose.rotation, target.rotation)
    delta_R = float(np.linalg.norm(G[3:, 3:], "fro")) * angle
    delta_p = float(np.linalg.norm(G[:3, :3] @ dp))
    return PoseDistance(
        geodesic=float(np.sqrt(delta_R + delta_p)),
        delta_p=delta_p,
        delta_R=delta_R,
        position_error=float(np.linalg.norm(dp)),
        rotation_error=angle,
    )
