"""Pinhole depth-camera model: intrinsics, the z16 depth codec, back-projection.

Conventions (OpenCV / RealSense optical frame): ``x`` right, ``y`` down,
``z`` along the optical axis, pixel ``(u, v)`` = (column, row) with the
centre of the top-left pixel at ``(0, 0)``. A depth image holds the ``z``
coordinate of the surface seen at each pixel, in metres; ``0`` marks an
invalid pixel (no reading), as the RealSense SDK does.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from geoservo._types import FloatArray

#: RealSense z16 value for a saturated / unreadable pixel.
Z16_SATURATED = 65535


@dataclass(frozen=True)
class CameraIntrinsics:
    """Pinhole intrinsics of a depth camera.

    Attributes:
        width: image width in pixels.
        height: image height in pixels.
        fx: focal length along ``u`` (pixels).
        fy: focal length along ``v`` (pixels).
        cx: principal point ``u`` (pixels).
        cy: principal point ``v`` (pixels).
        min_range: nearest valid depth (m).
        max_range: farthest valid depth (m).
    """

    width: int = 640
    height: int = 480
    fx: float = 385.0
    fy: float = 385.0
    cx: float = 319.5
    cy: float = 239.5
    min_range: float = 0.1
    max_range: float = 4.0

    def __post_init__(self) -> None:
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"camera.width/height must be positive, got {self.width}x{self.height}")
        if not (self.fx > 0 and self.fy > 0):
            raise ValueError(f"camera.fx/fy must be positive, got fx={self.fx}, fy={self.fy}")
        if not (0 <= self.min_range < self.max_range):
            raise ValueError(
                "camera.min_range must be >= 0 and below camera.max_range, got "
                f"{self.min_range} and {self.max_range}"
            )

    @property
    def shape(self) -> tuple[int, int]:
        """Image shape ``(height, width)``."""
        return (self.height, self.width)

    @property
    def fovy_deg(self) -> float:
        """Vertical field of view in degrees."""
        return float(np.degrees(2.0 * np.arctan(0.5 * self.height / self.fy)))

    def matrix(self) -> FloatArray:
        """The 3x3 intrinsic matrix ``K``."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def scaled(self, factor: float) -> CameraIntrinsics:
        """Intrinsics of the image resized by ``factor`` (e.g. 0.125 for 640 -> 80)."""
        return self.resized(round(self.width * factor), round(self.height * factor))

    def resized(self, w: int, h: int) -> CameraIntrinsics:
        """Intrinsics of the image resampled to ``w x h`` pixels (pixel centres kept)."""
        sx = w / self.width
        sy = h / self.height
        return CameraIntrinsics(
            width=w,
            height=h,
            fx=self.fx * sx,
            fy=self.fy * sy,
            cx=(self.cx + 0.5) * sx - 0.5,
            cy=(self.cy + 0.5) * sy - 0.5,
            min_range=self.min_range,
            max_range=self.max_range,
        )


