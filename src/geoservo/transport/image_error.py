"""The image error: depth maps -> measures -> unbalanced OT -> the rigid camera motion ``F``.

Pipeline (SPEC.md rows "eq. (dirac-measures)", "eq. (unbalanced-wasserstein)", "transport
map T*"):

1. the current and the taught depth images become measures ``mu = sum_i a_i delta_{x_i}``,
   ``nu = sum_j b_j delta_{y_j}`` inside the region of interest of the target
   (:mod:`geoservo.transport.measure`); both are divided by the target's total mass, so the
   target has mass 1 and the current frame keeps its relative mass;
2. entropic unbalanced OT (paper eq. (unbalanced-wasserstein))::

       P* = argmin_P <P, C> + epsilon KL(P | a b^T) + tau (KL(P 1 | a) + KL(P^T 1 | b))

   ``C_ij = |x_i - y_j|^2``: on the pixel grid (``grid``: cell indices times
   ``spacing = 1 / cols``, so costs are O(1); :func:`geoservo.transport.grid.sinkhorn_grid`)
   or between camera-frame 3-D points (``cloud``, metres;
   :func:`geoservo.transport.cloud.sinkhorn`);
3. the barycentric projection of the plan, ``T(x_i) = sum_j P_ij y_j / sum_j P_ij`` (the
   transport map ``T*``), with row masses ``P 1``;
4. the rigid motion that best realises it, by weighted Procrustes
   (:func:`geoservo.transport.rigid.weighted_procrustes`)::

       F = argmin_{(R, t)} sum_i (P 1)_i |T(x_i) - (R x_i + t)|^2

   For ``cloud`` the pairs are the 3-D points and their barycentric images. For ``grid``
   each source cell is back-projected with its own depth and its barycentric image (a
   fractional cell) with the TARGET depth there (bilinear over the target's valid cells);
5. the edge fit (:func:`edge_fit`, default ``fit="edges"``): Gauss-Newton from the
   Procrustes ``F`` on the residual components the transport map does determine, the
   normal displacement at the target's edges and the depth. The map of a squared-distance
   plan is curl-free, so the point fit alone sees only ~15 % of a turn about the optical
   axis of the square plate; the edge fit sees ~90-95 %.

``F`` maps CURRENT camera-frame points to TARGET camera-frame points: if the camera sits at
``T_base_cam = T_base_cam* Delta`` then ``x* = Delta x`` and ``F`` estimates ``Delta``, so the
camera must move by ``F^-1`` (expressed in the current camera frame) to see the taught
image again: ``T_base_cam* ~= T_base_cam F^-1``. In the flange frame, with the hand-eye
transform ``X = T_flange_cam``, the flange target is ``g F_flange`` with
``F_flange = X F^-1 X^-1`` (:func:`flange_correction`).

Measured on the simulated reference scene (plate 0.30 m ahead at the target, wall 0.5 m
behind it; default settings; one solve; percent of the error removed by moving the camera
by ``F^-1``, translation / rotation)::

    camera motion           grid          cloud
    x +2 cm, ry -3 deg      99.4 / 99.9   98.6 / 99.8
    x +2 cm, ry +3 deg      99.4 / 99.7   98.4 / 99.8
    y -2 cm, rx +3 deg      99.4 / 99.7   98.4 / 99.8
    z +2 cm, rz +3 deg      99.9 / 94.1   99.9 / 93.0
    z -2 cm, rz -3 deg      99.9 / 95.0  100.0 / 93.0
    2 cm, 3 deg diagonal    98.9 / 98.4   99.0 / 97.7

with RealSense-like noise (:func:`~geoservo.transport.measure.add_sensor_noise`, 1 mm at
1 m, 1 % dropout) within 1 point of these. Parameter sweep (same motions, worst case over
them): grid epsilon 1e-4 .. 1e-3 all >= 98 / 89 at tau = 1; tau = 0.1 drops translation to
~80 % (mass is destroyed rather than moved), tau = 10 is like tau = 1 but slower; cloud
epsilon 1e-5 .. 1e-4 m^2 all >= 98 / 89, the larger epsilon fastest and best. Whole image
instead of the ROI band (wall included): the correction makes the translation error up to
9 times WORSE.

The numbers above are at 60 x 80. The default working resolution is 30 x 40 with
``tol = 1e-3``, chosen by measurement for camera rate: one warm-started frame of the
hybrid law takes ~9 ms instead of ~28 ms, and one solve still removes >= 96 % of the
translation and >= 76 % of the rotation of every motion above (worst: a 3 deg turn about
the optical axis combined with 2 cm along it); iterated every frame in the closed loop the
final alignment is within 0.7 mm and 0.05 deg of a displaced feature (measured on the
disturbance scenario). Defaults: :data:`DEFAULT_EPSILON`, :data:`DEFAULT_TAU`.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from geoservo.camera_model import CameraIntrinsics
from geoservo.lie import SE3
from geoservo.transport.cloud import sinkhorn
from geoservo.transport.grid import sinkhorn_grid
from geoservo.transport.measure import (
    DepthMeasure,
    MeasureSettings,
    auto_roi_band,
    depth_in_metres,
    depth_measure,
)
from geoservo.transport.rigid import weighted_procrustes

FloatArray = NDArray[np.float64]

log = logging.getLogger(__name__)

#: entropic regularisation per measure kind: cloud in m^2; grid in (1/cols)^2 cost units,
#: where the default scales with the resolution (``GRID_EPSILON_CELLS2 / cols^2``: the same
#: blur of ~1.8 cells at any resolution; 2e-3 at 40 columns, 5e-4 at 80)
DEFAULT_EPSILON = {"grid": 2e-3, "cloud": 1e-4}
GRID_EPSILON_CELLS2 = 3.2
#: marginal relaxation per measure kind (masses are normalised: the target has mass 1)
DEFAULT_TAU = {"grid": 1.0, "cloud": 1.0}


@dataclass(frozen=True)
class ImageTermSettings:
    """Measure and solver settings of the image term.

    Attributes:
        measure: how depth images become measures (kind, resolution, mass, ROI).
        epsilon: entropic regularisation; None = :data:`DEFAULT_EPSILON` of the kind
            (grid: cost units ``(cell / cols)^2``; cloud: m^2).
        tau: KL marginal relaxation; None = :data:`DEFAULT_TAU` of the kind.
        tol: solver tolerance on the marginal error (log-ratio).
        max_iter: solver iteration cap (running out gives ``converged=False``).
        fit: ``"edges"`` (default: Procrustes, then :func:`edge_fit` on edge normals and
            depth) or ``"points"`` (weighted Procrustes of the whole map only; misses most
            of a turn about the optical axis, see :func:`edge_fit`).
        edge_sigma: Gaussian smoothing (cells) of the target mass whose gradient gives the
            edge normals and strengths.
    """

    measure: MeasureSettings = field(default_factory=MeasureSettings)
    epsilon: float | None = None
    tau: float | None = None
    tol: float = 1e-3
    max_iter: int = 1000
    fit: Literal["edges", "points"] = "edges"
    edge_sigma: float = 1.0

    def __post_init__(self) -> None:
        if self.fit not in ("edges", "points"):
            raise ValueError(f"fit must be 'edges' or 'points', got {self.fit!r}")
        if not self.edge_sigma > 0:
            raise ValueError(f"edge_sigma must be > 0 cells, got {self.edge_sigma}")

    @property
    def kind(self) -> str:
        return self.measure.kind

    @property
    def eps(self) -> float:
        """The epsilon in use."""
        if self.epsilon is not None:
            return float(self.epsilon)
        if self.kind == "grid":
            return GRID_EPSILON_CELLS2 / float(self.measure.resolution[1]) ** 2
        return float(DEFAULT_EPSILON[self.kind])

    @property
    def tau_value(self) -> float:
        """The tau in use."""
        return float(DEFAULT_TAU[self.kind] if self.tau is None else self.tau)


@dataclass(frozen=True, eq=False)
class TargetMeasure:
    """What is reused every frame from the taught target.

    Attributes:
        intrinsics: full-resolution camera intrinsics.
        band: the ROI depth band (near, far) in metres applied to every frame.
        measure: the target measure at the working resolution.
        mass_scale: 1 / target total mass (both measures are multiplied by it).
        depth_valid_sum, valid_weight: (H, W) target cell depth times validity and validity,
            for the valid-weighted bilinear interpolation of the target depth.
        depth_filled: (H, W) target cell depth with empty cells filled by the nearest
            valid one (the fallback of the interpolation).
        edge_rows, edge_cols: (H, W) gradient of the Gaussian-smoothed (``edge_sigma``
            cells) normalised target mass along rows and columns: the edge normals and
            strengths used by the ``"edges"`` fit.
    """

    intrinsics: CameraIntrinsics
    band: tuple[float, float]
    measure: DepthMeasure
    mass_scale: float
    depth_valid_sum: FloatArray = field(repr=False)
    valid_weight: FloatArray = field(repr=False)
    depth_filled: FloatArray = field(repr=False)
    edge_rows: FloatArray = field(repr=False)
    edge_cols: FloatArray = field(repr=False)

    @property
    def resolution(self) -> tuple[int, int]:
        return (int(self.measure.mass.shape[0]), int(self.measure.mass.shape[1]))


@dataclass(frozen=True, eq=False)
class ImageError:
    """The image error of one frame.

    Attributes:
        F: rigid motion mapping current camera-frame points to target camera-frame points;
            the camera should move by ``F^-1`` (current camera frame).
        cost: the unbalanced OT objective (normalised masses).
        iterations: solver sweeps.
        marginal_error: solver's marginal error at exit.
        converged: solver reached its tolerance.
        potentials: warm start for the next frame (pass as ``init``): grid ``(f, g)``
            (H, W) each; cloud ``(f, g)`` with ``f`` as an (H, W) cell image and ``g`` (m,)
            on the target points.
        source_mass, target_mass: total masses of the two measures as solved (normalised:
            the target's is 1).
        solve_ms: wall time of the whole estimate (measure, OT, map, Procrustes), ms.
        kind: the measure kind used.
        source_cells: (n, 2) (row, col) working-grid cells of the current measure's points.
        image_cells: (n, 2) fractional (row, col) of their barycentric images ``T(x_i)``
            (cloud: projected through the working-grid intrinsics).
        map_weights: (n,) the plan's row masses ``(P 1)_i`` (the fit's weights).
    """

    F: SE3
    cost: float
    iterations: int
    marginal_error: float
    converged: bool
    potentials: tuple[FloatArray, FloatArray] = field(repr=False)
    source_mass: float
    target_mass: float
    solve_ms: float
    kind: str = "grid"
    source_cells: FloatArray = field(default_factory=lambda: np.zeros((0, 2)), repr=False)
    image_cells: FloatArray = field(default_factory=lambda: np.zeros((0, 2)), repr=False)
    map_weights: FloatArray = field(default_factory=lambda: np.zeros(0), repr=False)


def _nearest_fill(depth: FloatArray, valid: NDArray[np.bool_]) -> FloatArray:
    from scipy.ndimage import distance_transform_edt

    if valid.all():
        return depth.copy()
    _, (ri, ci) = distance_transform_edt(~valid, return_indices=True)
    return np.asarray(depth[ri, ci], dtype=np.float64)


def prepare_target(
    depth_m: object,
    intrinsics: CameraIntrinsics,
    settings: ImageTermSettings | None = None,
) -> TargetMeasure:
    """Precompute the ROI band, the target measure and the interpolation tables.

    Args:
        depth_m: (H, W) taught target depth, float metres or uint16 z16 millimetres.
        intrinsics: the camera's full-resolution intrinsics.
        settings: image-term settings (default :class:`ImageTermSettings`).

    Raises:
        ValueError: bad image; EmptyMeasureError (a ValueError) if the target has no mass in
            its region of interest.
    """
    s = settings or ImageTermSettings()
    d = depth_in_metres(depth_m, intrinsics)
    ms = s.measure
    band = ms.roi_band or auto_roi_band(d, intrinsics, ms.roi_margin, ms.roi_mask)
    meas = depth_measure(d, intrinsics, ms, band)
    valid = meas.mass > 0
    w = valid.astype(np.float64)
    from scipy.ndimage import gaussian_filter

    smooth = gaussian_filter(meas.mass / meas.total_mass, s.edge_sigma, mode="constant")
    g_rows, g_cols = np.gradient(smooth)
    return TargetMeasure(
        intrinsics=intrinsics,
        band=band,
        measure=meas,
        mass_scale=1.0 / meas.total_mass,
        depth_valid_sum=meas.depth * w,
        valid_weight=w,
        depth_filled=_nearest_fill(meas.depth, valid),
        edge_rows=np.asarray(g_rows, dtype=np.float64),
        edge_cols=np.asarray(g_cols, dtype=np.float64),
    )


def _bilinear(img: FloatArray, r: FloatArray, c: FloatArray) -> FloatArray:
    H, W = img.shape
    r = np.clip(r, 0.0, H - 1.0)
    c = np.clip(c, 0.0, W - 1.0)
    r0 = np.minimum(np.floor(r).astype(np.intp), H - 2 if H > 1 else 0)
    c0 = np.minimum(np.floor(c).astype(np.intp), W - 2 if W > 1 else 0)
    fr = r - r0
    fc = c - c0
    r1 = np.minimum(r0 + 1, H - 1)
    c1 = np.minimum(c0 + 1, W - 1)
    return np.asarray(
        (1 - fr) * (1 - fc) * img[r0, c0]
        + (1 - fr) * fc * img[r0, c1]
        + fr * (1 - fc) * img[r1, c0]
        + fr * fc * img[r1, c1],
        dtype=np.float64,
    )


def target_depth_at(target: TargetMeasure, rows: FloatArray, cols: FloatArray) -> FloatArray:
    """Target depth at fractional cells: bilinear over the valid cells, nearest otherwise."""
    num = _bilinear(target.depth_valid_sum, rows, cols)
    den = _bilinear(target.valid_weight, rows, cols)
    near = _bilinear(target.depth_filled, rows, cols)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(den > 1e-6, num / np.maximum(den, 1e-300), near)


def _back_project(intr: CameraIntrinsics, rows: FloatArray, cols: FloatArray, z: FloatArray) -> FloatArray:
    return np.stack([(cols - intr.cx) / intr.fx * z, (rows - intr.cy) / intr.fy * z, z], axis=1)


#: Gauss-Newton steps of the edge fit (it starts from the point fit; 2-3 suffice)
EDGE_FIT_STEPS = 2


def edge_fit(
    X: FloatArray,
    Y: FloatArray,
    w: FloatArray,
    normals: FloatArray,
    strength: FloatArray,
    F0: SE3,
    steps: int = EDGE_FIT_STEPS,
) -> SE3:
    """Rigid fit that trusts only what the OT map determines: edge normals and depth.

    The barycentric map of a squared-distance plan is (close to) a Brenier map, the
    gradient of a convex potential, hence curl-free: between a uniform plate and its copy
    turned by ``theta`` about the optical axis its displacement is ``grad psi`` with
    ``Delta psi = 0`` inside and ``d psi / d n = theta (J x) . n`` on the boundary
    (linearised Monge-Ampere), so only the NORMAL displacement at the edges is the
    rotation's; the point-to-point Procrustes of the whole map sees about 15 % of such a
    turn (measured on the reference plate). This fit minimises, by Gauss-Newton on SE(3)
    from ``F0`` (left perturbations ``F <- exp(xi) F``)::

        sum_i w_i ( s_i (n_i . r_i)^2 + (e_z . r_i)^2 ),   r_i = y_i - F x_i

    with ``n_i`` the target's in-plane edge normal at ``y_i``, ``s_i`` in [0, 1] its edge
    strength (gradient of the smoothed target mass, relative to its maximum) and ``e_z``
    the optical axis (depth residuals, which fix the out-of-plane motion). In-plane
    tangential components, which the map does not determine, do not enter (point-to-line
    ICP, Chen & Medioni 1992, applied to the transport map's correspondences).
    Falls back to ``F0`` if the normal equations are singular or the result not finite.
    """
    ez = np.zeros_like(normals)
    ez[:, 2] = 1.0
    sq_n = np.sqrt(w * strength)[:, None]
    sq_z = np.sqrt(w)[:, None]
    F = F0
    for _ in range(steps):
        Xp = F.apply(X)
        r = Y - Xp
        # rows of the linearised residuals: d(n . X') / d(v, w) = (n, X' x n)
        G = np.concatenate(
            [
                sq_n * np.hstack([normals, np.cross(Xp, normals)]),
                sq_z * np.hstack([ez, np.cross(Xp, ez)]),
            ]
        )
        e = np.concatenate([sq_n[:, 0] * np.einsum("ij,ij->i", normals, r), sq_z[:, 0] * r[:, 2]])
        A = G.T @ G
        b = G.T @ e
        A.flat[::7] += 1e-12 * float(np.trace(A))
        try:
            xi = np.linalg.solve(A, b)
        except np.linalg.LinAlgError:
            return F0
        if not np.all(np.isfinite(xi)):
            return F0
        F = SE3.exp(xi) @ F
        if float(np.linalg.norm(xi)) < 1e-10:
            break
    return F if np.all(np.isfinite(F.matrix)) else F0


def _fit(
    X: FloatArray,
    Y: FloatArray,
    w: FloatArray,
    rows: FloatArray,
    cols: FloatArray,
    target: TargetMeasure,
    settings: ImageTermSettings,
) -> SE3 | None:
    """Point fit (weighted Procrustes), then the edge fit; None if nothing finite is left.

    ``rows``, ``cols``: fractional target cells of the images ``Y`` (where the edge normals
    are read).
    """
    ok = np.all(np.isfinite(X), axis=1) & np.all(np.isfinite(Y), axis=1) & np.isfinite(w)
    ok &= np.isfinite(rows) & np.isfinite(cols)
    ok &= w > 0
    if not ok.any():
        return None
    X, Y, w, rows, cols = X[ok], Y[ok], w[ok], rows[ok], cols[ok]
    F = weighted_procrustes(X, Y, w)
    if not np.all(np.isfinite(F.matrix)):
        return None
    if settings.fit == "points":
        return F
    gr = _bilinear(target.edge_rows, rows, cols)
    gc = _bilinear(target.edge_cols, rows, cols)
    g = np.hypot(gr, gc)
    g_max = float(g.max())
    if not g_max > 0:
        return F
    normals = np.stack([gc, gr, np.zeros_like(g)], axis=1) / np.maximum(g, 1e-300)[:, None]
    return edge_fit(X, Y, w, normals, g / g_max, F)


def estimate_image_error(
    depth_m: object,
    intrinsics: CameraIntrinsics,
    target: TargetMeasure,
    settings: ImageTermSettings | None = None,
    init: tuple[FloatArray, FloatArray] | None = None,
) -> ImageError:
    """The rigid camera motion ``F`` that the OT plan between current and target realises.

    Args:
        depth_m: (H, W) current depth, float metres or uint16 z16 millimetres.
        intrinsics: camera intrinsics (the target's).
        target: from :func:`prepare_target` with the same settings.
        settings: image-term settings (default :class:`ImageTermSettings`).
        init: the previous frame's ``ImageError.potentials`` (warm start), or None.

    Returns:
        An :class:`ImageError`. A solver that stops at ``max_iter`` gives
        ``converged=False`` and the ``F`` of its last iterate (identity if that is not
        finite), never an exception.

    Raises:
        ValueError: bad image or intrinsics that differ from the target's;
            EmptyMeasureError (a ValueError) when no mass is left in the region of interest.
    """
    t0 = time.perf_counter()
    s = settings or ImageTermSettings()
    if intrinsics.shape != target.intrinsics.shape:
        raise ValueError(
            f"intrinsics {intrinsics.shape} differ from the target's {target.intrinsics.shape}; "
            "prepare the target with the camera that takes the current frames"
        )
    if s.measure.resolution != target.resolution:
        raise ValueError(
            f"settings resolution {s.measure.resolution} differs from the target's "
            f"{target.resolution}; call prepare_target with the same settings"
        )
    cur = depth_measure(depth_m, intrinsics, s.measure, target.band)
    tgt = target.measure
    k = target.mass_scale
    eps, tau = s.eps, s.tau_value
    F: SE3 | None
    potentials: tuple[FloatArray, FloatArray]
    try:
        if s.kind == "grid":
            A = cur.mass * k
            B = tgt.mass * k
            _, cols = target.resolution
            res = sinkhorn_grid(
                A, B, epsilon=eps, tau=tau, spacing=1.0 / cols, tol=s.tol,
                max_iter=s.max_iter, init=init,
            )  # fmt: skip
            T_row, T_col, P1 = res.barycentric_map()
            r_i = cur.cells[:, 0]
            c_i = cur.cells[:, 1]
            X = _back_project(tgt.intrinsics, r_i.astype(float), c_i.astype(float), cur.depth[r_i, c_i])
            tr, tc = T_row[r_i, c_i], T_col[r_i, c_i]
            Y = _back_project(tgt.intrinsics, tr, tc, target_depth_at(target, tr, tc))
            w_map = P1[r_i, c_i]
            F = _fit(X, Y, w_map, tr, tc, target, s)
            potentials = (np.asarray(res.f), np.asarray(res.g))
            src_mass, tgt_mass = float(A.sum()), float(B.sum())
        else:
            a = cur.weights * k
            b = tgt.weights * k
            init_c = None
            if init is not None:
                f_img, g0 = init
                f_img = np.asarray(f_img, dtype=np.float64)
                if f_img.shape != cur.mass.shape:
                    raise ValueError(
                        f"init[0] must be the (H, W) = {cur.mass.shape} cell image of a cloud "
                        f"ImageError.potentials, got shape {f_img.shape}"
                    )
                init_c = (f_img[cur.cells[:, 0], cur.cells[:, 1]], np.asarray(g0))
            cres = sinkhorn(
                cur.points, a, tgt.points, b, epsilon=eps, tau=tau, tol=s.tol,
                max_iter=s.max_iter, init=init_c,
            )  # fmt: skip
            T, m = cres.barycentric_map()
            ci = tgt.intrinsics
            with np.errstate(invalid="ignore", divide="ignore"):
                tc = T[:, 0] / T[:, 2] * ci.fx + ci.cx
                tr = T[:, 1] / T[:, 2] * ci.fy + ci.cy
            w_map = m
            F = _fit(cur.points, T, m, tr, tc, target, s)
            f_img = np.full(cur.mass.shape, float(np.median(cres.f)))
            f_img[cur.cells[:, 0], cur.cells[:, 1]] = cres.f
            potentials = (f_img, np.asarray(cres.g))
            res = cres  # type: ignore[assignment]
            src_mass, tgt_mass = float(a.sum()), float(b.sum())
        cost, iters, merr, conv = res.cost, res.iterations, res.marginal_error, res.converged
    except FloatingPointError as exc:
        log.warning("image term: the OT solver failed (%s); F = identity", exc)
        F = None
        shape = target.resolution
        potentials = (np.zeros(shape), np.zeros(shape if s.kind == "grid" else len(tgt.weights)))
        cost, iters, merr, conv = float("nan"), s.max_iter, float("inf"), False
        src_mass, tgt_mass = float(cur.mass.sum() * k), float(tgt.mass.sum() * k)
        tr = tc = np.full(len(cur.cells), np.nan)
        w_map = np.zeros(len(cur.cells))
    if F is None:
        log.warning("image term: no finite transport map; F = identity, converged=False")
        F = SE3.identity()
        conv = False
    return ImageError(
        F=F,
        cost=float(cost),
        iterations=int(iters),
        marginal_error=float(merr),
        converged=bool(conv),
        potentials=potentials,
        source_mass=src_mass,
        target_mass=tgt_mass,
        solve_ms=1e3 * (time.perf_counter() - t0),
        kind=s.kind,
        source_cells=cur.cells.astype(np.float64),
        image_cells=np.stack([tr, tc], axis=1),
        map_weights=np.asarray(w_map, dtype=np.float64),
    )


def flange_correction(F_cam: SE3, T_flange_cam: SE3) -> SE3:
    """The flange-frame motion ``X F^-1 X^-1`` (``X = T_flange_cam``) that undoes ``F``.

    With ``T_base_cam = g X`` and the camera target ``T_base_cam F^-1``, the flange target
    is ``g X F^-1 X^-1``, i.e. ``g @ flange_correction(F, X)``.
    """
    X = T_flange_cam
    return X @ F_cam.inverse() @ X.inverse()
