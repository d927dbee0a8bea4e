"""RealSenseCamera on the real librealsense (pyrealsense2), no camera needed.

Frames come from the real RealSense target frame of ``../shared/reference/target_square_hole.npz``
(z16 millimetres; its 65535 "saturated" pixels set to 0 = no reading, as injected here),
pushed through a ``rs.software_device`` with one z16 depth sensor (``depth_units`` 0.001):
:class:`~geoservo.hardware.realsense.SensorSource` reads that sensor through an
``rs.frame_queue`` (``rs.pipeline`` does not list software devices). The filters are
librealsense's own; the independent reference is the SDK's filters run directly on the
same frames. Recordings are written by an ``rs.recorder`` around the software device and
played back through ``rs.pipeline`` + ``enable_device_from_file`` (``--camera file:``).
"""

from __future__ import annotations

import argparse
import gc
import json
import subprocess
import sys
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from geoservo.camera_model import CameraIntrinsics, depth_to_metres, depth_to_z16, warp_depth
from geoservo.hardware.errors import EndOfRecording, MissingExtraError, NotConnectedError, RealSenseError
from geoservo.hardware.factory import (
    DeviceConfigError,
    DeviceContext,
    RealSenseFileConfig,
    camera_name,
    make_camera,
    parse_camera,
)
from geoservo.hardware.interfaces import DepthCamera
from geoservo.hardware.realsense import RealSenseCamera, RealSenseConfig, SensorSource, load_pyrealsense2
from geoservo.hardware.realsense_file import PlaybackSource, open_recording
from geoservo.transport.contraction import MOTIONS, camera_motion, removed
from geoservo.transport.image_error import ImageTermSettings, estimate_image_error, prepare_target

try:
    rs: Any = load_pyrealsense2()
except MissingExtraError as _exc:
    pytest.skip(f"pyrealsense2 cannot import: {_exc}", allow_module_level=True)

INTR = CameraIntrinsics()  # the reference frame's pinhole (fx = fy = 385, centred)
RAW = RealSenseConfig(spatial=False, temporal=False, hole_filling=False)
HOLES = RealSenseConfig(spatial=False, temporal=False)  # hole filling only (mode 1, SDK default)
#: motions the recording walks through, after the target itself
RECORDED = ["x+2 ry+1", "z-2 rz-3", "y-2 rx+3", "diagonal 2 cm, 3 deg"]


class SoftwareDepth:
    """A ``rs.software_device`` with one z16 depth sensor; frames injected by hand."""

    def __init__(
        self,
        intr: CameraIntrinsics = INTR,
        *,
        depth_units: float = 0.001,
        fps: int = 30,
        record: Path | None = None,
    ) -> None:
        self.intr = intr
        self.fps = fps
        self.device = rs.software_device()
        self.sensor = self.device.add_sensor("Depth")
        ri = rs.intrinsics()
        ri.width, ri.height = intr.width, intr.height
        ri.fx, ri.fy, ri.ppx, ri.ppy = intr.fx, intr.fy, intr.cx, intr.cy
        ri.model, ri.coeffs = rs.distortion.brown_conrady, [0.0] * 5
        vs = rs.video_stream()
        vs.type, vs.index, vs.uid = rs.stream.depth, 0, 0
        vs.width, vs.height, vs.fps, vs.bpp, vs.fmt = intr.width, intr.height, fps, 2, rs.format.z16
        vs.intrinsics = ri
        self.profile = self.sensor.add_video_stream(vs)
        self.sensor.add_read_only_option(rs.option.depth_units, depth_units)
        self.device.create_matcher(rs.matchers.default)
        self.recorder = rs.recorder(str(record), self.device) if record is not None else None
        self.number = 0

    def source(self) -> SensorSource:
        """The sensor to read (the recorder's, which writes what passes, when recording)."""
        if self.recorder is None:
            return SensorSource(rs, self.sensor, self.profile)
        sensor = self.recorder.query_sensors()[0]
        return SensorSource(rs, sensor, sensor.get_stream_profiles()[0])

    def camera(self, config: RealSenseConfig = RAW, **kwargs: Any) -> RealSenseCamera:
        return RealSenseCamera(config, source=self.source(), **kwargs)

    def inject(self, z16: np.ndarray, timestamp_ms: float | None = None, number: int | None = None) -> None:
        self.number = self.number + 1 if number is None else number
        f = rs.software_video_frame()
        f.pixels = np.ascontiguousarray(z16, dtype=np.uint16)  # copied by librealsense
        f.bpp, f.stride = 2, 2 * self.intr.width
        f.timestamp = 1000.0 * self.number / self.fps if timestamp_ms is None else timestamp_ms
        f.domain = rs.timestamp_domain.hardware_clock
        f.frame_number = self.number
        f.profile = self.profile.as_video_stream_profile()
        self.sensor.on_video_frame(f)

    def close(self) -> None:
        """Drop the recorder: librealsense completes the file when it is destroyed (drop the
        sources of its sensors first: they keep it alive)."""
        self.recorder = None
        gc.collect()


