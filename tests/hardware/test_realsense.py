"""RealSense camera against a fake pyrealsense2: depth scale, intrinsics, filter chain."""

from __future__ import annotations

import sys

import numpy as np
import pytest

from geoservo.hardware.errors import MissingExtraError, NotConnectedError, RealSenseError
from geoservo.hardware.interfaces import DepthCamera
from geoservo.hardware.realsense import RealSenseCamera, RealSenseConfig, build_filters

from .fakes import FakeFrame, make_fake_rs


def z16(h: int = 480, w: int = 640) -> np.ndarray:
    img = np.full((h, w), 1234, dtype=np.uint16)
    img[0, 0] = 0  # no reading
    img[0, 1] = 65535  # saturated
    img[0, 2] = 500
    return img


def test_is_a_depth_camera() -> None:
    rs, _ = make_fake_rs([])
    cam = RealSenseCamera(rs_module=rs)
    with pytest.raises(NotConnectedError, match="after connect"):
        _ = cam.intrinsics  # unknown until the stream runs (an AttributeError too)
    with cam:
        assert isinstance(cam, DepthCamera)


def test_stream_configuration() -> None:
    rs, st = make_fake_rs([])
    cam = RealSenseCamera(RealSenseConfig(serial="123456", fps=15), rs_module=rs)
    with cam:
        assert st.started == 1
    assert st.enabled_streams == [("stream.depth", 640, 480, "format.z16", 15)]
    assert st.enabled_devices == ["123456"]
    assert st.stopped == 1


@pytest.mark.parametrize("scale", [0.001, 0.0001])
def test_depth_scale_to_metres_and_invalid_pixels(scale: float) -> None:
    rs, _ = make_fake_rs([FakeFrame(z16(), 1500.0, 7)], depth_scale=scale)
    with RealSenseCamera(rs_module=rs) as cam:
        assert cam.depth_scale == scale
        frame = cam.read_depth()
    d = frame.depth
    assert d.dtype == np.float64 and d.shape == (480, 640)
    assert d[0, 0] == 0.0 and d[0, 1] == 0.0  # 0 and 65535 are invalid
    assert d[0, 2] == pytest.approx(500 * scale)
    assert d[5, 5] == pytest.approx(1234 * scale)


def test_intrinsics_from_the_depth_profile() -> None:
    rs, _ = make_fake_rs([FakeFrame(z16(), 0.0, 0)])
    with RealSenseCamera(RealSenseConfig(min_range=0.2, max_range=3.0), rs_module=rs) as cam:
        K = cam.intrinsics
        frame = cam.read_depth()
    assert (K.width, K.height) == (640, 480)
    assert (K.fx, K.fy, K.cx, K.cy) == pytest.approx((383.2, 384.1, 321.7, 238.4))
    assert (K.min_range, K.max_range) == (0.2, 3.0)
    assert frame.intrinsics == K


def test_filter_chain_order_and_options() -> None:
    rs, st = make_fake_rs([FakeFrame(z16(), 0.0, 0)])
    with RealSenseCamera(rs_module=rs) as cam:
        assert cam.filter_names == ["spatial", "temporal", "hole_filling"]
        cam.read_depth()
    assert st.filter_log == ["spatial", "temporal", "hole_filling"]
    spatial, temporal, holes = st.filters
    o = rs.option
    # the SDK defaults (what the authors ran), set explicitly
    assert spatial.options == {
        o.filter_magnitude: 2.0,
        o.filter_smooth_alpha: 0.5,
        o.filter_smooth_delta: 20.0,
        o.holes_fill: 0.0,
    }
    assert temporal.options == {
        o.filter_smooth_alpha: 0.4,
        o.filter_smooth_delta: 20.0,
        o.holes_fill: 3.0,
    }
    assert holes.options == {o.holes_fill: 1.0}


