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

``pyrealsense2`` is imported lazily; without the ``realsense`` extra,
constructing the camera raises :class:`~geoservo.hardware.errors.MissingExtraError`.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from types import ModuleType
from typing import Any, Literal

import numpy as np

from geoservo.camera_model import CameraIntrinsics, depth_to_metres
from geoservo.hardware.errors import NotConnectedError, RealSenseError, require_extra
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
                f"realsense width/height/fps must be positive, got "
                f"{self.width}x{self.height} @ {self.fps}"
            )
        if self.timeout_ms <= 0:
            raise ValueError(f"realsense.timeout_ms must be positive, got {self.timeout_ms}")
        if self.hole_filling_mode not in (0, 1, 2):
            raise ValueError(
                f"realsense.hole_filling_mode must be 0, 1 or 2, got {self.hole_filling_mode}"
            )
        if self.timestamp not in ("device", "host"):
            raise ValueError(
                f"realsense.timestamp must be 'device' or 'host', got {self.timestamp!r}"
            )


def _load_rs() -> ModuleType:
    return require_extra("pyrealsense2", "the RealSense camera", "realsense")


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


class RealSenseCamera(Device):
    """A :class:`~geoservo.hardware.interfaces.DepthCamera` on an Intel RealSense.

    Args:
        config: stream and filter settings.
        rs_module: the ``pyrealsense2`` module (default: imported here, raising
            :class:`MissingExtraError` without the ``realsense`` extra). Tests pass a fake.
        clock: host clock for ``timestamp="host"``, s.
    """

    def __init__(
        self,
        config: RealSenseConfig | None = None,
        *,
        rs_module: Any = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.config = config if config is not None else RealSenseConfig()
        self._rs: Any = rs_module if rs_module is not None else _load_rs()
        self._clock = clock
        self._pipeline: Any = None
        self._intrinsics: CameraIntrinsics | None = None
        self._depth_scale: float | None = None
        self._filters: list[tuple[str, Any]] = []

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
        if self._pipeline is not None:
            return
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
            if not (np.isfinite(scale) and scale > 0):
                raise RealSenseError(f"RealSense reported an invalid depth scale {scale}")
            intr = profile.get_stream(rs.stream.depth).as_video_stream_profile().get_intrinsics()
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
            filters = build_filters(rs, cfg)
        except BaseException:
            pipeline.stop()
            raise
        self._pipeline = pipeline
        self._depth_scale = scale
        self._intrinsics = intrinsics
        self._filters = filters
        log.info(
            "RealSense started (%s): depth scale %g m, fx=%.1f fy=%.1f cx=%.1f cy=%.1f, filters %s",
            what,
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
        """
        if self._pipeline is None:
            raise RealSenseError("RealSense camera is not connected: call connect() first")
        try:
            frames = self._pipeline.wait_for_frames(self.config.timeout_ms)
        except RuntimeError as exc:
            raise TimeoutError(
                f"no RealSense frame within {self.config.timeout_ms} ms: {exc}"
            ) from exc
        t_host = self._clock()
        frame = frames.get_depth_frame()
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
        t = t_host if self.config.timestamp == "host" else float(frame.get_timestamp()) / 1000.0
        return DepthFrame(t=t, depth=depth, intrinsics=intr, index=int(frame.get_frame_number()))

    def disconnect(self) -> None:
        """Stop the stream (idempotent)."""
        pipeline, self._pipeline = self._pipeline, None
        self._filters = []
        if pipeline is not None:
            try:
                pipeline.stop()
            except RuntimeError as exc:
                log.warning("RealSense pipeline.stop() failed: %s", exc)


__all__ = ["RealSenseCamera", "RealSenseConfig", "build_filters"]
