"""The loop's compute time per camera frame with and without a Rerun recording
(``geoservo bench --rerun``).

Runs a scenario from one pose for a few seconds of simulated time, alternately without
and with the recorder, in one process; the loop's ``compute_ms`` (arm terms, image
estimate and law) per camera frame is pooled over the repeats. The simulated runs are
deterministic, so frame ``k`` is the same state with and without the recorder: the paired
per-frame difference removes the state's own variation.
"""

from __future__ import annotations

import dataclasses
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from geoservo.recording.sim_run import run_recorded
from geoservo.scenario import Scenario


def recording_overhead(scenario: Scenario, pose: str, seconds: float, repeats: int) -> dict[str, Any]:
    """``compute_ms`` / ``loop_ms`` samples (first frame of each run left out) without and with.

    Returns:
        ``{"without": {"compute_ms", "loop_ms"}, "with": {...}}`` (lists of ms),
        ``"dropped"`` (frames the recorder dropped, all runs) and ``"megabytes"`` (last file).
    """
    scenario = scenario.with_initial([pose])
    scenario = dataclasses.replace(scenario, run=dataclasses.replace(scenario.run, max_time=seconds))
    samples: dict[str, dict[str, list[float]]] = {
        label: {"compute_ms": [], "loop_ms": []} for label in ("without", "with")
    }
    dropped, size = 0, 0.0
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(repeats):
            for label in samples:
                path = None if label == "without" else Path(tmp) / f"run{i}.rrd"
                result, recorder = run_recorded(scenario, path)
                for key in ("compute_ms", "loop_ms"):
                    samples[label][key].extend(float(v) for v in result.runs[0].rows[key][1:])
                if path is not None and recorder is not None:
                    size = path.stat().st_size / 1e6
                    dropped += recorder.dropped
    return {**samples, "dropped": dropped, "megabytes": size}


def overhead_rows(
    scenario: Scenario, pose: str = "pose2", seconds: float = 3.0, repeats: int = 2
) -> list[dict[str, Any]]:
    """Benchmark rows (``geoservo bench`` layout): compute per frame with the recorder, against
    without it."""
    from geoservo.bench import row

    r = recording_overhead(scenario, pose, seconds, repeats)
    w, wo = np.asarray(r["with"]["compute_ms"]), np.asarray(r["without"]["compute_ms"])
    n = min(w.size, wo.size)
    paired = w[:n] - wo[:n]
    return [row(
        f"compute per camera frame with --rerun ({scenario.name}, {pose})", float(np.median(w)),
        "the same run without a recording", float(np.median(wo)),
        p95_ms=float(np.percentile(w, 95)), peer_p95_ms=float(np.percentile(wo, 95)),
        paired_median_ms=float(np.median(paired)), paired_p5_ms=float(np.percentile(paired, 5)),
        paired_p95_ms=float(np.percentile(paired, 95)), frames=int(n),
        loop_median_ms=float(np.median(r["with"]["loop_ms"])),
        peer_loop_median_ms=float(np.median(r["without"]["loop_ms"])),
        dropped=r["dropped"], megabytes=r["megabytes"], seconds=seconds, repeats=repeats,
    )]  # fmt: skip


__all__ = ["overhead_rows", "recording_overhead"]
