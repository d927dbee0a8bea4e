"""Shared fixtures: reference data from ../shared/reference, headless rendering."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")

REFERENCE = Path(__file__).resolve().parents[1].parent / "shared" / "reference"

TARGET_Q = np.array([2.097886, 0.724312, -0.839503, 2.169444, 1.516691, -3.031637])
INITIAL_Q = {
    "pose1": np.array([1.757546, 0.279253, -1.370084, 0.748746, 1.523672, -2.040290]),
    "pose2": np.array([1.612684, 0.706858, -1.507964, 0.647517, 1.398009, -3.286455]),
    "pose3": np.array([1.768018, -0.324631, -0.560251, 1.117011, 0.951204, -3.438299]),
    "pose4": np.array([1.302016, 0.509636, -0.301942, 1.680752, 1.619666, -2.556908]),
}


@pytest.fixture(autouse=True)
def _xarm_state_dir(tmp_path_factory: pytest.TempPathFactory, monkeypatch: pytest.MonkeyPatch) -> None:
    """The xArm backend keeps the user's original controller settings in a state file: tests
    write theirs to a temporary folder, never to ``~/.local/state/geoservo``."""
    monkeypatch.setenv("GEOSERVO_STATE_DIR", str(tmp_path_factory.mktemp("state")))


@pytest.fixture(scope="session")
def reference_dir() -> Path:
    if not REFERENCE.is_dir():
        pytest.skip(f"reference data not found at {REFERENCE}")
    return REFERENCE


def random_configurations(n: int, seed: int = 0) -> np.ndarray:
    """Joint vectors drawn uniformly inside practical xArm6 limits."""
    rng = np.random.default_rng(seed)
    lo = np.array([-3.0, -2.0, -3.8, -3.0, -1.6, -3.0])
    hi = np.array([3.0, 2.0, 0.1, 3.0, 3.0, 3.0])
    return rng.uniform(lo, hi, size=(n, 6))


@pytest.fixture(scope="session")
def paper_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """``geoservo run`` of the paper's scenario (torque drive, all four poses, figures):
    one run shared by every test that checks it (its output folder)."""
    from geoservo.cli import main

    out = tmp_path_factory.mktemp("paper")
    assert main(["run", "--out", str(out), "-q"]) == 0
    return out


_EXIT_STATUS: list[int] = []


def pytest_sessionfinish(session: pytest.Session, exitstatus: int) -> None:
    _EXIT_STATUS.append(int(exitstatus))


@pytest.hookimpl(trylast=True)
def pytest_unconfigure(config: pytest.Config) -> None:
    """End the test process with pytest's own status, skipping the interpreter's teardown.

    After the whole suite had passed and pytest had printed its summary, the teardown of the
    native libraries loaded in one process (librealsense, libfranka, rclpy, EGL contexts)
    once ended in a segmentation fault (exit 139), which would turn a green run red. The
    results are all written by then; nothing of the project runs in the teardown.
    """
    if _EXIT_STATUS and os.environ.get("GEOSERVO_TEST_NORMAL_EXIT") != "1":
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(_EXIT_STATUS[-1])
