"""Intel RealSense depth camera through ``pyrealsense2``.

Streams z16 depth, applies the post-processing filters the paper's authors
used (spatial, then temporal, then hole filling, each with the SDK's default
options unless configured), and returns metric :class:`DepthFrame` s:
``z16 * depth_scale`` metres with 0 (no reading) and 65535 (saturated) set to
0, the depth scale read from the device (``first_depth_sensor().get_depth_scale()``,
0.001 m per unit by default on D400 cameras).

Intrinsics come from the depth stream profile (``fx, fy, ppx, ppy, width,
height``). librealsense places integer pixel coordinates at pixel centres
(its align and deprojection code works that way), which is geoservo's
convention too, so ``cx = ppx`` and ``cy = ppy`` without a half-pixel shift.

Where the frames come from is a :class:`FrameSource`: :class:`PipelineSource`
(``rs.pipeline``, the connected camera of :class:`RealSenseConfig`; the default, what
``--camera realsense`` runs), :class:`SensorSource` (one sensor read through an
``rs.frame_queue``: a ``rs.software_device`` fed by hand, which ``rs.pipeline`` does not
list; the tests run the real library this way) or
:class:`~geoservo.hardware.realsense_file.PlaybackSource` (a ``.db3`` / ``.bag`` recording,
``--camera file:REC.db3``). The filters and the conversion are the same for all three.

``pyrealsense2`` is imported lazily (:func:`load_pyrealsense2`); without the ``realsense``
extra, constructing the camera raises :class:`~geoservo.hardware.errors.MissingExtraError`.
The ``pyrealsense2`` wheels need ``libusb-1.0.so.0`` and do not ship it: where the system
has none, the copy of the ``libusb-package`` wheel (part of the extra) is loaded first.
"""

from __future__ import annotations

import ctypes
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from types import ModuleType
from typing import Any, Literal, Protocol

import numpy as np

from geoservo.camera_model import CameraIntrinsics, depth_to_metres
from geoservo.hardware.errors import (
    MissingExtraError,
    NotConnectedError,
    RealSenseError,
    require_extra,
)
from geoservo.hardware.interfaces import DepthFrame, Device

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class RealSenseConfig:
    """Stream and post-processing settings of a RealSense depth camera.

    The filter defaults are the SDK's own defaults, which is what the authors
    ran (``rs.spatial_filter()``, ``rs.temporal_filter()``,
    ``rs.hole_filling_filter()`` with no options, in that order).

    Attributes:
        serial: serial number of the camera to open (``None``: the first one found).
        width: depth image width, px.
        height: depth image height, px.
        fps: frame rate, Hz.
        timeout_ms: how long :meth:`RealSenseCamera.read_depth` waits for a frame, ms.
        spatial: apply the spatial (edge-preserving) filter.
        spatial_magnitude: spatial filter iterations (``filter_magnitude``, 1-5).
        spatial_smooth_alpha: spatial filter alpha (``filter_smooth_alpha``, 0.25-1).
        spatial_smooth_delta: spatial filter step threshold (``filter_smooth_delta``, depth units).
        spatial_holes_fill: spatial filter hole filling (``holes_fill``, 0 = off ... 5 = unlimited).
        temporal: apply the temporal filter.
        temporal_smooth_alpha: temporal filter alpha (``filter_smooth_alpha``, 0-1).
        temporal_smooth_delta: temporal filter step threshold (``filter_smooth_delta``,
            depth units).
        temporal_persistence: temporal persistence mode (``holes_fill`` option, 0-8;
            3 = "valid in 2 of the last 4").
        hole_filling: apply the hole-filling filter.
        hole_filling_mode: 0 fill from left, 1 farthest from around, 2 nearest from around.
        min_range: nearest valid depth, m (for the intrinsics).
        max_range: farthest valid depth, m (for the intrinsics).
        timestamp: ``"device"``: ``frame.get_timestamp()`` (ms) / 1000, the camera's
            clock; ``"host"``: the camera's ``clock`` (default ``time.monotonic``)
            when the frame was received, the arm backend's clock.
    """

    serial: str | None = None
    width: int = 640
    height: int = 480
    fps: int = 30
    timeout_ms: int = 1000
    spatial: bool = True
    spatial_magnitude: int = 2
    spatial_smooth_alpha: float = 0.5
    spatial_smooth_delta: float = 20.0
    spatial_holes_fill: int = 0
    temporal: bool = True
    temporal_smooth_alpha: float = 0.4
    temporal_smooth_delta: float = 20.0
    temporal_persistence: int = 3
    hole_filling: bool = True
    hole_filling_mode: int = 1
    min_range: float = 0.1
    max_range: float = 4.0
    timestamp: Literal["device", "host"] = "device"

    def __post_init__(self) -> None:
        if self.width <= 0 or self.height <= 0 or self.fps <= 0:
            raise ValueError(
                f"realsense width/height/fps must be positive, got {self.width}x{self.height} @ {self.fps}"
            )
        if self.timeout_ms <= 0:
            raise ValueError(f"realsense.timeout_ms must be positive, got {self.timeout_ms}")
        if self.hole_filling_mode not in (0, 1, 2):
            raise ValueError(f"realsense.hole_filling_mode must be 0, 1 or 2, got {self.hole_filling_mode}")
        if self.timestamp not in ("device", "host"):
            raise ValueError(f"realsense.timestamp must be 'device' or 'host', got {self.timestamp!r}")


