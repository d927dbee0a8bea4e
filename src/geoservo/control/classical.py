"""Classical visual-servo laws (issue 11 baselines): PBVS, four-point IBVS, dense depth.

Pure numpy: features and poses in, a camera twist out. The loop-facing objects that
measure the features on each frame and send the twist are in :mod:`geoservo.baselines`.

Frames and twists. Every law here returns the **camera body twist** ``v_c = (v, w)``
(m/s, rad/s): the velocity of the camera's optical-frame origin and its angular
velocity, both expressed in the current camera frame (x right, y down, z forward),
the convention of Chaumette & Hutchinson, "Visual servo control, Part I: Basic
approaches", IEEE RAM 2006 (and ViSP's ``vpServo``). The arm's velocity drive takes the
**flange body twist**; with the hand-eye ``X = T_flange_cam`` the flange twist of the
same rigid motion is ``xi_f = Ad_X v_c`` (:func:`camera_to_flange_twist`).

The laws are kinematic: they command a velocity and assume the arm tracks it (the
velocity drive, the xArm's Cartesian velocity mode and the simulator's joint servo).
They do not reach the torque drive: there is no dynamics model in them to turn the
twist into a wrench, and geoservo does not invent one (modes pbvs, ibvs, dense_depth
require ``[controller] drive = "velocity"``).

PBVS (Chaumette & Hutchinson 2006, the position-based law with ``s = (c*t_c, theta u)``;
ViSP's ``vpFeatureTranslation`` / ``vpFeatureThetaU`` law): with the current camera pose
``(R, t)`` and the desired one ``(R*, t*)`` in any fixed frame,

    v = -lambda R^T (t - t*),        w = -lambda theta u,   theta u = log(R*^T R),

so that, when the camera follows the twist, ``t - t* = exp(-lambda t) (t0 - t0*)``
(a straight line in the fixed frame) and ``theta u`` decays as ``exp(-lambda t)`` about a
fixed axis: the pose error decays exponentially at rate ``lambda``.

IBVS (Chaumette & Hutchinson 2006, the interaction matrix of an image point): a point at normalised image
coordinates ``x = X/Z, y = Y/Z`` and depth ``Z`` moves as ``ds/dt = L_s v_c`` with

    L_s = [[-1/Z, 0, x/Z, x y, -(1 + x^2), y],
           [0, -1/Z, y/Z, 1 + y^2, -x y, -x]];

for four points stacked, ``v_c = -lambda L^+ (s - s*)`` with ``L`` the current
``L_s`` (current depths), the desired ``L_s*`` (desired points and depths) or their mean
``1/2 (L_s + L_s*)`` (Malis 2004; ViSP's ``vpServo::CURRENT / DESIRED / MEAN``).

Dense depth (Teulière & Marchand, "A dense and direct approach to visual servoing
using depth maps", IEEE T-RO 2014): the feature is the whole depth map ``Z(x, y)``; the
error ``e = Z - Z*`` pixel by pixel. A surface point ``P = (X, Y, Z)`` seen by a camera
moving with ``v_c`` moves as ``dP/dt = -v - w x P``, so its depth changes as
``dZ_P/dt = -v_z - w_x Y + w_y X = [0, 0, -1, -y Z, x Z, 0] v_c``; at a *fixed* pixel the
depth map changes by that, less the change due to the point sliding across the image,
``Z_x dx/dt + Z_y dy/dt`` (``Z_x = dZ/dx``, ``Z_y = dZ/dy``, gradients in normalised
coordinates): ``dZ/dt = L_Z v_c`` with ``L_Z = [0, 0, -1, -yZ, xZ, 0] - Z_x L_x - Z_y L_y``,

    L_Z = [ Z_x / Z,  Z_y / Z,  -(Z + x Z_x + y Z_y) / Z,
            -y Z - x y Z_x - (1 + y^2) Z_y,  x Z + (1 + x^2) Z_x + x y Z_y,  x Z_y - y Z_x ],

the interaction of the depth feature in Teulière & Marchand's paper (built from the same
two relations, the point motion and the constancy ``Z(x(t), y(t), t) = Z_P(t)``); the law is
theirs, ``v_c = -lambda L_Z^+ (Z - Z*)``, with ``L_Z`` at the current depth map (or the
desired / the mean, as for IBVS). (Derived here from the two stated relations and checked
against finite differences; geoservo has no copy of the paper's text, so no equation
numbers are cited.)
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from geoservo._types import FloatArray
from geoservo.camera_model import CameraIntrinsics
from geoservo.control.modes import MODE_TRAITS, MODES
from geoservo.lie import SE3, SO3

log = logging.getLogger(__name__)

#: the modes with a classical law (spelled once, in geoservo.control.modes)
CLASSICAL_MODES = tuple(m for m in MODES if MODE_TRAITS[m].classical)
INTERACTIONS = ("current", "desired", "mean")
CORNER_SOURCES = ("detected", "truth")
POSE_SOURCES = ("fk", "image")


@dataclass(frozen=True)
class ClassicalSettings:
    """``[controller.classical]``: settings of the classical baselines.

    Attributes:
        gain: ``lambda`` (1/s) of ``v = -lambda L^+ e`` (all three laws).
        interaction: IBVS and dense depth: the interaction matrix at the "current",
            "desired" or "mean" features (ViSP's CURRENT / DESIRED / MEAN).
        corners: IBVS: the four hole corners "detected" in the depth image
            (:mod:`geoservo.vision.corners`) or taken from the simulator's "truth".
        pose: PBVS: the current-to-target pose from the arm's forward kinematics ("fk",
            like mode pose) or from the image term's estimate ``F`` ("image").
        dense_stride: dense depth: use every ``dense_stride``-th pixel in each direction.
        dense_smoothing_px: dense depth: Gaussian blur (pixels, standard deviation) of both
            depth maps before the error and the gradients (0: none).
        dense_max_jump: dense depth: a pixel whose 3x3 neighbourhood spans more than this
            depth (m) is left out, with the blur's reach around it (its raw gradient is not a
            derivative); ``inf`` (the default) keeps the blurred discontinuities. The square-hole
            scene is two parallel planes: without its edges a depth map only fixes the distance
            and the two tilts, not the in-plane translation or the rotation about the normal.
    """

    gain: float = 1.0
    interaction: str = "current"
    corners: str = "detected"
    pose: str = "fk"
    dense_stride: int = 4
    dense_smoothing_px: float = 4.0
    dense_max_jump: float = float("inf")

    def __post_init__(self) -> None:
        w = "controller.classical."
        if not (np.isfinite(self.gain) and self.gain > 0):
            raise ValueError(f"{w}gain: expected a positive number (1/s), got {self.gain!r}")
        for name, allowed in (
            ("interaction", INTERACTIONS),
            ("corners", CORNER_SOURCES),
            ("pose", POSE_SOURCES),
        ):
            if getattr(self, name) not in allowed:
                raise ValueError(f"{w}{name}: must be one of {allowed}, got {getattr(self, name)!r}")
        if not (isinstance(self.dense_stride, int) and self.dense_stride >= 1):
            raise ValueError(f"{w}dense_stride: expected a positive integer, got {self.dense_stride!r}")
        if not (np.isfinite(self.dense_smoothing_px) and self.dense_smoothing_px >= 0):
            raise ValueError(
                f"{w}dense_smoothing_px: expected a number >= 0 (pixels), got {self.dense_smoothing_px!r}"
            )
        if not self.dense_max_jump > 0:  # inf: keep the (blurred) discontinuities
            raise ValueError(
                f"{w}dense_max_jump: expected a positive number (m), got {self.dense_max_jump!r}"
            )


def classical_settings(table: Mapping[str, Any]) -> ClassicalSettings:
    """A :class:`ClassicalSettings` from a ``[controller.classical]`` table.

    Raises:
        ValueError: an unknown key or a bad value; the message names the field.
    """
    d = ClassicalSettings()
    keys = set(d.__dataclass_fields__)
    unknown = sorted(set(table) - keys)
    if unknown:
        raise ValueError(
            f"controller.classical: unknown key {unknown[0]!r}; allowed keys: {', '.join(sorted(keys))}"
        )
    kwargs: dict[str, Any] = {}
    for k, v in table.items():
        default = getattr(d, k)
        if isinstance(default, str):
            if not isinstance(v, str):
                raise ValueError(f"controller.classical.{k}: expected a string, got {v!r}")
        elif isinstance(default, int):
            if not isinstance(v, int) or isinstance(v, bool):
                raise ValueError(f"controller.classical.{k}: expected an integer, got {v!r}")
        elif not isinstance(v, int | float) or isinstance(v, bool):
            raise ValueError(f"controller.classical.{k}: expected a number, got {v!r}")
        kwargs[k] = float(v) if isinstance(default, float) else v
    return ClassicalSettings(**kwargs)


# ----- frames -----------------------------------------------------------------


def camera_to_flange_twist(v_cam: FloatArray, T_flange_cam: SE3) -> FloatArray:
    """(6,) flange body twist of the rigid motion whose camera body twist is ``v_cam``.

    ``xi_f = Ad_X v_c`` with ``X = T_flange_cam`` (both ``(v, w)``, m/s and rad/s).
    """
    return np.asarray(T_flange_cam.adjoint() @ np.asarray(v_cam, dtype=np.float64), dtype=np.float64)


# ----- PBVS -------------------------------------------------------------------


def pbvs_error(T_target_cam: SE3) -> FloatArray:
    """(6,) PBVS error ``(R^T (t - t*), theta u)`` from the current camera pose in the target
    camera frame, ``T_target_cam = T*^-1 T`` (``c*T_c``; m and rad).

    ``R^T (t - t*) = R_rel^T t_rel`` is the position error in the current camera frame and
    ``theta u = log(R*^T R) = log(R_rel)``.
    """
    R = T_target_cam.rotation
    return np.concatenate([R.T @ T_target_cam.translation, SO3(R).log()])


def pbvs_twist(T_target_cam: SE3, gain: float) -> FloatArray:
    """(6,) camera body twist ``v_c = -lambda (R^T (t - t*), theta u)`` (m/s, rad/s)."""
    return -gain * pbvs_error(T_target_cam)


# ----- IBVS -------------------------------------------------------------------


def normalized_points(pixels: FloatArray, intrinsics: CameraIntrinsics) -> FloatArray:
    """(N, 2) normalised image coordinates ``(x, y) = ((u - cx)/fx, (v - cy)/fy)`` of (N, 2) pixels (u, v)."""
    p = np.asarray(pixels, dtype=np.float64).reshape(-1, 2)
    return np.stack([(p[:, 0] - intrinsics.cx) / intrinsics.fx, (p[:, 1] - intrinsics.cy) / intrinsics.fy], 1)


def point_interaction(xy: FloatArray, Z: FloatArray) -> FloatArray:
    """(2N, 6) interaction matrix of N points: rows ``(dx/dt, dy/dt)`` per point.

    Args:
        xy: (N, 2) normalised image coordinates.
        Z: (N,) depths (m), positive.
    """
    p = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    z = np.asarray(Z, dtype=np.float64).reshape(-1)
    if p.shape[0] != z.shape[0]:
        raise ValueError(f"point_interaction: {p.shape[0]} points but {z.shape[0]} depths")
    if not np.all(z > 0):
        raise ValueError("point_interaction: every depth Z must be positive")
    x, y = p[:, 0], p[:, 1]
    inv = 1.0 / z
    L = np.zeros((2 * p.shape[0], 6))
    L[0::2] = np.stack([-inv, 0 * x, x * inv, x * y, -(1 + x * x), y], 1)
    L[1::2] = np.stack([0 * x, -inv, y * inv, 1 + y * y, -x * y, -x], 1)
    return L


def combine_interaction(L_current: FloatArray, L_desired: FloatArray, which: str) -> FloatArray:
    """``L_s``, ``L_s*`` or ``1/2 (L_s + L_s*)`` by ``which`` ("current", "desired", "mean")."""
    if which == "current":
        return L_current
    if which == "desired":
        return L_desired
    if which == "mean":
        return 0.5 * (L_current + L_desired)
    raise ValueError(f"controller.classical.interaction: must be one of {INTERACTIONS}, got {which!r}")


def ibvs_twist(
    xy: FloatArray,
    Z: FloatArray,
    xy_star: FloatArray,
    Z_star: FloatArray,
    gain: float,
    interaction: str = "current",
) -> FloatArray:
    """(6,) camera body twist ``v_c = -lambda L^+ (s - s*)`` of four-point IBVS (m/s, rad/s).

    Args:
        xy, Z: (N, 2) current normalised points and (N,) their depths (m).
        xy_star, Z_star: the desired ones, in the same order.
        gain: ``lambda`` (1/s).
        interaction: "current", "desired" or "mean" (:func:`combine_interaction`).
    """
    e = (np.asarray(xy, dtype=np.float64) - np.asarray(xy_star, dtype=np.float64)).reshape(-1)
    L = combine_interaction(point_interaction(xy, Z), point_interaction(xy_star, Z_star), interaction)
    return np.asarray(-gain * (np.linalg.pinv(L) @ e), dtype=np.float64)


# ----- dense depth ------------------------------------------------------------


@dataclass(frozen=True)
class DepthFeature:
    """A depth map as the dense feature: depth and its gradient at the pixels used.

    Attributes:
        x, y: (H', W') normalised coordinates of the sampled pixels.
        Z: (H', W') depth (m) (smoothed as the settings ask).
        Zx, Zy: (H', W') ``dZ/dx``, ``dZ/dy`` in normalised coordinates (m per unit).
        usable: (H', W') pixels with a valid depth and a gradient (no discontinuity).
    """

    x: FloatArray
    y: FloatArray
    Z: FloatArray
    Zx: FloatArray
    Zy: FloatArray
    usable: NDArray[np.bool_]


def depth_feature(
    depth_m: FloatArray,
    intrinsics: CameraIntrinsics,
    stride: int = 4,
    smoothing_px: float = 4.0,
    max_jump: float = float("inf"),
) -> DepthFeature:
    """Sample a depth map as the dense feature of Teulière & Marchand's law.

    Invalid pixels (0, NaN, out of range) are filled from their valid neighbours only for
    the blur; they stay unusable. The gradient is the central difference of the (blurred)
    depth in pixels, times ``fx`` (``fy``) for normalised coordinates. A pixel is usable when
    it and its 3x3 neighbours are valid and the neighbourhood spans at most ``max_jump``.

    Args:
        depth_m: (H, W) depth (m), 0 where invalid.
        intrinsics: the camera's.
        stride: keep every ``stride``-th pixel in each direction (after the gradient).
        smoothing_px: Gaussian standard deviation (pixels); 0 for none.
        max_jump: (m) neighbourhood depth span above which a pixel is a discontinuity.
    """
    from scipy import ndimage

    from geoservo.camera_model import valid_mask

    d = np.asarray(depth_m, dtype=np.float64)
    if d.shape != intrinsics.shape:
        raise ValueError(f"depth image shape {d.shape} does not match the intrinsics {intrinsics.shape}")
    valid = valid_mask(d, intrinsics)
    z = np.where(valid, d, 0.0)
    if smoothing_px > 0:
        w = ndimage.gaussian_filter(valid.astype(np.float64), smoothing_px)
        with np.errstate(invalid="ignore", divide="ignore"):
            zs = ndimage.gaussian_filter(z, smoothing_px) / w
        zs = np.where(valid, zs, 0.0)
    else:
        zs = z
    gv, gu = np.gradient(zs)
    usable = ndimage.minimum_filter(valid, size=3)
    if np.isfinite(max_jump):
        hi = ndimage.maximum_filter(np.where(valid, d, -np.inf), size=3)
        lo = ndimage.minimum_filter(np.where(valid, d, np.inf), size=3)
        usable &= hi - lo <= max_jump
        if smoothing_px > 0:  # the blur spreads a discontinuity over ~2 sigma: keep clear of it
            r = int(np.ceil(2 * smoothing_px))
            usable &= ndimage.minimum_filter(usable, size=2 * r + 1)
    H, W = d.shape
    v, u = np.mgrid[0:H:stride, 0:W:stride].astype(np.float64)
    s = (slice(0, H, stride), slice(0, W, stride))
    return DepthFeature(
        x=(u - intrinsics.cx) / intrinsics.fx,
        y=(v - intrinsics.cy) / intrinsics.fy,
        Z=zs[s],
        Zx=intrinsics.fx * gu[s],
        Zy=intrinsics.fy * gv[s],
        usable=usable[s],
    )


def depth_interaction(
    x: FloatArray, y: FloatArray, Z: FloatArray, Zx: FloatArray, Zy: FloatArray
) -> FloatArray:
    """(N, 6) interaction rows ``L_Z`` of the depth feature (module docstring), one per pixel.

    All arguments (N,): normalised coordinates, depth (m) and its normalised-coordinate gradient.
    """
    x, y, Z, Zx, Zy = (np.asarray(a, dtype=np.float64).reshape(-1) for a in (x, y, Z, Zx, Zy))
    inv = 1.0 / Z
    return np.stack(
        [
            Zx * inv,
            Zy * inv,
            -(Z + x * Zx + y * Zy) * inv,
            -y * Z - x * y * Zx - (1 + y * y) * Zy,
            x * Z + (1 + x * x) * Zx + x * y * Zy,
            x * Zy - y * Zx,
        ],
        axis=1,
    )


@dataclass(frozen=True)
class DenseStep:
    """One dense-depth law evaluation.

    Attributes:
        twist: (6,) camera body twist (m/s, rad/s).
        residual_rms: RMS of ``Z - Z*`` over the pixels used (m).
        pixels: how many pixels were used.
    """

    twist: FloatArray
    residual_rms: float
    pixels: int


def dense_depth_twist(
    current: DepthFeature,
    desired: DepthFeature,
    gain: float,
    interaction: str = "current",
    min_pixels: int = 50,
) -> DenseStep:
    """``v_c = -lambda L^+ (Z - Z*)`` over the pixels usable in both maps.

    With fewer than ``min_pixels`` common pixels the twist is zero (nothing to servo on).
    """
    both = current.usable & desired.usable
    n = int(both.sum())
    if n < min_pixels:
        return DenseStep(np.zeros(6), float("nan"), n)
    e = current.Z[both] - desired.Z[both]
    x, y = current.x[both], current.y[both]
    Lc = Ld = None
    if interaction in ("current", "mean"):
        Lc = depth_interaction(x, y, current.Z[both], current.Zx[both], current.Zy[both])
    if interaction in ("desired", "mean"):
        Ld = depth_interaction(x, y, desired.Z[both], desired.Zx[both], desired.Zy[both])
    L = combine_interaction(
        Lc if Lc is not None else np.zeros((n, 6)), Ld if Ld is not None else np.zeros((n, 6)), interaction
    )
    twist, *_ = np.linalg.lstsq(L, e, rcond=None)
    return DenseStep(np.asarray(-gain * twist, dtype=np.float64), float(np.sqrt(np.mean(e * e))), n)


__all__ = [
    "CLASSICAL_MODES",
    "ClassicalSettings",
    "DenseStep",
    "DepthFeature",
    "camera_to_flange_twist",
    "classical_settings",
    "combine_interaction",
    "dense_depth_twist",
    "depth_feature",
    "depth_interaction",
    "ibvs_twist",
    "normalized_points",
    "pbvs_error",
    "pbvs_twist",
    "point_interaction",
]
