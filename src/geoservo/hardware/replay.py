"""Play recorded depth frames as a :class:`DepthCamera`, and write recordings.

Two npz layouts are read:

- **single frame** (the reference layout, what the authors saved):
  ``depth_image`` (H, W), uint16 z16 units (``depth_scale`` m each, default
  0.001: millimetres; 0 no reading, 65535 saturated) or float metres;
  optional ``pose`` (4, 4) flange pose in the base frame (m) and ``q_vals``
  (6,) or (6, 1) joint angles (rad).
- **stack** (what :func:`save_recording` writes): ``depth`` (K, H, W) as
  above, ``t`` (K,) timestamps (s); optional ``index`` (K,), ``q`` (K, 6)
  joint angles (rad), ``poses`` (K, 4, 4).

Either may carry intrinsics keys ``fx fy cx cy width height`` (px) and
``depth_scale`` (m per unit) that override the defaults for that file
(``min_range`` / ``max_range`` too). A source is one npz file, a directory
(its ``*.npz`` files in name order) or a list of files.

Timestamps: if every frame has a recorded ``t``, those are used; otherwise
frame ``k`` is at ``k / rate_hz`` s. When looping, each pass is shifted by
the recording's length plus one frame period, so ``t`` keeps increasing, and
``index`` increases by one per frame read.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from geoservo._types import FloatArray
from geoservo.camera_model import Z16_SATURATED, CameraIntrinsics, depth_to_metres
from geoservo.hardware.errors import EndOfRecording, RecordingError
from geoservo.hardware.interfaces import DepthFrame, Device

_INTRINSIC_INT_KEYS = ("width", "height")
_INTRINSIC_FLOAT_KEYS = ("fx", "fy", "cx", "cy", "min_range", "max_range")


@dataclass(frozen=True)
class _Frame:
    raw: NDArray[Any]
    depth_scale: float
    intrinsics: CameraIntrinsics
    t: float | None
    q: FloatArray | None
    pose: FloatArray | None
    source: str


def _scalar(data: Any, key: str, path: Path) -> float:
    arr = np.asarray(data[key])
    if arr.size != 1:
        raise RecordingError(f"{path}: key '{key}' must be a scalar, got shape {arr.shape}")
    return float(arr.reshape(()))


def _file_intrinsics(
    data: Any, path: Path, default: CameraIntrinsics, shape: tuple[int, int], scale: float
) -> tuple[CameraIntrinsics, float]:
    keys = set(data.files)
    changes: dict[str, Any] = {}
    for k in _INTRINSIC_INT_KEYS:
        if k in keys:
            changes[k] = int(_scalar(data, k, path))
    for k in _INTRINSIC_FLOAT_KEYS:
        if k in keys:
            changes[k] = _scalar(data, k, path)
    if "depth_scale" in keys:
        scale = _scalar(data, "depth_scale", path)
        if not (np.isfinite(scale) and scale > 0):
            raise RecordingError(f"{path}: depth_scale must be positive, got {scale}")
    try:
        intr = replace(default, **changes) if changes else default
    except ValueError as exc:
        raise RecordingError(f"{path}: invalid intrinsics: {exc}") from exc
    if intr.shape != shape:
        raise RecordingError(
            f"{path}: depth images are {shape[0]}x{shape[1]} (HxW) but the intrinsics are "
            f"{intr.height}x{intr.width}; store 'width'/'height'/'fx'/... in the file or pass "
            "matching intrinsics"
        )
    return intr, scale


def _check_depth_dtype(arr: NDArray[Any], path: Path, key: str) -> None:
    if arr.dtype != np.uint16 and not np.issubdtype(arr.dtype, np.floating):
        raise RecordingError(
            f"{path}: key '{key}' has dtype {arr.dtype}; "
            "expected uint16 (z16 units) or float metres"
        )


def _load_file(path: Path, default: CameraIntrinsics, depth_scale: float) -> list[_Frame]:
    try:
        data = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as exc:
        raise RecordingError(f"{path}: cannot read as npz: {exc}") from exc
    with data:
        keys = set(data.files)
        src = str(path)
        if "depth" in keys:
            depth = np.asarray(data["depth"])
            if depth.ndim != 3:
                raise RecordingError(
                    f"{path}: key 'depth' must be a (K, H, W) stack, got shape {depth.shape}"
                )
            if "t" not in keys:
                raise RecordingError(f"{path}: stack file has 'depth' but is missing key 't'")
            _check_depth_dtype(depth, path, "depth")
            k = depth.shape[0]
            t = np.asarray(data["t"], dtype=np.float64).reshape(-1)
            if t.shape != (k,):
                raise RecordingError(f"{path}: key 't' must have {k} entries, got {t.shape}")
            q = None
            if "q" in keys:
                q = np.asarray(data["q"], dtype=np.float64)
                if q.size != k * 6:
                    raise RecordingError(f"{path}: key 'q' must be ({k}, 6), got {q.shape}")
                q = q.reshape(k, 6)
            poses = None
            if "poses" in keys:
                poses = np.asarray(data["poses"], dtype=np.float64)
                if poses.shape != (k, 4, 4):
                    raise RecordingError(
                        f"{path}: key 'poses' must be ({k}, 4, 4), got {poses.shape}"
                    )
            intr, scale = _file_intrinsics(
                data, path, default, (depth.shape[1], depth.shape[2]), depth_scale
            )
            return [
                _Frame(
                    depth[i],
                    scale,
                    intr,
                    float(t[i]),
                    None if q is None else q[i],
                    None if poses is None else poses[i],
                    f"{src}[{i}]",
                )
                for i in range(k)
            ]
        if "depth_image" not in keys:
            raise RecordingError(
                f"{path}: missing key 'depth_image' (single frame) or 'depth' + 't' (stack); "
                f"the file has keys {sorted(keys)}"
            )
        img = np.asarray(data["depth_image"])
        if img.ndim != 2:
            raise RecordingError(f"{path}: key 'depth_image' must be (H, W), got shape {img.shape}")
        _check_depth_dtype(img, path, "depth_image")
        intr, scale = _file_intrinsics(
            data, path, default, (img.shape[0], img.shape[1]), depth_scale
        )
        q1 = None
        if "q_vals" in keys:
            q1 = np.asarray(data["q_vals"], dtype=np.float64).reshape(-1)
            if q1.shape != (6,):
                raise RecordingError(f"{path}: key 'q_vals' must hold 6 values, got {q1.shape}")
        pose = None
        if "pose" in keys:
            pose = np.asarray(data["pose"], dtype=np.float64)
            if pose.shape != (4, 4):
                raise RecordingError(f"{path}: key 'pose' must be (4, 4), got {pose.shape}")
        t1 = _scalar(data, "t", path) if "t" in keys else None
        return [_Frame(img, scale, intr, t1, q1, pose, src)]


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
        frames: list[_Frame] = []
        for p in self.paths:
            frames.extend(_load_file(p, default, depth_scale))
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
        depth = depth_to_metres(fr.raw, fr.depth_scale)
        self._next = k + 1
        return DepthFrame(t=t, depth=depth, intrinsics=fr.intrinsics, index=k)


def save_recording(
    path: str | Path,
    frames: Sequence[DepthFrame],
    q: ArrayLike | None = None,
    poses: ArrayLike | None = None,
    *,
    depth_dtype: Literal["uint16", "float32"] = "uint16",
    depth_scale: float = 0.001,
) -> Path:
    """Write frames as a stack npz that :class:`ReplayCamera` reads back.

    Args:
        path: output file (``.npz`` is appended if missing).
        frames: the depth frames (metres, 0 invalid), all the same shape and intrinsics.
        q: optional (K, 6) joint angles, rad, one row per frame.
        poses: optional (K, 4, 4) flange poses in the base frame, m.
        depth_dtype: ``"uint16"``: z16 units of ``depth_scale`` m (rounded; depths
            beyond 65534 units are clipped, 65535 stays reserved for saturated);
            ``"float32"``: metres.
        depth_scale: metres per unit for ``"uint16"``.

    Returns:
        The path written.

    Keys written: ``depth`` (K, H, W), ``t`` (K,) s, ``index`` (K,), ``fx fy cx cy
    width height min_range max_range depth_scale``, and ``q`` / ``poses`` if given.
    """
    if not frames:
        raise ValueError("save_recording needs at least one frame")
    out = Path(path)
    if out.suffix != ".npz":
        out = out.with_name(out.name + ".npz")
    intr = frames[0].intrinsics
    shape = frames[0].depth.shape
    for i, f in enumerate(frames):
        if f.depth.shape != shape:
            raise ValueError(f"frame {i} has shape {f.depth.shape}, frame 0 has {shape}")
        if f.intrinsics != intr:
            raise ValueError(f"frame {i} has other intrinsics than frame 0; save them separately")
    stack = np.stack([np.asarray(f.depth, dtype=np.float64) for f in frames])
    stack = np.where(np.isfinite(stack) & (stack > 0), stack, 0.0)
    k = len(frames)
    arrays: dict[str, Any] = {
        "t": np.asarray([f.t for f in frames], dtype=np.float64),
        "index": np.asarray([f.index for f in frames], dtype=np.int64),
        "fx": intr.fx,
        "fy": intr.fy,
        "cx": intr.cx,
        "cy": intr.cy,
        "width": intr.width,
        "height": intr.height,
        "min_range": intr.min_range,
        "max_range": intr.max_range,
    }
    if depth_dtype == "uint16":
        if not (np.isfinite(depth_scale) and depth_scale > 0):
            raise ValueError(f"depth_scale must be positive, got {depth_scale}")
        units = np.clip(np.rint(stack / depth_scale), 0, Z16_SATURATED - 1)
        arrays["depth"] = units.astype(np.uint16)
        arrays["depth_scale"] = float(depth_scale)
    elif depth_dtype == "float32":
        arrays["depth"] = stack.astype(np.float32)
    else:
        raise ValueError(f"depth_dtype must be 'uint16' or 'float32', got {depth_dtype!r}")
    if q is not None:
        qa = np.asarray(q, dtype=np.float64)
        if qa.size != k * 6:
            raise ValueError(f"q must be ({k}, 6), got {qa.shape}")
        arrays["q"] = qa.reshape(k, 6)
    if poses is not None:
        pa = np.asarray(poses, dtype=np.float64)
        if pa.shape != (k, 4, 4):
            raise ValueError(f"poses must be ({k}, 4, 4), got {pa.shape}")
        arrays["poses"] = pa
    out.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(out, **arrays)
    return out


__all__ = ["EndOfRecording", "ReplayCamera", "save_recording"]
