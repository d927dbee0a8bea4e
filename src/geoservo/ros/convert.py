"""ROS 2 messages <-> geoservo values, checked (no rclpy import: messages are duck-typed).

Each ``*_from_msg`` raises :class:`BadMessage` naming the field and what was expected;
the node refuses such a message with one log line and a zero twist.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from geoservo._types import FloatArray
from geoservo.camera_model import CameraIntrinsics, depth_to_metres

#: depth encodings accepted: ``16UC1`` millimetres (0 = no reading), ``32FC1`` metres
ENCODINGS = ("16UC1", "32FC1")
TWIST_FRAMES = ("flange", "base")


class BadMessage(ValueError):  # noqa: N818 (reads as the verdict on a message)
    """A message that cannot be used (wrong encoding, size, NaN, ...); the text says why."""


def intrinsics_from_camera_info(msg: Any, min_range: float = 0.1, max_range: float = 4.0) -> CameraIntrinsics:
    """``sensor_msgs/CameraInfo`` -> :class:`CameraIntrinsics` (``k`` row-major 3x3, pixels)."""
    k = np.asarray(msg.k, dtype=np.float64).reshape(-1)
    if k.shape != (9,) or not np.all(np.isfinite(k)):
        raise BadMessage(f"CameraInfo.k must be 9 finite numbers, got {k.tolist()}")
    width, height = int(msg.width), int(msg.height)
    try:
        return CameraIntrinsics(
            width=width, height=height, fx=float(k[0]), fy=float(k[4]), cx=float(k[2]), cy=float(k[5]),
            min_range=min_range, max_range=max_range,
        )  # fmt: skip
    except ValueError as exc:
        raise BadMessage(f"CameraInfo: {exc}") from exc


def depth_from_image(msg: Any, intrinsics: CameraIntrinsics, nan_is_no_reading: bool = False) -> FloatArray:
    """``sensor_msgs/Image`` depth -> (H, W) metres, 0 = no reading.

    Args:
        msg: the image: ``16UC1`` (millimetres) or ``32FC1`` (metres), little-endian.
        intrinsics: the camera's (from its CameraInfo): the image must have its size.
        nan_is_no_reading: ``32FC1`` NaN pixels are "no reading" (REP 118) instead of
            making the whole image refused (the default).

    Raises:
        BadMessage: another encoding, big-endian data, a size that differs from the
            CameraInfo's, a data length that does not match ``step * height``, NaN.
    """
    enc = str(msg.encoding)
    if enc not in ENCODINGS:
        raise BadMessage(f"Image.encoding {enc!r} is not a depth encoding; publish one of {ENCODINGS}")
    if int(msg.is_bigendian):
        raise BadMessage("Image.is_bigendian = 1: only little-endian depth images are read")
    h, w = int(msg.height), int(msg.width)
    if (h, w) != intrinsics.shape:
        raise BadMessage(
            f"Image is {h}x{w} but the CameraInfo says {intrinsics.height}x{intrinsics.width}; "
            "subscribe to the matching camera_info topic"
        )
    itemsize = 2 if enc == "16UC1" else 4
    step = int(msg.step)
    data = bytes(msg.data) if not isinstance(msg.data, bytes | bytearray | memoryview) else msg.data
    if step < w * itemsize or len(data) != step * h:
        raise BadMessage(
            f"Image data is {len(data)} bytes with step {step}; a {h}x{w} {enc} image needs "
            f"step >= {w * itemsize} and step * height bytes"
        )
    rows = np.frombuffer(data, dtype=np.uint8).reshape(h, step)[:, : w * itemsize]
    if enc == "16UC1":
        return depth_to_metres(np.ascontiguousarray(rows).view("<u2").reshape(h, w))
    depth = np.ascontiguousarray(rows).view("<f4").reshape(h, w).astype(np.float64)
    if not nan_is_no_reading and not np.all(np.isfinite(depth)):
        bad = int(np.count_nonzero(~np.isfinite(depth)))
        raise BadMessage(f"Image (32FC1) has {bad} NaN/inf pixels; publish 0 for no reading")
    return depth_to_metres(depth)


def joints_from_msg(msg: Any, names: Sequence[str]) -> tuple[FloatArray, FloatArray | None]:
    """``sensor_msgs/JointState`` -> ``(q (6,) rad, qd (6,) rad/s or None)`` in the order of ``names``.

    A message without names must hold exactly ``len(names)`` positions (taken in order).
    ``qd`` is None when the message has no velocities.

    Raises:
        BadMessage: a joint missing, counts that differ, NaN.
    """
    pos = np.asarray(msg.position, dtype=np.float64).reshape(-1)
    vel = np.asarray(msg.velocity, dtype=np.float64).reshape(-1)
    msg_names = list(msg.name)
    n = len(names)
    if msg_names:
        if len(msg_names) != pos.size:
            raise BadMessage(f"JointState has {len(msg_names)} names but {pos.size} positions")
        missing = [j for j in names if j not in msg_names]
        if missing:
            raise BadMessage(f"JointState lacks joints {missing} (it has {msg_names}); set joint_names")
        idx = [msg_names.index(j) for j in names]
    else:
        if pos.size != n:
            raise BadMessage(f"JointState without names must hold {n} positions, got {pos.size}")
        idx = list(range(n))
    q = pos[idx]
    qd = None
    if vel.size:
        if vel.size != pos.size:
            raise BadMessage(f"JointState has {pos.size} positions but {vel.size} velocities")
        qd = vel[idx]
    if not np.all(np.isfinite(q)) or (qd is not None and not np.all(np.isfinite(qd))):
        v = None if qd is None else qd.tolist()
        raise BadMessage(f"JointState holds NaN/inf: position {q.tolist()}, velocity {v}")
    return q, qd


def twist_in_frame(xi: FloatArray, frame: str, T_base_flange: FloatArray) -> FloatArray:
    """The flange body twist ``xi = (v, w)`` (6,) as sent in ``frame``.

    ``"flange"``: ``xi`` itself; ``"base"``: ``(R v, R w)`` with ``R`` the flange rotation
    in the base frame (the flange origin's velocity and the angular velocity, in base axes:
    what MoveIt Servo reads from a TwistStamped in the planning frame).
    """
    x = np.asarray(xi, dtype=np.float64).reshape(6)
    if frame == "flange":
        return x.copy()
    if frame != "base":
        raise ValueError(f"twist_frame must be one of {TWIST_FRAMES}, got {frame!r}")
    R = np.asarray(T_base_flange, dtype=np.float64)[:3, :3]
    return np.concatenate([R @ x[:3], R @ x[3:]])


def quaternion_xyzw(R: FloatArray) -> FloatArray:
    """Unit quaternion ``(x, y, z, w)`` of a rotation matrix (3, 3), ``w >= 0``."""
    m = np.asarray(R, dtype=np.float64)
    t = np.trace(m)
    if t > 0:
        s = 2.0 * np.sqrt(t + 1.0)
        q = np.array([(m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, 0.25 * s])
    else:
        i = int(np.argmax(np.diag(m)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * np.sqrt(max(1.0 + m[i, i] - m[j, j] - m[k, k], 1e-300))
        q = np.zeros(4)
        q[i] = 0.25 * s
        q[j] = (m[j, i] + m[i, j]) / s
        q[k] = (m[k, i] + m[i, k]) / s
        q[3] = (m[k, j] - m[j, k]) / s
    q /= np.linalg.norm(q)
    return q if q[3] >= 0 else -q
