"""The ``geoservo teach`` and ``geoservo servo`` sub-commands (front end of :mod:`geoservo.live`).

``register(subparsers)`` adds both to the ``geoservo`` parser. Each command
function takes the parsed arguments and returns the exit code:

- ``teach``: 0 written, 2 bad input (one line ``geoservo: error: ...`` on stderr),
  1 a hardware failure.
- ``servo``: 0 converged, 1 not converged (or stopped by a hardware / safety
  failure, reported in one line naming the cause), 2 bad input, 130
  interrupted (Ctrl-C) and 143 terminated (SIGTERM): the arm is stopped and
  disconnected and the partial results are written.

Safety flags (``--max-speed``, ``--workspace``, ``--tcp-offset``, ...) override
the target file's and the scenario's ``[safety]`` settings, and only when given.

The progress bar (one per run) goes to stderr; the result table and the list of files
written go to stdout.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import numpy as np

from geoservo.control.modes import DRIVES, MODES
from geoservo.errors import ScenarioError
from geoservo.hardware.errors import HardwareError, MissingExtraError, SafetyError

_CAMERA_HELP = (
    "depth camera: sim, realsense, file:REC.db3 or file:REC.bag (a RealSense recording played "
    "by librealsense, looping, with the live camera's filters; docs/realsense.md), or "
    "replay:PATH where PATH is an npz file (a target / reference frame or a recording), a "
    "directory (its *.npz in name order), or a comma-separated list of them, e.g. "
    "replay:initial_pose_1.npz,initial_pose_2.npz"
)


def _camera_type(text: str) -> Any:
    from geoservo.hardware.factory import parse_camera

    try:
        return parse_camera(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from exc


def _error(message: str) -> int:
    sys.stderr.write(f"geoservo: error: {message}\n")
    return 2


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split()) or type(exc).__name__


def _add_tool_flags(p: Any) -> None:
    p.add_argument(
        "--tcp-offset",
        type=float,
        nargs=6,
        metavar=("X", "Y", "Z", "ROLL", "PITCH", "YAW"),
        default=None,
        help="TCP offset to write to the xArm, x y z (m) roll pitch yaw (rad) (safety.tcp_offset; "
        "default: keep the controller's)",
    )
    p.add_argument(
        "--payload",
        type=float,
        default=None,
        metavar="KG",
        help="payload to write to the xArm, kg (safety.payload_kg; default: keep the controller's)",
    )
    p.add_argument(
        "--payload-com",
        type=float,
        nargs=3,
        metavar=("X", "Y", "Z"),
        default=None,
        help="payload centre of mass in the flange frame, m (safety.payload_com)",
    )
    p.add_argument(
        "--workspace",
        type=float,
        nargs=6,
        metavar=("XMIN", "YMIN", "ZMIN", "XMAX", "YMAX", "ZMAX"),
        default=None,
        help="box in the base frame (m) the flange and camera must stay in "
        "(safety.workspace_lower / workspace_upper)",
    )


#: the numeric safety flags: (flag, [safety] key, metavar, help)
_SAFETY_FLAGS = (
    ("--max-speed", "linear_speed_limit", "M/S", "flange linear speed limit, m/s"),
    ("--max-angular-speed", "angular_speed_limit", "RAD/S", "flange angular speed limit, rad/s"),
    ("--max-joint-speed", "joint_speed_limit", "RAD/S", "per-joint speed limit, rad/s"),
    ("--max-accel", "linear_accel_limit", "M/S2", "linear acceleration limit, m/s^2"),
    ("--max-angular-accel", "angular_accel_limit", "RAD/S2", "angular acceleration limit, rad/s^2"),
    ("--command-rate", "command_rate_hz", "HZ", "rate the xArm is read and commanded at, Hz"),
    ("--call-timeout", "call_timeout_s", "S", "an SDK call slower than this is a dead link, s"),
    ("--watchdog-periods", "watchdog_periods", "N", "loop watchdog: command periods without a command"),
)


def _add_safety_flags(p: Any) -> None:
    _add_tool_flags(p)
    for flag, key, metavar, text in _SAFETY_FLAGS:
        p.add_argument(
            flag, dest=key, type=float, default=None, metavar=metavar, help=f"{text} (safety.{key})"
        )
    p.add_argument(
        "--collision-sensitivity",
        type=int,
        default=None,
        metavar="N",
        help="xArm collision sensitivity 0-5 to set for the run (safety.collision_sensitivity)",
    )
    p.add_argument(
        "--no-reduced-mode",
        dest="reduced_mode",
        action="store_const",
        const=False,
        default=None,
        help="do not set the controller's reduced mode (safety.reduced_mode)",
    )


def _safety_flags(args: argparse.Namespace) -> dict[str, Any]:
    """The ``[safety]`` keys given on the command line (``None``: not given)."""
    out: dict[str, Any] = {
        "tcp_offset": None if args.tcp_offset is None else tuple(args.tcp_offset),
        "payload_kg": args.payload,
        "payload_com": None if args.payload_com is None else tuple(args.payload_com),
    }
    if args.workspace is not None:
        out["workspace_lower"] = tuple(args.workspace[:3])
        out["workspace_upper"] = tuple(args.workspace[3:])
    for key in (*(k for _, k, _, _ in _SAFETY_FLAGS), "collision_sensitivity", "reduced_mode"):
        if hasattr(args, key):
            out[key] = getattr(args, key)
    return out


def add_port_offset(p: argparse.ArgumentParser) -> None:
    """``--port-offset K``: the xArm's ports shifted by ``K`` (the emulator's; 0 for a real arm)."""
    p.add_argument(
        "--port-offset",
        type=int,
        default=None,
        metavar="K",
        help="--arm xarm: the controller's ports are 502+K and 30000+K..30003+K "
        "(geoservo xarm-emulator --port-offset K); default the scenario's [arm] port_offset, "
        "0 for a real arm",
    )


#: ``--arm`` choices: the simulator, a UFactory xArm (SDK), a Franka FR3 (libfranka, docs/franka.md).
ARMS = ("sim", "xarm", "franka")
_IP_HELP = (
    "the xArm's control box address (--arm xarm) or the Franka's FCI address (--arm franka; "
    "franky-sim: 127.0.0.1); default the scenario's [arm] ip"
)


def add_realtime(p: argparse.ArgumentParser) -> None:
    """``--realtime auto|ignore|enforce``: libfranka's realtime requirement (--arm franka)."""
    p.add_argument(
        "--realtime",
        choices=("auto", "ignore", "enforce"),
        default=None,
        help="--arm franka: libfranka's realtime kernel requirement; auto (default): ignored for a "
        "loopback address (franky-sim), enforced otherwise",
    )


