"""Depth images -> measures: invalid pixels never carry mass; ROI band; clear errors."""

from __future__ import annotations

import numpy as np
import pytest

from geoservo.camera_model import CameraIntrinsics
from geoservo.sim.noise import add_sensor_noise
from geoservo.transport.measure import (
    EmptyMeasureError,
    MeasureSettings,
    auto_roi_band,
    depth_in_metres,
    depth_measure,
)

INTR = CameraIntrinsics()  # 640 x 480, fx = fy = 385
SET = MeasureSettings(resolution=(60, 80))  # 8 x 8 blocks
BAND = (0.1, 4.0)


def _plate_scene() -> np.ndarray:
    """A plate at 0.30 m with a hole in the middle, a wall at 0.80 m behind it."""
    d = np.full(INTR.shape, 0.80)
    d[120:360, 160:480] = 0.30
    d[200:280, 280:360] = 0.80
    return d


def _block_of(r: int, c: int) -> tuple[int, int]:
    return r // 8, c // 8


def test_every_invalid_kind_carries_no_mass() -> None:
    d = np.full(INTR.shape, 0.5)
    bad_blocks = {
        "zero": (0, 0),
        "nan": (0, 8),
        "inf": (0, 16),
        "negative": (0, 24),
        "below_min_range": (0, 32),
        "beyond_max_range": (0, 40),
    }
    values = {
        "zero": 0.0,
        "nan": np.nan,
        "inf": np.inf,
        "negative": -1.0,
        "below_min_range": 0.05,
        "beyond_max_range": 5.0,
    }
    for name, (r, c) in bad_blocks.items():
        d[r : r + 8, c : c + 8] = values[name]
    m = depth_measure(d, INTR, SET, BAND)
    for name, (r, c) in bad_blocks.items():
        br, bc = _block_of(r, c)
        assert m.mass[br, bc] == 0.0, name
        assert m.depth[br, bc] == 0.0, name
        assert not np.any((m.cells[:, 0] == br) & (m.cells[:, 1] == bc)), name
    assert np.all(np.isfinite(m.mass)) and np.all(np.isfinite(m.points))
    # a fully valid block: mass = its depth (mean over the block)
    assert m.mass[10, 10] == pytest.approx(0.5)


def test_z16_saturated_and_zero_readings_carry_no_mass() -> None:
    raw = np.full(INTR.shape, 500, dtype=np.uint16)  # 0.5 m
    raw[0:8, 0:8] = 65535
    raw[0:8, 8:16] = 0
    raw[0:8, 16:24] = 4500  # 4.5 m: beyond range
    m = depth_measure(raw, INTR, SET, BAND)
    assert m.mass[0, 0] == 0 and m.mass[0, 1] == 0 and m.mass[0, 2] == 0
    assert m.mass[0, 3] == pytest.approx(0.5)
    np.testing.assert_allclose(depth_in_metres(raw, INTR)[0, 0:24], 0.0)


def test_partially_invalid_blocks_count_only_valid_pixels() -> None:
    d = np.full(INTR.shape, 0.5)
    d[0:8, 0:4] = 0.0  # half of block (0, 0) invalid
    d[0:8, 8:15] = np.nan  # 7/8 of block (0, 1) invalid: below min_valid_fraction
    m = depth_measure(d, INTR, SET, BAND)
    assert m.mass[0, 0] == pytest.approx(0.25)  # valid fraction 1/2 times depth 0.5
    assert m.depth[0, 0] == pytest.approx(0.5)  # the mean of the valid pixels only
    assert m.mass[0, 1] == 0.0
    uni = depth_measure(d, INTR, MeasureSettings(resolution=(60, 80), mass="uniform"), BAND)
    assert uni.mass[0, 0] == pytest.approx(0.5) and uni.mass[1, 1] == pytest.approx(1.0)


