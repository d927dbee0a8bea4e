"""Closed loop on the simulated twin of the real taught frame (issue: the image term on real scenes).

The twin (``[scene] from_depth``) is the mesh of what the RealSense saw at the target on the
authors' xArm6 (``../shared/reference/target_square_hole.npz``), with the default hand-eye
transform. Checked: ``hybrid`` converges from the four paper poses to < 1 mm and < 0.1 deg;
with the twin displaced after teaching (``examples/twin_square_hole_displaced.toml``,
about 3 cm and 2 deg), ``hybrid``
from the paper poses and ``image`` from near the taught pose end within 2 mm and 0.5 deg
of the displaced target ``D g*``, also with RealSense-like noise and dropout.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from tests.conftest import INITIAL_Q, TARGET_Q

from geoservo.experiment import ExperimentResult, run_experiment
from geoservo.lie import SE3, SO3
from geoservo.scenario import InitialPose, Scenario, load_scenario

pytestmark = pytest.mark.slow

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"
EXAMPLE = EXAMPLES / "twin_square_hole.toml"
#: the same twin displaced after teaching (about 3 cm and 2 deg at the camera)
DISPLACED = EXAMPLES / "twin_square_hole_displaced.toml"
#: a start near the taught pose (image mode is local)
NEAR_Q = TARGET_Q + np.array([0.02, -0.01, 0.01, -0.01, 0.01, 0.02])


def _scenario(mode: str, starts: dict[str, np.ndarray], noise: bool) -> Scenario:
    s = load_scenario(DISPLACED)
    return replace(
        s,
        initial=tuple(InitialPose(n, tuple(float(v) for v in q)) for n, q in starts.items()),
        controller=replace(s.controller, mode=mode),
        run=replace(s.run, snapshot_steps=(0,)),
        noise=(0.002, 0.02) if noise else (0.0, 0.0),
    )


def _final_errors(result: ExperimentResult, T_true: SE3) -> dict[str, tuple[float, float]]:
    out = {}
    for run in result.runs:
        rel = SE3(np.asarray(run.rows["T_base_flange"][-1])).inverse() @ T_true
        mm = 1e3 * float(np.linalg.norm(rel.translation))
        out[run.name] = (mm, float(np.degrees(SO3(rel.rotation).angle())))
    return out


@pytest.fixture(scope="module")
def frame(reference_dir: Path) -> Path:
    return reference_dir / "target_square_hole.npz"


def test_hybrid_converges_on_the_twin_from_the_paper_poses(frame: Path) -> None:
    scenario = load_scenario(EXAMPLE)
    assert scenario.controller.mode == "hybrid" and len(scenario.initial) == 4
    result = run_experiment(scenario)
    errors = _final_errors(result, result.teaching.T_base_flange)
    assert all(r.converged for r in result.runs), errors
    for name, (mm, deg) in errors.items():
        assert mm < 1.0 and deg < 0.1, (name, mm, deg)


@pytest.mark.parametrize(
    ("mode", "starts", "noise"),
    [
        ("hybrid", INITIAL_Q, False),
        ("image", {"near": NEAR_Q}, False),
        ("hybrid", {"pose2": INITIAL_Q["pose2"]}, True),
        ("image", {"near": NEAR_Q}, True),
    ],
    ids=["hybrid-paper-poses", "image-near", "hybrid-pose2-noisy", "image-near-noisy"],
)
def test_displaced_twin_is_followed(
    frame: Path, mode: str, starts: dict[str, np.ndarray], noise: bool
) -> None:
    scenario = _scenario(mode, starts, noise)
    result = run_experiment(scenario)
    T_true = scenario.scene.feature_offset @ result.teaching.T_base_flange
    moved = np.linalg.norm((result.teaching.T_base_flange.inverse() @ T_true).translation)
    assert moved > 0.025  # the displacement is real: the taught pose is > 2.5 cm off
    errors = _final_errors(result, T_true)
    for name, (mm, deg) in errors.items():
        assert mm < 2.0 and deg < 0.5, (mode, name, mm, deg)
