"""The ``geoservo`` command line.

``run`` (a scenario in simulation, by default the paper's experiment) and ``bench`` live
here; ``teach`` and ``servo`` (the hardware edge, and the simulator through the same loop)
in :mod:`geoservo.cli_live`; ``transport`` (the OT between two depth files) in
:mod:`geoservo.cli_transport`.
"""

from __future__ import annotations

import argparse
import importlib.util
import logging
import os
import sys
import time
from pathlib import Path
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")

log = logging.getLogger("geoservo")


def _cmd_run(args: argparse.Namespace) -> int:
    from geoservo.cli_progress import RunProgress, frames_of
    from geoservo.experiment import run_experiment
    from geoservo.pipeline import guard_summary, loop_settings, write_outputs
    from geoservo.results import format_table
    from geoservo.scenario import load_scenario, with_overrides

    scenario = with_overrides(load_scenario(args.scenario), mode=args.mode, drive=args.drive, poses=args.pose)
    out = Path(args.out)
    progress = RunProgress(frames_of(scenario.run.max_time, scenario.controller.camera_rate_hz), args.quiet)
    recorder = None
    if args.rerun is not None:
        from geoservo.recording.rerun_recorder import recorder_for

        recorder = recorder_for(args.rerun, scenario)

    def on_frame(name: str, k: int, run: Any) -> None:
        progress(name, k, run)
        if recorder is not None:
            recorder.on_frame(k, run)

    t0 = time.perf_counter()
    try:
        result = run_experiment(scenario, on_frame=on_frame, raise_errors=False, observer=recorder)
    finally:
        progress.close()
        if recorder is not None:
            recorder.close()
    wall = time.perf_counter() - t0
    error = result.error
    interrupted = any(o.interrupted for o in result.outcomes)
    extra = {
        "wall_time_s": wall,
        "mode": scenario.controller.mode,
        "drive": scenario.controller.drive,
        "converged": bool(result.outcomes) and all(o.converged for o in result.outcomes),
        "interrupted": interrupted,
        "error": None if error is None else f"{type(error).__name__}: {error}",
    }
    extra.update(guard_summary(result.outcomes, scenario.safety, loop_settings(scenario)))
    content, written = write_outputs(
        out, scenario.name, result.teaching, result.outcomes, extra, figures=not args.no_figures
    )
    if content["runs"]:
        print(format_table(content))
    print("wrote " + ", ".join(str(p) for p in written if p.suffix != ".png") + f" in {wall:.1f} s")
    if interrupted:
        print("geoservo: interrupted", file=sys.stderr)
        return 130
    if error is not None:
        print(f"geoservo: error: {type(error).__name__}: {' '.join(str(error).split())}", file=sys.stderr)
        return 1
    return 0 if extra["converged"] and len(result.outcomes) == len(scenario.initial) else 1


def _cmd_bench(args: argparse.Namespace) -> int:
    from geoservo.bench import format_bench, run_benchmarks

    if args.sweep is not None:
        from geoservo.sweep import load_sweep
        from geoservo.sweep.bench import sweep_benchmarks

        results = sweep_benchmarks(load_sweep(args.sweep), workers=(1, args.workers))
    elif args.rerun:
        from geoservo.recording.overhead import overhead_rows
        from geoservo.recording.rerun_recorder import VIEWER_EXTRA
        from geoservo.scenario import load_scenario

        if importlib.util.find_spec("rerun") is None:
            print(f"geoservo: error: bench --rerun needs rerun-sdk: {VIEWER_EXTRA}", file=sys.stderr)
            return 2
        scenario = load_scenario(args.scenario or "disturbance")
        results = overhead_rows(scenario, args.pose, args.seconds or 3.0, args.repeats_runs)
    elif args.ros:
        from geoservo.ros.cli import ROS_EXTRA

        if importlib.util.find_spec("rclpy") is None:
            print(f"geoservo: error: bench --ros needs ROS 2's rclpy: {ROS_EXTRA}", file=sys.stderr)
            return 2
        from geoservo.ros.latency import latency_rows

        params = {} if args.watchdog_periods is None else {"safety.watchdog_periods": args.watchdog_periods}
        results = latency_rows(tuple(args.ros_modes), args.seconds or 10.0, **params)
    else:
        results = run_benchmarks(repeats=args.repeats, quick=args.quick)
    print(format_bench(results))
    if args.json:
        import json

        Path(args.json).write_text(json.dumps(results, indent=2) + "\n")
    return 0


