"""The ``geoservo`` command line.

``run`` (a scenario in simulation, by default the paper's experiment) and ``bench`` live
here; ``teach`` and ``servo`` (the hardware edge, and the simulator through the same loop)
in :mod:`geoservo.cli_live`; ``transport`` (the OT between two depth files) in
:mod:`geoservo.cli_transport`.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

log = logging.getLogger("geoservo")


def _cmd_run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from geoservo.experiment import run_experiment
    from geoservo.results import format_table, summary, write_summary, write_trajectories
    from geoservo.scenario import load_scenario

    scenario = load_scenario(args.scenario)
    if args.pose:
        scenario = scenario.with_initial(args.pose)
    if args.mode or args.drive:
        from dataclasses import replace

        c = scenario.controller
        scenario = replace(
            scenario,
            controller=replace(c, mode=args.mode or c.mode, drive=args.drive or c.drive),
        )
    out = Path(args.out)
    max_frames = int(scenario.run.max_time * scenario.controller.camera_rate_hz) + 1
    bars: dict[str, tqdm] = {}

    def on_frame(name: str, k: int, run: object) -> None:
        if name not in bars:
            for b in bars.values():
                b.close()
            bars[name] = tqdm(
                total=max_frames,
                desc=f"{name:<8}",
                unit="frame",
                leave=True,
                disable=args.quiet,
                file=sys.stderr,
            )
        bar = bars[name]
        bar.update(1)
        rows = run.rows  # type: ignore[attr-defined]
        bar.set_postfix(
            d=f"{rows['geodesic'][-1]:.3f}",
            mm=f"{1e3 * rows['position_error'][-1]:.2f}",
            deg=f"{57.2958 * rows['rotation_error'][-1]:.3f}",
            refresh=False,
        )

    t0 = time.perf_counter()
    result = run_experiment(scenario, on_frame=on_frame)
    for b in bars.values():
        b.close()
    wall = time.perf_counter() - t0
    content = summary(
        scenario.name,
        result.runs,
        {"wall_time_s": wall, "mode": scenario.controller.mode, "drive": scenario.controller.drive},
    )
    traj = result.trajectories()
    write_trajectories(out / "trajectories.npz", traj)
    write_summary(out / "summary.json", content)
    if not args.no_figures:
        from geoservo.plots import write_all_figures

        write_all_figures(traj, out / "figures")
    print(format_table(content))
    print(
        f"wrote {out / 'summary.json'}, {out / 'trajectories.npz'}, {out / 'figures'}/ "
        f"in {wall:.1f} s"
    )
    return 0 if all(r.converged for r in result.runs) else 1


def _cmd_bench(args: argparse.Namespace) -> int:
    from geoservo.bench import format_bench, run_benchmarks

    results = run_benchmarks(repeats=args.repeats, quick=args.quick)
    print(format_bench(results))
    if args.json:
        import json

        Path(args.json).write_text(json.dumps(results, indent=2) + "\n")
    return 0


def build_parser() -> argparse.ArgumentParser:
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
    r.add_argument("--mode", choices=["pose", "hybrid", "image"], help="override controller.mode")
    r.add_argument("--drive", choices=["torque", "velocity"], help="override controller.drive")
    r.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    r.add_argument("-q", "--quiet", action="store_true", help="no progress bars")
    r.set_defaults(func=_cmd_run)
    b = sub.add_parser("bench", help="benchmarks: controller step, simulator, rendering")
    b.add_argument("--repeats", type=int, default=200)
    b.add_argument("--quick", action="store_true", help="fewer repeats")
    b.add_argument("--json", type=Path, default=None, help="also write the results as JSON")
    b.set_defaults(func=_cmd_bench)
    from geoservo.cli_live import register as register_live
    from geoservo.cli_transport import register as register_transport
    from geoservo.cli_view import register as register_view
    from geoservo.ros.cli import register as register_ros

    register_live(sub)  # teach, servo: the hardware edge (and the simulator through the same loop)
    register_transport(sub)  # transport: OT between two recorded depth frames
    register_view(sub)  # view: Rerun recordings in the Rerun viewer
    register_ros(sub)  # ros: the servo as a ROS 2 node
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.WARNING,
        format="%(levelname)s %(name)s: %(message)s",
    )
    from geoservo.scenario import ScenarioError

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
