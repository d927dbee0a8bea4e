"""Unbalanced entropic optimal transport between two weighted 3-D point clouds (dense).

Problem (identical to POT's ``ot.unbalanced.sinkhorn_unbalanced(a, b, C, reg=epsilon,
reg_m=tau)``, default ``reg_type='kl'``, ``C_ij = |x_i - y_j|^2``)::

    min_{P >= 0} <P, C> + epsilon KL(P | a b^T) + tau KL(P 1 | a) + tau KL(P^T 1 | b)

with generalised KL. Updates (Chizat, Peyre, Schmitzer, Vialard 2018, "Scaling algorithms
for unbalanced optimal transport problems", Math. Comp. 87), ``kappa = tau/(tau+epsilon)``::

    f_i <- -kappa epsilon log sum_j b_j exp((g_j - C_ij) / epsilon)
    g_j <- -kappa epsilon log sum_i a_i exp((f_i - C_ij) / epsilon)

Stabilisation by absorption (Schmitzer 2019, "Stabilized sparse scaling algorithms for
entropy regularized transport problems", SIAM J. Sci. Comput. 41, section 3): with absorbed
potentials ``(fh, gh)`` and the kernel
``Kt_ij = (a_i/max a)(b_j/max b) exp((fh_i + gh_j - C_ij)/epsilon)``::

    sum_j b_j exp((g_j - C_ij)/eps) = (max a max b / a_i) exp(-fh_i/eps) (Kt v)_i,
    v_j = exp((g_j - gh_j)/eps)

so an update is one dense matrix-vector product with a well-scaled kernel (every row has
maximum 1); when a potential drifts more than a threshold (in units of epsilon) from its
absorbed value the current potentials are re-absorbed. Each term of ``Kt v`` is
non-negative, so the product is exact to rounding; only negligible entries are floored
(subnormal numbers would make the products ~50x slower). Points without mass are left out
of the iteration and get their c-transform potentials at the end.

Precision: cold-start annealing stages and the first part of the final stage run in
float32 (cheaper kernel builds and products; README, "Solver precision"), down to a
marginal error of ``max(1e-4, 5e-7 max C / eps)`` that float32 rounding of the exponents
still allows; the final iterations, the plan and the cost are float64.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.distance import cdist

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

#: cold starts anneal from this fraction of the largest cost down to epsilon
EPS_START_FRACTION = 0.1
#: epsilon ratio between consecutive annealing stages (a stage costs a kernel rebuild)
EPS_FACTOR = 0.2
#: warm starts also run a float32 phase before the float64 one
_WARM_FLOAT32 = False

# The tables below are keyed by "the stage runs in float32".
#: re-absorb when a potential drifted more than this many epsilons from the absorbed one
_ABSORB_THRESHOLD = {True: 25.0, False: 100.0}
#: log of the kernel floor: with |drift| <= threshold every product Kt_ij v_j stays normal
#: (float32: e^-60 e^-25 > 1.2e-38; float64: e^-575 e^-100 > 2.3e-308)
_LOG_KERNEL_FLOOR = {True: -60.0, False: -575.0}
#: row sums below this are recomputed exactly: the floor entries (<= m e^(floor + 25 or
#: 100)) are then below the float32 / float64 rounding of the sum
_ROW_SUM_GUARD = {True: 1e-9, False: 1e-180}
#: float32 kernels only while every row's largest exponent stays below this
_FLOAT32_MAX_ROW_EXPONENT = 40.0
#: rows of the plan lighter than this get their barycentre from the log domain
_BARYCENTRE_MASS_FLOOR = 1e-250


def _check_points(name: str, p: object) -> FloatArray:
    arr = np.asarray(p, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"{name} must be an (n, 3) array of points, got shape {arr.shape}")
    if arr.shape[0] == 0:
        raise ValueError(f"{name} is empty; pass at least one point")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} contains NaN or inf coordinates; drop invalid points first")
    return arr


def squared_distances(x: FloatArray, y: FloatArray) -> FloatArray:
    """``C_ij = |x_i - y_j|^2`` (n, m), computed directly (no cancellation)."""
    return np.asarray(cdist(x, y, "sqeuclidean"), dtype=np.float64)


class _AbsorbedKernel:
    """Absorbed kernel on the supports, rebuilt when the stage or the drift demands.

    ``Kt_ij = (a_i/max a) (b_j/max b) exp((fh_i + gh_j - C_ij)/eps)``, so that with
    ``u_i = exp((f_i - fh_i)/eps)``, ``v_j = exp((g_j - gh_j)/eps)`` the plan is
    ``P = max a max b diag(u) Kt diag(v)`` and::

        log sum_j b_j exp((g_j - C_ij)/eps) = log (Kt v)_i + log(max a max b / a_i) - fh_i/eps

    A build from potentials ``(f, g)`` takes ``gh = g`` and ``fh = f - eps mu`` with
    ``mu_i`` the largest exponent of row ``i``: every row of ``Kt`` then has maximum 1 (no
    overflow whatever the state, e.g. right after epsilon shrinks), and the next ``Phi``
    is accurate, which makes the state consistent. The exponent is clipped below at
    :data:`_LOG_KERNEL_FLOOR` so no entry and no product ``Kt_ij v_j`` is subnormal
    (subnormal arithmetic is ~50x slower on x86); the floor is far below anything that
    matters for the sums. Rows / columns whose sum is nevertheless tiny (mass that cannot
    reach the other side) are recomputed by a direct log-sum-exp. The kernel is rebuilt
    when the stage changes or a potential drifts more than :data:`_ABSORB_THRESHOLD`
    epsilons from its value at the build.
    """

    def __init__(self, C: FloatArray, a: FloatArray, b: FloatArray, tau: float) -> None:
        self.C = C
        self._C32: NDArray[np.float32] | None = None
        self.a = a
        self.b = b
        self.a_max = float(a.max())
        self.b_max = float(b.max())
        self.log_a_rel = np.log(a / self.a_max)
        self.log_b_rel = np.log(b / self.b_max)
        self.log_a = np.log(a)
        self.log_b = np.log(b)
        self.log_ab = math.log(self.a_max * self.b_max)
        self.tau = tau
        self.stage: Stage | None = None
        self.fh = np.zeros(C.shape[0])
        self.gh = np.zeros(C.shape[1])
        self.f_ref = self.fh
        self.g_ref = self.gh
        self.K: NDArray[np.floating] = np.empty((0, 0))
        self.rebuilds = 0

    def _build(self, stage: Stage, f: FloatArray, g: FloatArray) -> None:
        # The exponent is rows_i + X_ij with X = cols - C/eps; its row maximum is
        # rows_i + max_j X_ij, so the row-shifted kernel exp(X - max_j X) never needs rows.
        inv_eps = 1.0 / stage.epsilon
        self.K = np.empty((0, 0))  # release the previous kernel before allocating
        rows = f * inv_eps + self.log_a_rel
        cols = g * inv_eps + self.log_b_rel
        use32 = stage.float32
        X: NDArray[np.floating]
        if use32:
            if self._C32 is None:
                self._C32 = self.C.astype(np.float32)
            X = np.multiply(self._C32, np.float32(-inv_eps))
            X += cols.astype(np.float32)[None, :]
        else:
            X = np.multiply(self.C, -inv_eps)
            X += cols[None, :]
        x_max = X.max(axis=1)
        if use32 and not float(np.max(rows + x_max)) < _FLOAT32_MAX_ROW_EXPONENT:
            # u = exp(mu) could overflow float32 in psi: this state needs float64.
            use32 = False
            X = np.multiply(self.C, -inv_eps)
            X += cols[None, :]
            x_max = X.max(axis=1)
        X -= x_max[:, None]
        np.maximum(X, _LOG_KERNEL_FLOOR[use32], out=X)
        np.exp(X, out=X)
        self.K = X
        mu = rows + x_max.astype(np.float64)
        self.fh = f - stage.epsilon * mu
        self.gh = g.copy()
        self.f_ref = f.copy()
        self.g_ref = g.copy()
        self.stage = stage
        self.rebuilds += 1

    def _drifted(self, x: FloatArray, ref: FloatArray, stage: Stage) -> bool:
        thr = _ABSORB_THRESHOLD[bool(stage.float32)] * stage.epsilon
        return bool(np.max(np.abs(x - ref)) > thr)

    def _exact_rows(self, rows: NDArray[np.intp], g: FloatArray, eps: float) -> FloatArray:
        """``log sum_j b_j exp((g_j - C_ij)/eps)`` for the given rows, by log-sum-exp."""
        Z = self.log_b[None, :] + (g[None, :] - self.C[rows, :]) / eps
        return _log_sum_rows(Z)

    def _exact_cols(self, cols: NDArray[np.intp], f: FloatArray, eps: float) -> FloatArray:
        Z = self.log_a[None, :] + (f[None, :] - self.C[:, cols].T) / eps
        return _log_sum_rows(Z)

    def phi(self, f: FloatArray, g: FloatArray, stage: Stage) -> FloatArray:
        if stage != self.stage or self._drifted(g, self.g_ref, stage):
            self._build(stage, f, g)
        eps = stage.epsilon
        v = np.exp((g - self.gh) / eps)
        s = (self.K @ v.astype(self.K.dtype, copy=False)).astype(np.float64, copy=False)
        with np.errstate(divide="ignore"):
            L = np.log(s) + (self.log_ab - self.log_a) - self.fh / eps
        low = s < _ROW_SUM_GUARD[bool(stage.float32)]
        if low.any():
            rows = np.flatnonzero(low)
            L[rows] = self._exact_rows(rows, g, eps)
        return (-(self.tau * eps) / (self.tau + eps)) * L

    def psi(self, f: FloatArray, g: FloatArray, stage: Stage) -> FloatArray:
        if stage != self.stage or self._drifted(f, self.f_ref, stage):
            self._build(stage, f, g)
        eps = stage.epsilon
        u = np.exp((f - self.fh) / eps)
        s = (self.K.T @ u.astype(self.K.dtype, copy=False)).astype(np.float64, copy=False)
        with np.errstate(divide="ignore"):
            L = np.log(s) + (self.log_ab - self.log_b) - self.gh / eps
        low = s < _ROW_SUM_GUARD[bool(stage.float32)]
        if low.any():
            cols = np.flatnonzero(low)
            L[cols] = self._exact_cols(cols, f, eps)
        return (-(self.tau * eps) / (self.tau + eps)) * L


def _log_sum_rows(Z: FloatArray) -> FloatArray:
    """Row-wise log-sum-exp of ``Z`` (rows all ``-inf`` give ``-inf``)."""
    m = Z.max(axis=1)
    m_safe = np.where(np.isfinite(m), m, 0.0)
    with np.errstate(divide="ignore"):
        return m_safe + np.log(np.exp(Z - m_safe[:, None]).sum(axis=1))


@dataclass(frozen=True, eq=False)
class CloudTransport:
    """Solution of the unbalanced entropic OT problem between two point clouds.

    Attributes:
        f: (n,) source potential, cost units: ``P = a_i b_j exp((f_i + g_j - C_ij)/eps)``
            (POT's ``log['logu'] = f / epsilon``).
        g: (m,) target potential (POT's ``log['logv'] * epsilon``).
        plan: (n, m) transport plan ``P`` (read-only).
        cost: the objective ``<P,C> + eps KL(P|ab^T) + tau (KL(P1|a) + KL(P^T1|b))`` with
            generalised KL. POT's ``log['total_cost']`` (= ``sinkhorn_unbalanced2(...,
            returnCost='total')``) omits the KL mass terms (``nx.kl_div(mass=False)``);
            ``cost = total_cost + eps (sum a sum b - sum P) + tau (sum a + sum b - 2 sum P)``.
        linear_cost: ``<P, C>``, the default return of ``ot.unbalanced.sinkhorn_unbalanced2``
            (``returnCost='linear'``, ``log['cost']``).
        iterations: (f, g) update sweeps, all epsilon-scaling stages included.
        marginal_error: largest log-ratio violation of the optimality conditions
            ``P1 = a exp(-f/tau)`` and ``P^T1 = b exp(-g/tau)`` on the supports (fixed-point
            residual times ``1/eps + 1/tau``); the returned ``f`` satisfies its condition
            exactly (to rounding).
        converged: ``marginal_error < tol`` within ``max_iter``.
        epsilon, tau: the problem parameters.
        source_points, source_masses, target_points, target_masses: the inputs (read-only).
    """

    f: FloatArray
    g: FloatArray
    plan: FloatArray = field(repr=False)
    cost: float
    linear_cost: float
    iterations: int
    marginal_error: float
    converged: bool
    epsilon: float
    tau: float
    source_points: FloatArray = field(repr=False)
    source_masses: FloatArray = field(repr=False)
    target_points: FloatArray = field(repr=False)
    target_masses: FloatArray = field(repr=False)

    def source_marginal(self) -> FloatArray:
        """``P 1`` (n,)."""
        return np.asarray(self.plan.sum(axis=1))

    def target_marginal(self) -> FloatArray:
        """``P^T 1`` (m,)."""
        return np.asarray(self.plan.sum(axis=0))

    def barycentric_map(self) -> tuple[FloatArray, FloatArray]:
        """Barycentric projection ``T(x_i) = sum_j P_ij y_j / sum_j P_ij`` and ``P 1``.

        Returns ``(T, mass)`` with ``T`` (n, 3) and ``mass = P 1`` (n,). Rows whose mass is
        too small for the plan's floating-point range (in particular points with zero source
        mass) are normalised in the log domain instead,
        ``P_ij / P1_i = softmax_j(log b_j + (g_j - C_ij)/eps)``: for a zero-mass point ``T`` is
        the barycentre of the conditional kernel row (its image for an infinitesimal mass).
        """
        mass = self.source_marginal()
        T = self.plan @ self.target_points
        small = mass < _BARYCENTRE_MASS_FLOOR
        ok = ~small
        T[ok] /= mass[ok, None]
        if small.any():
            C = squared_distances(self.source_points[small], self.target_points)
            with np.errstate(divide="ignore"):
                Z = np.log(self.target_masses)[None, :] + (self.g[None, :] - C) / self.epsilon
            Z -= _log_sum_rows(Z)[:, None]
            np.exp(Z, out=Z)
            T[small] = Z @ self.target_points
        return T, mass


def _readonly(x: FloatArray) -> FloatArray:
    y = np.array(x, dtype=np.float64, copy=True)
    y.setflags(write=False)
    return y


def sinkhorn(
    x: object,
    a: object,
    y: object,
    b: object,
    *,
    epsilon: float,
    tau: float,
    tol: float = 1e-6,
    max_iter: int = 2000,
    init: tuple[object, object] | None = None,
) -> CloudTransport:
    """Unbalanced entropic OT between weighted point sets, squared-Euclidean cost.

    Solves ``min_P <P,C> + epsilon KL(P|ab^T) + tau (KL(P1|a) + KL(P^T1|b))`` with
    ``C_ij = |x_i - y_j|^2`` (POT's ``sinkhorn_unbalanced(a, b, C, reg=epsilon,
    reg_m=tau)``) by absorption-stabilised, Anderson-accelerated Sinkhorn updates (module
    docstring), with epsilon scaling from ``max C`` on a cold start.

    Args:
        x: (n, 3) source points.
        a: (n,) non-negative source masses, not all zero.
        y: (m, 3) target points.
        b: (m,) non-negative target masses, not all zero.
        epsilon: entropic regularisation, > 0, in cost units (squared length).
        tau: marginal relaxation (KL penalty weight), > 0.
        tol: stop when the marginal error (see :class:`CloudTransport`) is below this.
        max_iter: cap on update sweeps (all stages). Running out is not an error: the result
            has ``converged=False`` and a warning is logged.
        init: warm start ``(f, g)``, potentials (n,), (m,) in cost units (e.g. the previous
            frame's ``(res.f, res.g)``); disables epsilon scaling.

    Returns:
        A frozen :class:`CloudTransport`.

    Raises:
        ValueError: on bad shapes, negative / NaN / inf masses or coordinates, zero total
            mass, ``epsilon <= 0``, ``tau <= 0``, bad ``tol`` / ``max_iter`` / ``init``.
    """
    xs = _check_points("x", x)
    ys = _check_points("y", y)
    am = check_masses("a", a, 1)
    bm = check_masses("b", b, 1)
    if am.shape[0] != xs.shape[0]:
        raise ValueError(
            f"a must have one mass per point of x: x has {xs.shape[0]} points, "
            f"a has {am.shape[0]} masses"
        )
    if bm.shape[0] != ys.shape[0]:
        raise ValueError(
            f"b must have one mass per point of y: y has {ys.shape[0]} points, "
            f"b has {bm.shape[0]} masses"
        )
    eps = check_positive("epsilon", epsilon)
    tau_v = check_positive("tau", tau)
    tol_v, max_it = check_tol_iter(tol, max_iter)
    n, m = xs.shape[0], ys.shape[0]
    warm = check_init(init, (n,), (m,))

    # Points without mass take no part in the iteration: solve on the supports, then give
    # them the c-transform potentials (what they would get with an infinitesimal mass).
    sa = am > 0
    sb = bm > 0
    Cs = squared_distances(xs[sa], ys[sb])
    ker = _AbsorbedKernel(Cs, am[sa], bm[sb], tau_v)
    if warm is None:
        f0 = np.zeros(int(sa.sum()))
        g0 = np.zeros(int(sb.sum()))
        c_max = float(Cs.max())
        schedule = eps_schedule(
            eps,
            tol_v,
            EPS_START_FRACTION * c_max,
            EPS_FACTOR,
            float32_stages=True,
            # float32 resolves exponents of size C/eps to ~6e-8 of it: stop that phase well
            # above the marginal error this rounding allows.
            float32_tol=max(1e-4, 5e-7 * c_max / eps),
        )
    else:
        f0 = warm[0][sa]
        g0 = warm[1][sb]
        schedule = eps_schedule(eps, tol_v, None, float32_stages=_WARM_FLOAT32)

    res = fixed_point_loop(ker.phi, ker.psi, f0, g0, am[sa], bm[sb], schedule, tau_v, max_it)
    log_nonconvergence(log, "sinkhorn", res, tol_v)
    ker.K = np.empty((0, 0))

    kappa = tau_v / (tau_v + eps)
    f = np.empty(n)
    g = np.empty(m)
    f[sa] = res.f
    g[sb] = res.g
    if not sa.all():
        Z = np.log(bm[sb])[None, :] + (res.g[None, :] - squared_distances(xs[~sa], ys[sb])) / eps
        f[~sa] = -kappa * eps * _log_sum_rows(Z)
    if not sb.all():
        Z = np.log(am[sa])[None, :] + (res.f[None, :] - squared_distances(ys[~sb], xs[sa])) / eps
        g[~sb] = -kappa * eps * _log_sum_rows(Z)

    # Plan on the supports in float64: P = a b^T exp((f + g - C)/eps), exponent clipped at
    # -700 (entries below ~1e-304 are not resolved; this keeps the sums free of subnormals).
    Ps = np.multiply(Cs, -1.0 / eps)
    Ps += (res.f / eps + np.log(am[sa]))[:, None]
    Ps += (res.g / eps + np.log(bm[sb]))[None, :]
    np.maximum(Ps, -700.0, out=Ps)
    np.exp(Ps, out=Ps)
    lin = float(np.vdot(Ps, Cs))
    if sa.all() and sb.all():
        P = Ps
    else:
        P = np.zeros((n, m))
        P[np.ix_(sa, sb)] = Ps
    row = P.sum(axis=1)
    col = P.sum(axis=0)
    obj = unbalanced_objective(f, g, am, bm, row, col, eps, tau_v)
    P.setflags(write=False)
    return CloudTransport(
        f=_readonly(f),
        g=_readonly(g),
        plan=P,
        cost=obj,
        linear_cost=lin,
        iterations=res.iterations,
        marginal_error=res.marginal_error,
        converged=res.converged,
        epsilon=eps,
        tau=tau_v,
        source_points=_readonly(xs),
        source_masses=_readonly(am),
        target_points=_readonly(ys),
        target_masses=_readonly(bm),
    )
