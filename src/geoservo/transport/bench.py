"""Benchmarks of the transport solvers against POT on depth-servo-like problems.

:func:`run_transport_benchmarks` times, in one run and interleaved (so both see the same
machine load), our solvers and POT's ``ot.unbalanced.sinkhorn_unbalanced`` on the same
problems at the same tolerance number (ours: marginal error, see
:mod:`geoservo.transport._common`; POT: ``stopThr`` on its relative change of ``u``):

* grid: a 60x80 depth image of a plate with a square hole (the paper's feature), mass =
  depth, the target moved by a few pixels; ``spacing = 1/80`` so costs lie in [0, 1.56];
  POT gets the dense (4800 x 4800) cost matrix (built outside the timing). Cold starts,
  and warm starts from the previous frame's potentials (the target one pixel earlier).
* cloud: the same scene back-projected to 3-D (metres) and subsampled to n = m = 2000,
  the target seen after a small rigid camera motion; POT gets the cost matrix. Cold and
  warm, against POT's ``'sinkhorn'`` and ``'sinkhorn_translation_invariant'``; plus a check
  of ``'sinkhorn_stabilized'`` at small epsilon, whose plan is wrong there.

POT is a development dependency (``pip install -e .[dev]``); it is imported on call.
"""

from __future__ import annotations

import functools
import statistics
import time
import warnings
from collections.abc import Callable
from typing import Any

import numpy as np

from geoservo._types import FloatArray
from geoservo.transport.cloud import sinkhorn, squared_distances
from geoservo.transport.grid import sinkhorn_grid


def plate_depth(
    shape: tuple[int, int] = (60, 80), shift: tuple[int, int] = (0, 0), hole: int = 20
) -> FloatArray:
    """Depth image (m) of a slightly tilted plate at ~0.45 m with a square hole through which
    a wall at 0.7 m is seen; the hole is moved by ``shift`` pixels (row, column)."""
    H, W = shape
    rr, cc = np.mgrid[0:H, 0:W]
    depth = 0.45 + 0.0005 * (rr - H / 2) + 0.0003 * (cc - W / 2)
    r0 = (H - hole) // 2 + shift[0]
    c0 = (W - hole) // 2 + shift[1]
    inside = (rr >= r0) & (rr < r0 + hole) & (cc >= c0) & (cc < c0 + hole)
    return np.where(inside, 0.70, depth)


def _rotation(rx: float, ry: float, rz: float) -> FloatArray:
    cx, sx, cy, sy, cz, sz = np.cos(rx), np.sin(rx), np.cos(ry), np.sin(ry), np.cos(rz), np.sin(rz)
    Rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    Ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    Rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return Rz @ Ry @ Rx


def depth_cloud(
    depth: FloatArray, n: int, seed: int, focal: float = 80.0
) -> tuple[FloatArray, FloatArray]:
    """``n`` random pixels of ``depth`` back-projected (pinhole, ``focal`` px), mass = depth/n."""
    H, W = depth.shape
    rng = np.random.default_rng(seed)
    rr, cc = np.mgrid[0:H, 0:W]
    z = depth.ravel()
    pts = np.stack(
        [(cc.ravel() - (W - 1) / 2) * z / focal, (rr.ravel() - (H - 1) / 2) * z / focal, z], 1
    )
    idx = rng.choice(z.size, size=n, replace=False)
    return pts[idx], z[idx] / n


def _median_ms(fn: Callable[[], Any], repeats: int, out: list[Any]) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out.append(fn())
        times.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(times)


def _interleaved(
    ours: Callable[[], Any], peer: Callable[[], Any], repeats: int, peer_repeats: int
) -> tuple[float, float, Any, Any]:
    """Median wall times (ms) of ``ours`` and ``peer``, alternated run by run."""
    t_ours: list[float] = []
    t_peer: list[float] = []
    r_ours: Any = None
    r_peer: Any = None
    for k in range(max(repeats, peer_repeats)):
        if k < repeats:
            t0 = time.perf_counter()
            r_ours = ours()
            t_ours.append(time.perf_counter() - t0)
        if k < peer_repeats:
            t0 = time.perf_counter()
            r_peer = peer()
            t_peer.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(t_ours), 1e3 * statistics.median(t_peer), r_ours, r_peer


def _pot_marginal_error(
    P: FloatArray, a: FloatArray, b: FloatArray, logu: FloatArray, logv: FloatArray, eps: float,
    tau: float,
) -> float:  # fmt: skip
    """Our marginal error (max log-ratio violation of P1 = a e^{-f/tau}, ...) of POT's exit."""
    f = eps * logu
    g = eps * logv
    with np.errstate(divide="ignore", invalid="ignore"):
        row = np.abs(np.log(P.sum(1)) - (np.log(a) - f / tau))
        col = np.abs(np.log(P.sum(0)) - (np.log(b) - g / tau))
    return float(max(np.max(row), np.max(col)))


