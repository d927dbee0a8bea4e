"""Compute time per camera frame with and without a Rerun recording (same process, same run).

Runs the disturbance scenario (hybrid mode, the image term on every frame) from one
pose for ``--seconds`` of simulated time, alternately without and with the recorder
(``--repeats`` times each), and prints the median and 95th percentile of the loop's
``compute_ms`` (arm terms, image estimate and law) and ``loop_ms`` (plus reading the
depth frame) per camera frame, pooled over the repeats.

    MUJOCO_GL=egl python examples/rerun_overhead.py --seconds 3 --repeats 2

Needs the extra ``[viewer]`` (rerun-sdk).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import tempfile
from pathlib import Path

import numpy as np

from geoservo.recording.sim_run import run_recorded
from geoservo.scenario import load_scenario


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--scenario", default="disturbance")
    p.add_argument("--pose", default="pose2")
    p.add_argument("--seconds", type=float, default=3.0, help="simulated time per run (s)")
    p.add_argument("--repeats", type=int, default=2)
    args = p.parse_args()
    scenario = load_scenario(args.scenario).with_initial([args.pose])
    scenario = dataclasses.replace(scenario, run=dataclasses.replace(scenario.run, max_time=args.seconds))
    samples: dict[str, dict[str, list[float]]] = {
        "without": {"compute_ms": [], "loop_ms": []},
        "with --rerun": {"compute_ms": [], "loop_ms": []},
    }
    dropped, size = 0, 0.0
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(args.repeats):
            for label in samples:
                path = None if label == "without" else Path(tmp) / f"run{i}.rrd"
                result, recorder = run_recorded(scenario, path)
                for key in ("compute_ms", "loop_ms"):
                    samples[label][key].extend(float(v) for v in result.runs[0].rows[key][1:])
                if path is not None and recorder is not None:
                    size = path.stat().st_size / 1e6
                    dropped += recorder.dropped
    print(f"{args.scenario}/{args.pose}, {args.seconds} s simulated x {args.repeats} runs each "
          f"(first frame of each run left out); last recording {size:.1f} MB, "
          f"{dropped} frames dropped in all")  # fmt: skip
    print("| recording | frames | compute_ms median | compute_ms p95 | loop_ms median | loop_ms p95 |")
    print("|---|---|---|---|---|---|")
    for label, s in samples.items():
        c, lp = np.asarray(s["compute_ms"]), np.asarray(s["loop_ms"])
        print(f"| {label} | {c.size} | {np.median(c):.2f} | {np.percentile(c, 95):.2f} "
              f"| {np.median(lp):.2f} | {np.percentile(lp, 95):.2f} |")  # fmt: skip
    # the simulated runs are deterministic: frame k of a run with and without the recorder is
    # the same state, so the per-frame difference removes the state's own variation
    a = np.asarray(samples["with --rerun"]["compute_ms"])
    b = np.asarray(samples["without"]["compute_ms"])
    n = min(a.size, b.size)
    d = a[:n] - b[:n]
    print(f"paired per-frame compute_ms difference (with - without): median {np.median(d):+.2f} ms, "
          f"p5 {np.percentile(d, 5):+.2f}, p95 {np.percentile(d, 95):+.2f} ({n} frames)")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
