"""File formats: target, recording and depth files, read and written in one place.

Every reader raises :class:`~geoservo.errors.FileFormatError` (one line naming the file and
the key); every writer writes atomically (a temporary file in the same folder, then a
rename), so a failure leaves no half-written file. Depth goes through the one z16 codec
(:func:`geoservo.camera_model.depth_to_z16` / :func:`~geoservo.camera_model.depth_to_metres`).

Two npz layouts:

- **Single frame** (the reference layout the authors saved; a target file is one):
  ``depth_m`` (H, W) float32 metres or ``depth_image`` (H, W) uint16 z16 units of
  ``depth_scale`` m (default 0.001: millimetres; 0 no reading, 65535 saturated) or
  float metres; ``depth_m`` is preferred when both are present. Optional ``pose`` (4, 4)
  flange pose in the base frame (m), ``q_vals`` (n,) or (n, 1) joint angles (rad; n the arm's
  joints), ``t``
  (s).
- **Stack** (a recording, :func:`save_recording`): ``depth`` (K, H, W) as above, ``t`` (K,)
  timestamps (s); optional ``index`` (K,), ``q`` (K, n) joint angles (rad), ``poses``
  (K, 4, 4).

Either may carry the intrinsics ``fx fy cx cy width height`` (px), ``min_range max_range``
(m) and ``depth_scale`` (m per unit).

A **target file** (:func:`write_target`, :func:`load_target`) is a single frame with
``pose`` required, plus ``q_vals``, both depth keys, the intrinsics, ``T_flange_cam`` (4, 4)
hand-eye transform (camera optical frame in the flange frame, m), ``timestamp`` (Unix
time, s) and optionally ``safety_<key>``: ``[safety]`` settings stored with the target
(``teach --tcp-offset / --payload / --payload-com / --workspace``). The reference files
``../shared/reference/*.npz`` are target files.
"""

from __future__ import annotations

import os
import tempfile
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from geoservo._types import FloatArray
from geoservo.camera_model import CameraIntrinsics, depth_to_metres, depth_to_z16
from geoservo.errors import FileFormatError
from geoservo.lie import SE3

if TYPE_CHECKING:
    from geoservo.hardware.interfaces import DepthFrame

#: Metres per unit of the uint16 depth written to files (millimetres, as the RealSense).
DEPTH_SCALE = 0.001
#: Prefix of the ``[safety]`` settings stored in a target file (``safety_tcp_offset``, ...).
TARGET_SAFETY_PREFIX = "safety_"
#: Focal length of the default pinhole at 640 px width (px), for files without intrinsics.
_DEFAULT_FOCAL_640 = 385.0

_INT_KEYS = ("width", "height")
_FLOAT_KEYS = ("fx", "fy", "cx", "cy", "min_range", "max_range")


def default_intrinsics(shape: tuple[int, int]) -> CameraIntrinsics:
    """The RealSense-like pinhole (fx = fy = 385 px at 640 px wide, centred) for an (H, W) image."""
    h, w = int(shape[0]), int(shape[1])
    f = _DEFAULT_FOCAL_640 * w / 640.0
    return CameraIntrinsics(width=w, height=h, fx=f, fy=f, cx=(w - 1) / 2.0, cy=(h - 1) / 2.0)


@dataclass(frozen=True)
class StoredFrame:
    """One depth frame as stored in a file (the depth still in its stored units).

    Attributes:
        raw: (H, W) uint16 z16 units or float metres.
        depth_scale: metres per unit of a uint16 ``raw``.
        intrinsics: the file's intrinsics, else the ones given to :func:`read_frames`.
        stored_intrinsics: the file carries its own ``fx fy cx cy``.
        t: recorded time, s, or ``None``.
        q: (n,) joint angles, rad, or ``None``.
        pose: (4, 4) flange pose in the base frame, m, or ``None``.
        source: ``file`` or ``file[i]`` (a stack's i-th frame).
    """

    raw: NDArray[Any]
    depth_scale: float
    intrinsics: CameraIntrinsics
    stored_intrinsics: bool
    t: float | None
    q: FloatArray | None
    pose: FloatArray | None
    source: str

    @property
    def depth_m(self) -> FloatArray:
        """(H, W) depth in metres, 0 = no reading."""
        return depth_to_metres(self.raw, self.depth_scale)


