"""Minimum-energy steering through the controllability Gramian (paper eqs. udc_control, transport-time).

For a linear model ``x' = A x + B u`` the minimum-energy input that steers
``x(0) = x0`` to ``x(h) = xf`` (Chen, Georgiou & Pavon 2017; any linear
systems text) is

    u(t) = B^T Phi(h, t)^T W(0, h)^-1 (xf - Phi(h, 0) x0),
    W(0, h) = int_0^h Phi(h, s) B B^T Phi(h, s)^T ds,

and the state it produces, the paper's interpolant ``T_t``, is

    x(t) = Phi(t, 0) x0 + W(0, t) Phi(h, t)^T W(0, h)^-1 (xf - Phi(h, 0) x0).

Applied to the remaining motion towards the image-estimated target, per axis a
double integrator (position error ``e``, velocity ``v``, acceleration input):
``Phi(h) = [[1, h], [0, 1]]``, ``W = [[h^3/3, h^2/2], [h^2/2, h]]``, and the
input at the start of the horizon (time-to-go form, re-solved every servo step)
is ``a = -6 e / h^2 - 4 v / h``.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike
from scipy.linalg import expm

from geoservo._types import FloatArray


def transition_and_gramian(A: ArrayLike, B: ArrayLike, h: float) -> tuple[FloatArray, FloatArray]:
    """``Phi(h) = exp(A h)`` and the reachability Gramian ``W(0, h)`` (Van Loan's block exponential)."""
    Am = np.asarray(A, dtype=np.float64)
    Bm = np.asarray(B, dtype=np.float64)
    n = Am.shape[0]
    if Am.shape != (n, n) or Bm.shape[0] != n:
        raise ValueError(f"A must be square and B must have {n} rows, got {Am.shape}, {Bm.shape}")
    if not h > 0:
        raise ValueError(f"horizon h must be positive, got {h}")
    M = np.zeros((2 * n, 2 * n))
    M[:n, :n] = -Am
    M[:n, n:] = Bm @ Bm.T
    M[n:, n:] = Am.T
    E = expm(M * h)
    Phi = E[n:, n:].T
    W = Phi @ E[:n, n:]
    return Phi, 0.5 * (W + W.T)


def double_integrator(h: float) -> tuple[FloatArray, FloatArray]:
    """Closed forms ``Phi(h)`` and ``W(0, h)`` of ``e' = v, v' = a`` (one axis)."""
    if not h > 0:
        raise ValueError(f"horizon h must be positive, got {h}")
    return (
        np.array([[1.0, h], [0.0, 1.0]]),
        np.array([[h**3 / 3.0, h**2 / 2.0], [h**2 / 2.0, h]]),
    )


def min_energy_input(
    A: ArrayLike, B: ArrayLike, x0: ArrayLike, xf: ArrayLike, h: float, t: float = 0.0
) -> FloatArray:
    """Open-loop minimum-energy input ``u(t)`` steering ``x0 -> xf`` over ``[0, h]``."""
    Am, Bm = np.asarray(A, float), np.asarray(B, float)
    Phi_h, W = transition_and_gramian(Am, Bm, h)
    Phi_ht = expm(Am * (h - t))
    nu = np.linalg.solve(W, np.asarray(xf, float) - Phi_h @ np.asarray(x0, float))
    return Bm.T @ Phi_ht.T @ nu


def min_energy_state(
    A: ArrayLike, B: ArrayLike, x0: ArrayLike, xf: ArrayLike, h: float, t: float
) -> FloatArray:
    """The interpolant ``T_t``: the state at ``t`` along the minimum-energy transfer."""
    Am, Bm = np.asarray(A, float), np.asarray(B, float)
    Phi_h, W = transition_and_gramian(Am, Bm, h)
    nu = np.linalg.solve(W, np.asarray(xf, float) - Phi_h @ np.asarray(x0, float))
    if t <= 0:
        return np.asarray(x0, float).copy()
    _, W_t = transition_and_gramian(Am, Bm, t)
    return expm(Am * t) @ np.asarray(x0, float) + W_t @ expm(Am * (h - t)).T @ nu


def steering_acceleration(remaining: ArrayLike, xi: ArrayLike, horizon: float) -> FloatArray:
    """Per-axis double-integrator steering in time-to-go form: ``a = 6 zeta / h^2 - 4 xi / h``.

    Args:
        remaining: (6,) ``zeta = log(g^-1 g_target)^vee``, the body-frame motion still to make.
        xi: (6,) current body twist.
        horizon: ``h`` (s), the time in which the model reaches the target at rest.

    Returns:
        (6,) body acceleration; the wrench is ``Mt a``.
    """
    if not horizon > 0:
        raise ValueError(f"controller.horizon must be positive, got {horizon}")
    z = np.asarray(remaining, dtype=np.float64)
    v = np.asarray(xi, dtype=np.float64)
    return 6.0 * z / horizon**2 - 4.0 * v / horizon
