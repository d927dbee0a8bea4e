"""The FR3 end to end on the real simulator and renderer (examples/fr3_square_hole.toml).

A 7-joint arm that compensates gravity itself: the law adds no gravity and damps the
self-motion through the dynamically consistent null-space projector. From one start (pose1,
13 cm and 14 deg from the taught pose), shortened to 12 s: pose and hybrid modes converge in
both drives, Theorem 1 holds at the camera rate, the hybrid inequality holds, and hybrid
follows a moved feature.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from tests.e2e.test_image_modes import _errors_to, assert_energy_inequality

from geoservo.experiment import run_experiment
from geoservo.lie import SE3
from geoservo.scenario import InitialPose, Scenario, load_scenario

pytestmark = pytest.mark.slow

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "fr3_square_hole.toml"


def _scenario(mode: str, drive: str, poses: tuple[str, ...] = ("pose1",), max_time: float = 12.0) -> Scenario:
    s = load_scenario(EXAMPLE).with_initial(list(poses))
    return replace(
        s,
        controller=replace(s.controller, mode=mode, drive=drive, image_compute_s=0.01),
        run=replace(s.run, max_time=max_time, snapshot_steps=(0,)),
    )


@pytest.mark.parametrize(
    ("mode", "drive"),
    [("pose", "torque"), ("pose", "velocity"), ("hybrid", "torque"), ("hybrid", "velocity")],
)
def test_fr3_converges_from_one_start(mode: str, drive: str) -> None:
    result = run_experiment(_scenario(mode, drive))
    (run,) = result.runs
    assert run.converged, (mode, drive)
    assert run.last("position_error") < 1e-3
    assert np.degrees(run.last("rotation_error")) < 0.1
    traj = result.trajectories()
    assert traj["pose1_q"].shape[1] == 7 and traj["pose1_qd"].shape[1] == 7
    # the FR3 compensates gravity itself: the law adds none, and records none
    np.testing.assert_array_equal(traj["pose1_u_gravity"], 0.0)
    if mode == "pose" and drive == "torque":  # Theorem 1 at the camera rate (H_d, or W)
        assert np.diff(traj["pose1_H_ext"]).max() < 1e-6 * traj["pose1_H_ext"][0]
    if mode == "hybrid":
        assert_energy_inequality(traj, "pose1", injects=False)


def test_fr3_hybrid_follows_a_moved_feature() -> None:
    """The plate moves 3 cm and 2.9 deg after teaching; from the taught pose, hybrid (torque)
    ends on the moved feature, and the hybrid inequality holds with the energy it injects."""
    s = load_scenario(EXAMPLE)
    offset = SE3.from_xyz_rpy([0.02, -0.015, 0.01], [0.0, 0.03, 0.04])
    s = replace(
        s,
        initial=(InitialPose("taught", s.target_q),),
        scene=replace(s.scene, feature_offset=offset),
        controller=replace(s.controller, mode="hybrid", image_compute_s=0.01),
        run=replace(s.run, max_time=15.0, snapshot_steps=(0,)),
    )
    result = run_experiment(s)
    (run,) = result.runs
    assert run.converged
    T_true = offset @ result.teaching.T_base_flange
    pos, rot = _errors_to(np.asarray(run.rows["T_base_flange"][-1]), T_true)
    assert pos < 2e-3 and rot < 0.5
    assert_energy_inequality(result.trajectories(), "taught", injects=True)
