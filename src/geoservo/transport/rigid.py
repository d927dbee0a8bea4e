"""Weighted rigid registration (Kabsch / Umeyama without scale).

Given point pairs ``(x_i, y_i)`` with weights ``w_i >= 0``, find the rigid motion
``F = (R, t)`` minimising::

    sum_i w_i |y_i - (R x_i + t)|^2

Closed form (Kabsch 1976, "A solution for the best rotation to relate two sets of
vectors", Acta Cryst. A32; Umeyama 1991, "Least-squares estimation of transformation
parameters between two point patterns", IEEE TPAMI 13(4), eqs. (38)-(42) with scale 1)::

    xbar = sum w_i x_i / sum w_i,   ybar = sum w_i y_i / sum w_i
    S    = sum w_i (y_i - ybar)(x_i - xbar)^T = U D V^T        (SVD)
    R    = U diag(1, 1, det(U V^T)) V^T                         (never a reflection)
    t    = ybar - R xbar

In the image term the pairs are the current camera-frame points and their barycentric
images under the optimal transport plan, the weights the plan's row masses, so ``F`` is the
rigid motion that best realises the transport map ``T*`` (docs/equations.md section 3, "transport map T*").
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

from geoservo.lie import SE3


def weighted_procrustes(X: ArrayLike, Y: ArrayLike, w: ArrayLike | None = None) -> SE3:
    """The rigid motion ``F`` (no scale) with ``Y ~= F X`` in the weighted least-squares sense.

    Args:
        X: (n, 3) source points.
        Y: (n, 3) target points, ``Y[i]`` paired with ``X[i]``.
        w: (n,) non-negative weights (None: all 1). Points with weight 0 are ignored.

    Returns:
        ``F`` as an :class:`~geoservo.lie.SE3`, ``F.apply(X) ~= Y``. For degenerate
        configurations (fewer than 3 non-collinear weighted points) the rotation about the
        undetermined axes is the one the SVD picks; it is still a proper rotation.

    Raises:
        ValueError: on mismatched or wrong shapes, non-finite values, negative weights, or a
            zero total weight.
    """
    x = np.asarray(X, dtype=np.float64)
    y = np.asarray(Y, dtype=np.float64)
    if x.ndim != 2 or x.shape[1] != 3:
        raise ValueError(f"X must be an (n, 3) array of points, got shape {x.shape}")
    if y.shape != x.shape:
        raise ValueError(f"Y must have the shape of X {x.shape}, got {y.shape}")
    if w is None:
        wt = np.ones(x.shape[0])
    else:
        wt = np.asarray(w, dtype=np.float64).reshape(-1)
        if wt.shape[0] != x.shape[0]:
            raise ValueError(f"w must have one weight per point ({x.shape[0]}), got {wt.shape[0]}")
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(y)) and np.all(np.isfinite(wt))):
        raise ValueError("X, Y and w must be finite; drop invalid points before the fit")
    if np.any(wt < 0):
        raise ValueError("weights w must be non-negative")
    total = float(wt.sum())
    if not total > 0:
        raise ValueError("weights w sum to zero; give at least one point a positive weight")
    wn = wt / total
    xbar = wn @ x
    ybar = wn @ y
    S = (y - ybar).T @ ((x - xbar) * wn[:, None])
    U, _, Vt = np.linalg.svd(S)
    d = 1.0 if np.linalg.det(U @ Vt) >= 0 else -1.0
    R = U @ np.diag([1.0, 1.0, d]) @ Vt
    t = ybar - R @ xbar
    return SE3.from_rt(R, t)
