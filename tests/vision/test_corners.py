"""The hole-corner detector (geoservo.vision.corners) on rendered frames and on the real
RealSense frame moved by known camera motions, against the ground truth."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from geoservo.camera_model import CameraIntrinsics, back_project_pixels, depth_to_metres, project, warp_depth
from geoservo.lie import SE3
from geoservo.vision.corners import CornersNotFoundError, detect_hole_corners, match_order


@pytest.fixture(scope="module")
def rendered() -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Depth frames of the paper scene at the target and the four initial poses, with the
    true hole corners in each camera frame (the simulator's feature pose)."""
    from geoservo.experiment import place_feature
    from geoservo.scenario import load_scenario
    from geoservo.sim.simulator import Simulator

    s = load_scenario("paper")
    sim = Simulator(s.plant, s.camera, s.scene)
    try:
        T_feature = place_feature(sim, s, s.target_q)
        hole = s.scene.plate_corners()[4:]
        out = {}
        for name, q in [("target", s.target_q), *((p.name, p.q) for p in s.initial)]:
            sim.reset(np.asarray(q))
            out[name] = (sim.render_depth(), sim.camera_pose().inverse().apply(T_feature.apply(hole)))
        return out
    finally:
        sim.close()


def _matched(found: np.ndarray, truth_px: np.ndarray) -> np.ndarray:
    return np.roll(found, -match_order(found, truth_px), axis=0)


@pytest.mark.parametrize(
    ("name", "tol_px"), [("target", 1.0), ("pose1", 4.5), ("pose3", 4.5), ("pose4", 2.5)]
)
def test_corners_of_rendered_frames_match_the_simulator(
    rendered: dict[str, tuple[np.ndarray, np.ndarray]], name: str, tol_px: float
) -> None:
    """Head-on (the target) to a pixel; obliquely a few pixels, the plate's 1 cm thickness:
    the hole's inner side wall hides part of the far edge (measured: up to 3.7 px with the
    1 cm plate, about 1 px with a 1 mm one)."""
    intr = CameraIntrinsics()
    depth, P = rendered[name]
    truth = project(P, intr)
    c = detect_hole_corners(depth, intr)
    px = _matched(c.pixels, truth)
    err = np.linalg.norm(px - truth, axis=1)
    assert err.max() < tol_px, err
    z = c.depth[[int(np.argmin(np.linalg.norm(c.pixels - p, axis=1))) for p in px]]
    np.testing.assert_allclose(z, P[:, 2], rtol=0.02)
    # tracking: the previous frame's corners as the prior give the same answer
    again = detect_hole_corners(depth, intr, prior=c.pixels)
    np.testing.assert_allclose(again.pixels, c.pixels, atol=0.5)


def test_corners_are_counter_clockwise_from_the_top_left(
    rendered: dict[str, tuple[np.ndarray, np.ndarray]],
) -> None:
    c = detect_hole_corners(rendered["target"][0], CameraIntrinsics()).pixels
    assert np.argmin(c.sum(axis=1)) == 0
    e1, e2 = c[1] - c[0], c[2] - c[1]
    assert e1[0] * e2[1] - e1[1] * e2[0] < 0  # counter-clockwise on screen (v down)


def test_a_hole_partly_out_of_view_is_not_found(rendered: dict[str, tuple[np.ndarray, np.ndarray]]) -> None:
    """pose2: three of the hole's corners are below the image."""
    depth, P = rendered["pose2"]
    assert (project(P, CameraIntrinsics())[:, 1] > 479).sum() >= 3
    with pytest.raises(CornersNotFoundError, match="wholly in view"):
        detect_hole_corners(depth, CameraIntrinsics())


def test_match_order_finds_the_cyclic_shift() -> None:
    ref = np.array([[0.0, 0.0], [0.0, 10.0], [10.0, 10.0], [10.0, 0.0]])
    for k in range(4):
        shifted = np.roll(ref, k, axis=0) + 0.3
        assert np.allclose(np.roll(shifted, -match_order(shifted, ref), axis=0), ref + 0.3)


MOTIONS = [
    ([0.01, 0.0, 0.0], [0.0, 0.0, 0.0]),
    ([0.0, 0.01, 0.0], [0.0, 0.0, 0.0]),
    ([0.0, 0.0, 0.02], [0.0, 0.0, 0.0]),
    ([0.0, 0.0, -0.03], [0.0, 0.0, 0.0]),
    ([0.0, 0.0, 0.0], [0.0, 0.0, 3.0]),
    ([0.01, -0.01, 0.01], [1.0, -1.0, 2.0]),
]


@pytest.mark.parametrize(("xyz", "rpy_deg"), MOTIONS)
def test_corners_on_the_real_frame_follow_known_motions(
    reference_dir: Path, xyz: list[float], rpy_deg: list[float]
) -> None:
    """The real frame, warped by a known camera motion (camera_model.warp_depth): the
    bottom corners, where the hole's left, bottom and right edges are seen, land where
    the motion takes the original detection's, to 3.5 px. (The real frame reads no depth
    above the hole, an invalid region that runs into it, so its top edge is not observed;
    its corners are not asserted. The search starts from a hand-placed box, as a
    tracker's first frame would.)"""
    intr = CameraIntrinsics(max_range=4.0)
    real = depth_to_metres(np.load(reference_dir / "target_square_hole.npz")["depth_image"])
    box = np.array([[232.0, 190.0], [232.0, 385.0], [430.0, 385.0], [430.0, 190.0]])
    c0 = detect_hole_corners(real, intr, prior=box)
    # the hole's observed edges in the data: left ~ column 220-232, bottom ~ row 369-388
    assert 215 < c0.pixels[1, 0] < 236 and 365 < c0.pixels[1, 1] < 392
    assert 425 < c0.pixels[2, 0] < 440 and 365 < c0.pixels[2, 1] < 392
    P0 = back_project_pixels(c0.pixels[:, 1], c0.pixels[:, 0], c0.depth, intr)
    T = SE3.from_xyz_rpy(xyz, np.radians(rpy_deg))
    truth = project(T.inverse().apply(P0), intr)
    c = detect_hole_corners(warp_depth(real, intr, T.matrix), intr, prior=c0.pixels)
    px = _matched(c.pixels, truth)
    err = np.linalg.norm(px - truth, axis=1)
    assert err[1:3].max() < 3.5, err
    assert np.linalg.norm(truth - c0.pixels, axis=1).max() > 4.0  # the motion moved them
