"""Depth images as discrete measures (paper eq. (dirac-measures); docs/equations.md sections 2-3).

A depth image ``z(u, v)`` becomes a sum of Diracs ``mu = sum_i m_i delta_{x_i}``:

* ``grid`` (the paper's own form): an (H, W) histogram on the downsampled pixel grid,
  ``x_i`` the cell centre, ``m_i`` its mass;
* ``cloud``: the valid cells back-projected through the (scaled) intrinsics to camera-frame
  3-D points ``x_i = z_i K^-1 (u_i, v_i, 1)`` (the centroid of the cell's valid pixels'
  back-projections) with the same masses.

Masses (``MeasureSettings.mass``): ``"depth"`` (the paper: the mass at a valid pixel is its
depth ``z``) or ``"uniform"`` (1 per valid pixel). A working cell of ``s x s`` pixels gets the
mean over the block of the pixel masses with invalid pixels counting 0::

    m_cell = (1 / s^2) sum_{valid p in cell} m(p)        (= valid fraction * mean mass)

so a cell half covered by the feature carries half the mass (sub-cell information is kept);
a cell whose valid fraction is below ``min_valid_fraction`` carries nothing.

Invalid pixels carry no mass, ever: 0 (no reading), NaN / inf, RealSense z16 65535
(saturated), depths outside the camera's ``[min_range, max_range]``, pixels outside the
region-of-interest depth band or outside ``roi_mask``.

Region of interest (docs/equations.md section 3: whole-image OT is biased by the surfaces cut by the image
border, whose visible part changes as the camera moves). The band is taken from the TAUGHT
target depth (:func:`auto_roi_band`) and applied to every current frame: the nearest
dominant surface of the target (the plate) is found on a 1 cm depth histogram as the first
run of occupied bins, counted from the near end, that holds at least
:data:`DOMINANT_FRACTION` of the valid pixels; its extent ``[lo, hi]`` (its 0.5 and 99.5 %
quantiles) widened by ``roi_margin`` on both sides is the band, the far edge clipped to the
middle of the gap to the next surface behind it (the wall behind the plate never enters).
Measured on the simulated reference scene (plate 0.30 m ahead, wall 0.5 m behind it): the
band is [0.20, 0.40] m with the default margin (0.1 m: ample for motions of a few cm and
degrees, far from the wall); with the whole image instead (wall included, cut by the
image border) one solve makes a 2 cm / 3 deg error worse, not better (see
:mod:`geoservo.transport.image_error`). On the real reference frames the taught plate is
at 0.87-0.95 m (band [0.77, 0.97] m) while the initial views see only 1.5-4 m: those
frames have no mass in the band (:class:`EmptyMeasureError`) until the camera comes near.
"""

from __future__ import annotations

import functools
import logging
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from geoservo._types import FloatArray
from geoservo.camera_model import CameraIntrinsics, depth_to_metres, valid_mask

BoolArray = NDArray[np.bool_]

log = logging.getLogger(__name__)

MeasureKind = Literal["grid", "cloud"]
MassKind = Literal["depth", "uniform"]

#: width of the depth-histogram bins used to find the target's surfaces (m)
HISTOGRAM_BIN = 0.01
#: a surface (run of occupied bins) is dominant when it holds this fraction of valid pixels
DOMINANT_FRACTION = 0.10
#: a histogram bin is occupied when it holds this fraction of the valid pixels
OCCUPIED_FRACTION = 5e-4


class EmptyMeasureError(ValueError):
    """A depth image has no mass inside the region of interest (nothing to transport)."""


