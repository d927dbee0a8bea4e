"""RealSense camera: what the real librealsense cannot show without a camera.

The camera itself (depth scale, intrinsics, metres, filters, timestamps, stalls,
recordings) is tested on the real pyrealsense2 through a software device in
``test_realsense_sdk.py``. Here, against the hand-written fake of ``fakes.py``: the
``rs.pipeline`` configuration a connected camera gets (serial, mode), a start failure
(the real pipeline waits 15 s for a camera first), frames of the wrong shape or type
(the real library delivers none), and the import without the extra / without libusb.
"""

from __future__ import annotations

import sys
import types
from typing import Any

import numpy as np
import pytest

import geoservo.hardware.realsense as realsense
from geoservo.hardware.errors import MissingExtraError, RealSenseError
from geoservo.hardware.realsense import PipelineSource, RealSenseCamera, RealSenseConfig

from .fakes import FakeFrame, make_fake_rs


def z16(h: int = 480, w: int = 640) -> np.ndarray:
    return np.full((h, w), 1234, dtype=np.uint16)


def test_stream_configuration() -> None:
    rs, st = make_fake_rs([FakeFrame(z16(), 0.0, 0)])
    cam = RealSenseCamera(RealSenseConfig(serial="123456", fps=15, timeout_ms=250), rs_module=rs)
    assert isinstance(cam.source, PipelineSource)  # the default: a connected camera
    with cam:
        assert st.started == 1
        cam.read_depth()
    assert st.enabled_streams == [("stream.depth", 640, 480, "format.z16", 15)]
    assert st.enabled_devices == ["123456"]
    assert st.wait_timeouts == [250]
    assert st.stopped == 1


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


def test_invalid_depth_scale_is_refused() -> None:
    rs, st = make_fake_rs([], depth_scale=0.0)
    with pytest.raises(RealSenseError, match="invalid depth scale 0"):
        RealSenseCamera(rs_module=rs).connect()
    assert st.started == st.stopped == 1  # the stream is stopped again


def test_config_validation() -> None:
    with pytest.raises(ValueError, match="hole_filling_mode"):
        RealSenseConfig(hole_filling_mode=5)
    with pytest.raises(ValueError, match="positive"):
        RealSenseConfig(width=0)
    with pytest.raises(ValueError, match="timeout_ms"):
        RealSenseConfig(timeout_ms=0)


def test_missing_extra(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "pyrealsense2", None)
    with pytest.raises(MissingExtraError) as info:
        RealSenseCamera()
    assert "'realsense' extra" in str(info.value)
    assert "pip install 'geoservo[realsense]'" in str(info.value)


def _import_needing_libusb(monkeypatch: pytest.MonkeyPatch) -> list[str]:
    """``import pyrealsense2`` fails as without libusb until libusb was loaded."""
    calls: list[str] = []
    loaded = {"libusb": False}
    fake = types.ModuleType("pyrealsense2")

    def import_module(name: str) -> Any:
        calls.append(name)
        if not loaded["libusb"]:
            raise ImportError("libusb-1.0.so.0: cannot open shared object file: No such file or directory")
        return fake

    def preload() -> bool:
        calls.append("preload")
        loaded["libusb"] = True
        return True

    monkeypatch.setattr("geoservo.hardware.errors.importlib.import_module", import_module)
    monkeypatch.setattr(realsense, "_preload_libusb", preload)
    return calls


def test_libusb_is_loaded_when_the_import_needs_it(monkeypatch: pytest.MonkeyPatch) -> None:
    calls = _import_needing_libusb(monkeypatch)
    assert realsense.load_pyrealsense2().__name__ == "pyrealsense2"
    assert calls == ["pyrealsense2", "preload", "pyrealsense2"]


def test_without_libusb_package_the_error_names_the_extra(monkeypatch: pytest.MonkeyPatch) -> None:
    _import_needing_libusb(monkeypatch)
    monkeypatch.setattr(realsense, "_preload_libusb", lambda: False)
    with pytest.raises(MissingExtraError, match=r"'realsense' extra.*libusb-1\.0\.so\.0"):
        realsense.load_pyrealsense2()


def test_preload_is_skipped_silently_without_libusb_package(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "libusb_package", None)
    assert realsense._preload_libusb() is False