@contextmanager
def _open_npz(path: Path) -> Iterator[Any]:
    if not path.is_file():
        raise FileFormatError(f"{path}: no such file")
    try:
        data = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as exc:
        raise FileFormatError(f"{path}: not a readable npz file ({' '.join(str(exc).split())})") from exc
    if not hasattr(data, "files"):
        raise FileFormatError(f"{path}: not an npz archive (a single .npy array?)")
    with data:
        yield data


def _scalar(data: Any, key: str, path: Path) -> float:
    arr = np.asarray(data[key])
    if arr.size != 1 or not np.issubdtype(arr.dtype, np.number):
        raise FileFormatError(f"{path}: key '{key}' must be a number, got shape {arr.shape} {arr.dtype}")
    return float(arr.reshape(()))


def _intrinsics(
    data: Any, path: Path, given: CameraIntrinsics | None, shape: tuple[int, int]
) -> tuple[CameraIntrinsics, bool]:
    keys = set(data.files)
    changes: dict[str, Any] = {k: int(_scalar(data, k, path)) for k in _INT_KEYS if k in keys}
    changes.update({k: _scalar(data, k, path) for k in _FLOAT_KEYS if k in keys})
    stored = all(k in keys for k in ("fx", "fy", "cx", "cy"))
    base = given if given is not None else default_intrinsics(shape)
    try:
        intr = replace(base, **changes) if changes else base
    except ValueError as exc:
        raise FileFormatError(f"{path}: invalid intrinsics: {exc}") from exc
    if intr.shape != shape:
        raise FileFormatError(
            f"{path}: depth images are {shape[0]}x{shape[1]} (HxW) but the intrinsics are "
            f"{intr.height}x{intr.width}; store 'width'/'height'/'fx'/... in the file or pass "
            "matching intrinsics"
        )
    return intr, stored


def _depth_scale(data: Any, path: Path, default: float) -> float:
    if "depth_scale" not in data.files:
        return default
    scale = _scalar(data, "depth_scale", path)
    if not (np.isfinite(scale) and scale > 0):
        raise FileFormatError(f"{path}: key 'depth_scale' must be positive, got {scale}")
    return scale


def _depth_array(data: Any, key: str, path: Path, ndim: int) -> NDArray[Any]:
    arr = np.asarray(data[key])
    if arr.ndim != ndim:
        want = "(K, H, W), a stack" if ndim == 3 else "(H, W), one image"
        raise FileFormatError(f"{path}: key '{key}' must be {want}; got shape {arr.shape}")
    if arr.dtype != np.uint16 and not np.issubdtype(arr.dtype, np.floating):
        raise FileFormatError(
            f"{path}: key '{key}' has dtype {arr.dtype}; expected uint16 (z16 units) or float metres"
        )
    return arr


def _joint_angles(value: Any, path: Path, key: str, count: int) -> FloatArray:
    """``count == 1``: (n,) from (n,), (n, 1) or (1, n); else (count, n) from (count, n) (or
    (count, n, 1)): n joints, as many as the arm has (6 for the xArm6, 7 for the FR3)."""
    q = np.asarray(value, dtype=np.float64)
    n = q.size // count if count > 0 else 0
    shape_ok = np.squeeze(q).ndim <= 1 if count == 1 else (q.ndim >= 1 and q.shape[0] == count)
    if n < 1 or q.size != n * count or not shape_ok or not np.all(np.isfinite(q)):
        shape = "n" if count == 1 else f"({count}, n)"
        raise FileFormatError(
            f"{path}: key '{key}' must hold {shape} finite joint angles (n joints), got shape {q.shape}"
        )
    return q.reshape(n) if count == 1 else q.reshape(count, n)


def _poses(value: Any, path: Path, key: str, count: int) -> FloatArray:
    shape = (4, 4) if count == 1 else (count, 4, 4)
    m = np.asarray(value, dtype=np.float64)
    if m.shape != shape:
        raise FileFormatError(f"{path}: key '{key}' must be {shape}, got shape {m.shape}")
    if not np.all(np.isfinite(m)):
        raise FileFormatError(f"{path}: key '{key}' has non-finite entries")
    return m