@dataclass(frozen=True)
class MeasureSettings:
    """How a depth image becomes a measure.

    Attributes:
        kind: ``"grid"`` (pixel-grid histogram, separable-kernel solver; the paper's form and
            the default) or ``"cloud"`` (camera-frame 3-D points, dense solver). The
            README's "The image term" section compares the two.
        resolution: working (rows, cols); must divide the image size. Default (30, 40):
            16 x 16 pixel blocks of a 480 x 640 image (the README compares it with (60, 80)).
        mass: ``"depth"`` (the paper: mass = depth) or ``"uniform"`` (mass = 1 per pixel).
        roi_band: (near, far) depth band in metres, or None to take it from the taught
            target (:func:`auto_roi_band`).
        roi_margin: metres added on both sides of the target's nearest dominant surface
            for the automatic band.
        roi_mask: optional full-resolution (H, W) boolean mask of the pixels that may carry
            mass (e.g. drawn around the feature in the taught image), applied on top of the
            band, to the target and to every current frame.
        min_valid_fraction: a working cell carries mass only if at least this fraction of
            its pixels is valid (inside range, band and mask).
    """

    kind: MeasureKind = "grid"
    resolution: tuple[int, int] = (30, 40)
    mass: MassKind = "depth"
    roi_band: tuple[float, float] | None = None
    roi_margin: float = 0.10
    roi_mask: BoolArray | None = field(default=None, compare=False, repr=False)
    min_valid_fraction: float = 0.25

    def __post_init__(self) -> None:
        if self.kind not in ("grid", "cloud"):
            raise ValueError(f"measure kind must be 'grid' or 'cloud', got {self.kind!r}")
        if self.mass not in ("depth", "uniform"):
            raise ValueError(f"measure mass must be 'depth' or 'uniform', got {self.mass!r}")
        res = tuple(int(r) for r in self.resolution)
        if len(res) != 2 or min(res) < 2:
            raise ValueError(f"measure resolution must be (rows, cols) with both >= 2, got {self.resolution}")
        object.__setattr__(self, "resolution", res)
        if self.roi_band is not None:
            near, far = (float(v) for v in self.roi_band)
            if not (np.isfinite(near) and np.isfinite(far) and 0 <= near < far):
                raise ValueError(
                    f"roi_band must be (near, far) metres with 0 <= near < far, got {self.roi_band}"
                )
            object.__setattr__(self, "roi_band", (near, far))
        if not (np.isfinite(self.roi_margin) and self.roi_margin >= 0):
            raise ValueError(f"roi_margin must be >= 0 metres, got {self.roi_margin}")
        if not 0 < self.min_valid_fraction <= 1:
            raise ValueError(f"min_valid_fraction must be in (0, 1], got {self.min_valid_fraction}")
        if self.roi_mask is not None:
            m = np.asarray(self.roi_mask)
            if m.ndim != 2 or m.dtype != np.bool_:
                raise ValueError(f"roi_mask must be a 2-D boolean array (H, W), got {m.dtype} {m.shape}")
            m = m.copy()
            m.setflags(write=False)
            object.__setattr__(self, "roi_mask", m)


@dataclass(frozen=True, eq=False)
class DepthMeasure:
    """A depth image as a measure at the working resolution.

    Attributes:
        mass: (H, W) cell masses (0 = no mass), unnormalised (metres for ``"depth"`` mass,
            valid fraction for ``"uniform"``).
        depth: (H, W) mean depth of each cell's valid pixels (0 where the cell has no mass).
        points: (n, 3) camera-frame points of the cells with mass (centroid of the cell's
            valid pixels' back-projections), row-major cell order.
        weights: (n,) their masses (``mass[cells[:, 0], cells[:, 1]]``).
        cells: (n, 2) integer (row, col) of those cells.
        intrinsics: the pinhole model of the working grid (cell centres as pixels).
        band: the (near, far) depth band applied.
    """

    mass: FloatArray
    depth: FloatArray
    points: FloatArray
    weights: FloatArray
    cells: NDArray[np.intp]
    intrinsics: CameraIntrinsics
    band: tuple[float, float]

    @property
    def total_mass(self) -> float:
        return float(self.mass.sum())


def depth_in_metres(depth: object, intrinsics: CameraIntrinsics, depth_scale: float = 0.001) -> FloatArray:
    """A depth image as float metres, invalid pixels 0, checked against the intrinsics.

    ``uint16`` is RealSense z16 (``value * depth_scale`` metres; 0 and 65535 invalid); float
    images are metres (NaN, inf, negative -> 0). Depths outside the camera's range -> 0.

    Raises:
        ValueError: wrong ndim, unsupported dtype, or a size that does not match the
            intrinsics.
    """
    out = depth_to_metres(_checked_image(depth, intrinsics), depth_scale)  # the one z16 decoder
    with np.errstate(invalid="ignore"):
        inside = (out >= intrinsics.min_range) & (out <= intrinsics.max_range)
    out[~inside] = 0.0
    return out


