"""The ROS node's adapter to the servo pipeline: inputs, staleness, refusals, parameters (no ROS needed)."""

from __future__ import annotations

import numpy as np
import pytest

from geoservo.camera_model import CameraIntrinsics
from geoservo.ros.pipeline import (
    LatestInputs,
    RefusedInputError,
    StaleInputError,
    TargetChanged,
    scenario_data,
    scenario_with,
)
from geoservo.scenario import ScenarioError

INTR = CameraIntrinsics(width=8, height=6)


class Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def fresh(clock: Clock) -> LatestInputs:
    inputs = LatestInputs(0.25, clock)
    inputs.put_depth(np.ones(INTR.shape), INTR, stamp=1.0)
    inputs.put_joints(np.zeros(6), np.zeros(6), stamp=1.0)
    return inputs


def test_inputs_go_stale_after_the_timeout() -> None:
    clock = Clock()
    inputs = LatestInputs(0.25, clock)
    assert inputs.missing() == "no depth frame within 250 ms"
    with pytest.raises(StaleInputError, match="no depth frame received yet"):
        inputs.depth()
    inputs = fresh(clock)
    assert inputs.missing() is None
    assert inputs.depth().index == 1 and inputs.joints().q.shape == (6,)
    clock.t += 0.3
    with pytest.raises(StaleInputError, match="no joint state for 300 ms"):
        inputs.joints()
    inputs.put_joints(np.zeros(6), None, stamp=1.3)
    assert inputs.missing() == "no depth frame within 250 ms"


def test_a_refusal_stops_the_run_even_if_a_good_message_follows_at_once() -> None:
    clock = Clock()
    inputs = fresh(clock)
    inputs.refuse("depth", "wrong encoding")
    assert "refused: wrong encoding" in (inputs.missing() or "")
    inputs.put_depth(np.ones(INTR.shape), INTR, stamp=1.1)  # the next good frame
    assert inputs.missing() is None
    with pytest.raises(RefusedInputError, match="wrong encoding"):
        inputs.joints()  # the running loop still stops on it, once
    inputs.joints()
    # a refusal from before a run started does not stop it
    inputs.refuse("joints", "NaN")
    inputs.put_joints(np.zeros(6), np.zeros(6), stamp=1.2)
    inputs.begin_run()
    inputs.joints()


def test_after_a_stop_a_new_run_waits_for_new_messages() -> None:
    clock = Clock()
    inputs = fresh(clock)
    clock.t += 0.01
    inputs.mark_stopped()
    assert inputs.missing() == "waiting for a new depth frame since the stop"
    clock.t += 0.01
    inputs.put_depth(np.ones(INTR.shape), INTR, stamp=1.2)
    assert inputs.missing() == "waiting for a new joint state since the stop"
    inputs.put_joints(np.zeros(6), np.zeros(6), stamp=1.2)
    assert inputs.missing() is None


def test_joint_velocities_are_differenced_when_the_message_has_none() -> None:
    inputs = LatestInputs(0.25, Clock())
    inputs.put_joints(np.zeros(6), None, stamp=1.0)
    inputs.put_joints(np.full(6, 0.02), None, stamp=1.01)
    np.testing.assert_allclose(inputs.joints().qd, np.full(6, 2.0))


def test_an_interrupt_ends_the_run_once() -> None:
    inputs = fresh(Clock())
    inputs.interrupt(TargetChanged("taught"))
    with pytest.raises(TargetChanged):
        inputs.depth()
    inputs.depth()


def test_scenario_parameters_override_the_file_by_their_scenario_names() -> None:
    data = scenario_data("paper")
    s = scenario_with(data, {"controller.mode": "hybrid", "controller.Kp": [10.0, 10.0, 10.0],
                             "safety.linear_speed_limit": 0.02}, "paper")  # fmt: skip
    assert s.controller.mode == "hybrid"
    np.testing.assert_allclose(np.diag(s.controller.gains.Kp), 10.0)
    assert s.safety.linear_speed_limit == 0.02
    assert data["controller"]["mode"] == "pose"  # the file's tables are left alone
    with pytest.raises(ScenarioError, match=r"section\.key"):
        scenario_with(data, {"mode": "hybrid"}, "paper")
    with pytest.raises(ScenarioError, match=r"controller\.mode"):
        scenario_with(data, {"controller.mode": "teleport"}, "paper")