def _frames_of(
    data: Any, path: Path, intrinsics: CameraIntrinsics | None, depth_scale: float
) -> list[StoredFrame]:
    keys = set(data.files)
    scale = _depth_scale(data, path, depth_scale)
    if "depth" in keys:
        stack = _depth_array(data, "depth", path, 3)
        if "t" not in keys:
            raise FileFormatError(f"{path}: stack file has 'depth' but is missing key 't'")
        k = stack.shape[0]
        t = np.asarray(data["t"], dtype=np.float64).reshape(-1)
        if t.shape != (k,):
            raise FileFormatError(f"{path}: key 't' must have {k} entries, got {t.shape}")
        q = _joint_angles(data["q"], path, "q", k) if "q" in keys else None
        poses = _poses(data["poses"], path, "poses", k) if "poses" in keys else None
        intr, stored = _intrinsics(data, path, intrinsics, (stack.shape[1], stack.shape[2]))
        return [
            StoredFrame(
                stack[i],
                scale,
                intr,
                stored,
                float(t[i]),
                None if q is None else q[i],
                None if poses is None else poses[i],
                f"{path}[{i}]",
            )
            for i in range(k)
        ]
    key = "depth_m" if "depth_m" in keys else "depth_image"
    if key not in keys:
        raise FileFormatError(
            f"{path}: missing key 'depth_image' (no depth; or 'depth_m', or a stack's 'depth' + 't'); "
            f"the file has keys {sorted(keys)}"
        )
    img = _depth_array(data, key, path, 2)
    if key == "depth_m":
        img = img.astype(np.float64)
    intr, stored = _intrinsics(data, path, intrinsics, (img.shape[0], img.shape[1]))
    q1 = _joint_angles(data["q_vals"], path, "q_vals", 1) if "q_vals" in keys else None
    pose = _poses(data["pose"], path, "pose", 1) if "pose" in keys else None
    t1 = _scalar(data, "t", path) if "t" in keys else None
    return [StoredFrame(img, scale, intr, stored, t1, q1, pose, str(path))]


def read_frames(
    path: str | Path, intrinsics: CameraIntrinsics | None = None, depth_scale: float = DEPTH_SCALE
) -> list[StoredFrame]:
    """The depth frames of one npz file, single frame or stack (see the module docstring).

    Args:
        path: the file.
        intrinsics: the intrinsics of a file that stores none (the file's own keys override
            them); ``None``: :func:`default_intrinsics` of the image size.
        depth_scale: metres per uint16 unit of a file without ``depth_scale``.

    Raises:
        FileFormatError: missing or unreadable file, missing key, wrong shape or dtype.
    """
    p = Path(path)
    with _open_npz(p) as data:
        return _frames_of(data, p, intrinsics, depth_scale)


def load_depth_file(path: str | Path) -> tuple[FloatArray, CameraIntrinsics, dict[str, NDArray[Any]]]:
    """The first depth frame of a file: (H, W) metres (0 invalid), its intrinsics, and its
    ``pose``, ``q_vals`` and ``T_flange_cam`` arrays where present.

    Raises:
        FileFormatError: as :func:`read_frames`.
    """
    p = Path(path)
    with _open_npz(p) as data:
        frame = _frames_of(data, p, None, DEPTH_SCALE)[0]
        extra = {k: np.asarray(data[k]) for k in ("pose", "q_vals", "T_flange_cam") if k in data.files}
    return frame.depth_m, frame.intrinsics, extra


# ----- target files --------------------------------------------------------------


