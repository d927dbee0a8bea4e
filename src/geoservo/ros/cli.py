"""The ``geoservo ros`` sub-command: run the servo as a ROS 2 node.

``geoservo ros --target TARGET.npz [--scenario FILE] [--rerun FILE.rrd] [--ros-args ...]``
starts :class:`geoservo.ros.node.ServoNode` and spins it until Ctrl-C. Any node or
scenario parameter can be set with ``--ros-args -p name:=value`` (``-p
controller.mode:=hybrid``, ``-p twist_frame:=base``) or a ROS parameter file
(``--ros-args --params-file FILE.yaml``).

Exit codes: 0 after Ctrl-C; 2 bad input or no ROS 2 (one line ``geoservo: error: ...``).
"""

# ruff: noqa: T201 - a command-line front end: print is its output
from __future__ import annotations

import argparse
import sys
from typing import Any

ROS_EXTRA = "pip install 'geoservo[ros]' (the ROS 2 wheels), or source a ROS 2 installation"


def _cmd_ros(args: argparse.Namespace) -> int:
    try:
        from geoservo.ros.node import main
    except ImportError as exc:
        print(f"geoservo: error: geoservo ros needs ROS 2's rclpy ({exc.name} is missing): {ROS_EXTRA}",
              file=sys.stderr)  # fmt: skip
        return 2
    values: dict[str, Any] = {"target": str(args.target)}
    if args.scenario:
        values["scenario"] = str(args.scenario)
    if args.rerun:
        values["rerun"] = str(args.rerun)
    ros_args = [] if args.ros_args is None else ["--ros-args", *args.ros_args]
    return main(ros_args=["geoservo-ros", *ros_args], values=values)


def register(subparsers: Any) -> None:
    """Add the ``ros`` sub-command to ``subparsers`` (``add_subparsers()``)."""
    p = subparsers.add_parser(
        "ros",
        help="the servo as a ROS 2 node (extra [ros])",
        description=__doc__.split("\n\n")[1] if __doc__ else None,
    )
    p.add_argument("--target", required=True, help="target file (geoservo teach writes one)")
    p.add_argument("--scenario", default=None, help="scenario TOML or a shipped name (default: paper)")
    p.add_argument("--rerun", default=None, help="also record the run to this .rrd file (extra [viewer])")
    p.add_argument(
        "--ros-args", dest="ros_args", nargs=argparse.REMAINDER, default=None,
        help="everything after it goes to ROS (-p NAME:=VALUE, --params-file FILE, -r FROM:=TO)",
    )  # fmt: skip
    p.set_defaults(func=_cmd_ros)
