"""The node and the simulated plant on localhost, for the ROS tests (imported by them only
after rclpy imported)."""

from __future__ import annotations

import dataclasses
import itertools
import os
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node

from geoservo.ros.sim_plant import SimPlant
from geoservo.scenario import load_scenario

#: start offset from the taught joint angles (rad): about 3 cm and 4 degrees at the flange
OFFSET = np.array([0.04, -0.03, 0.03, 0.04, -0.03, 0.04])
#: the node's input timeout in these tests: the scenario's default (``safety.depth_timeout_ms``)
INPUT_TIMEOUT_MS = 250.0
#: a ROS domain per system started: two systems of one process never hear each other
DOMAINS = itertools.count(100 + (os.getpid() % 20) * 5)


def wait_for(pred: Any, timeout: float, step: float = 0.02) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(step)
    return bool(pred())


@contextmanager
def running(folder: Path, mode: str = "pose", **params: Any) -> Iterator[tuple[Any, SimPlant, Node]]:
    """The node and the simulated plant, spun on localhost in a context of their own."""
    from geoservo.ros.node import ServoNode, parameters

    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=next(DOMAINS))
    scenario = load_scenario("paper")
    scenario = dataclasses.replace(
        scenario, controller=dataclasses.replace(scenario.controller, mode=mode, drive="velocity")
    )
    target_q = np.asarray(scenario.target_q)
    plant_node = Node("geoservo_test_plant", context=context)
    plant = SimPlant(plant_node, scenario, target_q + OFFSET, target_q, folder)
    diagnostics: list[str] = []
    plant_node.create_subscription(
        DiagnosticArray, "/diagnostics", lambda m: diagnostics.extend(s.message for s in m.status), 10
    )
    plant.diagnostics = diagnostics  # type: ignore[attr-defined]
    node = None
    executor = SingleThreadedExecutor(context=context)
    spin = threading.Thread(target=executor.spin, name="executor", daemon=True)
    try:
        plant.start()
        node = ServoNode(
            context=context,
            parameter_overrides=parameters({
                "target": str(plant.target_file),
                "scenario": "paper",
                "controller.mode": mode,
                "input_timeout_ms": INPUT_TIMEOUT_MS,
                **params,
            }),
        )  # fmt: skip
        executor.add_node(node)
        executor.add_node(plant_node)
        spin.start()
        node.start()
        yield node, plant, plant_node
    finally:
        if node is not None:
            node.close()
        plant.close()
        executor.shutdown()
        if node is not None:
            node.destroy_node()
        plant_node.destroy_node()
        rclpy.shutdown(context=context)
        if spin.is_alive():
            spin.join(5)
