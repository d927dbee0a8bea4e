"""The four corners of the square hole, found in a depth image (IBVS's features).

Pure numpy / scipy, no OpenCV. The square-hole feature (:mod:`geoservo.sim.scene`) is a
plate seen at some depth with a square through-hole; whatever lies behind the hole (the
backing wall, a far room, or no reading at all) is farther than the plate or invalid.

1. **Surfaces.** Valid pixels are joined to their 4-neighbours unless their depths differ
   by more than ``max_step`` (m, plus ``relative_step`` of the depth), in which case both
   are cut out: the connected surfaces of the image.
2. **Hole.** For each of the largest surfaces (the plate candidates), the regions it
   encloses (``binary_fill_holes``: regions touching the image border are not enclosed)
   are candidate holes; the largest whose valid pixels lie behind that surface wins.
   With a ``prior`` quadrilateral (tracking), only a window around it is searched and the
   candidates are what is not that surface inside the prior grown by ``prior_margin`` px.
3. **Edges.** The edge pixels are the hole's pixels with a 4-neighbour on the plate and the
   plate's with a 4-neighbour in the hole (the boundary lies half-way between them).
4. **Quadrilateral.** An initial quadrilateral (the prior, or the convex hull's
   farthest pair and the two points farthest from that diagonal) is refined by
   assigning each edge pixel to its nearest side, a total-least-squares line per side
   (pixels beyond ``inlier_px`` of the previous line are left out) and intersecting
   adjacent lines, three times.
5. **Depths.** ``1/Z`` of a plane is affine in the normalised image coordinates; it is fitted
   on the plate pixels in a ring around the hole and evaluated at the corners: the
   corners' depths on the plate.

Corners come counter-clockwise in the image as displayed (``u`` right, ``v`` down),
starting from the one nearest the top-left; :func:`match_order` gives the cyclic shift that best
matches a reference set (the previous frame's, or a prediction).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from geoservo._types import FloatArray
from geoservo.camera_model import CameraIntrinsics, valid_mask

log = logging.getLogger(__name__)


class CornersNotFoundError(ValueError):
    """No square hole could be found in the depth image (the message says why)."""


@dataclass(frozen=True)
class CornerSettings:
    """Detector thresholds.

    Attributes:
        max_step: (m) largest depth step between 4-neighbours on one surface.
        relative_step: the same, as a fraction of the depth (added to ``max_step``).
        min_hole_px: smallest hole area (pixels).
        candidates: how many of the largest surfaces are tried as the plate.
        prior_margin: (px) a prior quadrilateral is grown by this much to bound the hole.
        inlier_px: (px) edge pixels farther than this from a side's line are left out of its fit.
        ring_px: (px) width of the plate ring whose depths give the corners' depths.
    """

    max_step: float = 0.01
    relative_step: float = 0.01
    min_hole_px: int = 100
    candidates: int = 4
    prior_margin: float = 40.0
    inlier_px: float = 4.0
    ring_px: int = 12

    def __post_init__(self) -> None:
        if not (self.max_step > 0 and self.relative_step >= 0 and self.min_hole_px > 0):
            raise ValueError("corner detector: max_step and min_hole_px must be positive, relative_step >= 0")
        if not (self.candidates >= 1 and self.prior_margin >= 0 and self.inlier_px > 0 and self.ring_px >= 1):
            raise ValueError("corner detector: candidates, inlier_px, ring_px >= 1 and prior_margin >= 0")


@dataclass(frozen=True)
class HoleCorners:
    """The four corners of the hole in one depth image.

    Attributes:
        pixels: (4, 2) corner pixels ``(u, v)``, fractional, in order (module docstring).
        depth: (4,) depth of the plate at each corner (m), from the plate-ring plane fit.
        edge_pixels: how many edge pixels the sides were fitted on.
        rms_px: RMS distance of those pixels to their side's line (px).
    """

    pixels: FloatArray
    depth: FloatArray
    edge_pixels: int
    rms_px: float


def _surfaces(
    depth: FloatArray, valid: NDArray[np.bool_], s: CornerSettings
) -> tuple[NDArray[np.int64], int]:
    """Connected surfaces: labels (H, W) 1..n by decreasing size, 0 for invalid pixels.

    Both pixels of a depth step larger than the tolerance are cut out (a one-pixel seam on
    either side of every discontinuity, so a boundary stays centred), then the rest is
    labelled 4-connected.
    """
    from scipy import ndimage

    keep = valid.copy()
    for axis in (0, 1):
        a = np.take(depth, range(depth.shape[axis] - 1), axis=axis)
        b = np.take(depth, range(1, depth.shape[axis]), axis=axis)
        va = np.take(valid, range(depth.shape[axis] - 1), axis=axis)
        vb = np.take(valid, range(1, depth.shape[axis]), axis=axis)
        step = va & vb & (np.abs(a - b) > s.max_step + s.relative_step * np.minimum(a, b))
        pad_lo = [(0, 0), (0, 0)]
        pad_hi = [(0, 0), (0, 0)]
        pad_lo[axis], pad_hi[axis] = (0, 1), (1, 0)
        keep &= ~np.pad(step, pad_lo) & ~np.pad(step, pad_hi)
    lab, n = ndimage.label(keep)
    if n == 0:
        return np.zeros(depth.shape, dtype=np.int64), 0
    counts = np.bincount(lab.reshape(-1))[1:]
    order = np.argsort(-counts, kind="stable")
    remap = np.zeros(n + 1, dtype=np.int64)
    remap[order + 1] = np.arange(1, n + 1)
    return remap[lab], int(n)


def _fill_speckle(depth: FloatArray, valid: NDArray[np.bool_]) -> tuple[FloatArray, NDArray[np.bool_]]:
    """Isolated invalid pixels (at least 5 of their 8 neighbours valid: RealSense speckle, the
    gaps a forward warp leaves) take the mean of their valid neighbours; zeros elsewhere."""
    from scipy import ndimage

    k = np.ones((3, 3))
    z = np.where(valid, depth, 0.0)
    count = ndimage.convolve(valid.astype(np.float64), k, mode="constant")
    total = ndimage.convolve(z, k, mode="constant")
    fill = ~valid & (count >= 5)
    out = z.copy()
    out[fill] = total[fill] / count[fill]
    return out, valid | fill


def _polygon_mask(poly: FloatArray, shape: tuple[int, int]) -> NDArray[np.bool_]:
    """Pixels inside a convex polygon (u, v) (either orientation)."""
    H, W = shape
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    inside_pos = np.ones(shape, dtype=bool)
    inside_neg = np.ones(shape, dtype=bool)
    n = len(poly)
    for i in range(n):
        a, b = poly[i], poly[(i + 1) % n]
        cross = (b[0] - a[0]) * (v - a[1]) - (b[1] - a[1]) * (u - a[0])
        inside_pos &= cross >= 0
        inside_neg &= cross <= 0
    return inside_pos | inside_neg


def _grow(poly: FloatArray, margin: float) -> FloatArray:
    c = poly.mean(axis=0)
    d = poly - c
    r = np.linalg.norm(d, axis=1, keepdims=True)
    return np.asarray(c + d * (1.0 + margin / np.maximum(r, 1e-9)), dtype=np.float64)


def _initial_quad(points: FloatArray) -> FloatArray:
    """Four extreme points of a convex-ish blob: farthest pair, then farthest from its diagonal."""
    from scipy.spatial import ConvexHull

    hull = points[ConvexHull(points).vertices]
    d = np.linalg.norm(hull[:, None] - hull[None], axis=2)
    i, j = np.unravel_index(int(np.argmax(d)), d.shape)
    p, q = hull[i], hull[j]
    n = np.array([-(q - p)[1], (q - p)[0]])
    side = (hull - p) @ n
    a, b = hull[int(np.argmax(side))], hull[int(np.argmin(side))]
    return _ccw(np.array([p, a, q, b]))


def _ccw(quad: FloatArray) -> FloatArray:
    """Counter-clockwise as displayed (v down), starting nearest the top-left corner."""
    c = quad.mean(axis=0)
    ang = np.arctan2(-(quad[:, 1] - c[1]), quad[:, 0] - c[0])  # y up for the angle
    q = quad[np.argsort(ang)]
    start = int(np.argmin(q[:, 0] + q[:, 1]))
    return np.roll(q, -start, axis=0)


def _fit_line(pts: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Total least squares: (point on the line, unit normal)."""
    c = pts.mean(axis=0)
    _, _, vt = np.linalg.svd(pts - c, full_matrices=False)
    return c, vt[1]