def _preload_libusb() -> bool:
    """Load the ``libusb-1.0`` shipped by the ``libusb-package`` wheel, globally.

    ``pyrealsense2`` wheels link against ``libusb-1.0.so.0`` but do not ship it; on a
    system without libusb the import fails. Loading the wheel's copy with
    ``RTLD_GLOBAL`` (its soname is ``libusb-1.0.so.0``) satisfies that dependency.
    Returns whether a library was loaded (``False``: ``libusb_package`` is absent, ships
    no library, or it failed to load).
    """
    try:
        import libusb_package
    except ImportError:
        return False
    path = libusb_package.get_library_path()
    if path is None:
        return False
    try:
        ctypes.CDLL(str(path), mode=ctypes.RTLD_GLOBAL)
    except OSError as exc:
        log.debug("could not load %s: %s", path, exc)
        return False
    log.debug("loaded libusb from %s for pyrealsense2", path)
    return True


def load_pyrealsense2(component: str = "the RealSense camera") -> ModuleType:
    """Import ``pyrealsense2``, loading ``libusb-package``'s libusb if the import needs it.

    The system's libusb is used when there is one (the plain import succeeds); only when
    the import fails for want of libusb is the wheel's copy loaded and the import
    retried, silently skipped if ``libusb_package`` is not installed.

    Raises:
        MissingExtraError: ``pyrealsense2`` is absent, or fails to import (the message
            names the ``realsense`` extra and the reason).
    """
    try:
        return require_extra("pyrealsense2", component, "realsense")
    except MissingExtraError as exc:
        if "libusb" not in str(exc) or not _preload_libusb():
            raise
    return require_extra("pyrealsense2", component, "realsense")


def _load_rs() -> ModuleType:
    return load_pyrealsense2()


def build_filters(rs: Any, config: RealSenseConfig) -> list[tuple[str, Any]]:
    """Create the post-processing filters in the order they are applied.

    Returns ``[(name, filter), ...]`` for the enabled ones among
    ``spatial``, ``temporal``, ``hole_filling``, with the configured options
    set through ``set_option(rs.option.<name>, value)``.
    """
    opt = rs.option
    chain: list[tuple[str, Any]] = []
    if config.spatial:
        f = rs.spatial_filter()
        f.set_option(opt.filter_magnitude, float(config.spatial_magnitude))
        f.set_option(opt.filter_smooth_alpha, float(config.spatial_smooth_alpha))
        f.set_option(opt.filter_smooth_delta, float(config.spatial_smooth_delta))
        f.set_option(opt.holes_fill, float(config.spatial_holes_fill))
        chain.append(("spatial", f))
    if config.temporal:
        f = rs.temporal_filter()
        f.set_option(opt.filter_smooth_alpha, float(config.temporal_smooth_alpha))
        f.set_option(opt.filter_smooth_delta, float(config.temporal_smooth_delta))
        f.set_option(opt.holes_fill, float(config.temporal_persistence))
        chain.append(("temporal", f))
    if config.hole_filling:
        f = rs.hole_filling_filter()
        f.set_option(opt.holes_fill, float(config.hole_filling_mode))
        chain.append(("hole_filling", f))
    return chain


