"""Sweep throughput: trials per minute with 1 and N local workers, and one trial's cost against
one ``geoservo run`` pose (``geoservo bench --sweep FILE``)."""

from __future__ import annotations

import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

from geoservo.sweep.config import SweepConfig
from geoservo.sweep.runner import run_sweep


def sweep_benchmarks(config: SweepConfig, workers: tuple[int, ...] = (1, 2)) -> list[dict[str, Any]]:
    """Rows in the ``geoservo bench`` layout: pairs per minute per worker count (peer: 1 worker),
    and the median wall time of one pair against one pose of ``run_experiment`` on the base."""
    from geoservo.experiment import run_experiment

    rows: list[dict[str, Any]] = []
    per_minute: dict[int, float] = {}
    walls: list[float] = []
    for n in workers:
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            result = run_sweep(config, Path(tmp) / "out", workers=n)
            wall = time.perf_counter() - t0
        per_minute[n] = 60.0 * len(result) / wall
        if n == 1:
            walls = [float(r["wall_s"]) for r in result if r["wall_s"] == r["wall_s"]]
    for n in workers:
        rows.append(
            {
                "name": f"sweep '{config.name}': pairs per minute, {n} worker(s)",
                "median_ms": 60e3 / per_minute[n],
                "peer": "1 worker",
                "peer_median_ms": 60e3 / per_minute[workers[0]],
                "ratio": per_minute[n] / per_minute[workers[0]],
                "pairs_per_minute": per_minute[n],
            }
        )
    t0 = time.perf_counter()
    run_experiment(config.base)
    one_pose = time.perf_counter() - t0
    pair = statistics.median(walls) if walls else float("nan")
    rows.append(
        {
            "name": "one sweep pair (trial x controller, in a warm worker)",
            "median_ms": 1e3 * pair,
            "peer": "one geoservo run pose of the base (cold: model, simulator, renderer)",
            "peer_median_ms": 1e3 * one_pose,
            "ratio": one_pose / pair,
        }
    )
    return rows


__all__ = ["sweep_benchmarks"]