def _intersect(l1: tuple[FloatArray, FloatArray], l2: tuple[FloatArray, FloatArray]) -> FloatArray | None:
    (c1, n1), (c2, n2) = l1, l2
    A = np.array([n1, n2])
    if abs(np.linalg.det(A)) < 1e-6:
        return None
    return np.asarray(np.linalg.solve(A, [n1 @ c1, n2 @ c2]), dtype=np.float64)


def _seg_dist(pts: FloatArray, a: FloatArray, b: FloatArray) -> FloatArray:
    ab = b - a
    t = np.clip(((pts - a) @ ab) / max(float(ab @ ab), 1e-12), 0.0, 1.0)
    return np.asarray(np.linalg.norm(pts - (a + t[:, None] * ab), axis=1), dtype=np.float64)


def _refine(edges: FloatArray, quad: FloatArray, s: CornerSettings) -> tuple[FloatArray, int, float]:
    used, rms = 0, float("nan")
    lines: list[tuple[FloatArray, FloatArray] | None] = [None] * 4
    for it in range(3):
        d = np.stack([_seg_dist(edges, quad[k], quad[(k + 1) % 4]) for k in range(4)], axis=1)
        side = np.argmin(d, axis=1)
        dist = d[np.arange(len(edges)), side]
        new_lines: list[tuple[FloatArray, FloatArray] | None] = []
        sq, cnt = 0.0, 0
        for k in range(4):
            sel = side == k
            if lines[k] is not None and it > 0:
                c, n = lines[k]  # type: ignore[misc]
                sel &= np.abs((edges - c) @ n) <= s.inlier_px
            elif it == 0:
                sel &= dist <= max(4 * s.inlier_px, 0.15 * float(np.linalg.norm(quad[(k + 1) % 4] - quad[k])))
            pts = edges[sel]
            if len(pts) < 5:
                new_lines.append(None)
                continue
            line = _fit_line(pts)
            new_lines.append(line)
            r = (pts - line[0]) @ line[1]
            sq += float(r @ r)
            cnt += len(pts)
        if any(ln is None for ln in new_lines):
            raise CornersNotFoundError("a side of the hole has fewer than 5 edge pixels")
        corners = []
        for k in range(4):
            p = _intersect(new_lines[k - 1], new_lines[k])  # type: ignore[arg-type]
            if p is None:
                raise CornersNotFoundError("two adjacent sides of the hole are parallel")
            corners.append(p)
        quad = np.array(corners)
        lines = new_lines
        used, rms = cnt, float(np.sqrt(sq / max(cnt, 1)))
    return quad, used, rms


