"""A RealSense recording (``.db3`` or ``.bag``) played through ``pyrealsense2`` itself.

``--camera file:REC.db3`` (or ``file:REC.bag``) is the way RealSense users share data: a
file written by ``rs.recorder`` / ``realsense-viewer`` / ``rs-record``, played back by
librealsense's own playback device through a normal ``rs.pipeline``
(``rs.config.enable_device_from_file(path, repeat_playback=loop)``). The depth scale and
intrinsics are the recorded device's; the post-processing filters of
:class:`~geoservo.hardware.realsense.RealSenseConfig` run on the played frames exactly as
on a live camera's (a recording holds the sensor's raw frames), so a recorded session
replays what the live run saw.

Facts (pyrealsense2 2.59): ``rs.recorder`` writes rosbag2 ``.db3`` files only (it refuses
any other suffix); legacy ROS 1 ``.bag`` files from older releases still play. Playback
runs **not in real time** (``playback.set_real_time(False)``): librealsense then hands out
every frame, in order, as fast as they are read, instead of dropping the frames a slow
reader misses (in real time, a reader slower than the recording sees only some frames;
a servo loop computing an image term per frame is such a reader). It is switched before
the stream starts (on the device ``config.resolve`` makes, which ``pipeline.start`` then
uses): switched after ``start``, as librealsense's examples do, the first frames of a
recording made faster than real time were lost in about one start in four. The recorded device
timestamps are kept; with ``loop`` each pass continues one frame period after the last
(``t`` and ``index`` keep increasing, as :class:`~geoservo.hardware.replay.ReplayCamera`
does). Without ``loop``, :meth:`RealSenseCamera.read_depth` raises
:class:`~geoservo.hardware.errors.EndOfRecording` after the last frame.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from geoservo.hardware.errors import EndOfRecording, RealSenseError
from geoservo.hardware.realsense import (
    RealSenseCamera,
    RealSenseConfig,
    StreamInfo,
    load_pyrealsense2,
)

log = logging.getLogger(__name__)

#: File suffixes librealsense plays back: rosbag2 (2.56+) and legacy ROS 1 bags.
RECORDING_SUFFIXES = (".db3", ".bag")


@dataclass(frozen=True)
class RealSenseFileConfig:
    """A RealSense recording played as a camera (``--camera file:PATH``).

    Attributes:
        path: the ``.db3`` or ``.bag`` file.
        loop: start again after the last frame (``repeat_playback``); otherwise
            reading past the end raises :class:`EndOfRecording`.
        realsense: filters, ``timeout_ms``, ``timestamp`` and ranges, as for a live camera
            (its ``serial``, ``width``, ``height`` and ``fps`` are the recording's, not these).
        real_time: play at the recorded pace, dropping frames a slow reader misses
            (default off: every frame, in order).

    Raises:
        ValueError: ``path`` does not end in ``.db3`` or ``.bag``.
    """

    path: Path
    loop: bool = True
    realsense: RealSenseConfig = field(default_factory=RealSenseConfig)
    real_time: bool = False

    def __post_init__(self) -> None:
        object.__setattr__(self, "path", Path(self.path))
        if self.path.suffix.lower() not in RECORDING_SUFFIXES:
            npz = self.path.suffix.lower() == ".npz"
            hint = f"; for npz frames use --camera replay:{self.path}" if npz else ""
            raise ValueError(
                f"--camera file:{self.path}: a RealSense recording ends in .db3 (rosbag2) or .bag "
                f"(ROS 1), got {self.path.suffix or 'no suffix'!r}{hint}"
            )

    def __str__(self) -> str:
        return f"file:{self.path}"


class PlaybackSource:
    """Depth from a recording through ``rs.pipeline`` with ``enable_device_from_file``.

    Args:
        rs: the ``pyrealsense2`` module.
        path: the ``.db3`` / ``.bag`` file.
        loop: ``repeat_playback``.
        real_time: the playback device's ``set_real_time`` (see the module docstring).
    """

    def __init__(self, rs: Any, path: Path, *, loop: bool = True, real_time: bool = False) -> None:
        self._rs = rs
        self.path = Path(path)
        self.loop = loop
        self.real_time = real_time
        self._pipeline: Any = None
        self._playback: Any = None

    def start(self) -> StreamInfo:
        rs = self._rs
        if not self.path.is_file():
            raise RealSenseError(
                f"RealSense recording {self.path} does not exist: give the path of a .db3 or .bag file"
            )
        pipeline = rs.pipeline()
        cfg = rs.config()
        cfg.enable_device_from_file(str(self.path), repeat_playback=self.loop)
        cfg.enable_stream(rs.stream.depth)
        try:
            if not self.real_time:
                # resolving makes the playback device, which the pipeline's context keeps for
                # start(): switched before it streams, it drops no frame at the start
                cfg.resolve(pipeline).get_device().as_playback().set_real_time(False)
            profile = pipeline.start(cfg)
        except RuntimeError as exc:
            raise RealSenseError(
                f"could not play the RealSense recording {self.path}: {exc}. Hint: the file must be "
                "a librealsense recording (.db3 from rs.recorder / realsense-viewer, or a legacy .bag) "
                "holding a depth stream"
            ) from exc
        try:
            device = profile.get_device()
            playback = device.as_playback()
            if bool(playback.is_real_time()) != self.real_time:
                log.warning(
                    "%s: the playback started with real_time=%s; switching", self.path, not self.real_time
                )
                playback.set_real_time(self.real_time)
            scale = float(device.first_depth_sensor().get_depth_scale())
            depth = profile.get_stream(rs.stream.depth)
            vp = depth.as_video_stream_profile()
            what = (
                f"recording {self.path}: depth {vp.width()}x{vp.height()} {vp.format()} @ {vp.fps()} fps, "
                f"{playback.get_duration()} long, {'looping' if self.loop else 'once'}"
                f"{', real time' if self.real_time else ''}"
            )
        except BaseException:
            pipeline.stop()
            raise
        self._pipeline, self._playback = pipeline, playback
        return StreamInfo(scale, depth, what, looping=self.loop)

    def wait_for_depth(self, timeout_ms: int) -> Any:
        try:
            return self._pipeline.wait_for_frames(timeout_ms).get_depth_frame()
        except RuntimeError:
            if not self.loop and self._playback.current_status() == self._rs.playback_status.stopped:
                raise EndOfRecording(f"RealSense recording {self.path} has played its last frame") from None
            raise

    def stop(self) -> None:
        """Stop the playback, then the pipeline.

        A non-real-time playback blocks in its dispatcher while the pipeline's queue is
        full; stopping the pipeline then races the blocked delivery, which librealsense has
        deadlocked or aborted on (librealsense#3126, #9446; PR #4758, #8625). Pausing the
        playback and letting it run in real time first unblocks the dispatcher.
        """
        pipeline, playback = self._pipeline, self._playback
        self._pipeline, self._playback = None, None
        if playback is not None:
            for step in (playback.pause, lambda: playback.set_real_time(True)):
                try:
                    step()
                except RuntimeError as exc:  # already stopped at the end of the file
                    log.debug("playback stop: %s", exc)
        if pipeline is not None:
            pipeline.stop()


def open_recording(config: RealSenseFileConfig, *, rs_module: Any = None) -> RealSenseCamera:
    """The :class:`RealSenseCamera` playing ``config.path`` (connect it to start playing).

    Raises:
        MissingExtraError: ``pyrealsense2`` is not installed (the ``realsense`` extra).
    """
    rs = rs_module if rs_module is not None else load_pyrealsense2("the RealSense recording playback")
    source = PlaybackSource(rs, config.path, loop=config.loop, real_time=config.real_time)
    return RealSenseCamera(config.realsense, rs_module=rs, source=source)


__all__ = ["RECORDING_SUFFIXES", "PlaybackSource", "RealSenseFileConfig", "open_recording"]