def _checked_image(depth: object, intrinsics: CameraIntrinsics) -> NDArray[np.generic]:
    """The depth image as an array, after the ndim / dtype / size checks."""
    arr = np.asarray(depth)
    if arr.ndim != 2:
        raise ValueError(f"depth image must be 2-D (H, W), got shape {arr.shape}; pass one frame at a time")
    if arr.dtype == np.bool_ or not (arr.dtype == np.uint16 or np.issubdtype(arr.dtype, np.floating)):
        raise ValueError(
            f"depth image dtype {arr.dtype} is not supported: pass uint16 (RealSense z16, "
            "millimetres) or float metres"
        )
    if arr.shape != intrinsics.shape:
        raise ValueError(
            f"depth image shape {arr.shape} does not match the camera intrinsics "
            f"{intrinsics.shape} (height, width); pass the intrinsics of the camera that took it"
        )
    return arr


def _check_mask(settings: MeasureSettings, intrinsics: CameraIntrinsics) -> BoolArray | None:
    m = settings.roi_mask
    if m is not None and m.shape != intrinsics.shape:
        raise ValueError(
            f"roi_mask shape {m.shape} does not match the image {intrinsics.shape}; draw the "
            "mask on a full-resolution frame"
        )
    return m


def auto_roi_band(
    target_depth_m: FloatArray,
    intrinsics: CameraIntrinsics,
    margin: float = 0.10,
    roi_mask: BoolArray | None = None,
) -> tuple[float, float]:
    """Depth band around the nearest dominant surface of the taught target (module docstring).

    Raises:
        EmptyMeasureError: the target has no valid depth (inside ``roi_mask``).
    """
    d = np.asarray(target_depth_m, dtype=np.float64)
    ok = valid_mask(d, intrinsics)
    if roi_mask is not None:
        ok &= roi_mask
    z = d[ok]
    if z.size == 0:
        raise EmptyMeasureError(
            "no valid depth inside the region of interest of the target image: every pixel "
            "is 0, NaN, saturated or out of the camera's range (or outside roi_mask); "
            "record the target again with the feature in view"
        )
    lo_edge = np.floor(z.min() / HISTOGRAM_BIN) * HISTOGRAM_BIN
    n_bins = max(1, int(np.ceil((z.max() - lo_edge) / HISTOGRAM_BIN)) + 1)
    idx = np.minimum(((z - lo_edge) / HISTOGRAM_BIN).astype(np.intp), n_bins - 1)
    counts = np.bincount(idx, minlength=n_bins)
    occupied = counts >= max(1.0, OCCUPIED_FRACTION * z.size)
    # runs of occupied bins
    runs: list[tuple[int, int]] = []
    start = None
    for i, occ in enumerate(occupied):
        if occ and start is None:
            start = i
        elif not occ and start is not None:
            runs.append((start, i))
            start = None
    if start is not None:
        runs.append((start, n_bins))
    chosen = None
    for k, (a, b) in enumerate(runs):
        if counts[a:b].sum() >= DOMINANT_FRACTION * z.size:
            chosen = k
            break
    if chosen is None:  # no dominant surface: the most populated run
        chosen = int(np.argmax([counts[a:b].sum() for a, b in runs]))
    a, b = runs[chosen]
    in_run = (idx >= a) & (idx < b)
    surf = z[in_run]
    lo, hi = (float(v) for v in np.quantile(surf, [0.005, 0.995]))
    near = max(intrinsics.min_range, lo - margin)
    far = hi + margin
    if chosen + 1 < len(runs):
        next_start = lo_edge + runs[chosen + 1][0] * HISTOGRAM_BIN
        behind = z[z >= next_start]
        if behind.size:
            far = min(far, 0.5 * (hi + float(behind.min())))
    far = min(far, intrinsics.max_range)
    log.debug("auto ROI band [%.3f, %.3f] m (surface %.3f-%.3f m)", near, far, lo, hi)
    return (near, far)


def roi_pixels(
    depth_m: NDArray[np.floating],
    intrinsics: CameraIntrinsics,
    band: tuple[float, float],
    roi_mask: BoolArray | None = None,
) -> BoolArray:
    """Full-resolution mask of the pixels that may carry mass: valid, in band, in mask.

    The band is clipped to the camera's range, so one comparison each side also
    rejects invalid readings (NaN compares false, 0 is below ``min_range``).
    """
    near = max(band[0], intrinsics.min_range, 1e-6)  # a 0 (no reading) never counts
    far = min(band[1], intrinsics.max_range)
    with np.errstate(invalid="ignore"):
        ok = (depth_m >= near) & (depth_m <= far)
    if roi_mask is not None:
        ok &= roi_mask
    return ok