@dataclass(frozen=True)
class StreamInfo:
    """What a :class:`FrameSource` reports once its depth stream runs.

    Attributes:
        depth_scale: metres per z16 unit, as the device reports it.
        profile: the depth stream profile (``rs.stream_profile``; its
            ``as_video_stream_profile().get_intrinsics()`` gives the intrinsics).
        what: the stream in words, for log and error messages.
        looping: the source starts again after its last frame (a repeating playback): the
            camera then keeps ``t`` and ``index`` increasing across the restart.
    """

    depth_scale: float
    profile: Any
    what: str
    looping: bool = False


class FrameSource(Protocol):
    """Where :class:`RealSenseCamera` gets its z16 depth frames from.

    :class:`PipelineSource` (``rs.pipeline``, a connected camera) is the default;
    :class:`SensorSource` reads one sensor through an ``rs.frame_queue`` (a
    ``rs.software_device``, which ``rs.pipeline`` cannot open);
    :class:`geoservo.hardware.realsense_file.PlaybackSource` plays a recording.
    """

    def start(self) -> StreamInfo:
        """Start streaming depth.

        Raises:
            RealSenseError: the stream could not be started (the message says why and what to check).
        """
        ...

    def wait_for_depth(self, timeout_ms: int) -> Any:
        """The next depth frame (``rs.depth_frame``; falsy if a frameset held none).

        Raises:
            RuntimeError: no frame within ``timeout_ms`` (librealsense's own error).
        """
        ...

    def stop(self) -> None:
        """Stop streaming (called once per successful :meth:`start`)."""
        ...


class PipelineSource:
    """Depth from a connected camera through ``rs.pipeline`` (what ``--camera realsense`` runs).

    Streams ``config.width x config.height`` z16 at ``config.fps`` from the camera with
    serial ``config.serial`` (or the first one found).
    """

    def __init__(self, rs: Any, config: RealSenseConfig) -> None:
        self._rs = rs
        self.config = config
        self._pipeline: Any = None

    def start(self) -> StreamInfo:
        rs, cfg = self._rs, self.config
        pipeline = rs.pipeline()
        rs_cfg = rs.config()
        if cfg.serial:
            rs_cfg.enable_device(cfg.serial)
        rs_cfg.enable_stream(rs.stream.depth, cfg.width, cfg.height, rs.format.z16, cfg.fps)
        what = f"depth {cfg.width}x{cfg.height} z16 @ {cfg.fps} fps" + (
            f" on camera {cfg.serial}" if cfg.serial else ""
        )
        try:
            profile = pipeline.start(rs_cfg)
        except RuntimeError as exc:
            raise RealSenseError(
                f"could not start the RealSense stream ({what}): {exc}. Hint: check that the "
                "camera is on a USB 3 port, that no other program holds it, and that the mode "
                "is supported (rs-enumerate-devices)"
            ) from exc
        try:
            scale = float(profile.get_device().first_depth_sensor().get_depth_scale())
            depth = profile.get_stream(rs.stream.depth)
        except BaseException:
            pipeline.stop()
            raise
        self._pipeline = pipeline
        return StreamInfo(scale, depth, what)

    def wait_for_depth(self, timeout_ms: int) -> Any:
        return self._pipeline.wait_for_frames(timeout_ms).get_depth_frame()

    def stop(self) -> None:
        pipeline, self._pipeline = self._pipeline, None
        if pipeline is not None:
            pipeline.stop()


