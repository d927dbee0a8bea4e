"""The node and the simulated plant on localhost, for the ROS tests (imported by them only
after rclpy imported)."""

from __future__ import annotations

import itertools
import os
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from geoservo.control.modes import Mode
from geoservo.ros.sim_plant import SimPlant, simulated_system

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
def running(folder: Path, mode: Mode = "pose", **params: Any) -> Iterator[tuple[Any, SimPlant, Any]]:
    """The node and the simulated plant (:func:`~geoservo.ros.sim_plant.simulated_system`),
    with the input timeout given explicitly."""
    with simulated_system(
        folder, mode, domain_id=next(DOMAINS), input_timeout_ms=INPUT_TIMEOUT_MS, **params
    ) as parts:
        yield parts
