"""Measure geometries: how one kind of depth measure is transported against the target.

In the manner of ott-jax (geometry -> problem -> solver -> output): a geometry turns the
carried current masses and the target masses into an unbalanced OT problem, solves it with
its solver and returns the correspondences the rigid fit needs. The image error
(:mod:`geoservo.transport.image_error`) never asks which kind it holds; a new measure kind is
one new class registered in :data:`GEOMETRIES` (and named in ``MeasureSettings.kind``).

* :class:`GridGeometry` (``"grid"``, the paper's form): masses on the working pixel grid,
  the separable-kernel solver :func:`geoservo.transport.grid.sinkhorn_grid`;
* :class:`CloudGeometry` (``"cloud"``): camera-frame 3-D points, the dense solver
  :func:`geoservo.transport.cloud.sinkhorn`.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from geoservo._types import FloatArray
from geoservo.camera_model import back_project_pixels
from geoservo.transport.cells import bilinear, project_cells, splat
from geoservo.transport.cloud import CloudTransport, sinkhorn
from geoservo.transport.grid import sinkhorn_grid
from geoservo.transport.measure import DepthMeasure

if TYPE_CHECKING:
    from geoservo.transport.image_error import ImageTermSettings, TargetMeasure

Potentials = tuple[FloatArray, FloatArray]

#: grid entropic regularisation in squared cells: epsilon = GRID_EPSILON_CELLS2 / cols^2
GRID_EPSILON_CELLS2 = 3.2
#: cloud entropic regularisation (m^2)
CLOUD_EPSILON = 4e-4


@dataclass(frozen=True, eq=False)
class Correspondences:
    """One solve's output: where the carried current points go, and the solver's report.

    Attributes:
        Y: (n, 3) target-frame images of the carried current points (NaN: none).
        image_cells: (n, 2) their fractional target (row, col) cells.
        cost, iterations, marginal_error, converged: the solver's report.
        potentials: warm start for the next solve (kind-specific layout, see
            :class:`~geoservo.transport.image_error.ImageError`).
        source_mass, target_mass: the masses solved.
    """

    Y: FloatArray
    image_cells: FloatArray
    cost: float
    iterations: int
    marginal_error: float
    converged: bool
    potentials: Potentials
    source_mass: float
    target_mass: float


class MeasureGeometry(ABC):
    """The transport of one measure kind (module docstring)."""

    kind: str

    @abstractmethod
    def self_blur(
        self, measure: DepthMeasure, mass_scale: float, s: ImageTermSettings
    ) -> tuple[FloatArray, Potentials]:
        """The target transported to itself: its entropic blur (barycentric map minus the
        identity) and the potentials (a warm start for the next solve on the target)."""

    @abstractmethod
    def solve(
        self,
        X: FloatArray,
        rows: FloatArray,
        cols: FloatArray,
        a: FloatArray,
        b: FloatArray,
        target: TargetMeasure,
        s: ImageTermSettings,
        init: Potentials | None,
        cells: NDArray[np.intp],
    ) -> Correspondences:
        """Transport current masses ``a`` (n,) at target-frame points ``X`` (n, 3), whose
        fractional target cells are ``(rows, cols)`` and whose own current cells are
        ``cells`` (n, 2), to the target masses ``b`` (m,) on ``target.measure``'s points."""

    @abstractmethod
    def empty_potentials(self, target: TargetMeasure) -> Potentials:
        """Potentials of a failed solve (zeros in the kind's layout)."""

    @abstractmethod
    def default_epsilon(self, resolution: tuple[int, int]) -> float:
        """The entropic regularisation of the kind at a working resolution (its cost units)."""


class GridGeometry(MeasureGeometry):
    """Masses on the working pixel grid, squared cell-distance cost, separable solver."""

    kind = "grid"

    def self_blur(
        self, measure: DepthMeasure, mass_scale: float, s: ImageTermSettings
    ) -> tuple[FloatArray, Potentials]:
        rows, cols = measure.mass.shape
        m = measure.mass * mass_scale
        res = sinkhorn_grid(
            m, m, epsilon=s.eps, tau=s.tau_value, spacing=1.0 / cols, tol=s.tol, max_iter=s.max_iter
        )
        T_row, T_col, _ = res.barycentric_map()
        valid = measure.mass > 0
        blur = np.stack([
            np.where(valid, T_row - np.arange(rows)[:, None], 0.0),
            np.where(valid, T_col - np.arange(cols)[None, :], 0.0),
        ])  # fmt: skip
        return blur, (np.asarray(res.f), np.asarray(res.g))

    def solve(
        self,
        X: FloatArray,
        rows: FloatArray,
        cols: FloatArray,
        a: FloatArray,
        b: FloatArray,
        target: TargetMeasure,
        s: ImageTermSettings,
        init: Potentials | None,
        cells: NDArray[np.intp],
    ) -> Correspondences:
        shape = target.resolution
        tgt = target.measure
        r0, c0 = np.nan_to_num(rows), np.nan_to_num(cols)
        A = splat(r0, c0, a, shape)
        B = np.zeros(shape)
        B[tgt.cells[:, 0], tgt.cells[:, 1]] = b
        res = sinkhorn_grid(
            A, B, epsilon=s.eps, tau=s.tau_value, spacing=1.0 / shape[1], tol=s.tol,
            max_iter=s.max_iter, init=init,
        )  # fmt: skip
        T_row, T_col, P1 = res.barycentric_map()
        has = P1 > 0
        wts = np.where(has, P1, 0.0)
        # the map's displacement at each carried point: mass-weighted bilinear interpolation
        d_r = np.where(has, T_row - np.arange(shape[0])[:, None], 0.0) * wts
        d_c = np.where(has, T_col - np.arange(shape[1])[None, :], 0.0) * wts
        den, num_r, num_c = bilinear(np.stack([wts, d_r, d_c]), r0, c0)
        with np.errstate(invalid="ignore", divide="ignore"):
            tr = r0 + num_r / den
            tc = c0 + num_c / den
        tr = np.where((den > 0) & (a > 0), tr, np.nan)
        tc = np.where((den > 0) & (a > 0), tc, np.nan)
        ok = np.isfinite(tr)
        blur_r, blur_c = bilinear(target.blur, tr[ok], tc[ok])  # the target's own blur there
        tr[ok] -= blur_r
        tc[ok] -= blur_c
        z = np.full(len(tr), np.nan)
        z[ok] = target.depth_at(tr[ok], tc[ok])
        return Correspondences(
            Y=back_project_pixels(tr, tc, z, tgt.intrinsics), image_cells=np.stack([tr, tc], axis=1),
            cost=res.cost, iterations=res.iterations, marginal_error=res.marginal_error,
            converged=res.converged, potentials=(np.asarray(res.f), np.asarray(res.g)),
            source_mass=float(A.sum()), target_mass=float(B.sum()),
        )  # fmt: skip

    def empty_potentials(self, target: TargetMeasure) -> Potentials:
        return (np.zeros(target.resolution), np.zeros(target.resolution))

    def default_epsilon(self, resolution: tuple[int, int]) -> float:
        """``GRID_EPSILON_CELLS2 / cols^2``: the same blur of ~1.8 cells at any resolution
        (costs are in ``(cell / cols)^2`` units)."""
        return GRID_EPSILON_CELLS2 / float(resolution[1]) ** 2