def _row(
    name: str, ours_ms: float, peer: str, peer_ms: float, iterations: int, notes: str
) -> dict[str, Any]:
    return {
        "name": name,
        "median_ms": round(ours_ms, 3),
        "peer": peer,
        "peer_median_ms": round(peer_ms, 3),
        "ratio": round(peer_ms / ours_ms, 2) if ours_ms > 0 else float("inf"),
        "iterations": iterations,
        "notes": notes,
    }


def production_settings(kind: str) -> tuple[tuple[int, int], float, float, float]:
    """``(resolution, epsilon, tau, tol)`` the image term runs with by default for ``kind``
    (read from :class:`~geoservo.transport.image_error.ImageTermSettings`, their one home)."""
    from geoservo.transport.image_error import ImageTermSettings
    from geoservo.transport.measure import MeasureSettings

    s = ImageTermSettings(measure=MeasureSettings(kind=kind))  # type: ignore[arg-type]
    return tuple(s.measure.resolution), s.eps, s.tau_value, s.tol  # type: ignore[return-value]


def _grid_rows(
    repeats: int,
    peer_repeats: int,
    quick: bool,
    production: bool = False,
) -> list[dict[str, Any]]:
    """Cold and warm grid solves against POT; ``production``: at the image term's default
    resolution, epsilon, tau and tol (else 60x80 (30x40 quick), eps 1e-2, tol 1e-6)."""
    import ot

    if production:
        shape, eps, tau, tol = production_settings("grid")
    else:
        shape = (30, 40) if quick else (60, 80)
        eps, tau, tol = 1e-2, 1.0, 1e-6
    spacing = 1.0 / shape[1]
    hole = shape[0] // 3
    n_px = shape[0] * shape[1]
    A = plate_depth(shape, (0, 0), hole) / n_px
    B = plate_depth(shape, (2, 3), hole) / n_px
    B_prev = plate_depth(shape, (2, 2), hole) / n_px
    ii, jj = np.mgrid[0 : shape[0], 0 : shape[1]]
    pix = np.stack([ii.ravel(), jj.ravel()], 1) * spacing
    pix3 = np.column_stack([pix, np.zeros(n_px)])
    M = squared_distances(pix3, pix3)
    a, b, b_prev = A.ravel(), B.ravel(), B_prev.ravel()
    kw: dict[str, Any] = dict(epsilon=eps, tau=tau, spacing=spacing, tol=tol, max_iter=10_000)

    def pot(target: FloatArray, warm: tuple[FloatArray, FloatArray] | None = None) -> Any:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return ot.unbalanced.sinkhorn_unbalanced(
                a, target, M, eps, tau, method="sinkhorn", warmstart=warm,
                numItermax=100_000, stopThr=tol, log=True,
            )  # fmt: skip

    rows = []
    ours_ms, peer_ms, res, (P, log) = _interleaved(
        lambda: sinkhorn_grid(A, B, **kw), lambda: pot(b), repeats, peer_repeats
    )
    dev = float(np.max(np.abs(res.dense_plan() - P)) / np.max(P))
    pot_err = _pot_marginal_error(P, a, b, log["logu"], log["logv"], eps, tau)
    tag = "_production" if production else ""
    common = (
        f"{shape[0]}x{shape[1]} plate-with-hole depth histogram, target shifted (2,3) px, "
        f"spacing 1/{shape[1]}, eps={eps:g}, tau={tau}, tol=stopThr={tol}"
        + (" (the image term's defaults)" if production else "")
        + "; "
    )
    rows.append(
        _row(
            f"grid_{shape[0]}x{shape[1]}{tag}_cold",
            ours_ms,
            "ot.unbalanced.sinkhorn_unbalanced(method='sinkhorn'), dense cost",
            peer_ms,
            res.iterations,
            common
            + f"POT {len(log['err'])} iterations; plan max rel. difference {dev:.1e}; exit "
            f"marginal error ours {res.marginal_error:.1e}, POT {pot_err:.1e}; "
            f"{peer_repeats} POT runs",
        )
    )

    prev = sinkhorn_grid(A, B_prev, **kw)
    _, log_prev = pot(b_prev)
    init = (prev.f, prev.g)
    warm_pot = (log_prev["logu"], log_prev["logv"])
    ours_ms, peer_ms, res, (P, log) = _interleaved(
        lambda: sinkhorn_grid(A, B, init=init, **kw), lambda: pot(b, warm_pot), repeats,
        peer_repeats,
    )  # fmt: skip
    dev = float(np.max(np.abs(res.dense_plan() - P)) / np.max(P))
    rows.append(
        _row(
            f"grid_{shape[0]}x{shape[1]}{tag}_warm",
            ours_ms,
            "ot.unbalanced.sinkhorn_unbalanced(method='sinkhorn', warmstart=previous frame)",
            peer_ms,
            res.iterations,
            common
            + "warm start from the previous frame (target at (2,2) px); "
            f"POT {len(log['err'])} iterations; plan max rel. difference {dev:.1e}",
        )
    )
    return rows