def _corner_depths(
    quad: FloatArray,
    depth: FloatArray,
    plate: NDArray[np.bool_],
    hole: NDArray[np.bool_],
    intrinsics: CameraIntrinsics,
    s: CornerSettings,
) -> FloatArray:
    from scipy import ndimage

    ring = ndimage.binary_dilation(hole, iterations=s.ring_px) & plate
    v, u = np.nonzero(ring)
    if v.size < 10:
        raise CornersNotFoundError("too few plate pixels around the hole to fit its plane")
    x = (u - intrinsics.cx) / intrinsics.fx
    y = (v - intrinsics.cy) / intrinsics.fy
    A = np.stack([x, y, np.ones_like(x)], axis=1)
    inv_z = 1.0 / depth[v, u]
    coef, *_ = np.linalg.lstsq(A, inv_z, rcond=None)
    qx = (quad[:, 0] - intrinsics.cx) / intrinsics.fx
    qy = (quad[:, 1] - intrinsics.cy) / intrinsics.fy
    denom = np.stack([qx, qy, np.ones(4)], axis=1) @ coef
    if not np.all(denom > 0):
        raise CornersNotFoundError("the plate plane fitted around the hole is not in front of the camera")
    return np.asarray(1.0 / denom, dtype=np.float64)


def _is_behind(
    region: NDArray[np.bool_],
    plate: NDArray[np.bool_],
    depth: FloatArray,
    valid: NDArray[np.bool_],
    s: CornerSettings,
) -> bool:
    """A hole shows what is behind the plate: its valid pixels (if any) are mostly farther
    than the plate around it (this rejects a plate enclosed by a wall behind it)."""
    from scipy import ndimage

    inside = region & valid
    if inside.sum() < 0.05 * region.sum():
        return True  # no reading through the hole
    ring = ndimage.binary_dilation(region, iterations=3) & plate
    if not ring.any():
        return False
    plate_z = float(np.median(depth[ring]))
    return float(np.median(depth[inside])) > plate_z + s.max_step + s.relative_step * plate_z


