"""The simulated camera's latency and the hand-eye calibration error (the sweep's factors)."""

from __future__ import annotations

import numpy as np
import pytest

from geoservo.lie import SE3
from geoservo.pipeline import place_feature
from geoservo.scenario import ScenarioError, load_scenario, parse_scenario
from geoservo.sim.scene import CameraMount
from geoservo.sim.simulator import SimCamera, Simulator

TWIST = np.array([0.05, -0.03, 0.02, 0.1, 0.0, -0.2])


def test_latency_renders_the_pose_of_latency_ago_and_leaves_the_physics_alone() -> None:
    scenario = load_scenario()
    lagging = Simulator(camera=CameraMount(latency_ms=20.0))
    plain = Simulator()
    try:
        for sim in (lagging, plain):
            place_feature(sim, scenario, np.asarray(scenario.target_q))  # the arm at rest there
            sim.set_body_velocity(TWIST)
        qs = {}
        for _ in range(100):  # 0.1 s at 1 ms
            lagging.advance(0.001)
            plain.advance(0.001)
            qs[round(lagging.time, 6)] = lagging.data.qpos.copy()
        t_past = round(lagging.time - 0.020, 6)
        delayed = SimCamera(lagging).read_depth().depth
        now = SimCamera(plain).read_depth().depth
        # the delayed render leaves the physics as a render of the present does: the two
        # worlds stay identical to the last bit
        np.testing.assert_array_equal(lagging.data.qpos, plain.data.qpos)
        lagging.advance(0.01)
        plain.advance(0.01)
        np.testing.assert_array_equal(lagging.data.qpos, plain.data.qpos)
        np.testing.assert_array_equal(lagging.data.qvel, plain.data.qvel)
        # the delayed frame is the view from 20 ms ago, not from now
        ref = Simulator()
        ref.set_feature_pose(plain.feature_pose())
        ref.reset(qs[t_past])
        then = ref.render_depth()
        ref.close()
        np.testing.assert_allclose(delayed, then, atol=1e-6)
        assert np.abs(delayed - now).max() > 1e-3  # the arm moved in those 20 ms
    finally:
        lagging.close()
        plain.close()


def test_hand_eye_error_is_what_the_controller_believes() -> None:
    E = SE3.from_xyz_rpy([0.002, 0.0, -0.001], [0.0, 0.01, 0.0])
    mount = CameraMount(hand_eye_error=E)
    np.testing.assert_allclose(mount.T_flange_cam_calibrated.matrix, (mount.T_flange_cam @ E).matrix)
    base = {"target": {"q": [0.0] * 6}, "initial": [{"name": "a", "q": [0.0] * 6}]}
    s = parse_scenario({**base, "camera": {"hand_eye_error": {"xyz": [0.002, 0, -0.001]}, "latency_ms": 33}})
    assert s.camera.latency_ms == 33.0
    np.testing.assert_allclose(s.camera.hand_eye_error.translation, [0.002, 0.0, -0.001])
    with pytest.raises(ScenarioError, match=r"camera\.latency_ms"):
        parse_scenario({**base, "camera": {"latency_ms": -1}})