def sdk_frames(frames: Sequence[np.ndarray]) -> Iterator[Any]:
    """The frames as librealsense depth frames (a fresh software device, read raw)."""
    dev = SoftwareDepth()
    queue = rs.frame_queue(len(frames) + 1, keep_frames=True)
    dev.sensor.open(dev.profile)
    dev.sensor.start(queue)
    try:
        for z in frames:
            dev.inject(z)
            yield queue.wait_for_frame(1000).as_depth_frame()
    finally:
        dev.sensor.stop()
        dev.sensor.close()


def sdk_chain(frames: Sequence[np.ndarray], filters: Sequence[Any]) -> list[np.ndarray]:
    """The independent reference: librealsense filters run directly, in order, on ``frames``."""
    out = []
    for f in sdk_frames(frames):
        for flt in filters:
            f = flt.process(f)
        out.append(np.asanyarray(f.get_data()).copy())
    return out


def sdk_defaults() -> list[Any]:
    """The SDK's own filters with no option set (what the paper's authors ran)."""
    return [rs.spatial_filter(), rs.temporal_filter(), rs.hole_filling_filter()]


def moved(z16: np.ndarray, name: str) -> np.ndarray:
    return depth_to_z16(warp_depth(depth_to_metres(z16), INTR, MOTIONS[name].matrix))


@pytest.fixture(scope="module")
def target(reference_dir: Path) -> np.ndarray:
    """The real target frame as z16 mm with 0 = no reading (its 65535 pixels set to 0)."""
    raw = np.load(reference_dir / "target_square_hole.npz")["depth_image"]
    z = raw.copy()
    z[raw == 65535] = 0
    assert 0.15 < float(np.mean(z == 0)) < 0.3  # 1 % holes + 21 % saturated
    return z


# ----- the live camera on a software device ------------------------------------------


def test_geoservo_loads_libusb_for_pyrealsense2() -> None:
    """In a fresh interpreter: where a plain ``import pyrealsense2`` fails for want of
    libusb, geoservo's lazy import (libusb-package's library, loaded first) succeeds."""
    plain = subprocess.run([sys.executable, "-c", "import pyrealsense2"], capture_output=True, text=True)
    if plain.returncode == 0:
        pytest.skip("this machine has a system libusb: pyrealsense2 imports without help")
    assert "libusb" in plain.stderr
    code = "from geoservo.hardware.realsense import load_pyrealsense2 as f; print(f().__version__)"
    ours = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert ours.returncode == 0, ours.stderr
    assert ours.stdout.strip() == rs.__version__


def test_is_a_depth_camera_and_connects() -> None:
    dev = SoftwareDepth()
    cam = dev.camera()
    with pytest.raises(NotConnectedError, match="after connect"):
        _ = cam.intrinsics
    with cam:
        assert isinstance(cam, DepthCamera)
        cam.connect()  # idempotent
    cam.disconnect()  # idempotent
    with pytest.raises(RealSenseError, match="connect"):
        cam.read_depth()


