"""Independent references for the transport tests.

``naive_unbalanced`` is the most direct log-domain transcription of the unbalanced Sinkhorn
iteration (Chizat, Peyre, Schmitzer, Vialard 2018), with ``scipy.special.logsumexp`` on the
dense cost matrix and no acceleration of any kind. It is slow but stable at any epsilon,
which POT's ``method='sinkhorn'`` (scaling domain) is not.
"""

from __future__ import annotations

import numpy as np
from scipy.special import logsumexp


def grid_cost(shape: tuple[int, int], spacing: float) -> np.ndarray:
    """Dense ``(HW, HW)`` squared-distance matrix of the pixel grid, row-major order."""
    ii, jj = np.mgrid[0 : shape[0], 0 : shape[1]]
    p = np.stack([ii.ravel(), jj.ravel()], axis=1) * spacing
    return ((p[:, None, :] - p[None, :, :]) ** 2).sum(axis=-1)


def cloud_cost(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    return ((x[:, None, :] - y[None, :, :]) ** 2).sum(axis=-1)


def naive_unbalanced(
    a: np.ndarray,
    b: np.ndarray,
    C: np.ndarray,
    eps: float,
    tau: float,
    tol: float = 1e-13,
    max_iter: int = 200_000,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Plain alternating updates ``f = -k eps LSE(log b + (g - C)/eps)`` and the same for g.

    Returns ``(P, f, g)``. Stops when an update changes no potential by more than
    ``tol * eps`` (so the fixed point is reached to about ``tol / (1 - rate)``).
    """
    kappa = tau / (tau + eps)
    with np.errstate(divide="ignore"):
        la = np.log(a)
        lb = np.log(b)
    f = np.zeros(len(a))
    g = np.zeros(len(b))
    for _ in range(max_iter):
        f_new = -kappa * eps * logsumexp(lb[None, :] + (g[None, :] - C) / eps, axis=1)
        g_new = -kappa * eps * logsumexp(la[:, None] + (f_new[:, None] - C) / eps, axis=0)
        delta = max(np.max(np.abs(f_new - f)), np.max(np.abs(g_new - g)))
        f, g = f_new, g_new
        if delta < tol * eps:
            break
    else:
        raise RuntimeError("naive reference did not converge")
    with np.errstate(divide="ignore"):
        logP = la[:, None] + lb[None, :] + (f[:, None] + g[None, :] - C) / eps
    return np.exp(logP), f, g


def generalized_kl(p: np.ndarray, q: np.ndarray) -> float:
    pos = p > 0
    return float(np.sum(p[pos] * np.log(p[pos] / q[pos])) - p.sum() + q.sum())


def objective(
    P: np.ndarray, a: np.ndarray, b: np.ndarray, C: np.ndarray, eps: float, tau: float
) -> float:
    """``<P,C> + eps KL(P|ab^T) + tau KL(P1|a) + tau KL(P^T1|b)``, generalised KL, dense."""
    ab = a[:, None] * b[None, :]
    return (
        float(np.sum(P * C))
        + eps * generalized_kl(P.ravel(), ab.ravel())
        + tau * generalized_kl(P.sum(axis=1), a)
        + tau * generalized_kl(P.sum(axis=0), b)
    )


def pot_generalized_cost(
    log: dict, P: np.ndarray, a: np.ndarray, b: np.ndarray, eps: float, tau: float
) -> float:
    """POT's ``log['total_cost']`` plus the KL mass terms POT omits (``kl_div(mass=False)``)."""
    mP = float(P.sum())
    total = float(log["total_cost"])
    return total + eps * (a.sum() * b.sum() - mP) + tau * (a.sum() + b.sum() - 2 * mP)


def marginal_violation(
    P: np.ndarray, a: np.ndarray, b: np.ndarray, f: np.ndarray, g: np.ndarray, tau: float
) -> float:
    """``max |log P1 - log(a e^{-f/tau})|`` and the same for columns, on the supports."""
    sa = a > 0
    sb = b > 0
    row = np.abs(np.log(P.sum(axis=1)[sa]) - (np.log(a[sa]) - f[sa] / tau))
    col = np.abs(np.log(P.sum(axis=0)[sb]) - (np.log(b[sb]) - g[sb] / tau))
    return float(max(row.max(), col.max()))
