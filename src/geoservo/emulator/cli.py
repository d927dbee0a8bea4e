"""``geoservo xarm-emulator``: an emulated xArm6 controller for rehearsing ``geoservo servo --arm xarm``."""

from __future__ import annotations

import argparse
import json
import logging
import signal
import sys
import threading
from pathlib import Path
from typing import Any

from geoservo.emulator.controller import PAPER_POSE_1, ControllerSettings
from geoservo.emulator.server import FAULTS, ScheduledFault, XArmEmulator
from geoservo.files import atomic_write_text

log = logging.getLogger(__name__)


def _fault(text: str) -> ScheduledFault:
    try:
        return ScheduledFault.parse(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _firmware(text: str) -> tuple[int, int, int]:
    parts = text.strip().lstrip("vV").split(".")
    try:
        major, minor, revision = (int(p) for p in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"--firmware {text!r}: use MAJOR.MINOR.REVISION, e.g. 2.3.0"
        ) from None
    return major, minor, revision


def register(sub: Any) -> None:
    """Add ``xarm-emulator`` to the command line's subcommands."""
    e = sub.add_parser(
        "xarm-emulator",
        help="an emulated xArm6 controller that speaks the xArm SDK's protocol (rehearse --arm xarm)",
        description=(
            "Serve an emulated xArm6 controller on the SDK's ports shifted by K (control 502+K, reports "
            "30000+K..30003+K) until Ctrl-C, then `geoservo servo --arm xarm --ip HOST --port-offset K`. "
            "Faults: " + ", ".join(FAULTS) + "; KIND@SECONDS counts from the first velocity command."
        ),
    )
    e.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1)")
    e.add_argument("--port-offset", type=int, default=10000, metavar="K", help="port shift (default 10000)")
    e.add_argument(
        "--fault", type=_fault, action="append", default=[], metavar="KIND@SECONDS", help="a fault to run"
    )
    e.add_argument(
        "--q", type=float, nargs=6, metavar="Q", default=list(PAPER_POSE_1),
        help="initial joint angles, rad (default: the paper's pose 1)",
    )  # fmt: skip
    e.add_argument("--firmware", type=_firmware, default=(2, 3, 0), help="reported firmware (default 2.3.0)")
    e.add_argument(
        "--tcp-offset", type=float, nargs=6, metavar="V", default=None,
        help="the controller's TCP offset at start: x y z (mm) roll pitch yaw (rad)",
    )  # fmt: skip
    e.add_argument("--error", type=int, default=0, help="a controller error present at start (e.g. 31)")
    e.add_argument("--hang-s", type=float, default=5.0, help="how long a `hang` fault blocks, s")
    e.add_argument(
        "--duration", type=float, default=None, help="stop after this many seconds (default: Ctrl-C)"
    )
    e.add_argument(
        "--log", type=Path, default=None, metavar="FILE.json",
        help="on exit, write what the controller saw (every write, with its time, and the events)",
    )  # fmt: skip
    e.set_defaults(func=cmd_xarm_emulator)


def write_log(emulator: XArmEmulator, path: Path) -> None:
    """What the controller saw, as JSON: writes ``{t, register, values, error_code}`` and events."""
    c = emulator.controller
    with c.lock:
        data = {
            "writes": [
                {"t": w.t, "register": w.register, "values": list(w.values), "error_code": w.error_code}
                for w in c.writes
            ],
            "events": [{"t": t, "what": what} for t, what in c.events],
            "requests": {str(k): v for k, v in sorted(emulator.requests.items())},
            "final": {
                "q": [float(a) for a in c.q],
                "moving": c.moving,
                "error_code": c.error_code,
                "tcp_offset": list(c.tcp_offset),
                "tcp_load": list(c.tcp_load),
                "collision_sensitivity": c.collision_sensitivity,
                "reduced_on": c.reduced_on,
            },
        }
    atomic_write_text(path, json.dumps(data, indent=1))


def cmd_xarm_emulator(args: argparse.Namespace, **_: Any) -> int:
    """Run the emulator until Ctrl-C / SIGTERM / ``--duration``."""
    settings = ControllerSettings(
        q=tuple(args.q),
        firmware=tuple(args.firmware),
        tcp_offset=tuple(args.tcp_offset) if args.tcp_offset is not None else (0.0,) * 6,
        error_code=args.error,
    )
    if not 0 <= args.port_offset <= 30000:
        sys.stderr.write("geoservo: error: --port-offset must be in 0..30000\n")
        return 2
    emulator = XArmEmulator(args.host, args.port_offset, settings, tuple(args.fault), hang_s=args.hang_s)
    try:
        emulator.start()
    except OSError as exc:
        sys.stderr.write(f"geoservo: error: {exc}\n")
        return 1
    done = threading.Event()

    def _stop(signum: int, frame: Any) -> None:
        done.set()

    previous = signal.signal(signal.SIGTERM, _stop)
    sys.stdout.write(emulator.describe() + "\n")
    sys.stdout.flush()
    try:
        done.wait(args.duration)
    except KeyboardInterrupt:
        pass
    finally:
        signal.signal(signal.SIGTERM, previous)
        emulator.stop()
    c = emulator.controller
    if args.log is not None:
        write_log(emulator, args.log)
    sys.stdout.write(
        f"xarm-emulator stopped: {len(c.writes)} writes, error C{c.error_code}, {len(c.events)} events\n"
    )
    return 0


__all__ = ["cmd_xarm_emulator", "register"]