def valid_mask(depth_m: FloatArray, intrinsics: CameraIntrinsics) -> NDArray[np.bool_]:
    """Pixels whose depth is a finite reading inside the camera's range."""
    d = np.asarray(depth_m, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        return np.isfinite(d) & (d >= intrinsics.min_range) & (d <= intrinsics.max_range)


def depth_to_metres(depth: NDArray[np.generic], depth_scale: float = 0.001) -> FloatArray:
    """Convert a depth image to float metres with invalid pixels set to 0.

    A ``uint16`` image is RealSense z16: ``value * depth_scale`` metres, with 0
    (no reading) and 65535 (saturated) invalid. A float image is taken as
    metres already; NaN and negative values become 0.
    """
    arr = np.asarray(depth)
    if arr.ndim != 2:
        raise ValueError(f"depth image must be 2-D (H, W), got shape {arr.shape}")
    if arr.dtype == np.uint16:
        out = arr.astype(np.float64) * depth_scale
        out[(arr == 0) | (arr == Z16_SATURATED)] = 0.0
        return out
    if np.issubdtype(arr.dtype, np.integer):
        raise ValueError(
            f"depth image of integer type {arr.dtype} is not supported: pass uint16 "
            "(RealSense z16, millimetres) or float metres"
        )
    out = arr.astype(np.float64, copy=True)
    out[~np.isfinite(out) | (out < 0)] = 0.0
    return out


def depth_to_z16(depth_m: object, depth_scale: float = 0.001) -> NDArray[np.uint16]:
    """Float metres to RealSense z16 units of ``depth_scale`` m: the inverse of :func:`depth_to_metres`.

    Invalid readings (0, negative, NaN, inf) become 0. A valid depth rounds to at least
    1 unit (so a valid reading stays valid, however near) and at most 65534 (65535 is
    reserved for saturated).

    Raises:
        ValueError: ``depth_scale`` is not a positive finite number.
    """
    if not (np.isfinite(depth_scale) and depth_scale > 0):
        raise ValueError(f"depth_scale must be a positive number of metres per unit, got {depth_scale}")
    d = np.asarray(depth_m, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        valid = np.isfinite(d) & (d > 0)
    units = np.clip(np.rint(np.where(valid, d, 0.0) / depth_scale), 1, Z16_SATURATED - 1)
    return np.where(valid, units, 0).astype(np.uint16)


def back_project(depth_m: FloatArray, intrinsics: CameraIntrinsics) -> tuple[FloatArray, NDArray[np.bool_]]:
    """Back-project a depth image to camera-frame 3-D points.

    Returns:
        points: (H, W, 3) camera-frame points in metres (zeros where invalid).
        valid: (H, W) mask of valid pixels.
    """
    d = np.asarray(depth_m, dtype=np.float64)
    if d.shape != intrinsics.shape:
        raise ValueError(f"depth image shape {d.shape} does not match the intrinsics {intrinsics.shape}")
    valid = valid_mask(d, intrinsics)
    z = np.where(valid, d, 0.0)
    v, u = np.mgrid[0 : intrinsics.height, 0 : intrinsics.width].astype(np.float64)
    x = (u - intrinsics.cx) / intrinsics.fx * z
    y = (v - intrinsics.cy) / intrinsics.fy * z
    return np.stack([x, y, z], axis=-1), valid


def back_project_pixels(
    rows: FloatArray, cols: FloatArray, z: FloatArray, intrinsics: CameraIntrinsics
) -> FloatArray:
    """(N, 3) camera-frame points of fractional pixels ``(rows, cols)`` (= ``(v, u)``) at depths ``z`` (m)."""
    i = intrinsics
    return np.stack([(cols - i.cx) / i.fx * z, (rows - i.cy) / i.fy * z, z], axis=1)


def project(points_cam: FloatArray, intrinsics: CameraIntrinsics) -> FloatArray:
    """Project camera-frame points (N, 3) to pixels (N, 2) as (u, v)."""
    p = np.asarray(points_cam, dtype=np.float64).reshape(-1, 3)
    z = p[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = intrinsics.fx * p[:, 0] / z + intrinsics.cx
        v = intrinsics.fy * p[:, 1] / z + intrinsics.cy
    return np.stack([u, v], axis=-1)


def in_view(points_cam: FloatArray, intrinsics: CameraIntrinsics, margin: float = 0.0) -> NDArray[np.bool_]:
    """(N,) which camera-frame points (N, 3) the camera sees: in range along ``z`` and
    projecting inside the image, grown by ``margin`` px on every side (``-0.5``: the pixel
    centres' span; ``0.5``: the pixels' outer edges)."""
    p = np.asarray(points_cam, dtype=np.float64).reshape(-1, 3)
    uv = project(p, intrinsics)
    z = p[:, 2]
    lo, hi_u, hi_v = -margin, intrinsics.width - 1 + margin, intrinsics.height - 1 + margin
    with np.errstate(invalid="ignore"):
        return (
            (z > intrinsics.min_range)
            & (z < intrinsics.max_range)
            & (uv[:, 0] >= lo)
            & (uv[:, 0] <= hi_u)
            & (uv[:, 1] >= lo)
            & (uv[:, 1] <= hi_v)
        )


def warp_depth(depth_m: FloatArray, intrinsics: CameraIntrinsics, T_cam_moved: FloatArray) -> FloatArray:
    """The depth image a camera moved by ``T_cam_moved`` would see of the same surfaces.

    Every valid pixel is back-projected, expressed in the moved camera frame
    (``x' = T_cam_moved^-1 x``; ``T_cam_moved`` is the moved camera's pose in the original
    camera frame, 4x4) and forward-projected to the nearest pixel with a z-buffer (the
    nearest surface wins). Pixels that nothing lands on read 0, as a RealSense reports
    them: what the original view did not see (outside its image, behind a discontinuity,
    saturated or invalid pixels) stays unseen. A test harness for known camera motions on
    real frames.

    Args:
        depth_m: (H, W) depth in metres, 0 / NaN invalid.
        intrinsics: the camera's intrinsics.
        T_cam_moved: (4, 4) pose of the moved camera in the original camera frame.

    Returns:
        (H, W) float metres, 0 where nothing lands.
    """
    pts, valid = back_project(depth_m, intrinsics)
    X = pts[valid]
    T = np.asarray(T_cam_moved, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError(f"T_cam_moved must be a finite 4x4 pose, got shape {T.shape}")
    R, t = T[:3, :3], T[:3, 3]
    Y = (X - t) @ R  # R^T (x - t), row-wise
    front = Y[:, 2] > 1e-9
    Y = Y[front]
    uv = np.rint(project(Y, intrinsics)).astype(np.int64)
    H, W = intrinsics.shape
    ok = (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H)
    out = np.full(H * W, np.inf)
    np.minimum.at(out, uv[ok, 1] * W + uv[ok, 0], Y[ok, 2])
    out[~np.isfinite(out)] = 0.0
    return out.reshape(H, W)
