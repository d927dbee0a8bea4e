"""The image term end to end: real simulator, renderer and OT (issue 3's checks)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from geoservo.experiment import ExperimentResult, run_experiment
from geoservo.lie import SE3, SO3
from geoservo.scenario import InitialPose, load_scenario


def _errors_to(T_flange: np.ndarray, T_true: SE3) -> tuple[float, float]:
    rel = SE3(T_flange).inverse() @ T_true
    return float(np.linalg.norm(rel.translation)), float(np.degrees(SO3(rel.rotation).angle()))


def _disturbed(mode: str, drive: str = "torque") -> tuple[ExperimentResult, SE3]:
    s = load_scenario("disturbance")
    s = replace(
        s,
        initial=(InitialPose("taught", s.target_q),),
        controller=replace(s.controller, mode=mode, drive=drive),
        run=replace(s.run, snapshot_steps=(0,)),
    )
    result = run_experiment(s)
    return result, s.scene.feature_offset @ result.teaching.T_base_flange


@pytest.fixture(scope="module")
def shipped_scenario_exists() -> None:
    load_scenario("disturbance")


def test_pose_mode_converges_to_the_stale_pose(shipped_scenario_exists: None) -> None:
    result, T_true = _disturbed("pose")
    run = result.runs[0]
    T_final = np.asarray(run.rows["T_base_flange"][-1])
    pos, _ = _errors_to(T_final, result.teaching.T_base_flange)
    assert pos < 1e-3  # back on the taught pose ...
    pos_true, _ = _errors_to(T_final, T_true)
    assert pos_true > 0.03  # ... which is 3.7 cm off the moved feature


@pytest.mark.parametrize(
    ("mode", "drive"), [("hybrid", "torque"), ("image", "torque"), ("hybrid", "velocity")]
)
def test_image_modes_follow_the_moved_feature(mode: str, drive: str) -> None:
    result, T_true = _disturbed(mode, drive)
    run = result.runs[0]
    assert run.converged
    pos, rot = _errors_to(np.asarray(run.rows["T_base_flange"][-1]), T_true)
    assert pos < 2e-3
    assert rot < 0.5
    traj = result.trajectories()
    for key in ("u_DC", "ot_ms", "ot_iterations", "ot_marginal_error", "image_error"):
        arr = traj[f"taught_{key}"]
        assert arr.shape[0] == traj["taught_t"].shape[0]
    assert np.all(np.isfinite(traj["taught_u_DC"]))
    assert traj["taught_ot_ms"].max() > 0


def test_hybrid_converges_from_the_four_paper_poses() -> None:
    s = load_scenario()
    s = replace(
        s,
        controller=replace(s.controller, mode="hybrid"),
        run=replace(s.run, snapshot_steps=(0,)),
    )
    for run in run_experiment(s).runs:
        assert run.converged, run.name
        assert run.last("position_error") < 1e-3, run.name
        assert np.degrees(run.last("rotation_error")) < 0.1, run.name


def test_hybrid_follows_the_moved_feature_through_sensor_noise() -> None:
    """RealSense-like depth noise (1 mm at 1 m, growing with z^2) and 1 % pixel dropout."""
    s = load_scenario("disturbance")
    s = replace(
        s,
        initial=(InitialPose("taught", s.target_q),),
        run=replace(s.run, snapshot_steps=(0,)),
        noise=(0.001, 0.01),
    )
    result = run_experiment(s)
    run = result.runs[0]
    assert run.converged
    T_true = s.scene.feature_offset @ result.teaching.T_base_flange
    pos, rot = _errors_to(np.asarray(run.rows["T_base_flange"][-1]), T_true)
    assert pos < 2e-3 and rot < 0.5