def _hooks(kwargs: dict[str, Any]) -> Any:
    from geoservo.pipeline import Hooks

    hooks = kwargs.get("hooks")
    return hooks if hooks is not None else Hooks()


def cmd_teach(args: argparse.Namespace, **kwargs: Any) -> int:
    """Run ``geoservo teach``; ``kwargs`` may carry ``hooks=`` (:class:`geoservo.live.Hooks`)."""
    from geoservo.live import TeachOptions, teach_live

    opts = TeachOptions(
        out=Path(args.out),
        arm=args.arm,
        camera=args.camera,
        ip=args.ip,
        port_offset=args.port_offset,
        realtime=args.realtime,
        q=None if args.q is None else tuple(args.q),
        scenario=args.scenario,
        hand_eye=None if args.hand_eye is None else tuple(args.hand_eye),
        warmup=args.warmup,
        safety=_safety_flags(args),
    )
    try:
        result = teach_live(opts, _hooks(kwargs))
    except (ScenarioError, MissingExtraError) as exc:
        return _error(_one_line(exc))
    except (HardwareError, SafetyError) as exc:
        sys.stderr.write(f"geoservo: error: {_one_line(exc)}\n")
        return 1
    p = result.pose.translation
    valid = float(np.mean(result.depth_m > 0))
    sys.stdout.write(
        f"taught {result.path}: q = {np.round(result.q, 6).tolist()} rad, "
        f"flange at ({1e3 * p[0]:.1f}, {1e3 * p[1]:.1f}, {1e3 * p[2]:.1f}) mm, "
        f"{result.intrinsics.width}x{result.intrinsics.height} depth, {100 * valid:.0f}% valid\n"
    )
    return 0


