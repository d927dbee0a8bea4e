"""The image error: depth maps -> measures -> unbalanced OT -> the rigid camera motion ``F``.

Pipeline (docs/equations rows "eq. (dirac-measures)", "eq. (unbalanced-wasserstein)",
"transport map T*"):

1. the current and the taught depth images become measures ``mu = sum_i a_i delta_{x_i}``,
   ``nu = sum_j b_j delta_{y_j}`` inside the region of interest of the target
   (:mod:`geoservo.transport.measure`); both are divided by the target's total mass;
2. entropic unbalanced OT (paper eq. (unbalanced-wasserstein))::

       P* = argmin_P <P, C> + epsilon KL(P | a b^T) + tau (KL(P 1 | a) + KL(P^T 1 | b))

   ``C_ij = |x_i - y_j|^2``: on the pixel grid (``grid``: cell indices times
   ``spacing = 1 / cols``; :func:`geoservo.transport.grid.sinkhorn_grid`) or between
   camera-frame 3-D points (``cloud``, metres; :func:`geoservo.transport.cloud.sinkhorn`);
3. the barycentric projection of the plan, ``T(x_i) = sum_j P_ij y_j / sum_j P_ij`` (the
   transport map ``T*``), minus the target's own entropic blur (the barycentric map of the
   target transported to itself, measured once in :func:`prepare_target`);
4. the rigid motion that best realises it (:func:`joint_fit`): Gauss-Newton on SE(3) over
   the normal displacement at the target's edges (what a squared-distance OT map
   determines: it is curl-free, so it cannot show the tangential part of a turn) and the
   dense depth residual ``z*(pi(F x)) - (F x)_z`` against the taught depth map.

**Partial overlap** (a real surface that fills the view, is cut by the image border and by
the depth band, and changes what is visible as the camera moves): steps 1-4 run as a
co-visible re-solve (:func:`estimate_image_error`, ``refinements``): with the current
estimate ``F_k`` the current measure is carried into the target frame (``F_k x``), both
measures keep only what both views can see under ``F_k`` (inside both images by
``covisible_margin`` cells, inside the depth band in both frames), the OT is solved again
(warm-started) and the residual motion ``dF`` is fitted; ``F_{k+1} = B^-1 dF F_k``, with
``B`` the estimator's own answer on the taught image (measured once at teaching, so the
taught image gives exactly the identity). Parts of the scene that only one view sees then
carry no mass instead of being transported to the wrong place, which is what biased a
single solve on real scenes. In the closed loop the held estimate is the prior of the next
frame, so one re-solve per camera frame iterates the same fixed point across frames.

``F`` maps CURRENT camera-frame points to TARGET camera-frame points: if the camera sits at
``T_base_cam = T_base_cam* Delta`` then ``x* = Delta x`` and ``F`` estimates ``Delta``, so the
camera must move by ``F^-1`` (expressed in the current camera frame) to see the taught
image again: ``T_base_cam* ~= T_base_cam F^-1``. In the flange frame, with the hand-eye
transform ``X = T_flange_cam``, the flange target is ``g F_flange`` with
``F_flange = X F^-1 X^-1`` (:func:`flange_correction`).

The README's "image term" section has the measured one-solve contraction tables (paper
scene and real RealSense frame) and the table that chose this method.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import time
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from geoservo._types import FloatArray
from geoservo.camera_model import CameraIntrinsics, back_project_pixels
from geoservo.lie import SE3
from geoservo.transport.cells import band_fraction, bilinear, inside_fraction, project_cells
from geoservo.transport.geometry import GEOMETRIES, Correspondences
from geoservo.transport.measure import (
    DepthMeasure,
    EmptyMeasureError,
    MeasureSettings,
    auto_roi_band,
    depth_in_metres,
    depth_measure,
)
from geoservo.transport.rigid import weighted_procrustes

log = logging.getLogger(__name__)

#: marginal relaxation per measure kind (masses are normalised: the target has mass 1)
DEFAULT_TAU = {"grid": 1.0, "cloud": 1.0}


@dataclass(frozen=True)
class ImageTermSettings:
    """Measure and solver settings of the image term.

    Attributes:
        measure: how depth images become measures (kind, resolution, mass, ROI).
        epsilon: entropic regularisation; None = the kind's default
            (:meth:`geoservo.transport.geometry.MeasureGeometry.default_epsilon`)
            (grid: cost units ``(cell / cols)^2``; cloud: m^2).
        tau: KL marginal relaxation; None = :data:`DEFAULT_TAU` of the kind.
        tol: solver tolerance on the marginal error (log-ratio).
        max_iter: solver iteration cap per solve (running out gives ``converged=False``).
        fit: ``"edges"`` (default: :func:`joint_fit`, edge normals + dense depth) or
            ``"points"`` (weighted Procrustes of the whole map only; misses most of a turn
            about the optical axis).
        edge_sigma: Gaussian smoothing (cells) of the target mass whose gradient gives the
            edge normals and strengths.
        refinements: co-visible re-solves of one estimate without a prior (module docstring).
        prior_refinements: re-solves when a prior estimate is given (the closed loop: the
            held estimate of the previous frame).
        covisible_margin: cells kept clear of both image borders in the co-visible region.
        band_softness: (m) width of the soft edge of the depth band in the other frame.
        depth_weight: weight of the dense depth residuals against the edge residuals.
    """

    measure: MeasureSettings = field(default_factory=MeasureSettings)
    epsilon: float | None = None
    tau: float | None = None
    tol: float = 1e-3
    max_iter: int = 1000
    fit: Literal["edges", "points"] = "edges"
    edge_sigma: float = 1.0
    refinements: int = 8
    prior_refinements: int = 1
    covisible_margin: float = 1.0
    band_softness: float = 0.02
    depth_weight: float = 300.0

    def __post_init__(self) -> None:
        if self.fit not in ("edges", "points"):
            raise ValueError(f"fit must be 'edges' or 'points', got {self.fit!r}")
        if not self.edge_sigma > 0:
            raise ValueError(f"edge_sigma must be > 0 cells, got {self.edge_sigma}")
        for name in ("refinements", "prior_refinements"):
            v = getattr(self, name)
            if not (isinstance(v, int) and v >= 1):
                raise ValueError(f"{name} must be an integer >= 1, got {v!r}")
        if not (np.isfinite(self.covisible_margin) and self.covisible_margin >= 0):
            raise ValueError(f"covisible_margin must be >= 0 cells, got {self.covisible_margin}")
        if not self.band_softness > 0:
            raise ValueError(f"band_softness must be > 0 m, got {self.band_softness}")
        if not self.depth_weight >= 0:
            raise ValueError(f"depth_weight must be >= 0, got {self.depth_weight}")

    @property
    def kind(self) -> str:
        return self.measure.kind

    @property
    def eps(self) -> float:
        """The epsilon in use."""
        if self.epsilon is not None:
            return float(self.epsilon)
        return GEOMETRIES[self.kind].default_epsilon(self.measure.resolution)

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
        depth_rows, depth_cols: (H, W) gradient of ``depth_filled`` along rows and columns
            (m per cell), for the dense depth residual.
        edge_rows, edge_cols: (H, W) gradient of the Gaussian-smoothed (``edge_sigma``
            cells, image border continued) normalised target mass: edge normals and strengths.
        blur: the target's own entropic blur, the barycentric map of the target transported
            to itself minus the identity: grid (2, H, W) row and column displacement
            (cells); cloud (m, 3) displacement of each target point (m).
        bias_inverse: ``B^-1``, the inverse of the estimator's answer on the taught image.
    """

    intrinsics: CameraIntrinsics
    band: tuple[float, float]
    measure: DepthMeasure
    mass_scale: float
    depth_valid_sum: FloatArray = field(repr=False)
    valid_weight: FloatArray = field(repr=False)
    depth_filled: FloatArray = field(repr=False)
    depth_rows: FloatArray = field(repr=False)
    depth_cols: FloatArray = field(repr=False)
    edge_rows: FloatArray = field(repr=False)
    edge_cols: FloatArray = field(repr=False)
    blur: FloatArray = field(repr=False)
    bias_inverse: SE3 = field(default_factory=SE3.identity)

    @property
    def resolution(self) -> tuple[int, int]:
        return (int(self.measure.mass.shape[0]), int(self.measure.mass.shape[1]))

    @functools.cached_property
    def depth_tables(self) -> FloatArray:
        """(5, H, W) ``depth_valid_sum, valid_weight, depth_filled, depth_rows, depth_cols``:
        what the depth interpolation and its gradient read, stacked for one bilinear pass."""
        return np.stack(
            [self.depth_valid_sum, self.valid_weight, self.depth_filled, self.depth_rows, self.depth_cols]
        )

    @functools.cached_property
    def edge_tables(self) -> FloatArray:
        """(2, H, W) ``edge_rows, edge_cols`` stacked."""
        return np.stack([self.edge_rows, self.edge_cols])

    def depth_and_gradient_at(self, rows: FloatArray, cols: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Target depth (m) at fractional cells (bilinear over the valid cells, nearest
        otherwise) and its gradient (2, n) along rows and columns (m per cell)."""
        num, den, near, g_r, g_c = bilinear(self.depth_tables, rows, cols)
        with np.errstate(invalid="ignore", divide="ignore"):
            z = np.where(den > 1e-6, num / np.maximum(den, 1e-300), near)
        return z, np.stack([g_r, g_c])

    def depth_at(self, rows: FloatArray, cols: FloatArray) -> FloatArray:
        """Target depth (m) at fractional cells: bilinear over the valid cells, nearest otherwise."""
        return self.depth_and_gradient_at(rows, cols)[0]


@dataclass(frozen=True, eq=False)
class ImageError:
    """The image error of one frame.

    Attributes:
        F: rigid motion mapping current camera-frame points to target camera-frame points;
            the camera should move by ``F^-1`` (current camera frame).
        cost: the unbalanced OT objective of the last re-solve (normalised masses).
        iterations: solver sweeps, summed over the re-solves.
        marginal_error: solver's marginal error at exit of the last re-solve.
        converged: every re-solve reached its tolerance.
        potentials: warm start for the next frame (pass as ``init``): grid ``(f, g)``
            (H, W) each; cloud ``(f, g)`` with ``f`` as an (H, W) cell image and ``g`` (m,)
            on the target points.
        source_mass, target_mass: total masses of the two measures of the last re-solve
            (normalised: the whole target's is 1).
        solve_ms: wall time of the whole estimate (measures, OT, maps, fits), ms.
        kind: the measure kind used.
        refinements: co-visible re-solves made.
        source_cells: (n, 2) (row, col) working-grid cells of the current measure's points.
        image_cells: (n, 2) fractional target (row, col) of their barycentric images ``T(x_i)``
            in the last re-solve (NaN where a cell was outside the co-visible region).
        map_weights: (n,) the fit's weights of those pairs (0 outside the co-visible region).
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
    refinements: int = 1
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
    """Precompute the ROI band, the target measure, its blur, interpolation tables and bias.

    The bias ``B`` is the estimator's answer on the taught image itself (one co-visible
    re-solve at the identity); it is removed from every later estimate, so the taught image
    gives the identity exactly.

    Args:
        depth_m: (H, W) taught target depth, float metres or uint16 z16 millimetres.
        intrinsics: the camera's full-resolution intrinsics.
        settings: image-term settings (default :class:`ImageTermSettings`).

    Raises:
        ValueError: bad image; EmptyMeasureError (a ValueError) if the target has no mass in
            its region of interest.
    """
    from scipy.ndimage import gaussian_filter

    s = settings or ImageTermSettings()
    d = depth_in_metres(depth_m, intrinsics)
    ms = s.measure
    band = ms.roi_band or auto_roi_band(d, intrinsics, ms.roi_margin, ms.roi_mask)
    meas = depth_measure(d, intrinsics, ms, band)
    valid = meas.mass > 0
    w = valid.astype(np.float64)
    k = 1.0 / meas.total_mass
    smooth = gaussian_filter(meas.mass * k, s.edge_sigma, mode="nearest")
    g_rows, g_cols = np.gradient(smooth)
    filled = _nearest_fill(meas.depth, valid)
    d_rows, d_cols = np.gradient(filled)
    blur, warm = GEOMETRIES[s.kind].self_blur(meas, k, s)
    target = TargetMeasure(
        intrinsics=intrinsics,
        band=band,
        measure=meas,
        mass_scale=k,
        depth_valid_sum=meas.depth * w,
        valid_weight=w,
        depth_filled=filled,
        depth_rows=np.asarray(d_rows, dtype=np.float64),
        depth_cols=np.asarray(d_cols, dtype=np.float64),
        edge_rows=np.asarray(g_rows, dtype=np.float64),
        edge_cols=np.asarray(g_cols, dtype=np.float64),
        blur=np.asarray(blur, dtype=np.float64),
    )
    bias = _refine(meas, target, s, SE3.identity(), 1, warm).F
    if not np.all(np.isfinite(bias.matrix)):
        bias = SE3.identity()
    return dataclasses.replace(target, bias_inverse=bias.inverse())


def _left_jacobian(P: FloatArray) -> FloatArray:
    """(n, 3, 6) derivative of ``exp(xi) P`` at ``xi = 0`` (``xi = (v, w)``): ``[I, -[P]x]``."""
    n = len(P)
    J = np.zeros((n, 3, 6))
    J[:, 0, 0] = J[:, 1, 1] = J[:, 2, 2] = 1.0
    x, y, z = P[:, 0], P[:, 1], P[:, 2]
    J[:, 0, 4], J[:, 0, 5] = z, -y
    J[:, 1, 3], J[:, 1, 5] = -z, x
    J[:, 2, 3], J[:, 2, 4] = y, -x
    return J


#: Gauss-Newton steps of the joint fit per re-solve
FIT_STEPS = 3


def joint_fit(
    X: FloatArray,
    Y: FloatArray,
    w: FloatArray,
    normals: FloatArray,
    strength: FloatArray,
    Xd: FloatArray,
    wd: FloatArray,
    target: TargetMeasure,
    depth_weight: float,
    steps: int = FIT_STEPS,
) -> SE3:
    """Rigid motion ``dF`` that trusts only what the OT map and the depth determine.

    Minimises, by Gauss-Newton on SE(3) from the identity (left perturbations)::

        sum_i w_i s_i (n_i . (y_i - dF x_i))^2  +  depth_weight sum_k wd_k r_k^2,
        r_k = z*(pi(dF x_k)) - (dF x_k)_z

    The first sum is point-to-line ICP (Chen & Medioni 1992) on the transport map's pairs
    ``x_i -> y_i``, with ``n_i`` the target's in-plane edge normal at ``y_i`` and ``s_i`` in
    [0, 1] its edge strength: the barycentric map of a squared-distance plan is curl-free
    (close to a Brenier map), so between an edge and its turned copy only the NORMAL
    displacement is the motion's. The second is the dense depth residual against the taught
    depth map ``z*`` at the projection ``pi`` of the moved points (the error of dense
    depth-map servoing, Teulière & Marchand 2014), which fixes the out-of-plane motion
    (along the optical axis, and turns about the image axes) on surfaces with few edges.
    Points (m): ``X``, ``Y`` (n, 3), ``Xd`` (k, 3), target camera frame. Returns the identity
    if the normal equations are singular or the result is not finite.
    """
    intr = target.measure.intrinsics
    F = SE3.identity()
    sq_n = np.sqrt(w * strength)
    sq_d = np.sqrt(wd * depth_weight)
    for _ in range(steps):
        P = F.apply(X)
        Gn = np.einsum("ni,nij->nj", normals, _left_jacobian(P)) * sq_n[:, None]
        en = np.einsum("ni,ni->n", normals, Y - P) * sq_n
        Q = F.apply(Xd)
        z = Q[:, 2]
        rr, cc = project_cells(intr, Q)
        ok = np.isfinite(rr) & np.isfinite(cc)
        z_at, (g_r, g_c) = target.depth_and_gradient_at(np.nan_to_num(rr), np.nan_to_num(cc))
        z_t = np.where(ok, z_at, z)
        zs = np.where(ok, z, 1.0)
        # d(z*(pi(Q)) - Q_z)/dQ = grad z* . d pi / dQ - e_z
        row = np.stack(
            [g_c * intr.fx / zs, g_r * intr.fy / zs,
             -(g_c * intr.fx * Q[:, 0] + g_r * intr.fy * Q[:, 1]) / zs**2 - 1.0],
            axis=1,
        )  # fmt: skip
        sd = np.where(ok, sq_d, 0.0)
        Gd = np.einsum("ni,nij->nj", row, _left_jacobian(Q)) * sd[:, None]
        ed = -(z_t - z) * sd
        G = np.concatenate([Gn, Gd])
        e = np.concatenate([en, ed])
        A = G.T @ G
        b = G.T @ e
        A.flat[::7] += 1e-9 * float(np.trace(A)) + 1e-15
        try:
            xi = np.linalg.solve(A, b)
        except np.linalg.LinAlgError:
            return SE3.identity()
        if not np.all(np.isfinite(xi)):
            return SE3.identity()
        F = SE3.exp(xi) @ F
        if float(np.linalg.norm(xi)) < 1e-10:
            break
    return F if np.all(np.isfinite(F.matrix)) else SE3.identity()


def _refine(
    cur: DepthMeasure,
    target: TargetMeasure,
    s: ImageTermSettings,
    F: SE3,
    n: int,
    init: tuple[FloatArray, FloatArray] | None,
) -> ImageError:
    """``n`` co-visible re-solves from ``F`` (module docstring); the last one's report."""
    t0 = time.perf_counter()
    tgt = target.measure
    shape = target.resolution
    k = target.mass_scale
    ci = tgt.intrinsics
    m = s.covisible_margin
    cells = cur.cells
    X = back_project_pixels(cells[:, 0].astype(float), cells[:, 1].astype(float),
                            cur.depth[cells[:, 0], cells[:, 1]], ci)  # fmt: skip
    valid_frac = cur.mass[cells[:, 0], cells[:, 1]]
    if s.measure.mass == "depth":
        valid_frac = valid_frac / np.maximum(cur.depth[cells[:, 0], cells[:, 1]], 1e-12)
    own_c = inside_fraction(cells[:, 0].astype(float), cells[:, 1].astype(float), shape, m)
    own_t = inside_fraction(tgt.cells[:, 0].astype(float), tgt.cells[:, 1].astype(float), shape, m)
    Xt = tgt.points
    edge = np.hypot(target.edge_rows, target.edge_cols)
    edge_max = float(edge.max())
    iterations = 0
    converged = True
    step: Correspondences | None = None
    geometry = GEOMETRIES[s.kind]
    wc = np.zeros(len(X))
    done = 0
    for _ in range(n):
        Xp = F.apply(X)
        rr, cc = project_cells(ci, Xp)
        wc = own_c * inside_fraction(rr, cc, shape, m) * band_fraction(Xp[:, 2], target.band, s.band_softness)
        Z = F.inverse().apply(Xt)
        zr, zc = project_cells(ci, Z)
        wt = own_t * inside_fraction(zr, zc, shape, m) * band_fraction(Z[:, 2], target.band, s.band_softness)
        mass_c = valid_frac * (Xp[:, 2] if s.measure.mass == "depth" else 1.0)
        a = np.nan_to_num(mass_c * wc * k)
        b = tgt.weights * wt * k
        if not (a.sum() > 0 and b.sum() > 0):
            if step is None:
                raise EmptyMeasureError(
                    "no part of the region of interest is seen in both the current and the "
                    "taught view (under the prior estimate); bring the feature into view"
                )
            # the estimate left the co-visible range: keep the last one, flagged
            converged = False
            break
        a = a * (b.sum() / a.sum())
        step = geometry.solve(Xp, rr, cc, a, b, target, s, init, cells)
        init = step.potentials
        done += 1
        iterations += step.iterations
        converged &= step.converged
        Y = step.Y
        ok = np.all(np.isfinite(Y), axis=1) & (wc > 1e-3)
        if not ok.any():
            break
        w_fit = (wc * valid_frac)[ok]
        dF = weighted_procrustes(Xp[ok], Y[ok], w_fit)
        if s.fit == "edges" and edge_max > 0:
            tr, tc = step.image_cells[ok, 0], step.image_cells[ok, 1]
            gr, gc = bilinear(target.edge_tables, tr, tc)
            g = np.hypot(gr, gc)
            normals = np.stack([gc, gr, np.zeros_like(g)], axis=1) / np.maximum(g, 1e-300)[:, None]
            seen = bilinear(target.valid_weight, np.nan_to_num(rr), np.nan_to_num(cc))
            ok_d = (wc > 1e-3) & (seen > 0.999)
            dF = joint_fit(Xp[ok], Y[ok], w_fit, normals, g / edge_max, Xp[ok_d],
                           (wc * valid_frac)[ok_d], target, s.depth_weight)  # fmt: skip
        if not np.all(np.isfinite(dF.matrix)):
            break
        F = target.bias_inverse @ dF @ F
    assert step is not None  # the first pass either ran or raised
    w_map = np.where(np.all(np.isfinite(step.Y), axis=1), wc * valid_frac, 0.0)
    return ImageError(
        F=F,
        cost=float(step.cost),
        iterations=int(iterations),
        marginal_error=float(step.marginal_error),
        converged=bool(converged),
        potentials=step.potentials,
        source_mass=step.source_mass,
        target_mass=step.target_mass,
        solve_ms=1e3 * (time.perf_counter() - t0),
        kind=s.kind,
        refinements=done,
        source_cells=cells.astype(np.float64),
        image_cells=step.image_cells,
        map_weights=np.asarray(w_map, dtype=np.float64),
    )


def estimate_image_error(
    depth_m: object,
    intrinsics: CameraIntrinsics,
    target: TargetMeasure,
    settings: ImageTermSettings | None = None,
    init: tuple[FloatArray, FloatArray] | None = None,
    prior: SE3 | None = None,
    refinements: int | None = None,
) -> ImageError:
    """The rigid camera motion ``F`` that the OT plan between current and target realises.

    Args:
        depth_m: (H, W) current depth, float metres or uint16 z16 millimetres.
        intrinsics: camera intrinsics (the target's).
        target: from :func:`prepare_target` with the same settings.
        settings: image-term settings (default :class:`ImageTermSettings`).
        init: the previous frame's ``ImageError.potentials`` (warm start), or None.
        prior: an estimate of ``F`` to start from (the closed loop: the held estimate
            carried to this frame); then ``prior_refinements`` re-solves are made instead of
            ``refinements``.
        refinements: the number of re-solves, overriding both settings (e.g. a full count
            from a prior, for an estimate that is kept: ``ot_update = "init"``).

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
    start = prior if prior is not None and np.all(np.isfinite(prior.matrix)) else SE3.identity()
    n = s.prior_refinements if prior is not None else s.refinements
    if refinements is not None:
        if not (isinstance(refinements, int) and refinements >= 1):
            raise ValueError(f"refinements must be an integer >= 1, got {refinements!r}")
        n = refinements
    try:
        err = _refine(cur, target, s, start, n, init)
    except FloatingPointError as exc:
        log.warning("image term: the OT solver failed (%s); F = identity", exc)
        return ImageError(
            F=SE3.identity(), cost=float("nan"), iterations=s.max_iter, marginal_error=float("inf"),
            converged=False,
            potentials=GEOMETRIES[s.kind].empty_potentials(target),
            source_mass=float(cur.mass.sum() * target.mass_scale), target_mass=1.0,
            solve_ms=1e3 * (time.perf_counter() - t0), kind=s.kind,
            source_cells=cur.cells.astype(np.float64), image_cells=np.full((len(cur.cells), 2), np.nan),
            map_weights=np.zeros(len(cur.cells)),
        )  # fmt: skip
    if not np.all(np.isfinite(err.F.matrix)):
        log.warning("image term: no finite transport map; F = identity, converged=False")
        err = dataclasses.replace(err, F=SE3.identity(), converged=False)
    return dataclasses.replace(err, solve_ms=1e3 * (time.perf_counter() - t0))


def flange_correction(F_cam: SE3, T_flange_cam: SE3) -> SE3:
    """The flange-frame motion ``X F^-1 X^-1`` (``X = T_flange_cam``) that undoes ``F``.

    With ``T_base_cam = g X`` and the camera target ``T_base_cam F^-1``, the flange target
    is ``g X F^-1 X^-1``, i.e. ``g @ flange_correction(F, X)``.
    """
    X = T_flange_cam
    return X @ F_cam.inverse() @ X.inverse()
