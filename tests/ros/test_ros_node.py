"""The ROS 2 node in-process on localhost, closing the loop through the MuJoCo simulator.

A test publisher plays the simulator's rendered depth frames, its CameraInfo and its
joint states; the twists the node publishes are integrated on the simulator (its
velocity drive). Skips where rclpy (extra ``[ros]``) is not installed.
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest

pytest.importorskip("rclpy", reason="rclpy not installed (extra [ros])")

from rclpy.node import Node
from sensor_msgs.msg import Image, JointState
from std_srvs.srv import Trigger

from geoservo.ros.sim_plant import JOINTS, SimPlant
from tests.ros.ros_system import INPUT_TIMEOUT_MS, running, wait_for

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def system(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Any, SimPlant, Node]]:
    with running(tmp_path_factory.mktemp("ros")) as parts:
        yield parts


def test_node_servos_the_simulated_arm_to_the_target(system: tuple[Any, SimPlant, Node]) -> None:
    node, plant, _ = system
    p0, _ = plant.errors()
    assert p0 > 0.01  # starts centimetres away
    # twists arrive, moving the arm
    assert wait_for(lambda: any(np.any(x != 0) for _, x in plant.twists_since(0)), 30), node.reason
    # a stopped depth topic: zero twist within the input timeout, said in the diagnostics
    t_stop = time.monotonic()
    plant.depth_on.clear()
    assert wait_for(lambda: node.state == "waiting", 5.0), (node.state, node.reason)
    assert "no depth frame" in node.reason
    assert wait_for(lambda: any("no depth frame" in m for m in plant.diagnostics), 2.0)
    t_quiet = time.monotonic()
    time.sleep(0.3)
    late = plant.twists_since(t_quiet)
    assert all(np.all(x == 0) for _, x in late)  # nothing but zero twists once stopped
    moving = [s for s, x in plant.twists_since(t_stop) if np.any(x != 0)]
    # the last non-zero twist came within the timeout (plus one camera period and scheduling slack)
    assert not moving or moving[-1] - t_stop < INPUT_TIMEOUT_MS / 1e3 + 0.25
    stopped_at = plant.errors()
    plant.depth_on.set()
    # servoing resumes and converges (errors measured in the simulator, not by the node)
    assert wait_for(lambda: plant.errors()[0] < 1e-3 and plant.errors()[1] < 0.2, 60), (
        plant.errors(), node.state, node.reason,
    )  # fmt: skip
    assert stopped_at[0] > plant.errors()[0]
    # the twist rate is the configured command rate (median interval of the last second)
    t1 = time.monotonic()
    time.sleep(1.0)
    stamps = np.array([s for s, _ in plant.twists_since(t1)])
    period = 1.0 / node.parts.safety.command_rate_hz
    assert stamps.size > 10
    assert 0.5 * period < float(np.median(np.diff(stamps))) < 2.0 * period


def test_bad_messages_are_refused_with_a_log_line_and_a_zero_twist(
    system: tuple[Any, SimPlant, Node], capfd: pytest.CaptureFixture[str]
) -> None:
    node, plant, plant_node = system
    assert wait_for(lambda: node.state in ("servoing", "converged"), 30), (node.state, node.reason)
    intr = plant.scenario.camera.intrinsics
    bad_img = plant_node.create_publisher(Image, "/camera/camera/depth/image_rect_raw", 5)
    bad_js = plant_node.create_publisher(JointState, "/joint_states", 5)
    time.sleep(0.5)  # discovery
    cases: list[tuple[Any, Any, str]] = [
        (bad_img, Image(height=intr.height, width=intr.width, encoding="rgb8", step=3 * intr.width,
                        data=bytes(3 * intr.width * intr.height)), "not a depth encoding"),
        (bad_img, Image(height=10, width=10, encoding="16UC1", step=20, data=bytes(200)), "CameraInfo says"),
        (bad_img, Image(height=intr.height, width=intr.width, encoding="32FC1", step=4 * intr.width,
                        data=np.full(intr.shape, np.nan, "<f4").tobytes()), "NaN"),
        (bad_js, JointState(name=JOINTS, position=[0.0] * 5 + [math.nan]), "NaN"),
    ]  # fmt: skip
    for pub, msg, words in cases:
        t = time.monotonic()
        runs = node.runs
        pub.publish(msg)
        assert wait_for(lambda t=t: any(np.all(x == 0) for _, x in plant.twists_since(t)), 5.0), words
        seen: list[str] = []

        def logged(words: str = words, seen: list[str] = seen) -> bool:
            seen.append(capfd.readouterr().err)
            return any(f"refused {kind} message" in "".join(seen) for kind in ("depth", "joints")) and (
                words in "".join(seen)
            )

        assert wait_for(logged, 5.0), (words, seen)

        # the run stopped; the node servos again (a new run) on the next good messages
        def again(runs: int = runs) -> bool:
            return node.runs > runs and node.state in ("servoing", "converged")

        assert wait_for(again, 10.0), (words, node.state, node.reason)
    # teaching the current view makes it the target
    assert wait_for(lambda: node.inputs.missing() is None, 5.0), node.inputs.missing()
    client = plant_node.create_client(Trigger, "/geoservo_servo/teach")
    assert client.wait_for_service(timeout_sec=5.0)
    future = client.call_async(Trigger.Request())
    assert wait_for(future.done, 10.0)
    result = future.result()
    assert result is not None and result.success, result
    np.testing.assert_allclose(node.parts.target.translation, plant.flange[:3, 3], atol=2e-3)