def test_pixels_outside_the_band_and_the_mask_carry_no_mass() -> None:
    d = _plate_scene()
    band = auto_roi_band(d, INTR, margin=0.1)
    assert band == pytest.approx((0.2, 0.4))
    m = depth_measure(d, INTR, SET, band)
    # the wall (outside the plate, and seen through the hole) carries nothing
    assert m.mass[:15].sum() == 0 and m.mass[45:].sum() == 0
    assert m.mass[25:35, 35:45].sum() == 0
    assert m.mass[20, 30] == pytest.approx(0.3)
    np.testing.assert_allclose(m.points[:, 2], 0.3)
    mask = np.zeros(INTR.shape, dtype=bool)
    mask[:, :320] = True
    mm = depth_measure(d, INTR, MeasureSettings(roi_mask=mask), band)
    assert mm.mass[:, 40:].sum() == 0 and mm.mass[:, :40].sum() > 0


def test_auto_band_stops_before_the_surface_behind() -> None:
    d = _plate_scene()
    d[d > 0.5] = 0.42  # a wall only 12 cm behind: the band ends half-way
    near, far = auto_roi_band(d, INTR, margin=0.1)
    assert near == pytest.approx(0.2) and far == pytest.approx(0.36)
    # a few stray near pixels do not make a dominant surface
    d2 = _plate_scene()
    d2[0:3, 0:3] = 0.15
    assert auto_roi_band(d2, INTR, margin=0.05) == pytest.approx((0.25, 0.35))


def test_cloud_points_are_the_back_projected_cell_centroids() -> None:
    d = np.full(INTR.shape, 0.5)
    m = depth_measure(d, INTR, SET, BAND)
    ci = m.intrinsics
    assert (ci.width, ci.height) == (80, 60)
    r, c = m.cells[0]
    expected = np.array([(c - ci.cx) / ci.fx * 0.5, (r - ci.cy) / ci.fy * 0.5, 0.5])
    np.testing.assert_allclose(m.points[0], expected, atol=1e-12)
    np.testing.assert_allclose(m.weights, m.mass[m.cells[:, 0], m.cells[:, 1]])


def test_all_invalid_image_is_a_clear_error() -> None:
    for d in (np.zeros(INTR.shape), np.full(INTR.shape, np.nan)):
        with pytest.raises(EmptyMeasureError, match="no valid depth inside the region of interest"):
            depth_measure(d, INTR, SET, BAND)
        with pytest.raises(ValueError, match="no valid depth"):
            auto_roi_band(d, INTR)
    with pytest.raises(EmptyMeasureError, match="widen roi_band"):
        depth_measure(_plate_scene(), INTR, SET, (1.0, 2.0))  # valid, but not in the band


@pytest.mark.parametrize(
    ("depth", "match"),
    [
        (np.zeros((240, 320)), "does not match the camera intrinsics"),
        (np.zeros((480, 640, 3)), "must be 2-D"),
        (np.zeros((480, 640), dtype=np.int32), "dtype int32 is not supported"),
        (np.zeros((480, 640), dtype=bool), "dtype bool is not supported"),
    ],
)
def test_bad_images_raise(depth: np.ndarray, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        depth_measure(depth, INTR, SET, BAND)


def test_bad_settings_raise() -> None:
    with pytest.raises(ValueError, match="must divide the image size"):
        depth_measure(np.full(INTR.shape, 0.5), INTR, MeasureSettings(resolution=(50, 80)), BAND)
    with pytest.raises(ValueError, match="kind must be"):
        MeasureSettings(kind="mesh")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="roi_band"):
        MeasureSettings(roi_band=(0.5, 0.2))
    with pytest.raises(ValueError, match="roi_mask shape"):
        depth_measure(np.full(INTR.shape, 0.5), INTR, MeasureSettings(roi_mask=np.ones((4, 4), bool)), BAND)


def test_sensor_noise_grows_with_depth_and_drops_pixels() -> None:
    rng = np.random.default_rng(0)
    d = np.full((400, 400), 2.0)
    d[:200] = 0.5
    d[0, 0] = 0.0
    n = add_sensor_noise(d, rng, sigma_at_1m=0.001, dropout=0.05)
    near = n[1:200][n[1:200] > 0] - 0.5
    far = n[200:][n[200:] > 0] - 2.0
    assert np.std(far) / np.std(near) == pytest.approx(16.0, rel=0.1)  # (2 / 0.5)^2
    assert np.mean(n == 0) == pytest.approx(0.05, abs=0.01)
    assert n[0, 0] == 0.0 and np.all(n >= 0)
