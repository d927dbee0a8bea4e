"""The ROS 2 node in hybrid mode (the image term in the loop), recording to Rerun.

In a module of its own, so that no other node of this process runs meanwhile.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("rclpy", reason="rclpy not installed (extra [ros])")

from std_srvs.srv import Trigger

from tests.ros.ros_system import running, wait_for

pytestmark = pytest.mark.slow


def test_hybrid_node_converges_and_records_its_runs_to_rerun(tmp_path: Path) -> None:
    pytest.importorskip("rerun", reason="rerun-sdk not installed (extra [viewer])")
    pytest.importorskip("datafusion", reason="rerun-sdk[catalog] not installed (extra [viewer])")
    from rerun.chunk import RrdReader

    path = tmp_path / "node.rrd"
    # an image-term frame takes tens of ms of compute here: the loop watchdog gets 200 ms
    # (20 command periods) rather than the default 50 ms, so that a loaded 2-core CI
    # machine does not trip it (the pose-mode tests run the default)
    with running(tmp_path, "hybrid", rerun=str(path), **{"safety.watchdog_periods": 20.0}) as (
        node, plant, plant_node,
    ):  # fmt: skip
        assert wait_for(lambda: node.state in ("servoing", "converged") and node.runs >= 1, 30), node.reason
        # the image term in the loop (hybrid): the arm still reaches the taught pose
        assert wait_for(lambda: plant.errors()[0] < 1e-3 and plant.errors()[1] < 0.2, 60), plant.errors()
        first = f"run{node.runs}"
        first_target = node.parts.target.translation.copy()
        # teach the current view: the next run records the new target as its taught pose
        runs = node.runs
        client = plant_node.create_client(Trigger, "/geoservo_servo/teach")
        assert client.wait_for_service(timeout_sec=5.0)
        future = client.call_async(Trigger.Request())
        assert wait_for(future.done, 10.0)
        assert future.result() is not None and future.result().success, future.result()
        assert wait_for(lambda: node.runs > runs and node.state in ("servoing", "converged"), 10.0), (
            node.state, node.reason,
        )  # fmt: skip
        new_target = node.parts.target.translation.copy()
        time.sleep(0.5)  # a few frames of the new run
    table = RrdReader(path).stream().collect().reader(index="frame").to_arrow_table()
    names = set(table.column_names)
    run = f"run{node.runs}"
    static = RrdReader(path).stream().collect().reader(index=None).to_arrow_table()

    def taught(name: str) -> np.ndarray:
        values = static.column(f"/{name}/world/target/taught:Transform3D:translation").to_pylist()
        return np.asarray(next(v for v in values if v is not None)[0])

    assert np.linalg.norm(new_target - first_target) > 1e-5  # the arm is not exactly at g*
    np.testing.assert_allclose(taught(first), first_target, atol=1e-6)
    np.testing.assert_allclose(taught(run), new_target, atol=1e-6)
    for entity in ("series/position_error", "series/u", "world/arm/link6", "world/camera/image/depth",
                   "world/camera/image/correspondences"):  # fmt: skip
        assert any(n.startswith(f"/{run}/{entity}:") for n in names), (entity, sorted(names)[:20])