def test_filters_can_be_switched_off() -> None:
    rs, st = make_fake_rs([FakeFrame(z16(), 0.0, 0), FakeFrame(z16(), 0.0, 1)])
    cfg = RealSenseConfig(temporal=False)
    with RealSenseCamera(cfg, rs_module=rs) as cam:
        cam.read_depth()
    assert st.filter_log == ["spatial", "hole_filling"]
    rs2, st2 = make_fake_rs([FakeFrame(z16(), 0.0, 0)])
    off = RealSenseConfig(spatial=False, temporal=False, hole_filling=False)
    with RealSenseCamera(off, rs_module=rs2) as cam:
        cam.read_depth()
    assert st2.filter_log == []


def test_timestamps_and_index() -> None:
    frames = [FakeFrame(z16(), 1000.0 + 33.3 * k, 40 + k) for k in range(3)]
    rs, st = make_fake_rs(frames)
    with RealSenseCamera(RealSenseConfig(timeout_ms=250), rs_module=rs) as cam:
        got = [cam.read_depth() for _ in range(3)]
    assert [f.index for f in got] == [40, 41, 42]
    assert [f.t for f in got] == pytest.approx([1.0, 1.0333, 1.0666])
    assert st.wait_timeouts == [250, 250, 250]


def test_host_timestamps() -> None:
    rs, _ = make_fake_rs([FakeFrame(z16(), 5e9, 0)])
    cam = RealSenseCamera(RealSenseConfig(timestamp="host"), rs_module=rs, clock=lambda: 12.5)
    with cam:
        assert cam.read_depth().t == 12.5


def test_timeout_becomes_timeout_error() -> None:
    rs, _ = make_fake_rs([])
    with RealSenseCamera(rs_module=rs) as cam, pytest.raises(TimeoutError, match="1000 ms"):
        cam.read_depth()


def test_start_failure_is_explained() -> None:
    rs, _ = make_fake_rs([], fail_start="No device connected")
    cam = RealSenseCamera(rs_module=rs)
    with pytest.raises(RealSenseError, match=r"No device connected.*USB 3"):
        cam.connect()
    with pytest.raises(RealSenseError, match="connect"):
        cam.read_depth()


def test_wrong_shape_and_dtype_are_refused() -> None:
    rs, _ = make_fake_rs([FakeFrame(z16(240, 320), 0.0, 0)])
    with RealSenseCamera(rs_module=rs) as cam, pytest.raises(RealSenseError, match="shape"):
        cam.read_depth()
    rs, _ = make_fake_rs([FakeFrame(np.zeros((480, 640), np.float32), 0.0, 0)])
    with RealSenseCamera(rs_module=rs) as cam, pytest.raises(RealSenseError, match="z16"):
        cam.read_depth()


def test_config_validation() -> None:
    with pytest.raises(ValueError, match="hole_filling_mode"):
        RealSenseConfig(hole_filling_mode=5)
    with pytest.raises(ValueError, match="positive"):
        RealSenseConfig(width=0)


def test_missing_extra(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "pyrealsense2", None)
    with pytest.raises(MissingExtraError) as info:
        RealSenseCamera()
    assert "'realsense' extra" in str(info.value)
    assert "pip install 'geoservo[realsense]'" in str(info.value)


def test_filter_options_exist_in_the_real_sdk() -> None:
    """Only where pyrealsense2 imports: the filters and options used exist and take the values."""
    try:
        import pyrealsense2 as real_rs  # type: ignore[import-not-found]
    except ImportError as exc:
        pytest.skip(f"pyrealsense2 not importable ({exc})")
    cfg = RealSenseConfig()
    chain = build_filters(real_rs, cfg)
    assert [n for n, _ in chain] == ["spatial", "temporal", "hole_filling"]
    o = real_rs.option
    spatial, temporal, holes = (f for _, f in chain)
    assert spatial.get_option(o.filter_magnitude) == pytest.approx(cfg.spatial_magnitude)
    assert temporal.get_option(o.holes_fill) == pytest.approx(cfg.temporal_persistence)
    assert holes.get_option(o.holes_fill) == pytest.approx(cfg.hole_filling_mode)
