"""The classical baselines on the paper's poses: one markdown row per mode and pose.

    MUJOCO_GL=egl PYTHONPATH=src python examples/baselines_table.py \
        --modes pbvs ibvs dense_depth [--pose pose1] [--max-time 30] \
        [--set corners=truth] [--set interaction=mean] [--tol 0.0005 0.05] [--save DIR]

Every run is the paper scenario in the velocity drive, through ``geoservo.servo.run_servo``
(what ``geoservo run --mode MODE --drive velocity`` runs); ``--set`` overrides
``[controller.classical]`` keys, ``--tol`` the position (m) and rotation (deg) tolerances.
Columns: converged, time (simulated s) to convergence or the end, final position and
rotation errors to the taught pose, the law's own final error (``classical_error``:
PBVS |e| m+rad, IBVS RMS corner px, dense depth RMS residual m), the servo steps at a
speed limit, and the median loop time (wall ms per camera frame).
"""

from __future__ import annotations

import argparse
import os
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")


def _value(text: str) -> object:
    for cast in (int, float):
        try:
            return cast(text)
        except ValueError:
            pass
    return text


def main(argv: list[str] | None = None) -> int:
    from geoservo.control.classical import classical_settings
    from geoservo.experiment import run_experiment
    from geoservo.results import write_trajectories
    from geoservo.scenario import load_scenario

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--modes", nargs="+", default=["pbvs", "ibvs", "dense_depth"])
    p.add_argument("--pose", action="append", help="only this initial pose (repeatable)")
    p.add_argument("--max-time", type=float, default=30.0)
    p.add_argument("--set", action="append", default=[], help="[controller.classical] KEY=VALUE")
    p.add_argument("--tol", nargs=2, type=float, default=None, metavar=("POS_M", "ROT_DEG"))
    p.add_argument("--save", type=Path, default=None, help="write MODE/trajectories.npz here")
    args = p.parse_args(argv)
    table = dict(kv.split("=", 1) for kv in args.set)
    classical = classical_settings({k: _value(v) for k, v in table.items()})
    base = load_scenario("paper")
    if args.pose:
        base = base.with_initial(args.pose)
    run = replace(base.run, max_time=args.max_time, snapshot_steps=(0,))
    if args.tol:
        run = replace(run, tol_position=args.tol[0], tol_rotation_deg=args.tol[1])
    print(f"settings: {classical}")
    print("| mode | pose | converged | time s | pos mm | rot deg | law error | saturated steps | loop ms |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for mode in args.modes:
        c = replace(base.controller, mode=mode, drive="velocity", classical=classical)
        result = run_experiment(replace(base, controller=c, run=run))
        for r in result.runs:
            err = r.last("classical_error") if "classical_error" in r.rows else float("nan")
            print(
                f"| {mode} | {r.name} | {'yes' if r.converged else 'NO'} | {r.last('t'):.2f} | "
                f"{1e3 * r.last('position_error'):.3f} | {np.degrees(r.last('rotation_error')):.4f} | "
                f"{err:.4g} | {r.saturated_steps} | {np.median(r.rows['loop_ms']):.1f} |",
                flush=True,
            )
        if args.save:
            write_trajectories(args.save / mode / "trajectories.npz", result.trajectories())
    return 0


if __name__ == "__main__":
    sys.exit(main())
