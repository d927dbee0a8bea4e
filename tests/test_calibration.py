"""The teaching-time debiasing (issue 7, item 6): ``build_image_term`` calibrates on the taught image.

``build_image_term`` is where ``geoservo run`` (experiment) and ``geoservo servo`` (live)
make the image term, so both remove the estimator's self-transport bias.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from geoservo.experiment import build_image_term, teach
from geoservo.lie import SE3
from geoservo.robot.model import ArmModel
from geoservo.scenario import Scenario, load_scenario
from geoservo.sim.simulator import Simulator
from geoservo.transport.image_error import estimate_image_error

REPO = Path(__file__).resolve().parents[1]


def _taught(scenario: Scenario) -> tuple[Scenario, np.ndarray, SE3]:
    from dataclasses import replace

    s = replace(scenario, controller=replace(scenario.controller, mode="hybrid"))
    sim = Simulator(s.plant, s.camera, s.scene)
    try:
        taught = teach(sim, s, ArmModel.build(s.model))
    finally:
        sim.close()
    return s, taught.depth, taught.T_base_flange


@pytest.mark.parametrize("kind", ["grid", "cloud"])
def test_build_image_term_removes_the_self_transport_bias(kind: str) -> None:
    from dataclasses import replace

    s, depth, T_taught = _taught(replace(load_scenario(), transport={"kind": kind}))
    term = build_image_term(s, depth, T_taught)
    assert term is not None
    # independently: the estimate of the taught image against itself is the bias B
    B = estimate_image_error(depth, s.camera.intrinsics, term.target, term.settings.image).F
    np.testing.assert_allclose((B @ term.bias_inverse).matrix, np.eye(4), atol=1e-9)
    # so at the taught image the debiased estimate is the identity
    info = term.on_frame(depth, s.camera.intrinsics, T_taught)
    assert info.ran and info.accepted and info.image_error < 1e-8


def test_twin_bias_is_removed(reference_dir: Path) -> None:
    """On the twin of the real target frame the bias is measurable; calibrated, it is gone."""
    s, depth, T_taught = _taught(load_scenario(REPO / "examples" / "twin_square_hole.toml"))
    term = build_image_term(s, depth, T_taught)
    assert term is not None
    B = term.bias_inverse.inverse()
    assert np.all(np.isfinite(B.matrix))
    info = term.on_frame(depth, s.camera.intrinsics, T_taught)
    assert info.ran and info.image_error < 1e-8