@pytest.mark.parametrize("units", [0.001, 0.0001])
def test_depth_scale_intrinsics_metres_and_invalid_pixels(target: np.ndarray, units: float) -> None:
    intr = CameraIntrinsics(fx=383.2, fy=384.1, cx=321.7, cy=238.4)
    dev = SoftwareDepth(intr, depth_units=units)
    with dev.camera(RealSenseConfig(spatial=False, temporal=False, hole_filling=False, max_range=3.0)) as cam:
        assert cam.depth_scale == pytest.approx(units, rel=1e-6)  # float32 on the device
        K = cam.intrinsics
        raw = target.copy()
        raw[:5, :5] = 65535  # saturated
        dev.inject(raw)
        frame = cam.read_depth()
    assert (K.width, K.height) == (640, 480)
    assert (K.fx, K.fy, K.cx, K.cy) == pytest.approx((383.2, 384.1, 321.7, 238.4))
    assert K.max_range == 3.0 and frame.intrinsics == K
    d = frame.depth
    assert d.dtype == np.float64 and d.shape == (480, 640)
    assert np.all(d[:5, :5] == 0.0)  # 65535 is no reading
    valid = (raw > 0) & (raw < 65535)
    assert np.array_equal(d > 0, valid)  # 0 exactly where there is no reading
    np.testing.assert_allclose(d[valid], raw[valid] * units, rtol=1e-6)


def test_timestamps_and_frame_numbers_come_through_the_filters(target: np.ndarray) -> None:
    dev = SoftwareDepth()
    got = []
    with dev.camera(RealSenseConfig(timeout_ms=500)) as cam:  # all three filters
        for k in range(3):
            dev.inject(target, timestamp_ms=1000.0 + 33.3 * k, number=40 + k)
            got.append(cam.read_depth())
    assert [f.index for f in got] == [40, 41, 42]
    assert [f.t for f in got] == pytest.approx([1.0, 1.0333, 1.0666])
    dev2 = SoftwareDepth()
    with dev2.camera(RealSenseConfig(timestamp="host"), clock=lambda: 12.5) as cam:
        dev2.inject(target, timestamp_ms=5e9)
        assert cam.read_depth().t == 12.5


@pytest.mark.parametrize("mode", [0, 1, 2])
def test_hole_filling_is_librealsense_s(target: np.ndarray, mode: int) -> None:
    dev = SoftwareDepth()
    cfg = RealSenseConfig(spatial=False, temporal=False, hole_filling_mode=mode)
    with dev.camera(cfg) as cam:
        assert cam.filter_names == ["hole_filling"]
        dev.inject(target)
        got = depth_to_z16(cam.read_depth().depth)
    hf = rs.hole_filling_filter()
    hf.set_option(rs.option.holes_fill, mode)
    (expected,) = sdk_chain([target], [hf])
    assert np.array_equal(got, expected)
    # it fills: 22 % of the frame had no reading, about 1 % is left (large holes at the border)
    assert np.mean(target == 0) > 0.2 and np.mean(got == 0) < 0.02
    assert np.array_equal(got[target > 0], target[target > 0])  # readings are kept as they were


def test_default_chain_is_the_sdk_defaults_in_order(target: np.ndarray) -> None:
    """spatial -> temporal -> hole filling with geoservo's options == the SDK's defaults, run
    directly; the temporal filter's history spans the frames; off is the raw frame."""
    frames = [target, moved(target, "x+2 ry+1"), moved(target, "z-2 rz-3"), target]
    dev = SoftwareDepth()
    got = []
    with dev.camera(RealSenseConfig()) as cam:
        assert cam.filter_names == ["spatial", "temporal", "hole_filling"]
        for z in frames:
            dev.inject(z)
            got.append(depth_to_z16(cam.read_depth().depth))
    expected = sdk_chain(frames, sdk_defaults())
    for k, (g, e) in enumerate(zip(got, expected, strict=True)):
        assert np.array_equal(g, e), f"frame {k}"
    # the filters really ran: not the raw frame, and the order matters
    assert np.mean(got[0] != frames[0]) > 0.2
    other = sdk_chain(frames, [rs.hole_filling_filter(), rs.spatial_filter(), rs.temporal_filter()])
    assert not np.array_equal(other[0], got[0])
    # the temporal filter blends with the previous frames: the same frame reads differently
    assert not np.array_equal(got[3], got[0])
    # switched off: the frames as injected
    dev2 = SoftwareDepth()
    with dev2.camera(RAW) as cam:
        dev2.inject(frames[1])
        assert np.array_equal(depth_to_z16(cam.read_depth().depth), frames[1])


