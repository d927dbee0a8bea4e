"""The hybrid trust region lies inside the measured one-solve contraction range (issue 9)."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from tests.transport.test_image_error import Scene, _removed

from geoservo.camera_model import CameraIntrinsics
from geoservo.experiment import place_feature
from geoservo.image_term import ImageServoSettings
from geoservo.lie import SE3, SO3
from geoservo.scenario import ControllerSettings, load_scenario, parse_scenario
from geoservo.sim.simulator import Simulator
from geoservo.transport.contraction import contraction_table
from geoservo.transport.image_error import ImageTermSettings, estimate_image_error, prepare_target
from geoservo.transport.measure import EmptyMeasureError

pytestmark = pytest.mark.slow

#: unit directions (translation, rotation axis) of the camera motions tried
DIRECTIONS = [
    ([1, 0, 0], [0, -1, 0]),
    ([1, 0, 0], [0, 1, 0]),
    ([0, -1, 0], [1, 0, 0]),
    ([0, 0, 1], [0, 0, 1]),
    ([0, 0, -1], [0, 0, -1]),
    (list(np.array([1, -1, 1]) / np.sqrt(3)), list(np.array([1, 1, 1]) / np.sqrt(3))),
    ([0, 1, 0], [-1, 0, 0]),
    ([-1, 0, 0], [0, 1, 0]),
]


@pytest.fixture(scope="module")
def scene() -> Iterator[Scene]:
    s = Scene()
    yield s
    s.sim.close()


def test_default_trust_region_is_one_home() -> None:
    """The scenario's defaults are the image term's (one home: ImageServoSettings)."""
    c, s = ControllerSettings(), ImageServoSettings()
    assert c.image == s
    parsed = parse_scenario({"target": {"q": [0.0] * 6}, "initial": [{"name": "a", "q": [0.0] * 6}]})
    assert parsed.controller.image.trust_rotation == pytest.approx(s.trust_rotation)
    assert parsed.controller.image.trust_translation == s.trust_translation


def test_one_solve_contracts_out_to_the_trust_radius(scene: Scene) -> None:
    """At the edge of the default trust region (both limits at once), every direction:
    one solve removes >= 70 % of the translation and of the rotation (docs/equations.md section 3)."""
    s = ImageServoSettings()
    settings, target = scene.prepared("grid")
    for d_t, d_w in DIRECTIONS:
        delta = SE3.from_rt(
            SO3.exp(s.trust_rotation * np.asarray(d_w)).matrix, s.trust_translation * np.asarray(d_t)
        )
        err = estimate_image_error(scene.seen_after(delta), scene.intr, target, settings)
        tr, rot = _removed(delta, err.F)
        assert tr >= 70.0 and rot >= 70.0, (d_t, d_w, tr, rot)


def test_real_frame_contracts_in_every_direction_inside_the_trust_region(reference_dir: Path) -> None:
    """The real target frame (the twin's source) moved by known motions (warp harness) at
    fractions of the trust radius up to its edge: every solve contracts (measured worst
    40 % / 43 % removed at 3-4 cm; the 70 % bar of docs/equations.md section 3 holds there
    only at 2 cm, 3 deg)."""
    s = ImageServoSettings()
    taught = np.load(reference_dir / "target_square_hole.npz")["depth_image"]
    worst = 100.0
    for frac in (0.6, 0.8, 1.0):  # 3, 4, 5 cm and deg
        motions = {
            f"{frac}-{i}": SE3.from_rt(
                SO3.exp(frac * s.trust_rotation * np.asarray(d_w)).matrix,
                frac * s.trust_translation * np.asarray(d_t),
            )
            for i, (d_t, d_w) in enumerate(DIRECTIONS)
        }
        for row in contraction_table(taught, CameraIntrinsics(), s.image, motions):
            worst = min(worst, row.translation_removed, row.rotation_removed)
    assert worst > 25.0


class TwinScene:
    """The twin of the real target frame (``examples/twin_square_hole.toml``) at the target."""

    def __init__(self) -> None:
        scenario = load_scenario(Path(__file__).resolve().parents[2] / "examples" / "twin_square_hole.toml")
        q = np.asarray(scenario.target_q)
        self.sim = Simulator(scenario.plant, scenario.camera, scenario.scene)
        self.T_feature = place_feature(self.sim, scenario, q)
        self.sim.set_feature_pose(self.T_feature)
        self.sim.reset(q)
        self.T_cam = self.sim.camera_pose()
        self.intr = self.sim.camera.intrinsics
        self.settings = ImageTermSettings()
        self.target = prepare_target(self.sim.render_depth(), self.intr, self.settings)

    def worst(self, radius_m: float, radius_rad: float) -> float:
        """Worst percent removed (translation or rotation) over DIRECTIONS at that radius."""
        worst = 100.0
        for d_t, d_w in DIRECTIONS:
            delta = SE3.from_rt(SO3.exp(radius_rad * np.asarray(d_w)).matrix, radius_m * np.asarray(d_t))
            self.sim.set_feature_pose(self.T_cam @ delta.inverse() @ self.T_cam.inverse() @ self.T_feature)
            frame = self.sim.render_depth()
            self.sim.set_feature_pose(self.T_feature)
            try:
                err = estimate_image_error(frame, self.intr, self.target, self.settings)
            except EmptyMeasureError:
                return -np.inf
            worst = min(worst, *_removed(delta, err.F))
        return worst


@pytest.fixture(scope="module")
def twin(reference_dir: Path) -> Iterator[TwinScene]:
    t = TwinScene()
    yield t
    t.sim.close()


def test_the_trust_radius_holds_on_the_twin_and_a_larger_one_does_not(twin: TwinScene) -> None:
    """On the real scene (the twin) one solve still contracts at the default radius, and no
    longer at 8 cm, 8 deg (the radius before issue 9; on the paper scene 8 cm still holds with
    the co-visible re-solves, so the real scene is what sets the radius)."""
    s = ImageServoSettings()
    assert twin.worst(s.trust_translation, s.trust_rotation) >= 70.0
    assert twin.worst(0.08, np.radians(8.0)) < 70.0
