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
    and per controller the median wall time of a pair (the first three trials) against the same
    trials run cold through ``run_experiment`` (what one ``geoservo run`` pose costs)."""
    from geoservo.experiment import run_experiment

    rows: list[dict[str, Any]] = []
    per_minute: dict[int, float] = {}
    walls: dict[tuple[str, int], float] = {}
    for n in workers:
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            result = run_sweep(config, Path(tmp) / "out", workers=n)
            wall = time.perf_counter() - t0
        per_minute[n] = 60.0 * len(result) / wall
        if n == 1:
            walls = {(r["controller"], r["trial"]): float(r["wall_s"]) for r in result}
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
    from geoservo.sweep.sampling import draw_trials
    from geoservo.sweep.trial import trial_scenario

    trials = draw_trials(config)[:3]
    for controller in config.controllers:
        ours = [w for (c, i), w in walls.items() if c == controller and i < len(trials)]
        peer = []
        for trial in trials:  # the same trials, each a cold geoservo run (model, simulator, renderer)
            t0 = time.perf_counter()
            run_experiment(trial_scenario(config, trial, controller))
            peer.append(time.perf_counter() - t0)
        pair, one_pose = statistics.median(ours), statistics.median(peer)
        rows.append(
            {
                "name": f"one sweep pair, {controller} (in a warm worker)",
                "median_ms": 1e3 * pair,
                "peer": f"the same trial as one geoservo run pose, {controller} (cold)",
                "peer_median_ms": 1e3 * one_pose,
                "ratio": one_pose / pair,
            }
        )
    return rows


__all__ = ["sweep_benchmarks"]