def _cloud_rows(repeats: int, peer_repeats: int, quick: bool) -> list[dict[str, Any]]:
    import ot

    n = 500 if quick else 2000
    eps, tau, tol = 3e-3, 1.0, 1e-6
    depth = plate_depth()
    x, a = depth_cloud(depth, n, seed=0)
    y0, b = depth_cloud(depth, n, seed=1)
    motion = _rotation(*np.deg2rad([1.0, 2.0, -1.0])), np.array([0.01, -0.005, 0.01])
    motion_prev = _rotation(*np.deg2rad([0.8, 1.6, -0.8])), np.array([0.008, -0.004, 0.008])
    y = y0 @ motion[0].T + motion[1]
    y_prev = y0 @ motion_prev[0].T + motion_prev[1]
    M = squared_distances(x, y)
    M_prev = squared_distances(x, y_prev)
    kw: dict[str, Any] = dict(epsilon=eps, tau=tau, tol=tol, max_iter=10_000)
    common = (
        f"plate-with-hole depth scene back-projected, n=m={n}, target after a 1-2 deg / 1 cm "
        f"camera motion, costs in [0, {M.max():.2f}] m^2, eps={eps}, tau={tau}, "
        f"tol=stopThr={tol}; POT given the cost matrix; "
    )

    def pot(method: str, cost: FloatArray, warm: Any = None, thr: float = tol) -> Any:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return ot.unbalanced.sinkhorn_unbalanced(
                a, b, cost, eps, tau, method=method, warmstart=warm, numItermax=100_000,
                stopThr=thr, log=True,
            )  # fmt: skip

    ref = sinkhorn(x, a, y, b, epsilon=eps, tau=tau, tol=1e-10, max_iter=20_000).plan
    rows = []
    best: tuple[float, str] | None = None
    for method in ("sinkhorn", "sinkhorn_translation_invariant"):
        ours_ms, peer_ms, res, (P, log) = _interleaved(
            lambda: sinkhorn(x, a, y, b, **kw), functools.partial(pot, method, M), repeats,
            peer_repeats,
        )  # fmt: skip
        dev = float(np.max(np.abs(P - ref)) / np.max(ref))
        ours_dev = float(np.max(np.abs(res.plan - ref)) / np.max(ref))
        correct = dev < 1e-3
        if correct and (best is None or peer_ms < best[0]):
            best = (peer_ms, method)
        rows.append(
            _row(
                f"cloud_{n}_cold[{method}]",
                ours_ms,
                f"ot.unbalanced.sinkhorn_unbalanced(method='{method}')",
                peer_ms,
                res.iterations,
                common
                + f"POT {len(log['err'])} iterations, plan max rel. deviation from a tol=1e-10 "
                f"solution {dev:.1e} ({'correct' if correct else 'WRONG'}), ours {ours_dev:.1e}; "
                f"{peer_repeats} POT runs",
            )
        )

    method = best[1] if best is not None else "sinkhorn"
    prev = sinkhorn(x, a, y_prev, b, **kw)
    _, log_prev = pot(method, M_prev)
    init = (prev.f, prev.g)
    warm_pot = (log_prev["logu"], log_prev["logv"])
    ours_ms, peer_ms, res, (P, log) = _interleaved(
        lambda: sinkhorn(x, a, y, b, init=init, **kw), lambda: pot(method, M, warm_pot),
        repeats, peer_repeats,
    )  # fmt: skip
    dev = float(np.max(np.abs(P - ref)) / np.max(ref))
    rows.append(
        _row(
            f"cloud_{n}_warm",
            ours_ms,
            f"ot.unbalanced.sinkhorn_unbalanced(method='{method}', warmstart=previous frame)",
            peer_ms,
            res.iterations,
            common
            + f"warm start from the previous frame (0.8x the motion); POT {len(log['err'])} "
            f"iterations, plan deviation {dev:.1e}",
        )
    )

    # POT's log-stabilised method at small epsilon: fast, but its plan is wrong.
    eps_s, tau_s = 1e-3, 1.0
    ref_s = sinkhorn(x, a, y, b, epsilon=eps_s, tau=tau_s, tol=1e-10, max_iter=20_000).plan

    def pot_stab() -> Any:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return ot.unbalanced.sinkhorn_unbalanced(
                a, b, M, eps_s, tau_s, method="sinkhorn_stabilized", numItermax=100_000,
                stopThr=tol, log=True,
            )  # fmt: skip

    ours_ms, peer_ms, res, (P, log) = _interleaved(
        lambda: sinkhorn(x, a, y, b, epsilon=eps_s, tau=tau_s, tol=tol, max_iter=10_000),
        pot_stab, repeats, peer_repeats,
    )  # fmt: skip
    dev = float(np.max(np.abs(P - ref_s)) / np.max(ref_s))
    ours_dev = float(np.max(np.abs(res.plan - ref_s)) / np.max(ref_s))
    rows.append(
        _row(
            f"cloud_{n}_cold_eps{eps_s:g}[sinkhorn_stabilized]",
            ours_ms,
            "ot.unbalanced.sinkhorn_unbalanced(method='sinkhorn_stabilized')",
            peer_ms,
            res.iterations,
            f"eps={eps_s}, tau={tau_s}, same clouds; POT plan max rel. deviation from a "
            f"tol=1e-10 solution {dev:.2f} ({'WRONG' if dev > 1e-3 else 'correct'}; mass "
            f"{P.sum():.4f} vs {ref_s.sum():.4f}), ours {ours_dev:.1e}",
        )
    )
    return rows


