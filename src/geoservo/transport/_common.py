"""Shared pieces of the unbalanced Sinkhorn solvers: validation, the fixed-point loop, costs.

Problem (POT's ``ot.unbalanced.sinkhorn_unbalanced(a, b, C, reg=epsilon, reg_m=tau)``,
``reg_type='kl'``)::

    min_{P >= 0} <P, C> + epsilon KL(P | a b^T) + tau KL(P 1 | a) + tau KL(P^T 1 | b)

with the generalised Kullback-Leibler divergence ``KL(p | q) = sum p log(p/q) - p + q``.

Dual form and updates (Chizat, Peyre, Schmitzer, Vialard 2018, "Scaling algorithms for
unbalanced optimal transport problems", Math. Comp. 87, section 4, KL marginal penalty).
With potentials ``f``, ``g`` in cost units the primal solution is::

    P_ij = a_i b_j exp((f_i + g_j - C_ij) / epsilon)

and the alternate maximisation of the dual in ``f`` and ``g`` is::

    f_i <- Phi(g)_i = -kappa epsilon log sum_j b_j exp((g_j - C_ij) / epsilon)
    g_j <- Psi(f)_j = -kappa epsilon log sum_i a_i exp((f_i - C_ij) / epsilon)
    kappa = tau / (tau + epsilon)

i.e. the scaling form ``u = (a / K v)^(tau/(tau+epsilon))`` of POT's
``sinkhorn_knopp_unbalanced`` with ``K = a b^T exp(-C/epsilon)``, ``u = exp(f/epsilon)``,
``v = exp(g/epsilon)`` (POT's ``log['logu'] = f/epsilon``, ``log['logv'] = g/epsilon``).
The updates are computed in the log domain (nothing overflows at small epsilon).

Optimality (first-order) conditions of the dual: ``P 1 = a exp(-f/tau)`` and
``P^T 1 = b exp(-g/tau)``. Hence the *marginal error* reported by the solvers::

    marginal_error = max( max_{i: a_i>0} |log (P1)_i - log(a_i exp(-f_i/tau))|,
                          max_{j: b_j>0} |log (P^T1)_j - log(b_j exp(-g_j/tau))| )

the largest relative (log-ratio) violation of the unbalanced marginal conditions by the
returned plan. It equals ``(1/epsilon + 1/tau) * max|f - Phi(g)|`` (resp. ``g - Psi(f)``), the
fixed-point residual of the updates, and tends to the usual balanced relative marginal error
``max |log(P1/a)|`` as ``tau -> inf``.

Acceleration, all of which keep the fixed point (so the answer) unchanged:

* epsilon scaling on cold starts (Kosowsky & Yuille 1994; Schmitzer 2019, "Stabilized
  sparse scaling algorithms for entropy regularized transport problems", SIAM J. Sci.
  Comput. 41): solve for a geometric sequence ``epsilon_0 > ... > epsilon`` loosely and carry
  the potentials over (they are in cost units, so they transfer directly);
* an exact dual ascent step along the translation ``(f + lam, g - lam)`` after every
  sweep (Sejourne, Vialard, Peyre 2022), which removes the slow mode of unbalanced
  Sinkhorn when ``tau >> epsilon``;
* Anderson acceleration of the sweep ``g -> Psi(Phi(g))`` (Walker & Ni 2011). Measured on
  depth-like problems it needs 2-4x fewer sweeps than the plain iteration with the above,
  and fewer than adaptively over-relaxed Sinkhorn (Thibault et al. 2021), which was tried
  and dropped (its relaxation estimate overshoots on point clouds).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from geoservo._types import FloatArray

log = logging.getLogger(__name__)

#: how much epsilon shrinks from one annealing stage to the next on a cold start
EPS_SCALING_FACTOR = 0.35
#: marginal error at which an annealing stage hands over to the next (smaller) epsilon
STAGE_TOL = 0.3
#: iteration cap of one annealing stage (the last stage has the caller's cap)
STAGE_MAX_ITER = 100
#: Anderson acceleration: memory, Tikhonov regularisation (relative), restart rule
ANDERSON_MEMORY = 12
ANDERSON_REG = 1e-10
ANDERSON_REJECT = 2.0


def check_positive(name: str, value: float) -> float:
    """Return ``value`` as float, or raise ValueError naming ``name`` unless finite and > 0."""
    try:
        v = float(value)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be a positive finite number, got {value!r}") from exc
    if not math.isfinite(v) or v <= 0.0:
        raise ValueError(f"{name} must be a positive finite number, got {value!r}; pass {name} > 0")
    return v


def check_tol_iter(tol: float, max_iter: int) -> tuple[float, int]:
    """Validate the stopping parameters."""
    tol_v = check_positive("tol", tol)
    if isinstance(max_iter, bool) or not isinstance(max_iter, int | np.integer) or max_iter < 1:
        raise ValueError(f"max_iter must be a positive integer, got {max_iter!r}")
    return tol_v, int(max_iter)


def check_masses(name: str, m: object, ndim: int) -> FloatArray:
    """Return the mass array ``m`` as a float64 array, or raise ValueError naming ``name``.

    Masses must have ``ndim`` dimensions, be finite, non-negative and not all zero.
    """
    arr = np.asarray(m, dtype=np.float64)
    if arr.ndim != ndim:
        raise ValueError(f"{name} must be a {ndim}-D array of masses, got shape {arr.shape}")
    if arr.size == 0:
        raise ValueError(f"{name} is empty; pass at least one point/pixel with mass")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} contains NaN or inf; pass finite masses (use 0 for no mass)")
    if np.any(arr < 0):
        raise ValueError(f"{name} contains negative masses; masses must be >= 0")
    if not arr.sum() > 0:
        raise ValueError(f"{name} has zero total mass; give at least one entry positive mass")
    return arr


def check_init(
    init: tuple[object, object] | None, shape_f: tuple[int, ...], shape_g: tuple[int, ...]
) -> tuple[FloatArray, FloatArray] | None:
    """Validate a warm start ``init=(f, g)`` (potentials in cost units)."""
    if init is None:
        return None
    try:
        f0, g0 = init
    except (TypeError, ValueError) as exc:
        raise ValueError("init must be a pair (f, g) of potentials or None") from exc
    f = np.array(f0, dtype=np.float64)
    g = np.array(g0, dtype=np.float64)
    if f.shape != shape_f:
        raise ValueError(f"init[0] (f) must have shape {shape_f}, got {f.shape}")
    if g.shape != shape_g:
        raise ValueError(f"init[1] (g) must have shape {shape_g}, got {g.shape}")
    if not (np.all(np.isfinite(f)) and np.all(np.isfinite(g))):
        raise ValueError("init contains NaN or inf; pass finite potentials (f, g)")
    return f, g


@dataclass(frozen=True)
class Stage:
    """One stage of the solve: an epsilon, the marginal error that ends it, its precision.

    ``float32`` stages are a hint to solvers that can run faster in single precision; the
    last stage of a schedule is always float64 at the target epsilon and tolerance.
    """

    epsilon: float
    tol: float
    float32: bool = False


def eps_schedule(
    epsilon: float,
    tol: float,
    eps_start: float | None,
    factor: float = EPS_SCALING_FACTOR,
    float32_stages: bool = False,
    float32_tol: float = 1e-4,
) -> list[Stage]:
    """Stages ``eps_start, eps_start*factor, ... , epsilon`` (just ``[epsilon]`` if None).

    Intermediate stages end at :data:`STAGE_TOL`. With ``float32_stages`` they are marked
    float32, and a float32 stage at the target epsilon (ending at ``float32_tol``) precedes
    the final float64 one (when ``tol`` is below ``float32_tol``).
    """
    stages: list[Stage] = []
    if eps_start is not None and eps_start > epsilon:
        e = eps_start
        while e > epsilon / factor:
            stages.append(Stage(e, max(tol, STAGE_TOL), float32_stages))
            e *= factor
    if float32_stages and tol < float32_tol:
        stages.append(Stage(epsilon, float32_tol, True))
    stages.append(Stage(epsilon, tol, False))
    return stages


def generalized_kl(p: FloatArray, q: FloatArray) -> float:
    """``sum p log(p/q) - p + q`` with ``0 log 0 = 0`` (``p`` must vanish where ``q`` does)."""
    pos = p > 0
    return float(np.sum(p[pos] * np.log(p[pos] / q[pos])) - p.sum() + q.sum())


def unbalanced_objective(
    f: FloatArray,
    g: FloatArray,
    a: FloatArray,
    b: FloatArray,
    row: FloatArray,
    col: FloatArray,
    epsilon: float,
    tau: float,
) -> float:
    """Primal objective from the potentials and the marginals ``row = P1``, ``col = P^T1``.

    With ``P = a b^T exp((f + g - C)/eps)``, ``sum P log(P/(a b^T)) = (<P1, f> + <P^T1, g>
    - <P, C>) / eps``, so::

        <P,C> + eps KL(P|ab^T) = <P1, f> + <P^T1, g> - eps (sum P - sum a sum b)

    and the marginal terms are ``tau KL(P1|a) + tau KL(P^T1|b)``.
    """
    mass = 0.5 * (row.sum() + col.sum())
    pos_a = a > 0
    pos_b = b > 0
    ent = float(np.dot(row[pos_a], f[pos_a]) + np.dot(col[pos_b], g[pos_b]))
    ent -= epsilon * (mass - a.sum() * b.sum())
    return ent + tau * (generalized_kl(row, a) + generalized_kl(col, b))


@dataclass
class LoopResult:
    """Outcome of :func:`fixed_point_loop`."""

    f: FloatArray
    g: FloatArray
    iterations: int
    marginal_error: float
    converged: bool


def _log_sum_exp(x: FloatArray) -> float:
    m = float(x.max())
    return m + math.log(float(np.exp(x - m).sum()))


def _support_view(x: FloatArray, supp: NDArray[np.bool_] | None) -> FloatArray:
    return x.ravel() if supp is None else x[supp]


class _Anderson:
    """Anderson mixing (type II) for a fixed point ``x = G(x)`` with residual ``r = G(x) - x``.

    Walker & Ni 2011, "Anderson acceleration for fixed-point iterations", SIAM J. Numer.
    Anal. 49(4): with the last ``mem`` iterates ``x_i`` and residuals ``r_i``,
    ``gamma = argmin |r - dR gamma|`` (Tikhonov-regularised normal equations) and
    ``x_new = x + r - (dX + dR) gamma``, where the columns of ``dX``, ``dR`` are ``x - x_i``,
    ``r - r_i``. Equivalently ``x_new = (1 - sum gamma)(x + r) + sum_i gamma_i (x_i + r_i)``;
    the Gram matrix ``<r_i, r_j>`` is kept up to date, so a step costs two skinny products.
    """

    def __init__(self, n: int, mem: int) -> None:
        self.mem = mem
        self.S = np.empty((mem, n))  # x_i + r_i
        self.R = np.empty((mem, n))  # r_i
        self.G = np.empty((mem, mem))  # <r_i, r_j>
        self.count = 0
        self.pos = 0

    def reset(self) -> None:
        self.count = 0
        self.pos = 0

    def step(self, x: FloatArray, r: FloatArray) -> FloatArray:
        """Next iterate from the current ``x`` and its residual ``r`` (flat arrays)."""
        k = self.count
        xr = x + r
        rr = float(r @ r)
        c = self.R[:k] @ r if k else np.zeros(0)
        out = xr
        if k:
            # dR^T dR and dR^T r from the Gram matrix.
            M = rr - c[:, None] - c[None, :] + self.G[:k, :k]
            rhs = rr - c
            M.flat[:: k + 1] += ANDERSON_REG * float(np.trace(M)) / k + 1e-300
            try:
                gamma = np.linalg.solve(M, rhs)
            except np.linalg.LinAlgError:
                gamma = None
            if gamma is not None and np.all(np.isfinite(gamma)):
                out = (1.0 - float(gamma.sum())) * xr + self.S[:k].T @ gamma
        p = self.pos
        self.S[p] = xr
        self.R[p] = r
        if k:
            self.G[p, :k] = c
            self.G[:k, p] = c
        self.G[p, p] = rr
        self.pos = (p + 1) % self.mem
        self.count = min(k + 1, self.mem)
        return out


def fixed_point_loop(
    phi: Callable[[FloatArray, FloatArray, Stage], FloatArray],
    psi: Callable[[FloatArray, FloatArray, Stage], FloatArray],
    f: FloatArray,
    g: FloatArray,
    a: FloatArray,
    b: FloatArray,
    schedule: list[Stage],
    tau: float,
    max_iter: int,
) -> LoopResult:
    """Accelerated alternate updates ``f <- Phi_eps(g)``, ``g <- Psi_eps(f)`` to the fixed point.

    ``phi(f, g, stage)`` returns ``Phi_eps(g)`` at ``eps = stage.epsilon`` (the current ``f``
    is passed for solvers that stabilise by absorption); likewise ``psi(f, g, stage)``
    returns ``Psi_eps(f)``. Each stage of ``schedule`` runs until its marginal error is below
    ``stage.tol`` (the last stage is the target epsilon and tolerance); ``max_iter`` caps all
    stages together (an *iteration* is one ``Phi`` and one ``Psi`` evaluation).

    One iteration, from the current ``g``::

        f  = Phi(g)
        g~ = Psi(f)                      (the plain Sinkhorn update)
        error of the state (f, g): the row condition holds exactly; the column condition is
            violated by |g~ - g|, i.e. marginal error = (1/eps + 1/tau) max |g~ - g|
        stop and return (f, g) if below the stage tolerance, else
        lam = (tau/2) log(<a, e^{-f/tau}> / <b, e^{-g~/tau}>)
        g  <- Anderson(g, residual = (g~ - lam) - g)

    ``lam`` is the exact maximisation of the dual along its translation direction
    ``(f + lam, g - lam)``, the slow mode of unbalanced Sinkhorn when tau >> eps (Sejourne,
    Vialard, Peyre 2022, "Faster unbalanced optimal transport: translation invariant Sinkhorn
    and 1-D Frank-Wolfe", AISTATS; POT's ``sinkhorn_translation_invariant``); it vanishes at
    the optimum. Anderson mixing (:class:`_Anderson`, memory :data:`ANDERSON_MEMORY`) only
    changes how the fixed point of the plain map is reached, not the fixed point. It is
    safeguarded: an extrapolated point whose marginal error exceeds :data:`ANDERSON_REJECT`
    times that of the point it was extrapolated from is discarded for the plain step from
    that point (the plain map is a contraction, Chizat et al. 2018), and the mixing
    restarts; it also restarts at each stage. The reported marginal error is that of the
    returned state, not an estimate.
    """
    supp_a = None if bool(np.all(a > 0)) else a > 0
    supp_b = None if bool(np.all(b > 0)) else b > 0
    log_a = np.log(_support_view(a, supp_a))
    log_b = np.log(_support_view(b, supp_b))
    shape_g = g.shape
    mixer = _Anderson(g.size, ANDERSON_MEMORY)
    n_total = 0
    err = math.inf
    last = len(schedule) - 1
    final = False
    for i_stage, stage in enumerate(schedule):
        eps = stage.epsilon
        scale = 1.0 / eps + 1.0 / tau
        final = i_stage == last
        # Annealing stages may use at most half of what is left, so that the target epsilon
        # always gets iterations (a result from a coarse stage would be meaningless).
        remaining = max_iter - n_total
        cap = remaining if final else min(STAGE_MAX_ITER, remaining // (2 * (last - i_stage)))
        mixer.reset()
        rejected = 0
        extrapolated = False
        g_fallback = g
        err_fallback = math.inf
        k = 0
        while k < cap:
            k += 1
            n_total += 1
            f = phi(f, g, stage)
            g_plain = psi(f, g, stage)
            r = g_plain - g
            err = float(np.max(np.abs(_support_view(r, supp_b)))) * scale
            if not math.isfinite(err):
                raise FloatingPointError("unbalanced Sinkhorn produced non-finite potentials")
            if err < stage.tol:
                break
            if extrapolated and err > ANDERSON_REJECT * err_fallback:
                # The extrapolated point is worse than the one it came from: discard it and
                # take the plain step from that point instead (a contraction).
                mixer.reset()
                rejected += 1
                g = g_fallback
                extrapolated = False
                continue
            lam = 0.5 * tau * (
                _log_sum_exp(log_a - _support_view(f, supp_a) / tau)
                - _log_sum_exp(log_b - _support_view(g_plain, supp_b) / tau)
            )  # fmt: skip
            r -= lam
            if supp_b is not None:
                r[~supp_b] = 0.0  # potentials without mass are inert; keep them out of the mix
            g_fallback = g + r
            err_fallback = err
            extrapolated = mixer.count > 0
            g = mixer.step(g.ravel(), r.ravel()).reshape(shape_g)
            if log.isEnabledFor(logging.DEBUG - 1):
                log.log(logging.DEBUG - 1, "k=%d err=%.3g lam=%.3g", k, err, lam)
        if log.isEnabledFor(logging.DEBUG):
            log.debug(
                "stage eps=%.4g float32=%s: %d iterations, %d rejected, marginal error %.3g",
                eps,
                stage.float32,
                k,
                rejected,
                err,
            )
        if n_total >= max_iter:
            break
    return LoopResult(
        f=f,
        g=g,
        iterations=n_total,
        marginal_error=err,
        converged=bool(final and err < schedule[-1].tol),
    )


def log_nonconvergence(logger: logging.Logger, name: str, res: LoopResult, tol: float) -> None:
    """Emit the warning the solvers give when ``max_iter`` ran out."""
    if not res.converged:
        logger.warning(
            "%s did not converge in %d iterations: marginal error %.3g > tol %.3g "
            "(raise max_iter, or increase epsilon)",
            name,
            res.iterations,
            res.marginal_error,
            tol,
        )
