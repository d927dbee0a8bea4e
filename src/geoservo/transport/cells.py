"""Pure helpers on the working cell grid: interpolation, splatting, projection, windows.

Cells are addressed by fractional ``(row, col)``: cell ``(i, j)`` is centred at ``(i, j)``
(the working grid's pinhole model treats cell centres as pixels).
"""

from __future__ import annotations

import numpy as np

from geoservo._types import FloatArray
from geoservo.camera_model import CameraIntrinsics, project


def bilinear(img: FloatArray, r: FloatArray, c: FloatArray) -> FloatArray:
    """``img`` (H, W) or a stack (K, H, W) at fractional cells ``(r, c)`` (n,), clamped to the
    grid: (n,) or (K, n). A stack shares one set of weights (one pass for K tables)."""
    H, W = img.shape[-2:]
    r = np.clip(r, 0.0, H - 1.0)
    c = np.clip(c, 0.0, W - 1.0)
    r0 = np.minimum(np.floor(r).astype(np.intp), H - 2 if H > 1 else 0)
    c0 = np.minimum(np.floor(c).astype(np.intp), W - 2 if W > 1 else 0)
    fr = r - r0
    fc = c - c0
    r1 = np.minimum(r0 + 1, H - 1)
    c1 = np.minimum(c0 + 1, W - 1)
    return np.asarray(
        (1 - fr) * (1 - fc) * img[..., r0, c0]
        + (1 - fr) * fc * img[..., r0, c1]
        + fr * (1 - fc) * img[..., r1, c0]
        + fr * fc * img[..., r1, c1],
        dtype=np.float64,
    )


def splat(r: FloatArray, c: FloatArray, w: FloatArray, shape: tuple[int, int]) -> FloatArray:
    """Masses ``w`` at fractional cells ``(r, c)`` spread bilinearly onto an ``shape`` grid."""
    H, W = shape
    out = np.zeros(H * W)
    r = np.clip(r, 0.0, H - 1.0)
    c = np.clip(c, 0.0, W - 1.0)
    r0 = np.minimum(np.floor(r).astype(np.intp), H - 2)
    c0 = np.minimum(np.floor(c).astype(np.intp), W - 2)
    fr = r - r0
    fc = c - c0
    for dr, dc, wt in (
        (0, 0, (1 - fr) * (1 - fc)), (0, 1, (1 - fr) * fc), (1, 0, fr * (1 - fc)), (1, 1, fr * fc),
    ):  # fmt: skip
        out += np.bincount((r0 + dr) * W + c0 + dc, weights=w * wt, minlength=H * W)
    return out.reshape(H, W)


def project_cells(intr: CameraIntrinsics, P: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Fractional (row, col) of camera-frame points (NaN behind the camera)."""
    uv = project(P, intr)
    bad = ~(P[:, 2] > 1e-9)
    uv[bad] = np.nan
    return uv[:, 1], uv[:, 0]


def inside_fraction(r: FloatArray, c: FloatArray, shape: tuple[int, int], margin: float) -> FloatArray:
    """Fraction of a unit cell at ``(r, c)`` inside the grid shrunk by ``margin`` cells."""
    H, W = shape
    with np.errstate(invalid="ignore"):
        f = np.clip(r + 1.0 - margin, 0, 1) * np.clip(H - margin - r, 0, 1)
        f = f * np.clip(c + 1.0 - margin, 0, 1) * np.clip(W - margin - c, 0, 1)
    return np.nan_to_num(f, nan=0.0)


def band_fraction(z: FloatArray, band: tuple[float, float], soft: float) -> FloatArray:
    """Soft (width ``soft`` m) indicator of depths ``z`` inside ``band`` = (near, far) m."""
    lo, hi = band
    with np.errstate(invalid="ignore"):
        f = np.clip((z - lo) / soft + 0.5, 0, 1) * np.clip((hi - z) / soft + 0.5, 0, 1)
    return np.nan_to_num(f, nan=0.0)