def build_parser() -> argparse.ArgumentParser:
    from geoservo.control.modes import DRIVES, MODES

    p = argparse.ArgumentParser(
        prog="geoservo",
        description="Geometric visual servoing via optimal transport (Canzini, Pope, Tiwari).",
    )
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = p.add_subparsers(dest="command", required=True)
    r = sub.add_parser("run", help="run a scenario in simulation (default: the paper's)")
    r.add_argument(
        "--scenario",
        default=None,
        help="scenario TOML, or the name of a shipped one: paper (default), disturbance",
    )
    r.add_argument("--out", type=Path, default=Path("runs/paper"), help="output folder")
    r.add_argument("--pose", action="append", help="run only this initial pose (repeatable)")
    r.add_argument("--mode", choices=MODES, help="override controller.mode (default: the scenario's)")
    r.add_argument("--drive", choices=DRIVES, help="override controller.drive (default: the scenario's)")
    r.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    r.add_argument(
        "--rerun", type=Path, default=None, metavar="FILE.rrd", help="also record the runs (geoservo view)"
    )
    r.add_argument("-q", "--quiet", action="store_true", help="no progress bars")
    r.set_defaults(func=_cmd_run)
    b = sub.add_parser("bench", help="benchmarks: controller step, simulator, rendering")
    b.add_argument("--repeats", type=int, default=200)
    b.add_argument("--quick", action="store_true", help="fewer repeats")
    b.add_argument("--json", type=Path, default=None, help="also write the results as JSON")
    what = b.add_mutually_exclusive_group()
    what.add_argument(
        "--sweep",
        type=Path,
        default=None,
        metavar="FILE",
        help="instead: the sweep's throughput (1 and N workers)",
    )
    b.add_argument("--workers", type=int, default=2, help="with --sweep: the N of the comparison (default 2)")
    what.add_argument(
        "--rerun",
        action="store_true",
        help="instead: compute per camera frame with and without a Rerun recording (extra [viewer])",
    )
    what.add_argument(
        "--ros", action="store_true", help="instead: the ROS node's publish-to-twist latency (extra [ros])"
    )
    b.add_argument(
        "--seconds", type=float, default=None, help="--rerun: simulated s per run (3); --ros: s per mode (10)"
    )
    b.add_argument("--scenario", default=None, help="--rerun: the scenario (default disturbance)")
    b.add_argument("--pose", default="pose2", help="--rerun: the initial pose (default pose2)")
    b.add_argument("--runs", dest="repeats_runs", type=int, default=2, help="--rerun: runs each way (2)")
    b.add_argument(
        "--modes", dest="ros_modes", nargs="+", default=["pose", "hybrid"], choices=MODES,
        help="--ros: the node's modes (default pose hybrid)",
    )  # fmt: skip
    b.add_argument(
        "--watchdog-periods", type=float, default=None,
        help="--ros: the loop watchdog in command periods (default: the scenario's, 5)",
    )  # fmt: skip
    b.set_defaults(func=_cmd_bench)
    from geoservo.cli_live import register as register_live
    from geoservo.cli_sweep import register as register_sweep
    from geoservo.cli_transport import register as register_transport
    from geoservo.cli_view import register as register_view
    from geoservo.emulator.cli import register as register_emulator
    from geoservo.ros.cli import register as register_ros

    register_live(sub)  # teach, servo: the hardware edge (and the simulator through the same loop)
    register_transport(sub)  # transport: OT between two recorded depth frames
    register_sweep(sub)  # sweep: Monte Carlo studies, local processes or a Dask cluster
    register_view(sub)  # view: Rerun recordings in the Rerun viewer
    register_ros(sub)  # ros: the servo as a ROS 2 node
    register_emulator(sub)  # xarm-emulator: an emulated xArm controller on the SDK's protocol
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.WARNING,
        format="%(levelname)s %(name)s: %(message)s",
    )
    from geoservo.errors import ScenarioError

    try:
        return int(args.func(args))
    except ScenarioError as exc:
        print(f"geoservo: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("geoservo: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
