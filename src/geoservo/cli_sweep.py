"""The ``geoservo sweep`` sub-command: Monte Carlo trials on local processes or a Dask cluster.

``geoservo sweep SWEEP.toml --out DIR [--workers N] [--scheduler tcp://HOST:PORT] [--resume]``
writes ``DIR/trials/*.json`` (one per finished trial x controller, at once), then
``DIR/trials.csv``, ``DIR/summary.json`` and ``DIR/figures/``. Exit codes: 0 done,
2 bad input (one line naming the field), 130 interrupted (finished trials are kept:
``--resume`` goes on from them).
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)


def cmd_sweep(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from geoservo.sweep import load_sweep, run_sweep
    from geoservo.sweep.report import summarize, write_report

    config = load_sweep(args.sweep)
    out = Path(args.out)
    total = config.trials * len(config.controllers)
    bar = tqdm(total=total, desc=config.name, unit="trial", disable=args.quiet, file=sys.stderr)

    def on_row(row: dict[str, Any], progress: Any, todo: int) -> None:
        if bar.n == 0 and todo < total:
            bar.update(total - todo)  # finished before (--resume)
        bar.update(1)
        bar.set_postfix(success=f"{100 * progress.succeeded / progress.done:.0f}%", refresh=False)

    t0 = time.perf_counter()
    try:
        rows = run_sweep(
            config, out, workers=args.workers, scheduler=args.scheduler, resume=args.resume, on_row=on_row
        )
    finally:
        bar.close()
    wall = time.perf_counter() - t0
    written = write_report(out, rows, config)
    stats = summarize(rows, config.controllers)["controllers"]
    sys.stdout.write(
        f"{'controller':<12} {'trials':>6} {'success':>8} {'95% CI':>14} {'pos mm':>8} {'rot deg':>8}\n"
    )
    for c, s in stats.items():
        lo, hi = s["success_rate_95ci"]
        sys.stdout.write(
            f"{c:<12} {s['trials']:>6d} {100 * s['success_rate']:>7.0f}% {100 * lo:>6.0f}-{100 * hi:<4.0f}%  "
            f"{1e3 * s['median_final_position_error_m']:>8.2f} {s['median_final_rotation_error_deg']:>8.3f}\n"
        )
    files = ", ".join(str(p) for p in written if p.suffix != ".png")
    sys.stdout.write(f"wrote {files}, {out / 'figures'}/ in {wall:.0f} s\n")
    return 0


def register(subparsers: Any) -> None:
    """Add ``sweep`` to the ``geoservo`` parser."""
    p = subparsers.add_parser(
        "sweep",
        help="Monte Carlo sweep: scenario perturbations x controllers (local processes or Dask)",
        description=(
            "Draw the sweep file's trials (seeded: the same seed gives the same trials whatever "
            "the number of workers), run every controller on each (paired trials) through the "
            "pipeline of `geoservo run`, and write DIR/trials/*.json as each finishes, then "
            "DIR/trials.csv, DIR/summary.json and DIR/figures/."
        ),
    )
    p.add_argument("sweep", type=Path, help="sweep TOML (e.g. sweeps/compare.toml)")
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.add_argument("--workers", type=int, default=1, help="local worker processes (default 1)")
    p.add_argument(
        "--scheduler", default=None, metavar="ADDRESS", help="Dask scheduler, e.g. tcp://10.0.0.5:8786"
    )
    p.add_argument(
        "--resume", action="store_true", help="finish a sweep begun in --out (skip its finished trials)"
    )
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_sweep)


__all__ = ["cmd_sweep", "register"]