def test_known_motions_survive_librealsense(target: np.ndarray) -> None:
    """Moved frames come out of librealsense as they went in (raw), and with the filters the
    image error still removes the motion (a fresh camera per frame: no temporal blending)."""
    settings = ImageTermSettings()
    names = ["x+2 ry+1", "z-2 rz-3"]
    dev = SoftwareDepth()
    with dev.camera(RAW) as cam:
        for name in names:
            z = moved(target, name)
            dev.inject(z)
            d = cam.read_depth().depth
            assert np.array_equal(d, depth_to_metres(z, cam.depth_scale)), name

    def filtered(z: np.ndarray) -> np.ndarray:
        one = SoftwareDepth()
        with one.camera(RealSenseConfig()) as cam:
            one.inject(z)
            return cam.read_depth().depth

    taught = prepare_target(filtered(target), INTR, settings)
    for name in names:
        err = estimate_image_error(filtered(moved(target, name)), INTR, taught, settings)
        tr, rot = removed(MOTIONS[name], err.F)
        assert tr >= 70.0 and rot >= 50.0, name
    # 1 cm backwards along the optical axis reads 1 cm farther on the plate, filters on
    step = camera_motion([0, 0, -1], [0, 0, 0]).matrix
    back = filtered(depth_to_z16(warp_depth(depth_to_metres(target), INTR, step)))
    here = filtered(target)
    c = (slice(400, 420), slice(500, 520))
    both = (back[c] > 0) & (here[c] > 0)
    assert both.mean() > 0.5
    assert np.median(back[c][both] - here[c][both]) == pytest.approx(0.01, abs=2e-3)


def test_a_stalled_stream_times_out_and_recovers(target: np.ndarray) -> None:
    dev = SoftwareDepth()
    with dev.camera(RealSenseConfig(timeout_ms=200)) as cam:
        t0 = time.monotonic()
        with pytest.raises(TimeoutError, match="no RealSense frame within 200 ms"):
            cam.read_depth()
        assert time.monotonic() - t0 < 5 * 0.2  # bounded: it does not hang
        dev.inject(target)
        assert cam.read_depth().index == 1  # the stream goes on once frames come again


@pytest.mark.slow
def test_start_failure_is_explained() -> None:
    """librealsense's pipeline waits 15 s for a camera before "No device connected"."""
    if len(rs.context().query_devices()) > 0:
        pytest.skip("a RealSense camera is connected")
    cam = RealSenseCamera()
    with pytest.raises(
        RealSenseError, match=r"could not start the RealSense stream.*No device connected.*USB 3"
    ):
        cam.connect()
    with pytest.raises(RealSenseError, match="connect"):
        cam.read_depth()


def test_filter_options_are_set_on_the_real_filters() -> None:
    from geoservo.hardware.realsense import build_filters

    cfg = RealSenseConfig(spatial_magnitude=3, temporal_persistence=5, hole_filling_mode=2)
    chain = build_filters(rs, cfg)
    assert [n for n, _ in chain] == ["spatial", "temporal", "hole_filling"]
    o = rs.option
    spatial, temporal, holes = (f for _, f in chain)
    assert spatial.get_option(o.filter_magnitude) == 3
    assert spatial.get_option(o.filter_smooth_alpha) == pytest.approx(0.5)
    assert temporal.get_option(o.holes_fill) == 5
    assert temporal.get_option(o.filter_smooth_alpha) == pytest.approx(0.4)
    assert holes.get_option(o.holes_fill) == 2
    # geoservo's defaults are the SDK's defaults
    checked = 0
    for (name, mine), sdk in zip(build_filters(rs, RealSenseConfig()), sdk_defaults(), strict=True):
        for opt in (o.filter_magnitude, o.filter_smooth_alpha, o.filter_smooth_delta, o.holes_fill):
            if opt in sdk.get_supported_options():
                assert mine.get_option(opt) == pytest.approx(sdk.get_option(opt)), (name, opt)
                checked += 1
    assert checked == 4 + 3 + 1