@dataclass(frozen=True)
class TargetFile:
    """A taught target, as read by :func:`load_target`.

    Attributes:
        path: the file.
        pose: (4, 4) flange pose in the base frame, m (as stored).
        q: (n,) joint angles at the target, rad, or ``None`` if the file has no ``q_vals``.
        depth_m: (H, W) target depth map, m (0 = no reading).
        intrinsics: the stored intrinsics, or ``None``.
        T_flange_cam: (4, 4) stored hand-eye transform, or ``None``.
        safety: ``[safety]`` settings stored with the target (keys without the
            ``safety_`` prefix, e.g. ``tcp_offset``, ``workspace_lower``).
    """

    path: Path
    pose: FloatArray
    q: FloatArray | None
    depth_m: FloatArray
    intrinsics: CameraIntrinsics | None = None
    T_flange_cam: FloatArray | None = None
    safety: dict[str, Any] = field(default_factory=dict)

    def target_pose(self) -> SE3:
        """The pose as an :class:`SE3`: as stored when its rotation is orthonormal to 1e-12
        (a file ``teach`` wrote), else projected onto SO(3) (rounded files)."""
        try:
            return SE3.from_matrix(self.pose, atol=1e-12)
        except ValueError:
            pass
        try:
            return SE3.from_matrix(self.pose, project=True)
        except ValueError as exc:
            raise FileFormatError(f"{self.path}: key 'pose' is not a rigid transform: {exc}") from exc


def load_target(path: str | Path) -> TargetFile:
    """Read a target file (see the module docstring for the layout).

    Raises:
        FileFormatError: the file is missing or not an npz, ``pose`` or the depth is
            missing or of the wrong shape, a stored ``safety_<key>`` is invalid; the message
            names the file and the key.
    """
    from geoservo.hardware.safety import safety_config

    p = Path(path)
    with _open_npz(p) as data:
        if "pose" not in data.files:
            raise FileFormatError(f"{p}: missing key 'pose' (the file has {sorted(data.files)})")
        if "depth" in data.files:
            raise FileFormatError(f"{p}: a recording (key 'depth'), not a target: give a single frame")
        frame = _frames_of(data, p, None, DEPTH_SCALE)[0]
        hand_eye = None
        if "T_flange_cam" in data.files:
            hand_eye = _poses(data["T_flange_cam"], p, "T_flange_cam", 1)
        stored: dict[str, Any] = {}
        for key in data.files:
            if key.startswith(TARGET_SAFETY_PREFIX):
                value = np.asarray(data[key])
                stored[key[len(TARGET_SAFETY_PREFIX) :]] = value.item() if value.ndim == 0 else value.tolist()
    try:
        safety_config(stored, where=f"{p}: safety")
    except ValueError as exc:
        raise FileFormatError(str(exc)) from exc
    assert frame.pose is not None
    return TargetFile(
        p,
        frame.pose,
        frame.q,
        frame.depth_m,
        frame.intrinsics if frame.stored_intrinsics else None,
        hand_eye,
        stored,
    )


def _intrinsic_arrays(intrinsics: CameraIntrinsics) -> dict[str, Any]:
    return {
        "fx": float(intrinsics.fx),
        "fy": float(intrinsics.fy),
        "cx": float(intrinsics.cx),
        "cy": float(intrinsics.cy),
        "width": int(intrinsics.width),
        "height": int(intrinsics.height),
        "min_range": float(intrinsics.min_range),
        "max_range": float(intrinsics.max_range),
    }


def _atomic(path: str | Path, write: Callable[[IO[bytes]], object]) -> Path:
    """Call ``write`` on a temporary file in ``path``'s folder, then rename it onto ``path``."""
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=out.parent, prefix=f".{out.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            write(fh)
        os.replace(tmp, out)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return out


def atomic_savez(path: str | Path, arrays: Mapping[str, Any]) -> Path:
    """``np.savez_compressed`` to a temporary file in the same folder, then rename onto ``path``."""
    return _atomic(path, lambda fh: np.savez_compressed(fh, **arrays))


def atomic_write_text(path: str | Path, text: str) -> Path:
    """Write ``text`` to a temporary file in the same folder, then rename it onto ``path``."""
    return _atomic(path, lambda fh: fh.write(text.encode()))


