"""``geoservo bench --ros``: the node's publish-to-twist latency against an echo node."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("rclpy", reason="rclpy not installed (extra [ros])")

from geoservo.ros.latency import latency_rows, measure_latency
from tests.ros.ros_system import DOMAINS

pytestmark = pytest.mark.slow


def test_latency_is_measured_per_frame_the_loop_read() -> None:
    # the loop watchdog at 20 periods: the simulator shares this process and stalled the loop
    # past the default 50 ms at times (55-82 ms, in 2 of 9 tries of 3 s); the node tests
    # run the default, this one measures latency and wants one uninterrupted run
    r = measure_latency("pose", 3.0, next(DOMAINS), **{"safety.watchdog_periods": 20.0})
    lat, echo = r["latency_ms"], r["echo_ms"]
    # depth at 15 Hz for 3 s: most frames read by the loop and answered by a twist
    assert 30 <= r["frames"] <= 46 and lat.size == r["frames"]
    assert r["runs"] == 1  # nothing stopped the arm meanwhile
    # causality: every twist counted came after the frame's publication; none waited a second
    assert np.all(lat > 0) and np.all(lat < 1000.0)
    assert echo.size >= 30 and np.all(echo > 0)
    # the echo answers at once; the node waits for its camera tick and computes the law
    assert np.median(echo) < np.median(lat)


def test_latency_rows_are_bench_rows() -> None:
    (row,) = latency_rows(("pose",), 2.0)
    assert row["name"] == "ros node (pose): depth published -> twist"
    assert row["ratio"] == pytest.approx(row["peer_median_ms"] / row["median_ms"])
    assert row["median_ms"] <= row["p95_ms"] and row["peer_median_ms"] <= row["peer_p95_ms"]
    assert row["middleware"].startswith("rmw_")
