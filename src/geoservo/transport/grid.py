"""Unbalanced entropic optimal transport between two histograms on the same pixel grid.

Problem (identical to POT's ``ot.unbalanced.sinkhorn_unbalanced(a, b, C, reg=epsilon,
reg_m=tau)``, default ``reg_type='kl'``, with ``a = A.ravel()``, ``b = B.ravel()``)::

    min_{P >= 0} <P, C> + epsilon KL(P | a b^T) + tau KL(P 1 | a) + tau KL(P^T 1 | b)

with generalised KL and the squared-Euclidean pixel cost
``C((i, j), (k, l)) = spacing^2 ((i - k)^2 + (j - l)^2)``.

Separable kernel (Solomon, de Goes, Peyre, Cuturi, Butscher, Nguyen, Du, Guibas 2015,
"Convolutional Wasserstein distances", ACM TOG 34(4)): ``exp(-C/epsilon)`` factors as
``K_rows[i, k] * K_cols[j, l]`` with ``K_rows = exp(-spacing^2 (i-k)^2 / epsilon)`` (H x H) and
``K_cols`` (W x W), so applying the kernel to an image ``X`` is ``K_rows @ X @ K_cols`` and the
``(HW)^2`` matrix is never formed.

Updates (Chizat, Peyre, Schmitzer, Vialard 2018, "Scaling algorithms for unbalanced optimal
transport problems", Math. Comp. 87; see :mod:`geoservo.transport._common`), with
``kappa = tau / (tau + epsilon)``::

    f_ij <- -kappa epsilon log sum_kl B_kl exp((g_kl - C((i,j),(k,l))) / epsilon)
    g_kl <- -kappa epsilon log sum_ij A_ij exp((f_ij - C((i,j),(k,l))) / epsilon)

Stability at small epsilon (log domain). Each update needs ``log (K_rows @ exp(X) @ K_cols)``
for ``X = log B + g/eps``. The fast path shifts by the global maximum::

    L = max X + log (K_rows @ exp(X - max X) @ K_cols)

Every term of these sums of non-negative numbers is <= 1, so each entry is exact to
rounding unless it falls far below 1 (< 1e-130: pixels whose mass could only come from
``sqrt(300 epsilon)`` or farther, in cost units). Tiny factors are floored so nothing is
subnormal (subnormal arithmetic is ~50x slower). If such an entry concerns a pixel with
mass, the update falls back to the robust path: one axis at a time with a per-column
max-shift, ``T_il = m_l + log (K_rows @ exp(X - m))_il``, ``m_l = max_k X_kl``, and a
direct log-sum-exp for any entry that still underflows. Nothing overflows for any epsilon.
The potentials of massless pixels are recomputed exactly at the end (c-transforms).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from geoservo.transport._common import (
    FloatArray,
    Stage,
    check_init,
    check_masses,
    check_positive,
    check_tol_iter,
    eps_schedule,
    fixed_point_loop,
    log_nonconvergence,
    unbalanced_objective,
)

log = logging.getLogger(__name__)

# Subnormal numbers make x86 floating point ~50x slower, and at small epsilon most kernel
# entries would be subnormal. So every factor entering a kernel product is either 0 or at
# least _FLOOR (kernel entries below it are set to 0, shifted exponentials are clipped up to
# it), which keeps every product and partial sum a normal number. Each such change moves a
# term of a sum by less than _FLOOR while every term is <= 1 (max-shift), so any result
# above _GUARD is exact to ~1e-16 relative (the sums have far fewer than 1e13 terms);
# results below _GUARD are recomputed by a direct log-sum-exp.
_FLOOR = 1e-150
_LOG_FLOOR = math.log(_FLOOR)
_GUARD = 1e-130


def _lse_rows(K: FloatArray, logK: FloatArray, X: FloatArray) -> FloatArray:
    """``T[i, l] = log sum_k K[i, k] exp(X[k, l])`` for ``K = exp(logK)``, stably.

    ``X`` may hold ``-inf`` (zero mass). Columns of ``X`` that are all ``-inf`` give ``-inf``.
    """
    m = X.max(axis=0)
    finite = np.isfinite(m)
    m_safe = np.where(finite, m, 0.0)
    E = X - m_safe
    np.maximum(E, _LOG_FLOOR, out=E)
    np.exp(E, out=E)
    if not finite.all():
        E[:, ~finite] = 0.0
    R = K @ E
    with np.errstate(divide="ignore"):
        T = np.log(R)
    T += m_safe
    bad = R < _GUARD
    bad &= finite[None, :]
    if bad.any():
        rs, ls = np.nonzero(bad)
        Z = logK[rs, :] + X[:, ls].T
        mz = Z.max(axis=1)
        ok = np.isfinite(mz)
        mz_safe = np.where(ok, mz, 0.0)
        with np.errstate(divide="ignore"):
            lse = mz_safe + np.log(np.exp(Z - mz_safe[:, None]).sum(axis=1))
            T[rs, ls] = np.where(ok, lse, -np.inf)
    if not finite.all():
        T[:, ~finite] = -np.inf
    return T


@dataclass(frozen=True)
class _AxisKernel:
    """A 1-D kernel ``K = exp(logK)`` along one image axis."""

    K: FloatArray
    logK: FloatArray


def _axis_kernel(n: int, spacing: float, epsilon: float, kind: str) -> _AxisKernel:
    """Gibbs kernel along an axis of length ``n``, or one of its moment variants.

    ``"k"``: ``exp(-c/eps)``; ``"cost"``: ``c * exp(-c/eps)`` (for ``<P, C>``);
    ``"coord"``: ``index * exp(-c/eps)`` (target index in pixel units, for the barycentric
    map), where ``c[i, k] = spacing^2 (i - k)^2``.
    """
    idx = np.arange(n, dtype=np.float64)
    c = spacing**2 * (idx[:, None] - idx[None, :]) ** 2
    logK = -c / epsilon
    with np.errstate(divide="ignore"):
        if kind == "cost":
            logK = logK + np.log(c)
        elif kind == "coord":
            logK = logK + np.log(idx)[None, :]
        elif kind != "k":
            raise ValueError(f"unknown kernel kind {kind!r}")
    K = np.where(logK >= _LOG_FLOOR, np.exp(np.maximum(logK, _LOG_FLOOR)), 0.0)
    return _AxisKernel(K, logK)


class _GridKernel:
    """Separable log-domain kernel applications on an (H, W) grid at one epsilon."""

    def __init__(self, shape: tuple[int, int], spacing: float, epsilon: float) -> None:
        self.shape = shape
        self.spacing = spacing
        self.epsilon = epsilon
        self._axes: dict[tuple[int, str], _AxisKernel] = {}
        self._Kr = self.axis(0, "k").K
        self._Kc = self.axis(1, "k").K

    def axis(self, ax: int, kind: str) -> _AxisKernel:
        """The 1-D kernel of ``kind`` along axis ``ax`` (cached)."""
        key = (ax, kind)
        ker = self._axes.get(key)
        if ker is None:
            ker = self._axes[key] = _axis_kernel(self.shape[ax], self.spacing, self.epsilon, kind)
        return ker

    def log_apply(self, X: FloatArray, row: str = "k", col: str = "k") -> FloatArray:
        """``L[i, j] = log sum_kl Kr[i, k] Kc[j, l] exp(X[k, l])``, robust for any ``X``.

        ``row`` / ``col`` pick the 1-D kernel per axis (``"k"``, ``"cost"``, ``"coord"``).
        Two max-shifted matrix products, one per axis, with exact recomputation of the
        entries that would underflow.
        """
        kr = self.axis(0, row)
        kc = self.axis(1, col)
        T = _lse_rows(kr.K, kr.logK, X)
        return _lse_rows(kc.K, kc.logK, T.T).T

    def log_apply_fast(self, X: FloatArray, care: NDArray[np.bool_] | None) -> FloatArray:
        """:meth:`log_apply` with the plain kernel, one global max-shift, one exp, one log.

        ``Kr @ exp(X - max X) @ Kc`` sums non-negative terms <= 1, so every entry above
        ``_GUARD`` is exact to rounding (see the note on ``_FLOOR``). If entries below it
        fall on ``care`` (pixels with mass on the side being updated) the robust
        :meth:`log_apply` is used instead; elsewhere they are clipped (the potential of a
        pixel without mass does not enter the problem, and is recomputed at the end).
        """
        M = float(X.max())
        E = X - M
        np.maximum(E, _LOG_FLOOR, out=E)
        np.exp(E, out=E)
        R1 = self._Kr @ E
        np.maximum(R1, _FLOOR, out=R1)
        R = R1 @ self._Kc
        if R.min() < _GUARD:
            low = R < _GUARD
            if care is None or np.any(low & care):
                return self.log_apply(X)
            np.maximum(R, _GUARD, out=R)
        L = np.log(R)
        L += M
        return L


def _log_masses(m: FloatArray) -> FloatArray:
    with np.errstate(divide="ignore"):
        return np.log(m)


@dataclass(frozen=True, eq=False)
class GridTransport:
    """Solution of the unbalanced entropic OT problem on a pixel grid (see module docstring).

    Attributes:
        f: (H, W) source potential, cost units: ``P = a_i b_j exp((f_i + g_j - C_ij)/eps)``.
            POT's ``log['logu']`` is ``f.ravel() / epsilon``.
        g: (H, W) target potential (POT's ``log['logv'] * epsilon``).
        cost: the objective value ``<P,C> + eps KL(P|ab^T) + tau (KL(P1|a) + KL(P^T1|b))``
            with generalised KL (``sum p log(p/q) - p + q``). This is POT's
            ``sinkhorn_unbalanced2(..., returnCost='total')`` / ``log['total_cost']`` PLUS
            the mass terms POT drops (POT's ``nx.kl_div`` defaults to ``mass=False``):
            ``cost = total_cost + eps (sum a sum b - sum P) + tau (sum a + sum b - 2 sum P)``.
        linear_cost: ``<P, C>``, what ``ot.unbalanced.sinkhorn_unbalanced2`` returns by
            default (``returnCost='linear'``, also ``log['cost']``).
        iterations: number of (f, g) update sweeps, all epsilon-scaling stages included.
        marginal_error: largest log-ratio violation of the unbalanced optimality conditions
            ``P1 = a exp(-f/tau)``, ``P^T1 = b exp(-g/tau)`` over the supports (the fixed-point
            residual of the updates times ``1/eps + 1/tau``); the returned ``f`` satisfies
            its condition exactly, so this is the violation of the column condition.
        converged: ``marginal_error < tol`` within ``max_iter``.
        epsilon, tau, spacing: the problem parameters.
        source, target: the histograms ``A``, ``B`` (read-only copies).
    """

    f: FloatArray
    g: FloatArray
    cost: float
    linear_cost: float
    iterations: int
    marginal_error: float
    converged: bool
    epsilon: float
    tau: float
    spacing: float
    source: FloatArray = field(repr=False)
    target: FloatArray = field(repr=False)

    @property
    def shape(self) -> tuple[int, int]:
        """Grid shape (H, W)."""
        return (int(self.f.shape[0]), int(self.f.shape[1]))

    def _kernel(self) -> _GridKernel:
        return _GridKernel(self.shape, self.spacing, self.epsilon)

    def _log_row_terms(self) -> FloatArray:
        """``log sum_kl B_kl exp((g_kl - C_ij,kl)/eps)`` for every source pixel."""
        return self._kernel().log_apply(_log_masses(self.target) + self.g / self.epsilon)

    def source_marginal(self) -> FloatArray:
        """``P 1`` as an (H, W) image (mass leaving each source pixel)."""
        L = self._log_row_terms()
        with np.errstate(invalid="ignore"):
            out = self.source * np.exp(self.f / self.epsilon + L)
        return np.where(self.source > 0, out, 0.0)

    def target_marginal(self) -> FloatArray:
        """``P^T 1`` as an (H, W) image (mass arriving at each target pixel)."""
        L = self._kernel().log_apply(_log_masses(self.source) + self.f / self.epsilon)
        with np.errstate(invalid="ignore"):
            out = self.target * np.exp(self.g / self.epsilon + L)
        return np.where(self.target > 0, out, 0.0)

    def dense_plan(self) -> FloatArray:
        """The (H*W, H*W) plan in row-major pixel order (small grids and tests only)."""
        H, W = self.shape
        ii, jj = np.mgrid[0:H, 0:W]
        pts = np.stack([ii.ravel(), jj.ravel()], axis=1).astype(np.float64) * self.spacing
        C = ((pts[:, None, :] - pts[None, :, :]) ** 2).sum(axis=-1)
        f = self.f.ravel()
        g = self.g.ravel()
        a = self.source.ravel()
        b = self.target.ravel()
        P = np.exp((f[:, None] + g[None, :] - C) / self.epsilon)
        P *= a[:, None]
        P *= b[None, :]
        return P

    def barycentric_map(self) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Barycentric projection ``T(x_i) = sum_j P_ij y_j / sum_j P_ij``, plan-free.

        Returns ``(rows, cols, mass)``: the row and column coordinates (pixel index units,
        float) of ``T`` at every source pixel, and the row marginal ``P 1`` (H, W).
        The numerators are kernel applications with the coordinate-weighted 1-D kernel on
        one axis, so ``T_row = exp(L_row - L)`` with separable log-sum-exps. For pixels with
        no source mass ``P 1 = 0`` and ``T`` is the barycentre of the conditional kernel row
        ``B_kl exp((g_kl - C)/eps)`` (what the plan's row would be for an infinitesimal mass).
        """
        ker = self._kernel()
        X = _log_masses(self.target) + self.g / self.epsilon
        L = ker.log_apply(X)
        L_row = ker.log_apply(X, row="coord")
        L_col = ker.log_apply(X, col="coord")
        T_row = np.exp(L_row - L)
        T_col = np.exp(L_col - L)
        with np.errstate(invalid="ignore"):
            mass = self.source * np.exp(self.f / self.epsilon + L)
        mass = np.where(self.source > 0, mass, 0.0)
        return T_row, T_col, mass


def _readonly(x: FloatArray) -> FloatArray:
    y = np.array(x, dtype=np.float64, copy=True)
    y.setflags(write=False)
    return y


def sinkhorn_grid(
    A: object,
    B: object,
    *,
    epsilon: float,
    tau: float,
    spacing: float = 1.0,
    tol: float = 1e-6,
    max_iter: int = 2000,
    init: tuple[object, object] | None = None,
) -> GridTransport:
    """Unbalanced entropic OT between two (H, W) histograms with the separable grid kernel.

    Solves ``min_P <P,C> + epsilon KL(P|ab^T) + tau (KL(P1|a) + KL(P^T1|b))`` (POT's
    ``sinkhorn_unbalanced(A.ravel(), B.ravel(), C, reg=epsilon, reg_m=tau)``) with
    ``C((i,j),(k,l)) = spacing^2 ((i-k)^2 + (j-l)^2)``, by log-domain separable Sinkhorn
    updates (module docstring), Anderson-accelerated, with epsilon scaling from the squared
    grid diameter on a cold start. Everything is float64: the kernel products are two
    (H x H)(H x W)(W x W) matrix products, too small for float32 to pay (README, "Solver
    precision").

    Args:
        A: (H, W) non-negative source masses (zero = no mass), not all zero.
        B: (H, W) non-negative target masses, same shape.
        epsilon: entropic regularisation, > 0, in cost units (``spacing^2``).
        tau: marginal relaxation (KL penalty weight), > 0.
        spacing: pixel pitch; costs are ``spacing^2`` times squared index distances.
        tol: stop when the marginal error (see :class:`GridTransport`) is below this.
        max_iter: cap on update sweeps (all epsilon stages together). Running out is not an
            error: the result has ``converged=False`` and a warning is logged.
        init: warm start ``(f, g)`` (H, W) potentials in cost units, e.g. the previous
            frame's ``(res.f, res.g)``; disables epsilon scaling.

    Returns:
        A frozen :class:`GridTransport`.

    Raises:
        ValueError: on mismatched shapes, negative / NaN / inf masses, zero total mass,
            ``epsilon <= 0``, ``tau <= 0``, ``spacing <= 0``, bad ``tol`` / ``max_iter`` /
            ``init``.
    """
    a = check_masses("A", A, 2)
    b = check_masses("B", B, 2)
    if a.shape != b.shape:
        raise ValueError(
            f"A and B must have the same (H, W) shape, got A {a.shape} and B {b.shape}; "
            "resample one histogram onto the other's grid"
        )
    eps = check_positive("epsilon", epsilon)
    tau_v = check_positive("tau", tau)
    h = check_positive("spacing", spacing)
    tol_v, max_it = check_tol_iter(tol, max_iter)
    shape = (int(a.shape[0]), int(a.shape[1]))
    warm = check_init(init, shape, shape)

    log_a = _log_masses(a)
    log_b = _log_masses(b)
    supp_a = a > 0
    supp_b = b > 0

    kernels: dict[float, _GridKernel] = {}

    def kernel(e: float) -> _GridKernel:
        ker = kernels.get(e)
        if ker is None:
            kernels.clear()
            ker = kernels[e] = _GridKernel(shape, h, e)
        return ker

    def phi(f: FloatArray, g: FloatArray, stage: Stage) -> FloatArray:
        e = stage.epsilon
        L = kernel(e).log_apply_fast(log_b + g / e, supp_a)
        L *= -(tau_v * e) / (tau_v + e)
        return L

    def psi(f: FloatArray, g: FloatArray, stage: Stage) -> FloatArray:
        e = stage.epsilon
        L = kernel(e).log_apply_fast(log_a + f / e, supp_b)
        L *= -(tau_v * e) / (tau_v + e)
        return L

    if warm is None:
        f0 = np.zeros(shape)
        g0 = np.zeros(shape)
        diam2 = h**2 * ((shape[0] - 1) ** 2 + (shape[1] - 1) ** 2)
        schedule = eps_schedule(eps, tol_v, diam2)
    else:
        f0, g0 = warm
        schedule = eps_schedule(eps, tol_v, None)

    res = fixed_point_loop(phi, psi, f0, g0, a, b, schedule, tau_v, max_it)
    log_nonconvergence(log, "sinkhorn_grid", res, tol_v)

    ker = kernel(eps)
    f = res.f.copy()
    g = res.g.copy()
    kappa = tau_v / (tau_v + eps)
    # Pixels without mass: their potentials are the exact c-transforms (what they would be
    # with an infinitesimal mass); they take no part in the problem.
    if not supp_a.all():
        f[~supp_a] = (-kappa * eps * ker.log_apply_fast(log_b + g / eps, None))[~supp_a]
    if not supp_b.all():
        g[~supp_b] = (-kappa * eps * ker.log_apply_fast(log_a + f / eps, None))[~supp_b]
    Xb = log_b + g / eps
    Xa = log_a + f / eps
    with np.errstate(invalid="ignore"):
        row = np.where(supp_a, a * np.exp(f / eps + ker.log_apply_fast(Xb, None)), 0.0)
        col = np.where(supp_b, b * np.exp(g / eps + ker.log_apply_fast(Xa, None)), 0.0)
    # <P, C> = sum_ij P_ij (c_rows + c_cols): moment kernels on one axis at a time.
    lin = 0.0
    for axis_kernels in ({"row": "cost"}, {"col": "cost"}):
        Lc = ker.log_apply(Xb, **axis_kernels)
        with np.errstate(invalid="ignore"):
            lin += float(np.sum(np.where(supp_a, a * np.exp(f / eps + Lc), 0.0)))
    obj = unbalanced_objective(f, g, a, b, row, col, eps, tau_v)
    out = GridTransport(
        f=_readonly(f),
        g=_readonly(g),
        cost=obj,
        linear_cost=lin,
        iterations=res.iterations,
        marginal_error=res.marginal_error,
        converged=res.converged,
        epsilon=eps,
        tau=tau_v,
        spacing=h,
        source=_readonly(a),
        target=_readonly(b),
    )
    return out
