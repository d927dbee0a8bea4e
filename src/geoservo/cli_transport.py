"""The ``geoservo transport`` sub-command: the image error F between two depth files.

``geoservo transport TARGET.npz CURRENT.npz [--kind grid|cloud] [--plot FILE]`` builds the
measures of the two depth maps (region of interest from TARGET), solves the unbalanced OT
problem, fits the rigid camera motion ``F`` (:mod:`geoservo.transport.image_error`) and
prints the solver's iterations, marginal error, cost, time and ``F`` (translation in mm,
rotation vector in degrees, the 4x4). ``F`` maps CURRENT camera-frame points to TARGET
camera-frame points: the camera must move by ``F^-1`` to see TARGET again.

File layout (that of the reference frames and of ``geoservo teach``): ``depth_image``
(uint16 z16 millimetres, 0 / 65535 invalid) or ``depth_m`` (float metres); optional ``pose``,
``q_vals``; optional intrinsics ``fx fy cx cy width height`` (default: the RealSense-like
pinhole of docs/equations.md section 5, fx = fy = 385, principal point at the image centre), optional
``min_range max_range depth_scale``, and ``T_flange_cam`` (then the flange-frame correction
is printed too).

Exit codes: 0 solved, 2 bad input (one line ``geoservo: error: ...`` on stderr).
"""

# ruff: noqa: T201 - a command-line front end: print is its output
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

from geoservo.errors import FileFormatError
from geoservo.files import load_depth_file

#: default working resolution of this offline command per measure kind (the closed loop's
#: default is 30 x 40 for both: camera rate)
OFFLINE_RESOLUTION = {"grid": (60, 80), "cloud": (30, 40)}


class _BadInputError(Exception):
    """Bad arguments (one line, exit 2)."""


def _print_F(label: str, F: Any) -> None:
    from geoservo.lie import SO3

    t_mm = 1e3 * F.translation
    rv = np.degrees(SO3(F.rotation).log())
    print(f"{label}:")
    print(f"  translation (mm):        {t_mm[0]:9.2f} {t_mm[1]:9.2f} {t_mm[2]:9.2f}")
    print(
        f"  rotation vector (deg):   {rv[0]:9.3f} {rv[1]:9.3f} {rv[2]:9.3f}"
        f"   (angle {np.linalg.norm(rv):.3f})"
    )
    for row in F.matrix:
        print("  [" + " ".join(f"{v:11.6f}" for v in row) + "]")