def cmd_servo(args: argparse.Namespace, **kwargs: Any) -> int:
    """Run ``geoservo servo``; ``kwargs`` may carry ``hooks=`` (:class:`geoservo.live.Hooks`)."""
    from geoservo.cli_progress import RunProgress, frames_of
    from geoservo.live import ServoOptions, servo_live, servo_scenario
    from geoservo.results import format_table

    opts = ServoOptions(
        target=Path(args.target),
        arm=args.arm,
        camera=args.camera,
        mode=args.mode,
        drive=args.drive,
        start=None if args.start is None else tuple(args.start),
        ip=args.ip,
        port_offset=args.port_offset,
        realtime=args.realtime,
        record=args.record,
        out=Path(args.out),
        max_time=args.max_time,
        dry_run=args.dry_run,
        scenario=args.scenario,
        figures=not args.no_figures,
        name=args.name,
        clear_errors=args.clear_errors,
        safety=_safety_flags(args),
        rerun=args.rerun,
    )
    try:
        scenario = servo_scenario(opts)
        frames = frames_of(scenario.run.max_time, scenario.controller.camera_rate_hz)
        progress = RunProgress(frames, args.quiet)
        try:
            outcome = servo_live(opts, _hooks(kwargs), on_status=lambda k, run: progress(opts.name, k, run))
        finally:
            progress.close()
    except (ScenarioError, MissingExtraError) as exc:
        return _error(_one_line(exc))
    except (HardwareError, SafetyError) as exc:
        sys.stderr.write(f"geoservo: error: {_one_line(exc)}\n")
        return 1
    if outcome.content["runs"]:
        sys.stdout.write(format_table(outcome.content) + "\n")
    sys.stdout.write(
        "wrote "
        + ", ".join(str(p) for p in outcome.written if p.suffix != ".png")
        + (f", {outcome.out / 'figures'}/" if any(p.suffix == ".png" for p in outcome.written) else "")
        + (f"; recording in {opts.record}/" if outcome.recording else "")
        + "\n"
    )
    if outcome.interrupted:
        sig = outcome.signal or "SIGINT"
        sys.stderr.write(f"geoservo: interrupted ({sig}); the arm was stopped and disconnected\n")
        return 143 if sig == "SIGTERM" else 130
    if outcome.error is not None:
        moved = bool(outcome.content.get("runs"))
        beside = ""
        if outcome.stop_failures and outcome.stop_failures[0] is not outcome.error:
            beside = f"; while stopping: {_one_line(outcome.stop_failures[0])}"
        sys.stderr.write(
            f"geoservo: error: {type(outcome.error).__name__}: {_one_line(outcome.error)}{beside} "
            + ("(the arm was stopped)" if moved else "(nothing was moved)")
            + "\n"
        )
        return 1
    return 0 if outcome.converged else 1