# ----- recordings: rs.recorder -> .db3 -> rs.pipeline playback -----------------------


@dataclass(frozen=True)
class Recording:
    path: Path
    frames: list[np.ndarray]  #: z16 as injected
    stamps_ms: list[float]


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory, target: np.ndarray) -> Recording:
    """The target frame, then the target moved by the RECORDED motions, through an rs.recorder."""
    path = tmp_path_factory.mktemp("rec") / "session.db3"
    frames = [target] + [moved(target, n) for n in RECORDED]
    dev = SoftwareDepth(record=path)
    stamps = []
    cam = dev.camera(RAW)  # the recorder's sensor: read through geoservo while recording
    with cam:
        for z in frames:
            dev.inject(z)
            stamps.append(1000.0 * cam.read_depth().t)
    del cam  # its source holds the recorder's sensor, which holds the recorder
    dev.close()
    assert path.is_file() and path.stat().st_size > 0
    return Recording(path, frames, stamps)


def test_playback_gives_back_what_was_recorded(recording: Recording) -> None:
    cfg = RealSenseFileConfig(recording.path, loop=False, realsense=RealSenseConfig(
        spatial=False, temporal=False, hole_filling=False, timeout_ms=300))  # fmt: skip
    with open_recording(cfg) as cam:
        assert isinstance(cam.source, PlaybackSource)
        assert cam.depth_scale == pytest.approx(0.001, rel=1e-6)
        assert cam.intrinsics == INTR
        got = [cam.read_depth() for _ in recording.frames]
        with pytest.raises(EndOfRecording, match="last frame"):
            cam.read_depth()
    for k, (f, z) in enumerate(zip(got, recording.frames, strict=True)):
        assert np.array_equal(depth_to_z16(f.depth), z), f"frame {k}"
    assert [f.index for f in got] == list(range(1, len(recording.frames) + 1))
    assert [1000.0 * f.t for f in got] == pytest.approx(recording.stamps_ms)


def test_looping_playback_keeps_time_and_index_increasing(recording: Recording) -> None:
    n = len(recording.frames)
    cfg = RealSenseFileConfig(recording.path, realsense=RAW)  # loop (the default)
    with open_recording(cfg) as cam:
        got = [cam.read_depth() for _ in range(2 * n + 1)]
    for k, f in enumerate(got):
        assert np.array_equal(depth_to_z16(f.depth), recording.frames[k % n]), f"frame {k}"
    assert [f.index for f in got] == list(range(1, 2 * n + 2))
    dt = np.diff([f.t for f in got])
    assert np.all(dt > 0)
    assert dt[n - 1] == pytest.approx(1 / 30)  # the restart: one frame period after the last


def test_playback_filters_as_the_live_camera(recording: Recording) -> None:
    cfg = RealSenseFileConfig(recording.path, loop=False)  # the live camera's default filters
    with open_recording(cfg) as cam:
        assert cam.filter_names == ["spatial", "temporal", "hole_filling"]
        got = [depth_to_z16(cam.read_depth().depth) for _ in recording.frames]
    expected = sdk_chain(recording.frames, sdk_defaults())
    for k, (g, e) in enumerate(zip(got, expected, strict=True)):
        assert np.array_equal(g, e), f"frame {k}"


def cli(*argv: str | Path) -> int:
    from geoservo.cli_live import register

    p = argparse.ArgumentParser(prog="geoservo")
    sub = p.add_subparsers(dest="command", required=True)
    register(sub)
    args = p.parse_args([str(a) for a in argv])
    return int(args.func(args))