def cell_intrinsics(intrinsics: CameraIntrinsics, resolution: tuple[int, int]) -> CameraIntrinsics:
    """Pinhole model of the (rows, cols) working grid (cell centres as pixels)."""
    rows, cols = resolution
    return intrinsics.resized(cols, rows)


@functools.lru_cache(maxsize=8)
def _normalised_axes(intrinsics: CameraIntrinsics) -> tuple[FloatArray, FloatArray]:
    """``(u - cx) / fx`` over the columns and ``(v - cy) / fy`` over the rows (cached)."""
    H, W = intrinsics.shape
    xn = (np.arange(W, dtype=np.float64) - intrinsics.cx) / intrinsics.fx
    yn = (np.arange(H, dtype=np.float64) - intrinsics.cy) / intrinsics.fy
    xn.setflags(write=False)
    yn.setflags(write=False)
    return xn, yn


def depth_measure(
    depth: object,
    intrinsics: CameraIntrinsics,
    settings: MeasureSettings,
    band: tuple[float, float],
) -> DepthMeasure:
    """The measure of one depth image inside ``band`` (and ``settings.roi_mask``).

    Raises:
        ValueError: bad image (ndim, dtype, size vs intrinsics), a resolution that does not
            divide the image size.
        EmptyMeasureError: no mass inside the region of interest.
    """
    arr = _checked_image(depth, intrinsics)
    rows, cols = settings.resolution
    H, W = intrinsics.shape
    if H % rows or W % cols:
        raise ValueError(
            f"measure resolution {settings.resolution} must divide the image size {(H, W)}; "
            "pick e.g. (60, 80) or (120, 160) for 480 x 640"
        )
    by, bx = H // rows, W // cols
    # float32 over the full-resolution image (sums of at most a block are exact enough),
    # float64 from the block sums on
    # invalid readings need no separate pass: the band (clipped to the camera's range) rejects
    # 0, NaN, inf, negative and saturated values (65535 * 1 mm = 65.5 m) alike
    d32 = arr.astype(np.float32)
    if arr.dtype == np.uint16:
        d32 *= np.float32(0.001)
    ok = roi_pixels(d32, intrinsics, band, _check_mask(settings, intrinsics))
    z = d32 * ok
    n_pix = float(by * bx)
    # Separable block sums, one pass over the image: the back-projected x = xn(u) z and
    # y = yn(v) z sums factor into column / row weights of the partial sums.
    xn, yn = _normalised_axes(intrinsics)
    z_rows = z.reshape(rows, by, W).sum(axis=1)  # (rows, W): summed over a block's rows
    zy_rows = (z * yn.astype(np.float32)[:, None]).reshape(rows, by, W).sum(axis=1)
    ok_rows = ok.reshape(rows, by, W).sum(axis=1, dtype=np.int32)
    count = ok_rows.reshape(rows, cols, bx).sum(axis=2).astype(np.float64)
    zsum = z_rows.reshape(rows, cols, bx).sum(axis=2, dtype=np.float64)
    xs = (z_rows * xn.astype(np.float32)).reshape(rows, cols, bx).sum(axis=2, dtype=np.float64)
    ys = zy_rows.reshape(rows, cols, bx).sum(axis=2, dtype=np.float64)
    frac = count / n_pix
    keep = (frac >= settings.min_valid_fraction) & (count > 0)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean_z = np.where(keep, zsum / np.maximum(count, 1.0), 0.0)
    mass = np.where(keep, zsum / n_pix if settings.mass == "depth" else frac, 0.0)
    if not mass.sum() > 0:
        raise EmptyMeasureError(
            f"no valid depth inside the region of interest (band {band[0]:.3f}-{band[1]:.3f} m"
            f"{', roi_mask' if settings.roi_mask is not None else ''}): every pixel is 0, NaN, "
            "saturated, out of range or outside the band; bring the feature into view, or "
            "widen roi_band / roi_margin"
        )
    # centroid of the back-projected valid pixels of each cell
    r_idx, c_idx = np.nonzero(keep)
    cnt = count[r_idx, c_idx]
    pts = np.stack([xs[r_idx, c_idx] / cnt, ys[r_idx, c_idx] / cnt, zsum[r_idx, c_idx] / cnt], 1)
    return DepthMeasure(
        mass=mass,
        depth=mean_z,
        points=pts,
        weights=mass[r_idx, c_idx],
        cells=np.stack([r_idx, c_idx], axis=1),
        intrinsics=cell_intrinsics(intrinsics, (rows, cols)),
        band=band,
    )
