"""The ROS 2 node in hybrid mode (the image term in the loop), recording to Rerun.

In a module of its own, so that no other node of this process runs meanwhile.
"""

from __future__ import annotations

from pathlib import Path

import pytest

pytest.importorskip("rclpy", reason="rclpy not installed (extra [ros])")

from tests.ros.ros_system import REAL_TIME, running, wait_for

pytestmark = pytest.mark.slow


@REAL_TIME
def test_hybrid_node_converges_and_records_its_runs_to_rerun(tmp_path: Path) -> None:
    pytest.importorskip("rerun", reason="rerun-sdk not installed (extra [viewer])")
    pytest.importorskip("datafusion", reason="rerun-sdk[catalog] not installed (extra [viewer])")
    from rerun.chunk import RrdReader

    path = tmp_path / "node.rrd"
    with running(tmp_path, "hybrid", rerun=str(path)) as (node, plant, _):
        assert wait_for(lambda: node.state in ("servoing", "converged") and node.runs >= 1, 30), node.reason
        # the image term in the loop (hybrid): the arm still reaches the taught pose
        assert wait_for(lambda: plant.errors()[0] < 1e-3 and plant.errors()[1] < 0.2, 60), plant.errors()
    table = RrdReader(path).stream().collect().reader(index="frame").to_arrow_table()
    names = set(table.column_names)
    run = f"run{node.runs}"
    for entity in ("series/position_error", "series/u", "world/arm/link6", "world/camera/image/depth",
                   "world/camera/image/correspondences"):  # fmt: skip
        assert any(n.startswith(f"/{run}/{entity}:") for n in names), (entity, sorted(names)[:20])