class SensorSource:
    """Depth from one sensor, opened on ``profile`` and read through an ``rs.frame_queue``.

    For a ``rs.software_device`` (frames injected with ``on_video_frame``), which
    ``rs.pipeline`` does not list, and for any sensor used without a pipeline (a
    ``rs.recorder``'s sensor records what it reads). The depth scale is the sensor's (its
    ``depth_units`` option).

    Args:
        rs: the ``pyrealsense2`` module.
        sensor: the depth sensor (``rs.sensor`` / ``rs.software_sensor``).
        profile: the z16 depth stream profile to open.
        capacity: frames the queue holds; a new frame then drops the oldest (a software
            device injecting 5 frames into a queue of 2 is read as frames 4 and 5).

    Not for a recording's playback device: played not in real time into a full
    ``frame_queue``, librealsense 2.59 deadlocks (the reader's ``wait_for_frame`` too);
    :class:`~geoservo.hardware.realsense_file.PlaybackSource` goes through ``rs.pipeline``.
    """

    def __init__(self, rs: Any, sensor: Any, profile: Any, *, capacity: int = 16) -> None:
        self._rs = rs
        self.sensor = sensor
        self.profile = profile
        self.capacity = capacity
        self._queue: Any = None

    def start(self) -> StreamInfo:
        vp = self.profile.as_video_stream_profile()
        what = f"depth {vp.width()}x{vp.height()} @ {vp.fps()} fps on sensor {self.sensor.name!r}"
        try:
            if self.sensor.is_depth_sensor():
                scale = float(self.sensor.as_depth_sensor().get_depth_scale())
            else:  # e.g. a recorder's wrapper of a depth sensor: the same option
                scale = float(self.sensor.get_option(self._rs.option.depth_units))
            queue = self._rs.frame_queue(self.capacity, keep_frames=True)
            self.sensor.open(self.profile)
        except RuntimeError as exc:
            raise RealSenseError(
                f"could not open the RealSense sensor ({what}): {exc}. Hint: the sensor needs a "
                "z16 depth profile and a depth_units option"
            ) from exc
        try:
            self.sensor.start(queue)
        except RuntimeError as exc:
            self.sensor.close()
            raise RealSenseError(f"could not start the RealSense sensor ({what}): {exc}") from exc
        self._queue = queue
        return StreamInfo(scale, self.profile, what)

    def wait_for_depth(self, timeout_ms: int) -> Any:
        frame = self._queue.wait_for_frame(timeout_ms)
        return frame.as_depth_frame() if frame.is_depth_frame() else None

    def stop(self) -> None:
        if self._queue is None:
            return
        self._queue = None
        try:
            self.sensor.stop()
        finally:
            self.sensor.close()