def register(subparsers: Any) -> None:
    """Add the ``teach`` and ``servo`` sub-commands to ``subparsers`` (``add_subparsers()``)."""
    t = subparsers.add_parser(
        "teach",
        help="record a target: joint angles, flange pose, one depth frame -> target.npz",
        description=(
            "Connect the arm and the camera, read the joint angles, the flange pose (controller "
            "model forward kinematics) and one depth frame, and write them atomically as a "
            "target npz: pose (4,4), q_vals (6,1), depth_image (HxW uint16 mm, 0 = invalid), "
            "depth_m (float32 m), fx fy cx cy width height min_range max_range depth_scale, "
            "T_flange_cam (4,4), timestamp."
        ),
    )
    t.add_argument("--arm", choices=ARMS, default="sim", help="arm (default sim)")
    t.add_argument("--ip", default=None, help=_IP_HELP)
    add_port_offset(t)
    add_realtime(t)
    t.add_argument("--camera", type=_camera_type, default="sim", help=_CAMERA_HELP)
    t.add_argument("--out", type=Path, required=True, help="target file to write (npz)")
    t.add_argument(
        "--q",
        type=float,
        nargs=6,
        metavar="Q",
        default=None,
        help="--arm sim: joint angles to teach at, rad (default: the scenario's target q)",
    )
    t.add_argument(
        "--scenario",
        type=Path,
        default=None,
        help="scenario TOML for the simulated world and controller model (default: paper)",
    )
    t.add_argument(
        "--hand-eye",
        type=float,
        nargs=6,
        metavar=("X", "Y", "Z", "ROLL", "PITCH", "YAW"),
        default=None,
        help="T_flange_cam as x y z (m) roll pitch yaw (rad); default: the scenario's camera mount",
    )
    t.add_argument(
        "--warmup",
        type=int,
        default=None,
        metavar="N",
        help="depth frames to discard before the one kept (default: 30 for realsense, else 0)",
    )
    _add_tool_flags(t)
    t.set_defaults(func=cmd_teach)

    s = subparsers.add_parser(
        "servo",
        help="servo to a taught target (Algorithm 1) on the simulator or the xArm",
        description=(
            "Run Algorithm 1 (the pipeline of `geoservo run`) to the target file's pose. The xArm "
            "is behind the safety layer (speed limits, workspace box, NaN stop, watchdogs); the "
            "simulated arm too when the scenario has [safety], the target stores safety "
            "settings, or safety flags are given. "
            "Simulated arm: starts at --start, else at a replay's first recorded joint "
            "angles, else at the scenario's first initial pose (paper: pose1); torque drive by "
            "default (the scenario's), SimPacer. xArm: velocity drive, real-time pacing, starts "
            "where it is. A replay or file: camera loops. Writes OUT/summary.json, OUT/trajectories.npz "
            "and OUT/figures/. Exit 0 converged, 1 not converged or stopped by a failure, "
            "2 bad input, 130 interrupted, 143 terminated (SIGTERM). Safety flags override the "
            "target file's and the scenario's [safety] settings, only when given."
        ),
    )
    s.add_argument("--arm", choices=ARMS, default="sim", help="arm (default sim)")
    s.add_argument("--camera", type=_camera_type, default="sim", help=_CAMERA_HELP)
    s.add_argument("--target", type=Path, required=True, help="target npz (from teach, or a reference file)")
    s.add_argument(
        "--mode",
        choices=MODES,
        default=None,
        help="controller mode: pose (u_ES + u_DI), hybrid (+ u_DC), image (no taught pose); "
        "default: the scenario's",
    )
    s.add_argument(
        "--drive",
        choices=DRIVES,
        default=None,
        help="sim: default the scenario's (torque); xArm: velocity only",
    )
    s.add_argument(
        "--start",
        type=float,
        nargs=6,
        metavar="Q",
        default=None,
        help="--arm sim: initial joint angles, rad",
    )
    s.add_argument("--ip", default=None, help=_IP_HELP)
    add_port_offset(s)
    add_realtime(s)
    s.add_argument(
        "--record",
        type=Path,
        default=None,
        metavar="DIR",
        help="save the depth frames seen (with q and flange pose) to DIR/recording_*.npz; "
        "replay them with --camera replay:DIR",
    )
    s.add_argument("--out", type=Path, default=Path("runs/servo"), help="output folder")
    s.add_argument("--max-time", type=float, default=None, metavar="S", help="stop after S seconds")
    s.add_argument(
        "--dry-run",
        action="store_true",
        help="connect and read the arm, and log the commands it would send with their safety "
        "verdicts; changes no mode, state, error, TCP offset or payload and sends no motion",
    )
    s.add_argument(
        "--clear-errors",
        action="store_true",
        help="clear an error / warning the xArm reports at start (default: refuse to start)",
    )
    _add_safety_flags(s)
    s.add_argument(
        "--scenario",
        type=Path,
        default=None,
        help="scenario TOML: gains, rates, tolerances, simulated world (default: paper)",
    )
    s.add_argument("--name", default="servo", help="run name in the outputs (default servo)")
    s.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    s.add_argument(
        "--rerun", type=Path, default=None, metavar="FILE.rrd", help="also record the run for `geoservo view`"
    )
    s.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    s.set_defaults(func=cmd_servo)


__all__ = ["cmd_servo", "cmd_teach", "register"]