def _plot(path: Path, target: Any, current_mass: np.ndarray, err: Any, max_arrows: int) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4.4), constrained_layout=True)
    for ax, img, title in (
        (axes[0], current_mass, "current measure and transport to the target"),
        (axes[1], target.measure.mass, "target measure"),
    ):
        im = ax.imshow(np.where(img > 0, img, np.nan), cmap="viridis", interpolation="nearest")
        ax.set_title(title)
        ax.set_xlabel("column (cell)")
        ax.set_ylabel("row (cell)")
        fig.colorbar(im, ax=ax, shrink=0.8, label="mass")
    src, dst, w = err.source_cells, err.image_cells, err.map_weights
    ok = np.all(np.isfinite(dst), axis=1) & (w > 0)
    idx = np.flatnonzero(ok)
    if idx.size > max_arrows:
        idx = idx[:: int(np.ceil(idx.size / max_arrows))]
    if idx.size:
        axes[0].quiver(
            src[idx, 1], src[idx, 0], dst[idx, 1] - src[idx, 1], dst[idx, 0] - src[idx, 0],
            angles="xy", scale_units="xy", scale=1.0, color="red", width=0.003,
        )  # fmt: skip
        tb = target.measure.mass
        axes[1].contour(tb > 0, levels=[0.5], colors="white", linewidths=0.6)
        axes[0].contour(tb > 0, levels=[0.5], colors="white", linewidths=0.6, linestyles="--")
    fig.suptitle(
        f"{err.kind}: {err.iterations} iterations, marginal error {err.marginal_error:.1e}, "
        f"cost {err.cost:.3g}, {err.solve_ms:.0f} ms"
    )
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _cmd_transport(args: argparse.Namespace) -> int:
    from geoservo.lie import SE3
    from geoservo.transport.image_error import (
        ImageTermSettings,
        estimate_image_error,
        flange_correction,
        prepare_target,
    )
    from geoservo.transport.measure import MeasureSettings, depth_measure

    try:
        try:
            d_t, intr, extra_t = load_depth_file(Path(args.target))
            d_c, intr_c, _ = load_depth_file(Path(args.current))
        except FileFormatError as exc:
            raise _BadInputError(str(exc)) from exc
        if intr_c.shape != intr.shape:
            raise _BadInputError(
                f"{args.current}: image {intr_c.shape} differs from the target's {intr.shape}"
            )
        try:
            measure = MeasureSettings(
                kind=args.kind,
                resolution=tuple(args.resolution or OFFLINE_RESOLUTION[args.kind]),
                roi_band=tuple(args.band) if args.band else None,
                roi_margin=args.margin,
            )
            settings = ImageTermSettings(
                measure=measure, epsilon=args.epsilon, tau=args.tau, max_iter=args.max_iter
            )
            target = prepare_target(d_t, intr, settings)
            err = estimate_image_error(d_c, intr, target, settings)
        except ValueError as exc:
            raise _BadInputError(str(exc).splitlines()[0]) from exc
    except _BadInputError as exc:
        print(f"geoservo: error: {exc}", file=sys.stderr)
        return 2
    near, far = target.band
    if args.json:
        doc = {
            "kind": args.kind, "resolution": list(measure.resolution), "band": [near, far],
            "epsilon": settings.eps, "tau": settings.tau_value, "iterations": err.iterations,
            "refinements": err.refinements, "converged": err.converged,
            "marginal_error": err.marginal_error if np.isfinite(err.marginal_error) else None,
            "cost": err.cost if np.isfinite(err.cost) else None,
            "source_mass": err.source_mass, "target_mass": err.target_mass, "time_ms": err.solve_ms,
            "F": err.F.matrix.tolist(),
            "translation_mm": (1e3 * err.F.translation).tolist(),
        }  # fmt: skip
        print(json.dumps(doc, allow_nan=False))
        return 0
    print(f"measure: {args.kind} {measure.resolution[0]}x{measure.resolution[1]}, "
          f"band {near:.3f}-{far:.3f} m, mass {measure.mass}")  # fmt: skip
    print(f"epsilon {settings.eps:.3g}  tau {settings.tau_value:.3g}")
    print(f"iterations:      {err.iterations}  (converged: {'yes' if err.converged else 'no'})")
    print(f"marginal error:  {err.marginal_error:.3e}")
    print(f"cost:            {err.cost:.6g}")
    print(f"masses:          current {err.source_mass:.4f}, target {err.target_mass:.4f}")
    print(f"time:            {err.solve_ms:.1f} ms")
    _print_F("F (current camera frame -> target camera frame; move the camera by F^-1)", err.F)
    if "T_flange_cam" in extra_t:
        try:
            X = SE3.from_matrix(extra_t["T_flange_cam"], project=True)
            _print_F("flange correction X F^-1 X^-1", flange_correction(err.F, X))
        except ValueError:
            pass
    if args.plot is not None:
        cur = depth_measure(d_c, intr, measure, target.band)
        _plot(Path(args.plot), target, cur.mass, err, args.max_arrows)
        print(f"wrote {args.plot}")
    return 0


def register(subparsers: Any) -> None:
    """Add the ``transport`` sub-command to ``subparsers`` (``add_subparsers()``)."""
    p = subparsers.add_parser(
        "transport",
        help="OT image error F between a target and a current depth file",
        description=__doc__.split("\n\n")[1] if __doc__ else None,
    )
    p.add_argument("target", help="target depth npz (depth_image uint16 mm or depth_m)")
    p.add_argument("current", help="current depth npz (same layout)")
    p.add_argument("--kind", choices=("grid", "cloud"), default="grid", help="measure kind")
    p.add_argument("--plot", default=None, help="write a figure of the measures and the map")
    p.add_argument(
        "--band", type=float, nargs=2, metavar=("NEAR", "FAR"), default=None,
        help="region-of-interest depth band in metres (default: from the target)",
    )  # fmt: skip
    p.add_argument("--margin", type=float, default=0.10, help="auto band margin (m)")
    p.add_argument(
        "--resolution", type=int, nargs=2, metavar=("ROWS", "COLS"), default=None,
        help="working resolution (default 60 80 for grid, 30 40 for cloud: its dense solver grows "
        "with the square of the cells)",
    )  # fmt: skip
    p.add_argument("--epsilon", type=float, default=None, help="entropic regularisation")
    p.add_argument("--tau", type=float, default=None, help="marginal relaxation")
    p.add_argument("--max-iter", type=int, default=1000, help="solver iteration cap")
    p.add_argument("--max-arrows", type=int, default=300, help="arrows drawn with --plot")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of the text report")
    p.set_defaults(func=_cmd_transport)
