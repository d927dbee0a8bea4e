"""End to end on the real simulator and renderer: the paper's experiment converges."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from geoservo.experiment import run_experiment
from geoservo.scenario import load_scenario

POSES = ["pose1", "pose2", "pose3", "pose4"]


pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def torque_run(paper_run: Path) -> Path:
    """``geoservo run`` of the paper's scenario (the session's shared run, conftest)."""
    return paper_run


def test_torque_drive_converges_from_all_four_poses(torque_run: Path) -> None:
    summary = json.loads((torque_run / "summary.json").read_text())
    assert summary["scenario"] == "paper"
    assert [r["name"] for r in summary["runs"]] == POSES
    for r in summary["runs"]:
        assert r["converged"], r
        assert r["final_position_error_m"] < 1e-3
        assert np.degrees(r["final_rotation_error_rad"]) < 0.1
        for key in ("steps", "final_geodesic", "loop_ms_median", "loop_ms_p95"):
            assert np.isfinite(r[key])


def test_trajectories_have_the_documented_layout(torque_run: Path) -> None:
    traj = np.load(torque_run / "trajectories.npz")
    for name in POSES:
        T = traj[f"{name}_t"].shape[0]
        assert T > 10
        shapes = {
            "q": (T, 6),
            "qd": (T, 6),
            "T_base_flange": (T, 4, 4),
            "u": (T, 6),
            "H": (T,),
            "H_d": (T,),
            "H_ext": (T,),
            "u_I": (T, 6),
            "geodesic": (T,),
            "delta_p": (T,),
            "delta_R": (T,),
            "kinetic": (T,),
            "loop_ms": (T,),
        }
        for key, shape in shapes.items():
            assert traj[f"{name}_{key}"].shape == shape, key
            assert np.all(np.isfinite(traj[f"{name}_{key}"]))
        depth = traj[f"{name}_depth"]
        assert depth.ndim == 3 and depth.shape[1:] == (480, 640) and depth.shape[0] >= 5
        # Theorem 1 at the camera rate: the law's energy never rises (H_d, or with the
        # integral action on by default, its extended energy W)
        Hd = traj[f"{name}_H_ext"]
        assert np.diff(Hd).max() <= 1e-6 * Hd[0]
        assert traj[f"{name}_H_ext"][0] == pytest.approx(traj[f"{name}_H_d"][0])  # z = 0 at start
        assert traj[f"{name}_geodesic"][-1] < traj[f"{name}_geodesic"][0]


def test_figures_are_written(torque_run: Path) -> None:
    figs = torque_run / "figures"
    names = {p.name for p in figs.glob("*.png")}
    assert "fig5_all.png" in names
    for name in POSES:
        assert f"fig4_{name}.png" in names
    for p in figs.glob("*.png"):
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_target_depth_shows_the_hole(torque_run: Path) -> None:
    traj = np.load(torque_run / "trajectories.npz")
    depth = traj["target_depth"]
    s = load_scenario().scene
    h, w = depth.shape
    centre = depth[h // 2 - 5 : h // 2 + 5, w // 2 - 5 : w // 2 + 5]
    # through the hole: the wall behind the plate
    np.testing.assert_allclose(centre, s.plate_distance + s.backing_distance, atol=0.01)
    # around the hole (between hole edge and plate edge): the plate
    fx = 385.0
    ring = int(fx * (s.hole_size / 2 + (s.plate_size - s.hole_size) / 4) / s.plate_distance)
    for dv, du in ((0, ring), (0, -ring), (ring, 0), (-ring, 0)):
        assert depth[h // 2 + dv, w // 2 + du] == pytest.approx(s.plate_distance, abs=0.005)


def test_velocity_drive_converges_from_all_four_poses() -> None:
    from dataclasses import replace

    scenario = load_scenario()
    scenario = replace(
        scenario,
        controller=replace(scenario.controller, drive="velocity"),
        run=replace(scenario.run, snapshot_steps=(0,)),
    )
    result = run_experiment(scenario)
    for run in result.runs:
        assert run.converged, run.name
        assert run.last("position_error") < 1e-3
        assert np.degrees(run.last("rotation_error")) < 0.1
