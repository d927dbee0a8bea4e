"""A sweep's results a person can read: ``trials.csv``, ``summary.json`` and figures.

``trials.csv`` (CSV, not Parquet: it opens in any spreadsheet or ``pandas.read_csv`` and needs
no extra dependency for a few thousand rows) has one row per trial x controller: ``trial``,
``controller``, ``converged``, the sampled factors, the final errors to the true target,
the time to converge, the median compute time, the saturated servo steps and the failure
reason. ``wall_s`` and ``compute_ms_median`` are measured on the machine (they differ from
run to run); every other column is determined by the sweep file.

``summary.json``: per controller, the success rate with its 95 % Wilson interval, the
median final errors and the time-to-converge quartiles of the successful trials; and the
paired comparison (for each two controllers, the trials where one succeeded and the
other failed).
"""

from __future__ import annotations

import csv
import io
import logging
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from geoservo.files import atomic_write_text
from geoservo.results import write_summary

log = logging.getLogger(__name__)

#: the columns that are measured, not determined by the sweep file
MEASURED = ("wall_s", "compute_ms_median")
FIRST = ("trial", "controller", "converged")


def wilson_interval(successes: int, n: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """The 95 % Wilson score interval of a success rate (``(nan, nan)`` for ``n = 0``)."""
    if n == 0:
        return math.nan, math.nan
    p = successes / n
    den = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return max(0.0, centre - half), min(1.0, centre + half)


def columns(rows: Sequence[dict[str, Any]]) -> list[str]:
    keys: list[str] = list(FIRST)
    for r in rows:
        keys.extend(k for k in r if k not in keys)
    return keys


def table_csv(rows: Sequence[dict[str, Any]]) -> str:
    """The rows as CSV text (numbers with full precision)."""
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=columns(rows), lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({k: repr(v) if isinstance(v, float) else v for k, v in r.items()})
    return buf.getvalue()


def summarize(rows: Sequence[dict[str, Any]], controllers: Sequence[str]) -> dict[str, Any]:
    """Per controller statistics and the paired comparison."""
    out: dict[str, Any] = {"controllers": {}, "paired": {}}
    by: dict[str, dict[int, dict[str, Any]]] = {c: {} for c in controllers}
    for r in rows:
        by.setdefault(r["controller"], {})[r["trial"]] = r
    for c in controllers:
        rs = list(by[c].values())
        ok = [r for r in rs if r["converged"]]
        lo, hi = wilson_interval(len(ok), len(rs))
        ttc = np.array([r["time_to_converge_s"] for r in ok], dtype=float)
        failures: dict[str, int] = {}
        for r in rs:
            if not r["converged"]:
                reason = str(r["failure"]).split(":")[0] or "unknown"
                failures[reason] = failures.get(reason, 0) + 1
        out["controllers"][c] = {
            "trials": len(rs),
            "successes": len(ok),
            "success_rate": len(ok) / len(rs) if rs else math.nan,
            "success_rate_95ci": [lo, hi],
            "median_final_position_error_m": _median([r["final_position_error_m"] for r in rs]),
            "median_final_rotation_error_deg": _median([r["final_rotation_error_deg"] for r in rs]),
            "time_to_converge_s_quartiles": [float(np.quantile(ttc, q)) for q in (0.25, 0.5, 0.75)]
            if ttc.size
            else None,
            "failures": failures,
        }
    for a in controllers:
        for b in controllers:
            if a == b:
                continue
            common = set(by[a]) & set(by[b])
            out["paired"][f"{a}>{b}"] = sum(
                1 for t in common if by[a][t]["converged"] and not by[b][t]["converged"]
            )
    return out


def _median(values: Sequence[float]) -> float:
    v = np.array([x for x in values if x is not None and np.isfinite(x)], dtype=float)
    return float(np.median(v)) if v.size else math.nan


def write_report(out: Path, rows: Sequence[dict[str, Any]], config: Any) -> list[Path]:
    """``trials.csv``, ``summary.json`` and ``figures/*.png`` in ``out``; returns the paths.

    A failing figure is logged and skipped (the table and the summary are never lost to it).
    """
    atomic_write_text(out / "trials.csv", table_csv(rows))
    content = {
        "name": config.name,
        "seed": config.seed,
        "trials": config.trials,
        "success": {"position_m": config.success_position, "rotation_deg": config.success_rotation_deg},
        **summarize(rows, config.controllers),
    }
    write_summary(out / "summary.json", content)
    written = [out / "trials.csv", out / "summary.json"]
    try:
        from geoservo.sweep.figures import write_figures

        written.extend(write_figures(rows, config.controllers, out / "figures"))
    except Exception as exc:  # figures are a convenience
        log.warning("sweep figures failed: %s", exc)
    return written


__all__ = ["MEASURED", "summarize", "table_csv", "wilson_interval", "write_report"]