def test_servo_from_a_recording(recording: Recording, reference_dir: Path, tmp_path: Path) -> None:
    """``geoservo servo --arm sim --camera file:REC.db3``: every frame read is the recording's,
    in order, looping, filtered as a live camera's."""
    out, frames_dir = tmp_path / "out", tmp_path / "frames"
    rc = cli(
        "servo", "--arm", "sim", "--camera", f"file:{recording.path}",
        "--target", reference_dir / "target_square_hole.npz", "--max-time", "0.4",
        "--record", frames_dir, "--out", out, "--no-figures", "-q",
    )  # fmt: skip
    assert rc == 1  # ran to --max-time without converging: the recorded view does not follow the arm
    summary = json.loads((out / "summary.json").read_text())
    assert summary["camera"] == f"file:{recording.path}" and summary["error"] is None
    (run,) = summary["runs"]
    assert not run["converged"]
    steps = int(run["steps"])
    n = len(recording.frames)
    assert steps == round(0.4 * 30) + 1 > n  # a frame every 1/30 s of simulated time; it looped
    with np.load(sorted(frames_dir.glob("*.npz"))[0]) as rec:
        seen, index = rec["depth"], rec["index"]
    assert len(seen) == steps
    assert list(index) == list(range(1, steps + 1))
    expected = sdk_chain([recording.frames[k % n] for k in range(steps)], sdk_defaults())
    for k in range(steps):
        assert np.max(np.abs(seen[k].astype(int) - expected[k].astype(int))) <= 1, f"frame {k}"


def test_servo_reads_the_recording_unfiltered_to_the_depth_unit(recording: Recording, tmp_path: Path) -> None:
    """The factory's file camera with the filters off: the frames read are the recording's."""
    cfg = RealSenseFileConfig(recording.path, realsense=RAW)
    cam = make_camera(cfg, DeviceContext(depth_timeout_ms=250))
    assert isinstance(cam, RealSenseCamera) and cam.config.timeout_ms == 250
    with cam:
        for z in recording.frames:
            assert np.array_equal(depth_to_z16(cam.read_depth().depth), z)


# ----- --camera file: ------------------------------------------------------------------


def test_parse_file_camera(recording: Recording, tmp_path: Path) -> None:
    cfg = parse_camera(f"file:{recording.path}")
    assert isinstance(cfg, RealSenseFileConfig)
    assert cfg.path == recording.path and cfg.loop and not cfg.real_time
    assert cfg.realsense == RealSenseConfig()  # the live camera's filters
    assert camera_name(cfg) == f"file:{recording.path}"
    assert parse_camera(camera_name(cfg)) == cfg
    with pytest.raises(
        DeviceConfigError, match=r"--camera file:.*missing\.db3 does not exist.*\.db3 or \.bag"
    ):
        parse_camera(f"file:{tmp_path / 'missing.db3'}")
    with pytest.raises(DeviceConfigError, match=r"ends in \.db3 .* or \.bag.*use --camera replay:"):
        parse_camera(f"file:{tmp_path / 'frames.npz'}")
    with pytest.raises(DeviceConfigError, match="needs a RealSense recording"):
        parse_camera("file:")
    with pytest.raises(DeviceConfigError, match=r"file:REC\.db3"):
        parse_camera("bag")


def test_a_file_that_is_not_a_recording_is_refused(tmp_path: Path) -> None:
    for name in ("junk.bag", "junk.db3"):
        bad = tmp_path / name
        bad.write_bytes(b"not a recording\n" * 10)
        cam = make_camera(parse_camera(f"file:{bad}"))
        with pytest.raises(
            RealSenseError, match=rf"could not play the RealSense recording .*{name}.*depth stream"
        ):
            cam.connect()
    gone = tmp_path / "gone.db3"
    cfg = RealSenseFileConfig(gone)
    with pytest.raises(DeviceConfigError, match="does not exist"):
        make_camera(cfg)
