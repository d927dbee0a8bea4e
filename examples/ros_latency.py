"""Publish-to-twist latency of the ROS 2 node (``geoservo ros``), in-process on localhost.

The simulated arm and camera (:class:`geoservo.ros.sim_plant.SimPlant`) publish depth
frames (15 Hz) and joint states (100 Hz) and integrate the node's twists. For every
depth frame the node's loop used, the latency is the time from the frame's publication
to the first twist the plant received after the loop read it (DDS transport, the wait
for the loop's camera tick, the image estimate and law, the command decimation to
``safety.command_rate_hz``, DDS back). Prints the median and 95th percentile per mode.

    MUJOCO_GL=egl python examples/ros_latency.py --seconds 10 --modes pose hybrid

Needs the extra ``[ros]``.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node

from geoservo.ros.node import ServoNode, parameters
from geoservo.ros.sim_plant import SimPlant
from geoservo.scenario import load_scenario

OFFSET = np.array([0.04, -0.03, 0.03, 0.04, -0.03, 0.04])


def measure(mode: str, seconds: float, folder: Path, domain: int) -> dict[str, Any]:
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=domain)
    scenario = load_scenario("paper")
    target_q = np.asarray(scenario.target_q)
    plant_node = Node("latency_plant", context=context)
    plant = SimPlant(plant_node, scenario, target_q + OFFSET, target_q, folder)
    target = plant.start()
    node = ServoNode(context=context, parameter_overrides=parameters(
        {"target": str(target), "controller.mode": mode}
    ))  # fmt: skip
    reads: dict[int, tuple[float, float]] = {}  # frame index -> (read time, stamp)
    depth = node.inputs.depth

    def depth_read() -> Any:
        frame = depth()
        reads.setdefault(frame.index, (time.monotonic(), frame.t))
        return frame

    node.inputs.depth = depth_read  # type: ignore[method-assign]
    # one executor thread: rclpy 9.1's MultiThreadedExecutor spins hot (rclpy#1452) and
    # starves the loop and plant threads of the GIL
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    executor.add_node(plant_node)
    spin = threading.Thread(target=executor.spin, daemon=True)
    spin.start()
    node.start()
    time.sleep(seconds)
    node.close()
    plant.close()
    executor.shutdown()
    node.destroy_node()
    plant_node.destroy_node()
    rclpy.shutdown(context=context)
    published = {round(stamp, 6): t for t, stamp in plant.depth_published}
    twist_t = np.array([t for t, _ in plant.twists])
    lat = []
    for t_read, stamp in reads.values():
        t_pub = published.get(round(stamp, 6))
        after = twist_t[twist_t > t_read]
        if t_pub is not None and after.size:
            lat.append(after[0] - t_pub)
    ms = 1e3 * np.asarray(lat)
    return {"mode": mode, "frames": int(ms.size), "median_ms": float(np.median(ms)),
            "p95_ms": float(np.percentile(ms, 95)), "runs": node.runs}  # fmt: skip


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seconds", type=float, default=10.0, help="wall time per mode (s)")
    p.add_argument("--modes", nargs="+", default=["pose", "hybrid"], choices=["pose", "hybrid", "image"])
    args = p.parse_args()
    logging.basicConfig(level=logging.ERROR, format="%(levelname)s %(name)s: %(message)s")
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    print(f"ROS 2 middleware {rclpy.get_rmw_implementation_identifier()}; {args.seconds:.0f} s per mode")
    print("| mode | frames | latency median (ms) | latency p95 (ms) | servo runs |")
    print("|---|---|---|---|---|")
    for i, mode in enumerate(args.modes):
        with tempfile.TemporaryDirectory() as tmp:
            r = measure(mode, args.seconds, Path(tmp), 150 + (os.getpid() + i) % 50)
        print(f"| {r['mode']} | {r['frames']} | {r['median_ms']:.1f} | {r['p95_ms']:.1f} | {r['runs']} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
