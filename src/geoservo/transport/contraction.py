"""Known camera motions applied to a depth frame, and how much of each one ``F`` removes.

The harness behind the one-solve contraction checks (docs/equations.md section 3, "transport map T*": applying
``F`` removes at least 70 % of a known motion's translation and rotation): a taught depth
frame is warped by a known camera motion ``Delta`` (:func:`geoservo.camera_model.warp_depth`),
the image error ``F`` of the warped frame against the taught one is estimated, and the
camera moved by ``F^-1`` is compared with the taught pose: the residual is ``Delta F^-1``.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass

import numpy as np

from geoservo.camera_model import CameraIntrinsics, depth_to_metres, depth_to_z16, warp_depth
from geoservo.lie import SE3, SO3
from geoservo.transport.image_error import ImageTermSettings, estimate_image_error, prepare_target


def camera_motion(translation_cm: Iterable[float], rotation_deg: Iterable[float]) -> SE3:
    """A camera motion from a translation (cm) and a rotation vector (deg), camera frame."""
    t = np.asarray(list(translation_cm), dtype=float) / 100.0
    w = np.radians(np.asarray(list(rotation_deg), dtype=float))
    return SE3.from_rt(SO3.exp(w).matrix, t)


_D = np.array([1.0, -1.0, 1.0]) / np.sqrt(3.0)
#: camera motions (camera frame: x right, y down, z the optical axis) up to 2 cm and 3 deg,
#: along and about every axis, the optical axis included
MOTIONS: dict[str, SE3] = {
    "x+2 ry+1": camera_motion([2, 0, 0], [0, 1, 0]),
    "x-2 rz+2": camera_motion([-2, 0, 0], [0, 0, 2]),
    "y+2 rx-1": camera_motion([0, 2, 0], [-1, 0, 0]),
    "y-2 rz-2": camera_motion([0, -2, 0], [0, 0, -2]),
    "z+2 rz+3": camera_motion([0, 0, 2], [0, 0, 3]),
    "z-2 rz-3": camera_motion([0, 0, -2], [0, 0, -3]),
    "z+2 rx+2": camera_motion([0, 0, 2], [2, 0, 0]),
    "z-1.5 ry-2": camera_motion([0, 0, -1.5], [0, -2, 0]),
    "x+1 rx+3": camera_motion([1, 0, 0], [3, 0, 0]),
    "y-1 ry+3": camera_motion([0, -1, 0], [0, 3, 0]),
    "x+2 ry-3": camera_motion([2, 0, 0], [0, -3, 0]),
    "y-2 rx+3": camera_motion([0, -2, 0], [3, 0, 0]),
    "diagonal 2 cm, 3 deg": camera_motion(2 * _D, 3 * np.abs(_D)),
    "x+1 z+1 rz+3": camera_motion([1, 0, 1], [0, 0, 3]),
}


def removed(delta: SE3, F: SE3) -> tuple[float, float]:
    """Percent of the translation and of the rotation of ``delta`` left after ``F^-1``."""
    res = delta @ F.inverse()
    t0, r0 = float(np.linalg.norm(delta.translation)), SO3(delta.rotation).angle()
    t1, r1 = float(np.linalg.norm(res.translation)), SO3(res.rotation).angle()
    pct_t = 100.0 * (1.0 - t1 / t0) if t0 > 0 else float("nan")
    pct_r = 100.0 * (1.0 - r1 / r0) if r0 > 0 else float("nan")
    return pct_t, pct_r


@dataclass(frozen=True)
class ContractionRow:
    """One motion of a contraction table."""

    motion: str
    translation_removed: float  #: percent
    rotation_removed: float  #: percent
    solve_ms: float
    iterations: int
    converged: bool


def contraction_table(
    taught: np.ndarray,
    intrinsics: CameraIntrinsics,
    settings: ImageTermSettings,
    motions: Mapping[str, SE3] = MOTIONS,
) -> list[ContractionRow]:
    """One estimate per motion of ``taught`` warped by it (stored as z16, as recorded)."""
    metres = depth_to_metres(np.asarray(taught))
    target = prepare_target(taught, intrinsics, settings)
    rows = []
    for name, delta in motions.items():
        frame = depth_to_z16(warp_depth(metres, intrinsics, delta.matrix))
        err = estimate_image_error(frame, intrinsics, target, settings)
        t, r = removed(delta, err.F)
        rows.append(ContractionRow(name, t, r, err.solve_ms, err.iterations, err.converged))
    return rows
