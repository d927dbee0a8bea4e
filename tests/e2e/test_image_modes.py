"""The image term end to end: real simulator, renderer and OT (issue 3's checks)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from geoservo.experiment import ExperimentResult, run_experiment
from geoservo.lie import SE3, SO3
from geoservo.scenario import InitialPose, load_scenario

pytestmark = pytest.mark.slow


def _errors_to(T_flange: np.ndarray, T_true: SE3) -> tuple[float, float]:
    rel = SE3(T_flange).inverse() @ T_true
    return float(np.linalg.norm(rel.translation)), float(np.degrees(SO3(rel.rotation).angle()))


def assert_energy_inequality(traj: dict, name: str, *, injects: bool) -> float:
    """The hybrid law's inequality along a run: N_H_d[k+1] - N_H_d[k] <= N_energy_injected[k+1]
    (H_d against the target in use), up to integration error; returns the worst margin (J).
    With the torque drive's integral action (issue 13) the energy that obeys it is the
    extended energy N_H_ext (= N_H_d when the integrator is off or unused)."""
    Hd, inj = traj[f"{name}_H_ext"], traj[f"{name}_energy_injected"]
    assert Hd.shape == inj.shape == traj[f"{name}_t"].shape
    worst = float(np.max(np.diff(Hd) - inj[1:]))
    assert worst <= 1e-4 * max(float(Hd.max()), 1e-3), (name, worst)
    if injects:  # not vacuous: the target moved, and the taught-pose H_d is not what falls
        assert np.abs(inj).sum() > 1e-3
    return worst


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
    if mode == "hybrid":
        assert_energy_inequality(traj, "taught", injects=True)
        # H_d against the taught pose rises in this run (the equilibrium moved): the old log
        Hd_taught = traj["taught_H_d_taught"]
        assert Hd_taught[-1] > Hd_taught[0] + 1e-2


@pytest.mark.parametrize("drive", ["torque", "velocity"])
def test_hybrid_converges_from_the_four_paper_poses(drive: str) -> None:
    s = load_scenario()
    s = replace(
        s,
        controller=replace(s.controller, mode="hybrid", drive=drive),
        run=replace(s.run, snapshot_steps=(0,)),
    )
    result = run_experiment(s)
    traj = result.trajectories()
    for run in result.runs:
        assert run.converged, run.name
        assert run.last("position_error") < 1e-3, run.name
        assert np.degrees(run.last("rotation_error")) < 0.1, run.name
        assert_energy_inequality(traj, run.name, injects=False)


@pytest.mark.parametrize("drive", ["torque", "velocity"])
def test_hybrid_follows_the_moved_feature_through_sensor_noise(drive: str) -> None:
    """RealSense-like depth noise (1 mm at 1 m, growing with z^2) and 1 % pixel dropout."""
    s = load_scenario("disturbance")
    s = replace(
        s,
        initial=(InitialPose("taught", s.target_q),),
        controller=replace(s.controller, drive=drive),
        run=replace(s.run, snapshot_steps=(0,)),
        noise=(0.001, 0.01),
    )
    result = run_experiment(s)
    run = result.runs[0]
    assert run.converged
    T_true = s.scene.feature_offset @ result.teaching.T_base_flange
    pos, rot = _errors_to(np.asarray(run.rows["T_base_flange"][-1]), T_true)
    assert pos < 2e-3 and rot < 0.5
    assert_energy_inequality(result.trajectories(), "taught", injects=True)