class RealSenseCamera(Device):
    """A :class:`~geoservo.hardware.interfaces.DepthCamera` on an Intel RealSense.

    Args:
        config: stream and filter settings.
        rs_module: the ``pyrealsense2`` module (default: imported here, raising
            :class:`MissingExtraError` without the ``realsense`` extra). Tests pass a fake.
        clock: host clock for ``timestamp="host"``, s.
        source: where the frames come from (default: :class:`PipelineSource`, the camera
            of ``config``); a :class:`SensorSource` on a software device in tests, a
            :class:`~geoservo.hardware.realsense_file.PlaybackSource` for a recording.
            The filters of ``config`` run on every source's frames alike.
    """

    def __init__(
        self,
        config: RealSenseConfig | None = None,
        *,
        rs_module: Any = None,
        clock: Callable[[], float] = time.monotonic,
        source: FrameSource | None = None,
    ) -> None:
        self.config = config if config is not None else RealSenseConfig()
        self._rs: Any = rs_module if rs_module is not None else _load_rs()
        self._clock = clock
        self.source: FrameSource = source if source is not None else PipelineSource(self._rs, self.config)
        self._running = False
        self._intrinsics: CameraIntrinsics | None = None
        self._depth_scale: float | None = None
        self._filters: list[tuple[str, Any]] = []
        self._unwrap: _Unwrap | None = None

    @property
    def intrinsics(self) -> CameraIntrinsics:
        """Intrinsics of the depth stream (available after :meth:`connect`)."""
        if self._intrinsics is None:
            raise NotConnectedError("RealSense intrinsics are known only after connect()")
        return self._intrinsics

    @property
    def depth_scale(self) -> float:
        """Metres per z16 unit, read from the device (available after :meth:`connect`)."""
        if self._depth_scale is None:
            raise NotConnectedError("RealSense depth scale is known only after connect()")
        return self._depth_scale

    @property
    def filter_names(self) -> list[str]:
        """Names of the post-processing filters, in the order they are applied."""
        return [name for name, _ in self._filters]

    def connect(self) -> None:
        """Start the depth stream and read the depth scale and the intrinsics."""
        if self._running:
            return
        cfg = self.config
        info = self.source.start()
        try:
            scale = info.depth_scale
            if not (np.isfinite(scale) and scale > 0):
                raise RealSenseError(f"RealSense reported an invalid depth scale {scale}")
            vp = info.profile.as_video_stream_profile()
            intr = vp.get_intrinsics()
            intrinsics = CameraIntrinsics(
                width=int(intr.width),
                height=int(intr.height),
                fx=float(intr.fx),
                fy=float(intr.fy),
                cx=float(intr.ppx),
                cy=float(intr.ppy),
                min_range=cfg.min_range,
                max_range=cfg.max_range,
            )
            filters = build_filters(self._rs, cfg)
            unwrap = _Unwrap(1.0 / float(vp.fps())) if info.looping else None
        except BaseException:
            self.source.stop()
            raise
        self._running = True
        self._depth_scale = scale
        self._intrinsics = intrinsics
        self._filters = filters
        self._unwrap = unwrap
        log.info(
            "RealSense started (%s): depth scale %g m, fx=%.1f fy=%.1f cx=%.1f cy=%.1f, filters %s",
            info.what,
            scale,
            intrinsics.fx,
            intrinsics.fy,
            intrinsics.cx,
            intrinsics.cy,
            self.filter_names,
        )

    def read_depth(self) -> DepthFrame:
        """Wait for the next depth frame, filter it and convert it to metres.

        Raises:
            TimeoutError: no frame within ``config.timeout_ms``.
            RealSenseError: not connected, or a frame without depth / of the wrong shape.
            EndOfRecording: a non-repeating playback has played its last frame.
        """
        if not self._running:
            raise RealSenseError("RealSense camera is not connected: call connect() first")
        try:
            frame = self.source.wait_for_depth(self.config.timeout_ms)
        except RuntimeError as exc:
            raise TimeoutError(f"no RealSense frame within {self.config.timeout_ms} ms: {exc}") from exc
        t_host = self._clock()
        if not frame:
            raise RealSenseError("RealSense frameset holds no depth frame")
        for _, f in self._filters:
            frame = f.process(frame)
        raw = np.asanyarray(frame.get_data())
        intr = self.intrinsics
        if raw.shape != intr.shape:
            raise RealSenseError(
                f"RealSense depth frame has shape {raw.shape}, expected {intr.shape} "
                "(a decimating filter changes the resolution)"
            )
        if raw.dtype != np.uint16:
            raise RealSenseError(f"RealSense depth frame is {raw.dtype}, expected z16 (uint16)")
        depth = depth_to_metres(raw, self.depth_scale)
        # device: frame.get_timestamp() is in ms on the camera's clock
        t_device = float(frame.get_timestamp()) / 1000.0
        index = int(frame.get_frame_number())
        if self._unwrap is not None:
            t_device, index = self._unwrap(t_device, index)
        t = t_host if self.config.timestamp == "host" else t_device
        return DepthFrame(t=t, depth=depth, intrinsics=intr, index=index)

    def disconnect(self) -> None:
        """Stop the stream (idempotent)."""
        running, self._running = self._running, False
        self._filters = []
        if running:
            try:
                self.source.stop()
            except RuntimeError as exc:
                log.warning("RealSense stop failed: %s", exc)


class _Unwrap:
    """Keeps a repeating playback's timestamps and frame numbers increasing.

    Each restart (a frame number not above the last one) continues one frame period
    after the last frame, as :class:`~geoservo.hardware.replay.ReplayCamera` does.
    """

    def __init__(self, period_s: float) -> None:
        self.period_s = period_s
        self._last: tuple[float, int] | None = None  # the last frame as recorded
        self._dt = 0.0
        self._dn = 0

    def __call__(self, t: float, index: int) -> tuple[float, int]:
        if self._last is not None and index <= self._last[1]:
            self._dt += self._last[0] + self.period_s - t
            self._dn += self._last[1] + 1 - index
        self._last = (t, index)
        return t + self._dt, index + self._dn


__all__ = [
    "FrameSource",
    "PipelineSource",
    "RealSenseCamera",
    "RealSenseConfig",
    "SensorSource",
    "StreamInfo",
    "build_filters",
    "load_pyrealsense2",
]