class CloudGeometry(MeasureGeometry):
    """Camera-frame 3-D points, squared Euclidean cost (m^2), dense solver.

    Potentials: ``f`` as an (H, W) image over the current cells, ``g`` (m,) on the target's
    points, so a warm start survives points entering and leaving the co-visible region.
    """

    kind = "cloud"

    def self_blur(
        self, measure: DepthMeasure, mass_scale: float, s: ImageTermSettings
    ) -> tuple[FloatArray, Potentials]:
        w = measure.weights * mass_scale
        res = sinkhorn(measure.points, w, measure.points, w, epsilon=s.eps, tau=s.tau_value, tol=s.tol,
                       max_iter=s.max_iter)  # fmt: skip
        T, _ = res.barycentric_map()
        f_img = np.zeros(measure.mass.shape)
        f_img[measure.cells[:, 0], measure.cells[:, 1]] = res.f
        return T - measure.points, (f_img, np.asarray(res.g))

    def solve(
        self,
        X: FloatArray,
        rows: FloatArray,
        cols: FloatArray,
        a: FloatArray,
        b: FloatArray,
        target: TargetMeasure,
        s: ImageTermSettings,
        init: Potentials | None,
        cells: NDArray[np.intp],
    ) -> Correspondences:
        tgt = target.measure
        keep_a = a > 0
        keep_b = b > 0
        init_c = None
        if init is not None:
            f_img = np.asarray(init[0], dtype=np.float64)
            g0 = np.asarray(init[1], dtype=np.float64)
            if f_img.shape != target.resolution:
                raise ValueError(
                    f"init[0] must be the (H, W) = {target.resolution} cell image of a cloud "
                    f"ImageError.potentials, got shape {f_img.shape}"
                )
            if g0.shape == (len(b),):
                init_c = (f_img[cells[keep_a, 0], cells[keep_a, 1]], g0[keep_b])
        def run(start: Potentials | None) -> CloudTransport:
            return sinkhorn(
                X[keep_a], a[keep_a], tgt.points[keep_b], b[keep_b], epsilon=s.eps, tau=s.tau_value,
                tol=s.tol, max_iter=s.max_iter, init=start,
            )  # fmt: skip

        res = run(init_c)
        if init_c is not None and not res.converged:
            # a warm start far from the new problem can stall the dense solver (no epsilon
            # annealing from a warm start): solve again cold, which anneals
            cold = run(None)
            res = replace(cold, iterations=cold.iterations + res.iterations)
        T, m = res.barycentric_map()
        with np.errstate(invalid="ignore", divide="ignore"):
            blur = (res.plan @ target.blur[keep_b]) / m[:, None]  # the blur where the plan lands
        Y = np.full((len(a), 3), np.nan)
        Y[keep_a] = T - np.where(np.isfinite(blur), blur, 0.0)
        tr, tc = project_cells(tgt.intrinsics, np.nan_to_num(Y, nan=-1.0))
        tr[~keep_a] = np.nan
        tc[~keep_a] = np.nan
        f_img = np.full(target.resolution, float(np.median(res.f)) if len(res.f) else 0.0)
        f_img[cells[keep_a, 0], cells[keep_a, 1]] = res.f
        g_full = np.zeros(len(b))
        g_full[keep_b] = res.g
        return Correspondences(
            Y=Y, image_cells=np.stack([tr, tc], axis=1), cost=res.cost, iterations=res.iterations,
            marginal_error=res.marginal_error, converged=res.converged, potentials=(f_img, g_full),
            source_mass=float(a.sum()), target_mass=float(b.sum()),
        )  # fmt: skip

    def empty_potentials(self, target: TargetMeasure) -> Potentials:
        return (np.zeros(target.resolution), np.zeros(len(target.measure.weights)))

    def default_epsilon(self, resolution: tuple[int, int]) -> float:
        """``CLOUD_EPSILON`` m^2 (a blur of ~2 cm, removed again by the target's own blur)."""
        return CLOUD_EPSILON


#: one geometry per measure kind (``MeasureSettings.kind``)
GEOMETRIES: dict[str, MeasureGeometry] = {g.kind: g for g in (GridGeometry(), CloudGeometry())}
