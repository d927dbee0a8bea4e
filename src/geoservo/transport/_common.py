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

Acceleration, both of which keep the fixed point (so the answer) unchanged:

* epsilon scaling on cold starts (Kosowsky & Yuille 1994; Schmitzer 2019, "Stabilized
  sparse scaling algorithms for entropy regularized transport problems", SIAM J. Sci.
  Comput. 41): solve for a geometric sequence ``epsilon_0 > ... > epsilon`` loosely and carry
  the potentials over (they are in cost units, so they transfer directly);
* successive over-relaxation of both half steps, ``f <- f + omega (Phi(g) - f)`` (Thibault,
  Chizat, Dossal, Papadakis 2021, "Overrelaxed Sinkhorn-Knopp algorithm for regularized
  optimal transport", Algorithms 14), with ``omega`` chosen from the observed linear rate.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

#: how much epsilon shrinks from one annealing stage to the next on a cold start
EPS_SCALING_FACTOR = 0.35
#: marginal error at which an annealing stage hands over to the next (smaller) epsilon
STAGE_TOL = 3e-2
#: iteration cap of one annealing stage (the last stage has the caller's cap)
STAGE_MAX_ITER = 60


def check_positive(name: str, value: float) -> float:
    """Return ``value`` as float, or raise ValueError naming ``name`` unless finite and > 0."""
    try:
        v = float(value)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be a positive finite number, got {value!r}") from exc
    if not math.isfinite(v) or v <= 0.0:
        raise ValueError(
            f"{name} must be a positive finite number, got {value!r}; pass {name} > 0"
        )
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


def eps_schedule(epsilon: float, eps_start: float, cold: bool) -> list[float]:
    """Decreasing epsilons ending exactly at ``epsilon`` (only ``[epsilon]`` when warm)."""
    if not cold or eps_start <= epsilon:
        return [epsilon]
    out: list[float] = []
    e = eps_start
    while e > epsilon / EPS_SCALING_FACTOR:
        out.append(e)
        e *= EPS_SCALING_FACTOR
    out.append(epsilon)
    return out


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
    linear_cost: float,
    epsilon: float,
    tau: float,
) -> float:
    """Primal objective from the potentials and marginals, without the plan.

    With ``P = a b^T exp((f + g - C)/eps)``, ``sum P log(P/(a b^T)) = (<P1, f> + <P^T1, g>
    - <P, C>) / eps``, so::

        <P,C> + eps KL(P|ab^T) = <P1, f> + <P^T1, g> - eps (sum P - sum a sum b)

    and the marginal terms are ``tau KL(P1|a) + tau KL(P^T1|b)``.
    """
    del linear_cost  # cancels out, kept in the signature for clarity of the caller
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


def fixed_point_loop(
    phi: Callable[[FloatArray, FloatArray, float], FloatArray],
    psi: Callable[[FloatArray, FloatArray, float], FloatArray],
    f: FloatArray,
    g: FloatArray,
    supp_a: NDArray[np.bool_],
    supp_b: NDArray[np.bool_],
    schedule: list[float],
    tau: float,
    tol: float,
    max_iter: int,
    relax: bool = True,
) -> LoopResult:
    """Alternate (over-relaxed) updates ``f <- Phi_eps(g)``, ``g <- Psi_eps(f)``.

    ``phi(f, g, eps)`` returns ``Phi_eps(g)`` (the current ``f`` is passed for solvers that
    stabilise by absorption); likewise ``psi(f, g, eps)`` returns ``Psi_eps(f)``.

    Each iteration computes, for the current state ``(f, g)``::

        r_f = Phi(g) - f;      f' = f + omega r_f
        r_g = Psi(f') - g;     g' = g + omega r_g

    The state ``(f', g)`` then violates the row condition by ``|1 - omega| |r_f|`` and the
    column condition by ``|r_g|`` exactly (in potential units); times ``1/eps + 1/tau`` this
    is the marginal error (see module docstring). When it is below ``tol`` at the last
    epsilon, ``(f', g)`` is returned, so the reported error is that of the returned state,
    not an estimate.
    """
    n_total = 0
    err = math.inf
    last = len(schedule) - 1
    final = False
    for stage, eps in enumerate(schedule):
        scale = 1.0 / eps + 1.0 / tau
        final = stage == last
        stage_tol = tol if final else max(tol, STAGE_TOL)
        cap = max_iter - n_total if final else min(STAGE_MAX_ITER, max_iter - n_total - 1)
        omega = 1.0
        prev_err = math.inf
        rate_hist: list[float] = []
        k = 0
        while k < cap:
            k += 1
            n_total += 1
            phig = phi(f, g, eps)
            r_f = phig - f
            f_new = f + omega * r_f if omega != 1.0 else phig
            psif = psi(f_new, g, eps)
            r_g = psif - g
            ef = float(np.max(np.abs(r_f[supp_a])))
            eg = float(np.max(np.abs(r_g[supp_b])))
            err = max(abs(1.0 - omega) * ef, eg) * scale
            f = f_new
            if not math.isfinite(err):
                raise FloatingPointError("unbalanced Sinkhorn produced non-finite potentials")
            if err < stage_tol:
                break
            g = g + omega * r_g if omega != 1.0 else psif
            if relax:
                # The plain iteration's residual contracts linearly at a rate rho (the
                # spectral radius of the linearised sweep); SOR with
                # omega = 2 / (1 + sqrt(1 - rho)) is the optimum for consistently ordered
                # (two-block) iterations. Estimate rho from plain iterations only.
                res = max(ef, eg)
                if omega == 1.0 and math.isfinite(prev_err) and prev_err > 0:
                    rate_hist.append(res / prev_err)
                    if len(rate_hist) >= 4:
                        rho = float(np.median(rate_hist[-3:]))
                        if 0.3 < rho < 1.0:
                            omega = min(1.9, 2.0 / (1.0 + math.sqrt(1.0 - rho)))
                prev_err = res
        if n_total >= max_iter:
            break
    return LoopResult(
        f=f,
        g=g,
        iterations=n_total,
        marginal_error=err,
        converged=bool(final and err < tol),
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