def write_target(
    path: str | Path,
    *,
    q: ArrayLike,
    pose: ArrayLike,
    depth_m: ArrayLike,
    intrinsics: CameraIntrinsics,
    T_flange_cam: ArrayLike,
    timestamp: float | None = None,
    safety: Mapping[str, Any] | None = None,
) -> Path:
    """Write a target file atomically.

    ``safety`` settings given (``None`` values skipped) are stored as ``safety_<key>``;
    ``servo`` applies them over the scenario's ``[safety]``.

    Returns:
        The path written (``path`` as given; no suffix is added).
    """
    depth = np.asarray(depth_m, dtype=np.float64)
    arrays: dict[str, Any] = {
        "pose": np.asarray(pose, dtype=np.float64).reshape(4, 4),
        "q_vals": np.asarray(q, dtype=np.float64).reshape(-1, 1),
        "depth_image": depth_to_z16(depth, DEPTH_SCALE),
        "depth_m": np.where(np.isfinite(depth) & (depth > 0), depth, 0.0).astype(np.float32),
        **_intrinsic_arrays(intrinsics),
        "depth_scale": DEPTH_SCALE,
        "T_flange_cam": np.asarray(T_flange_cam, dtype=np.float64).reshape(4, 4),
        "timestamp": float(time.time() if timestamp is None else timestamp),
    }
    for key, value in (safety or {}).items():
        if value is not None:
            arrays[TARGET_SAFETY_PREFIX + key] = np.asarray(value)
    return atomic_savez(path, arrays)


# ----- recordings ------------------------------------------------------------------


def save_recording(
    path: str | Path,
    frames: Sequence[DepthFrame],
    q: ArrayLike | None = None,
    poses: ArrayLike | None = None,
    *,
    depth_dtype: Literal["uint16", "float32"] = "uint16",
    depth_scale: float = DEPTH_SCALE,
) -> Path:
    """Write frames as a stack npz (atomically) that :func:`read_frames` and
    :class:`~geoservo.hardware.replay.ReplayCamera` read back.

    Args:
        path: output file (``.npz`` is appended if missing).
        frames: the depth frames (metres, 0 invalid), all the same shape and intrinsics.
        q: optional (K, n) joint angles, rad, one row per frame.
        poses: optional (K, 4, 4) flange poses in the base frame, m.
        depth_dtype: ``"uint16"``: z16 units of ``depth_scale`` m (the z16 codec);
            ``"float32"``: metres.
        depth_scale: metres per unit for ``"uint16"``.

    Returns:
        The path written.

    Keys written: ``depth`` (K, H, W), ``t`` (K,) s, ``index`` (K,), ``fx fy cx cy
    width height min_range max_range depth_scale``, and ``q`` / ``poses`` if given.

    Raises:
        ValueError: no frames, frames of different shapes or intrinsics, bad ``q`` / ``poses``.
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
    k = len(frames)
    arrays: dict[str, Any] = {
        "t": np.asarray([f.t for f in frames], dtype=np.float64),
        "index": np.asarray([f.index for f in frames], dtype=np.int64),
        **_intrinsic_arrays(intr),
    }
    if depth_dtype == "uint16":
        arrays["depth"] = depth_to_z16(stack, depth_scale)
        arrays["depth_scale"] = float(depth_scale)
    elif depth_dtype == "float32":
        arrays["depth"] = np.where(np.isfinite(stack) & (stack > 0), stack, 0.0).astype(np.float32)
    else:
        raise ValueError(f"depth_dtype must be 'uint16' or 'float32', got {depth_dtype!r}")
    if q is not None:
        qa = np.asarray(q, dtype=np.float64)
        if qa.ndim < 1 or qa.shape[0] != k or qa.size == 0 or qa.size % k:
            raise ValueError(f"q must be ({k}, n) joint angles (n joints), got {qa.shape}")
        arrays["q"] = qa.reshape(k, qa.size // k)
    if poses is not None:
        pa = np.asarray(poses, dtype=np.float64)
        if pa.shape != (k, 4, 4):
            raise ValueError(f"poses must be ({k}, 4, 4), got {pa.shape}")
        arrays["poses"] = pa
    return atomic_savez(out, arrays)


#: The name this error had in earlier releases.
TargetFileError = FileFormatError

__all__ = [
    "DEPTH_SCALE",
    "TARGET_SAFETY_PREFIX",
    "FileFormatError",
    "StoredFrame",
    "TargetFile",
    "TargetFileError",
    "atomic_savez",
    "atomic_write_text",
    "default_intrinsics",
    "load_depth_file",
    "load_target",
    "read_frames",
    "save_recording",
    "write_target",
]
