"""Publish-to-twist latency of the ROS 2 node (``geoservo bench --ros``), on localhost.

The simulated arm and camera (:func:`geoservo.ros.sim_plant.simulated_system`) publish
depth frames (15 Hz) and joint states (100 Hz) and integrate the node's twists. For every
depth frame the node's loop used, the latency is the time from the frame's publication to
the first twist the plant received after the loop read it: DDS transport, the wait for the
loop's camera tick, the image estimate and law, the command decimation to
``safety.command_rate_hz``, DDS back.

The peer, measured in the same run: an echo (on the plant's node, spun by the same
executor) that answers every depth frame at once with a zero twist stamped like the frame
(DDS and rclpy both ways, no servo), the floor of any rclpy node on this machine.
"""

from __future__ import annotations

import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from geoservo.control.modes import Mode
from geoservo.hardware.interfaces import DepthFrame
from geoservo.ros.sim_plant import simulated_system

ECHO_TOPIC = "/geoservo_bench/echo_twist"


def _stamp_s(stamp: Any) -> float:
    return round(float(stamp.sec) + 1e-9 * float(stamp.nanosec), 6)


def measure_latency(mode: Mode, seconds: float, domain_id: int, **params: Any) -> dict[str, Any]:
    """Run the node ``seconds`` (wall time) in ``mode``; latencies (ms) of it and the echo.

    ``params`` are more node parameters (``safety.watchdog_periods``, ...).

    Returns:
        ``{"mode", "frames", "latency_ms" (array), "echo_ms" (array), "runs"}``.
    """
    from geometry_msgs.msg import TwistStamped
    from sensor_msgs.msg import Image

    echoed: list[tuple[float, float]] = []  # (receive time, stamp of the frame answered)
    lock = threading.Lock()

    def add_echo(plant_node: Any) -> None:
        """The echo on the plant's node, before the loop starts (spun by the same executor)."""
        echo_pub = plant_node.create_publisher(TwistStamped, ECHO_TOPIC, 10)

        def answer(msg: Any) -> None:
            out = TwistStamped()
            out.header.stamp = msg.header.stamp
            echo_pub.publish(out)

        def heard(msg: Any) -> None:
            with lock:
                echoed.append((time.monotonic(), _stamp_s(msg.header.stamp)))

        plant_node.create_subscription(Image, "/camera/camera/depth/image_rect_raw", answer, 5)
        plant_node.create_subscription(TwistStamped, ECHO_TOPIC, heard, 10)

    reads: dict[int, tuple[float, float]] = {}  # frame index -> (loop read time, stamp)

    def depth_read(frame: DepthFrame) -> None:
        reads.setdefault(frame.index, (time.monotonic(), round(frame.t, 6)))

    with tempfile.TemporaryDirectory() as tmp, simulated_system(
        Path(tmp), mode, domain_id=domain_id, setup=add_echo, **params
    ) as (node, plant, _):
        node.inputs.on_depth_read = depth_read
        time.sleep(seconds)
        runs = node.runs
        published = {round(stamp, 6): t for t, stamp in plant.depth_published}
        twist_t = np.array([t for t, _ in plant.twists])
    latency = []
    for t_read, stamp in reads.values():
        t_pub = published.get(stamp)
        after = twist_t[twist_t > t_read]
        if t_pub is not None and after.size:
            latency.append(after[0] - t_pub)
    echo_lat = [t - published[s] for t, s in echoed if s in published]
    return {"mode": mode, "frames": len(latency), "latency_ms": 1e3 * np.asarray(latency),
            "echo_ms": 1e3 * np.asarray(echo_lat), "runs": runs}  # fmt: skip


def latency_rows(
    modes: tuple[Mode, ...] = ("pose", "hybrid"), seconds: float = 10.0, **params: Any
) -> list[dict[str, Any]]:
    """Benchmark rows (``geoservo bench`` layout): the node's latency median against the echo's.

    ``runs`` in a row counts the node's servo runs: more than one means a watchdog or a stale
    input stopped the arm meanwhile (the node then starts a new run).
    """
    import rclpy

    from geoservo.bench import row

    rows = []
    for i, mode in enumerate(modes):
        r = measure_latency(mode, seconds, domain_id=150 + i, **params)
        lat, echo = r["latency_ms"], r["echo_ms"]
        name = f"ros node ({mode}): depth published -> twist"
        if lat.size == 0 or echo.size == 0:
            rows.append({"name": name, "skipped": "no frame measured"})
            continue
        rows.append(row(
            name, float(np.median(lat)),
            "echo node: depth -> zero twist (DDS + rclpy)", float(np.median(echo)),
            p95_ms=float(np.percentile(lat, 95)), peer_p95_ms=float(np.percentile(echo, 95)),
            frames=r["frames"], runs=r["runs"], seconds=seconds,
            middleware=rclpy.get_rmw_implementation_identifier(), **params,
        ))  # fmt: skip
    return rows


__all__ = ["ECHO_TOPIC", "latency_rows", "measure_latency"]