def detect_hole_corners(
    depth_m: FloatArray,
    intrinsics: CameraIntrinsics,
    prior: FloatArray | None = None,
    settings: CornerSettings | None = None,
) -> HoleCorners:
    """The square hole's four corners in a depth image (module docstring).

    Args:
        depth_m: (H, W) depth (m), 0 / NaN / out of range invalid.
        intrinsics: the camera's.
        prior: optional (4, 2) quadrilateral (u, v) near the hole (a previous frame's corners);
            it bounds the search and starts the fit.
        settings: thresholds.

    Raises:
        CornersNotFoundError: no enclosed region, or a side without edge pixels.
    """
    from scipy import ndimage

    s = settings or CornerSettings()
    d = np.asarray(depth_m, dtype=np.float64)
    if d.shape != intrinsics.shape:
        raise ValueError(f"depth image shape {d.shape} does not match the intrinsics {intrinsics.shape}")
    if prior is not None:
        # a tracker's search: only the window around the grown prior (and its plate ring)
        grown = _grow(np.asarray(prior, dtype=np.float64), s.prior_margin + s.ring_px + 2)
        lo = np.clip(np.floor(grown.min(axis=0)).astype(int), 0, None)
        hi = np.minimum(np.ceil(grown.max(axis=0)).astype(int) + 1, [intrinsics.width, intrinsics.height])
        if np.all(hi - lo >= 8) and (lo.any() or np.any(hi < [intrinsics.width, intrinsics.height])):
            from dataclasses import replace

            sub = replace(
                intrinsics,
                width=int(hi[0] - lo[0]),
                height=int(hi[1] - lo[1]),
                cx=intrinsics.cx - lo[0],
                cy=intrinsics.cy - lo[1],
            )
            c = detect_hole_corners(d[lo[1] : hi[1], lo[0] : hi[0]], sub, np.asarray(prior) - lo, s)
            return HoleCorners(c.pixels + lo, c.depth, c.edge_pixels, c.rms_px)
    d, valid = _fill_speckle(d, valid_mask(d, intrinsics))
    labels, n = _surfaces(d, valid, s)
    if n == 0:
        raise CornersNotFoundError("the depth image has no valid pixel")
    bound = None if prior is None else _polygon_mask(_grow(np.asarray(prior, float), s.prior_margin), d.shape)
    best: tuple[int, int, NDArray[np.bool_]] | None = None
    for k in range(1, min(n, s.candidates) + 1):
        plate = labels == k
        # tracking: what is not plate inside the grown prior; else what the plate encloses
        enclosed = ndimage.binary_fill_holes(plate) & ~plate if bound is None else bound & ~plate
        lab, m = ndimage.label(enclosed)
        if m == 0:
            continue
        sizes = np.bincount(lab.reshape(-1))[1:]
        for j in np.argsort(-sizes):
            if sizes[j] < s.min_hole_px or (best is not None and sizes[j] <= best[0]):
                break
            region = lab == j + 1
            if _is_behind(region, plate, d, valid, s):
                best = (int(sizes[j]), k, region)
                break
    if best is None:
        raise CornersNotFoundError(
            "no region enclosed by a surface (the hole must be wholly in view, with plate all around it)"
        )
    _, k, hole = best
    plate = labels == k
    cross = ndimage.generate_binary_structure(2, 1)
    # both sides of the boundary: the fitted line lies on it, half-way between the pixels
    edge = (hole & ndimage.binary_dilation(plate, structure=cross)) | (
        plate & ndimage.binary_dilation(hole, structure=cross)
    )
    v, u = np.nonzero(edge)
    edges = np.stack([u, v], axis=1).astype(np.float64)
    if len(edges) < 20:
        raise CornersNotFoundError("the hole has fewer than 20 edge pixels on the plate")
    hv, hu = np.nonzero(hole)
    if prior is not None:
        quad0 = _ccw(np.asarray(prior, dtype=np.float64))
    else:
        quad0 = _initial_quad(np.stack([hu, hv], 1).astype(np.float64))
    quad, used, rms = _refine(edges, quad0, s)
    quad = _ccw(quad)
    return HoleCorners(quad, _corner_depths(quad, d, plate, hole, intrinsics, s), used, rms)


def match_order(corners: FloatArray, reference: FloatArray) -> int:
    """The cyclic shift ``k`` (same orientation) for which ``np.roll(corners, -k, axis=0)``
    (4, 2) best matches ``reference`` (4, 2) (least squares)."""
    c = np.asarray(corners, dtype=np.float64)
    ref = np.asarray(reference, dtype=np.float64)
    costs = [float(np.sum((np.roll(c, -k, axis=0) - ref) ** 2)) for k in range(4)]
    return int(np.argmin(costs))


__all__ = ["CornerSettings", "CornersNotFoundError", "HoleCorners", "detect_hole_corners", "match_order"]
