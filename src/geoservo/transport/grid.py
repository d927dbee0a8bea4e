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

Stability at small epsilon: the log-sum-exp is evaluated separably, one axis at a time,
each axis as a matrix product with a max-shift::

    T_il = log sum_k K_rows[i,k] exp(X_kl)  = m_l + log (K_rows @ exp(X - m))_il,
    m_l = max_k X_kl

(and the same along columns). Every term of the sum is <= the largest one, so the product is
exact to rounding unless the result falls into the floating-point underflow range (only
when the kernel itself underflows, i.e. mass would have to travel more than
``sqrt(700 epsilon)`` in cost units); such entries are detected and recomputed by a direct
log-sum-exp. Nothing overflows for any epsilon.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

from geoservo.transport._common import (
    FloatArray,
    check_init,
    check_masses,
    check_positive,
    check_tol_iter,
    eps_schedule,
    fixed_point_loop,
    log_nonconvergence,
    unbalanced_objective,
)

logger = logging.getLogger(__name__)

#: results of a max-shifted kernel product below this are recomputed exactly (float64)
_UNDERFLOW_GUARD = 1e-280


def _lse_rows(K: FloatArray, logK: FloatArray, X: FloatArray) -> FloatArray:
    """``T[i, l] = log sum_k K[i, k] exp(X[k, l])`` for ``K = exp(logK)``, stably.

    ``X`` may hold ``-inf`` (zero mass). Columns of ``X`` that are all ``-inf`` give ``-inf``.
    """
    m = X.max(axis=0)
    finite = np.isfinite(m)
    m_safe = np.where(finite, m, 0.0)
    E = np.exp(X - m_safe)
    R = K @ E
    with np.errstate(divide="ignore"):
        T = np.log(R)
    T += m_safe
    bad = R < _UNDERFLOW_GUARD
    bad &= finite[None, :]
    if bad.any():
        rs, ls = np.nonzero(bad)
        Z = logK[rs, :] + X[:, ls].T
        mz = Z.max(axis=1)
        ok = np.isfinite(mz)
        mz_safe = np.where(ok, mz, 0.0)
        with np.errstate(divide="ignore"):
            T[rs, ls] = np.where(
                ok, mz_safe + np.log(np.exp(Z - mz_safe[:, None]).sum(axis=1)), -np.inf
            )
    if not finite.all():
        T[:, ~finite] = -np.inf
    return T


@dataclass(frozen=True)
class _AxisKernel:
    """A 1-D kernel ``K = exp(logK)`` along one image axis."""

    K: FloatArray
    logK: FloatArray


def _axis_kernels(n: int, spacing: float, epsilon: float) -> dict[str, _AxisKernel]:
    """Gibbs kernel along an axis of length ``n`` and its moment variants.

    ``"k"``: ``exp(-c/eps)``; ``"cost"``: ``c * exp(-c/eps)`` (for ``<P, C>``);
    ``"coord"``: ``index * exp(-c/eps)`` (target index in pixel units, for the barycentric
    map), where ``c[i, k] = spacing^2 (i - k)^2``.
    """
    idx = np.arange(n, dtype=np.float64)
    c = spacing**2 * (idx[:, None] - idx[None, :]) ** 2
    logK = -c / epsilon
    with np.errstate(divide="ignore"):
        log_c = np.log(c)
        log_idx = np.log(idx)
    return {
        "k": _AxisKernel(np.exp(logK), logK),
        "cost": _AxisKernel(c * np.exp(logK), logK + log_c),
        "coord": _AxisKernel(np.exp(logK) * idx[None, :], logK + log_idx[None, :]),
    }


class _GridKernel:
    """Separable log-domain kernel applications on an (H, W) grid at one epsilon."""

    def __init__(self, shape: tuple[int, int], spacing: float, epsilon: float) -> None:
        self.epsilon = epsilon
        self.rows = _axis_kernels(shape[0], spacing, epsilon)
        self.cols = _axis_kernels(shape[1], spacing, epsilon)

    def log_apply(self, X: FloatArray, row: str = "k", col: str = "k") -> FloatArray:
        """``L[i, j] = log sum_kl Kr[i, k] Kc[j, l] exp(X[k, l])`` (kernels are symmetric
        for ``"k"`` and ``"cost"``; ``"coord"`` weights by the summed-over index)."""
        kr = self.rows[row]
        kc = self.cols[col]
        T = _lse_rows(kr.K, kr.logK, X)
        return _lse_rows(kc.K, kc.logK, T.T).T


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
    updates (module docstring), over-relaxed, with epsilon scaling from the grid diameter
    on a cold start.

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

    def phi(f: FloatArray, g: FloatArray, e: float) -> FloatArray:
        L = kernel(e).log_apply(log_b + g / e)
        return (-(tau_v * e) / (tau_v + e)) * L

    def psi(f: FloatArray, g: FloatArray, e: float) -> FloatArray:
        L = kernel(e).log_apply(log_a + f / e)
        return (-(tau_v * e) / (tau_v + e)) * L

    if warm is None:
        f0 = np.zeros(shape)
        g0 = np.zeros(shape)
        diam2 = h**2 * ((shape[0] - 1) ** 2 + (shape[1] - 1) ** 2)
        schedule = eps_schedule(eps, max(diam2, eps), cold=True)
    else:
        f0, g0 = warm
        schedule = [eps]

    res = fixed_point_loop(phi, psi, f0, g0, supp_a, supp_b, schedule, tau_v, tol_v, max_it)
    log_nonconvergence(logger, "sinkhorn_grid", res, tol_v)

    ker = kernel(eps)
    Xb = log_b + res.g / eps
    Xa = log_a + res.f / eps
    L_b = ker.log_apply(Xb)
    with np.errstate(invalid="ignore"):
        row = np.where(supp_a, a * np.exp(res.f / eps + L_b), 0.0)
        col = np.where(supp_b, b * np.exp(res.g / eps + ker.log_apply(Xa)), 0.0)
    # <P, C> = sum_ij P_ij (c_rows + c_cols): moment kernels on one axis at a time.
    lin = 0.0
    for axis_kernels in ({"row": "cost"}, {"col": "cost"}):
        Lc = ker.log_apply(Xb, **axis_kernels)
        with np.errstate(invalid="ignore"):
            lin += float(np.sum(np.where(supp_a, a * np.exp(res.f / eps + Lc), 0.0)))
    obj = unbalanced_objective(res.f, res.g, a, b, row, col, lin, eps, tau_v)
    out = GridTransport(
        f=_readonly(res.f),
        g=_readonly(res.g),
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