def _cloud_production_rows(repeats: int, peer_repeats: int) -> list[dict[str, Any]]:
    """Cold cloud solve at the image term's defaults: one point per cell of its working
    resolution, its epsilon (m^2), tau, tol and iteration cap, against POT's ``'sinkhorn'``
    (one POT run, capped at the image term's iteration cap)."""
    import ot

    shape, eps, tau, tol = production_settings("cloud")
    n = shape[0] * shape[1]
    depth = plate_depth()
    x, a = depth_cloud(depth, n, seed=0)
    y0, b = depth_cloud(depth, n, seed=1)
    R, t = _rotation(*np.deg2rad([1.0, 2.0, -1.0])), np.array([0.01, -0.005, 0.01])
    y = y0 @ R.T + t
    M = squared_distances(x, y)

    def pot() -> Any:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return ot.unbalanced.sinkhorn_unbalanced(
                a, b, M, eps, tau, method="sinkhorn", numItermax=1000, stopThr=tol, log=True
            )

    ours_ms, peer_ms, res, (P, log) = _interleaved(
        lambda: sinkhorn(x, a, y, b, epsilon=eps, tau=tau, tol=tol, max_iter=10_000),
        pot, min(repeats, 3), 1,
    )  # fmt: skip
    ref = sinkhorn(x, a, y, b, epsilon=eps, tau=tau, tol=1e-8, max_iter=20_000).plan
    with np.errstate(invalid="ignore"):
        dev = float(np.max(np.abs(P - ref)) / np.max(ref)) if np.all(np.isfinite(P)) else np.nan
    ours_dev = float(np.max(np.abs(res.plan - ref)) / np.max(ref))
    return [
        _row(
            f"cloud_{n}_production_cold",
            ours_ms,
            "ot.unbalanced.sinkhorn_unbalanced(method='sinkhorn')",
            peer_ms,
            res.iterations,
            f"n=m={n} (one point per cell of {shape[0]}x{shape[1]}), eps={eps:g} m^2, tau={tau}, "
            f"tol=stopThr={tol} (the image term's defaults); POT {len(log['err'])} iterations "
            "(capped at 1000, the image term's max_iter; one POT run); "
            "plan max rel. deviation from a tol=1e-8 solution: POT "
            f"{'non-finite' if not np.isfinite(dev) else f'{dev:.1e}'}, ours {ours_dev:.1e}",
        )
    ]


def run_transport_benchmarks(repeats: int = 5, quick: bool = False) -> list[dict[str, Any]]:
    """Time :func:`sinkhorn_grid` and :func:`sinkhorn` against POT; one dict per case.

    Each dict has ``name``, ``median_ms`` (ours), ``peer`` (the POT call), ``peer_median_ms``,
    ``ratio`` (``peer_median_ms / median_ms``: > 1 means ours is faster), ``iterations``
    (ours, all epsilon-scaling stages), ``notes`` (problem, POT iterations, agreement of the
    plans, exit marginal errors). POT runs ``min(repeats, 3)`` times per case (it takes
    seconds per solve); ``quick`` uses a 30x40 grid and 500-point clouds with one repeat.
    Wall-clock times on a shared machine are noisy: runs are interleaved so both solvers
    see the same load, and medians are reported.
    """
    if repeats < 1:
        raise ValueError(f"repeats must be >= 1, got {repeats}")
    if quick:
        repeats = 1
    peer_repeats = min(repeats, 3)
    return (
        _grid_rows(repeats, peer_repeats, quick)
        + _grid_rows(repeats, peer_repeats, quick, production=True)
        + _cloud_rows(repeats, peer_repeats, quick)
        + _cloud_production_rows(repeats, peer_repeats)
    )
