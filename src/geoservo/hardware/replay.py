"""Play recorded depth frames as a :class:`DepthCamera`.

The files are read by :func:`geoservo.files.read_frames` (single frames, as the reference
files and target files, and stacks, as :func:`geoservo.files.save_recording` writes; the
layouts are in :mod:`geoservo.files`). A source is one npz file, a directory (its
``*.npz`` files in name order) or a list of files.

Timestamps: if every frame has a recorded ``t``, those are used; otherwise
frame ``k`` is at ``k / rate_hz`` s. When looping, each pass is shifted by
the recording's length plus one frame period, so ``t`` keeps increasing, and
``index`` increases by one per frame read.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path

import numpy as np

from geoservo._types import FloatArray
from geoservo.camera_model import CameraIntrinsics
from geoservo.files import StoredFrame, read_frames, save_recording
from geoservo.hardware.errors import EndOfRecording, RecordingError
from geoservo.hardware.interfaces import DepthFrame, Device


def _expand(source: str | Path | Iterable[str | Path]) -> list[Path]:
    if isinstance(source, str | Path):
        p = Path(source)
        if p.is_dir():
            files = sorted(p.glob("*.npz"))
            if not files:
                raise RecordingError(f"{p}: directory holds no .npz recordings")
            return files
        if not p.exists():
            raise FileNotFoundError(f"recording {p} does not exist")
        return [p]
    paths: list[Path] = []
    for item in source:
        paths.extend(_expand(item))
    if not paths:
        raise RecordingError("no recordings given")
    return paths


class ReplayCamera(Device):
    """A :class:`~geoservo.hardware.interfaces.DepthCamera` that plays npz recordings.

    Args:
        paths_or_dir: one npz file, a directory of them, or a list of files.
        intrinsics: intrinsics of files that do not store their own.
        rate_hz: frame rate used for timestamps of frames without a recorded ``t``, Hz
            (and for pacing when ``realtime``).
        loop: start again after the last frame (otherwise :meth:`read_depth`
            raises :class:`EndOfRecording`).
        depth_scale: metres per uint16 unit of files without ``depth_scale``.
        realtime: block in :meth:`read_depth` until each frame's time has come
            (on ``clock``), as a live camera would; default off (as fast as read).
        clock: monotonic clock, s; sleep: sleep function (for ``realtime``).
    """

    def __init__(
        self,
        paths_or_dir: str | Path | Sequence[str | Path],
        intrinsics: CameraIntrinsics | None = None,
        rate_hz: float = 30.0,
        loop: bool = False,
        *,
        depth_scale: float = 0.001,
        realtime: bool = False,
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        if not (np.isfinite(rate_hz) and rate_hz > 0):
            raise ValueError(f"replay rate_hz must be positive, got {rate_hz}")
        self.rate_hz = float(rate_hz)
        self.loop = bool(loop)
        self.realtime = bool(realtime)
        self._clock = clock
        self._sleep = sleep
        default = intrinsics if intrinsics is not None else CameraIntrinsics()
        self.paths = _expand(paths_or_dir)
        frames: list[StoredFrame] = []
        for p in self.paths:
            frames.extend(read_frames(p, default, depth_scale))
        self._frames = frames
        n = len(frames)
        recorded = [f.t for f in frames]
        if all(t is not None for t in recorded) and (
            n == 1 or np.all(np.diff(np.asarray(recorded, dtype=np.float64)) > 0)
        ):
            self._t = np.asarray(recorded, dtype=np.float64)
        else:
            self._t = np.arange(n, dtype=np.float64) / self.rate_hz
        self._period = float(self._t[-1] - self._t[0]) + 1.0 / self.rate_hz
        self._next = 0
        self._start: float | None = None

    def __len__(self) -> int:
        """Number of frames in one pass of the recording."""
        return len(self._frames)

    @property
    def intrinsics(self) -> CameraIntrinsics:
        """Intrinsics of the next frame to be read (of the first one once exhausted)."""
        return self._frames[self._next % len(self._frames)].intrinsics

    @property
    def exhausted(self) -> bool:
        """Whether a non-looping replay has played every frame."""
        return not self.loop and self._next >= len(self._frames)

    @property
    def timestamps(self) -> FloatArray:
        """(K,) timestamps of one pass, s."""
        return self._t.copy()

    def first_q(self) -> FloatArray | None:
        """Joint angles (6,) rad recorded with the first frame, or ``None``."""
        q = self._frames[0].q
        return None if q is None else q.copy()

    def first_pose(self) -> FloatArray | None:
        """Flange pose (4, 4) in the base frame (m) recorded with the first frame, or ``None``."""
        pose = self._frames[0].pose
        return None if pose is None else pose.copy()

    def q_at(self, k: int) -> FloatArray | None:
        """Joint angles (6,) rad recorded with frame ``k`` of a pass, or ``None``."""
        q = self._frames[k].q
        return None if q is None else q.copy()

    def pose_at(self, k: int) -> FloatArray | None:
        """Flange pose (4, 4) recorded with frame ``k`` of a pass, or ``None``."""
        pose = self._frames[k].pose
        return None if pose is None else pose.copy()

    def rewind(self) -> None:
        """Start again from the first frame (index and timestamps restart too)."""
        self._next = 0
        self._start = None

    def connect(self) -> None:
        """Nothing to open: the frames were loaded at construction."""

    def disconnect(self) -> None:
        """Nothing to close."""

    def read_depth(self) -> DepthFrame:
        """The next recorded frame, in metres (invalid pixels 0).

        Raises:
            EndOfRecording: the last frame was played and ``loop`` is off.
        """
        n = len(self._frames)
        k = self._next
        if not self.loop and k >= n:
            raise EndOfRecording(
                f"replay of {n} frame(s) from {self.paths[0]}"
                + (f" and {len(self.paths) - 1} more file(s)" if len(self.paths) > 1 else "")
                + " has ended (pass loop=True to repeat)"
            )
        cycle, i = divmod(k, n)
        fr = self._frames[i]
        t = float(self._t[i]) + cycle * self._period
        if self.realtime:
            now = self._clock()
            if self._start is None:
                self._start = now - (t - float(self._t[0]))
            wait = self._start + (t - float(self._t[0])) - now
            if wait > 0:
                self._sleep(wait)
        depth = fr.depth_m
        self._next = k + 1
        return DepthFrame(t=t, depth=depth, intrinsics=fr.intrinsics, index=k)


__all__ = ["EndOfRecording", "ReplayCamera", "save_recording"]
