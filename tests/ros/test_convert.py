"""ROS message checks and conversions (no ROS needed: messages are duck-typed)."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from geoservo.camera_model import CameraIntrinsics, depth_to_metres, depth_to_z16, warp_depth
from geoservo.lie import SE3, SO3
from geoservo.ros.convert import (
    BadMessage,
    depth_from_image,
    intrinsics_from_camera_info,
    joints_from_msg,
    quaternion_xyzw,
    twist_in_frame,
)
from geoservo.transport.contraction import MOTIONS, removed
from geoservo.transport.image_error import ImageTermSettings, estimate_image_error, prepare_target
from geoservo.transport.measure import MeasureKind, MeasureSettings

INTR = CameraIntrinsics(width=8, height=6, fx=10.0, fy=10.0, cx=3.5, cy=2.5)


def image(depth: np.ndarray, encoding: str, step_pad: int = 0, bigendian: int = 0) -> SimpleNamespace:
    h, w = depth.shape
    dtype = "<u2" if encoding == "16UC1" else "<f4"
    raw = depth.astype(dtype)
    rows = [raw[r].tobytes() + b"\0" * step_pad for r in range(h)]
    return SimpleNamespace(encoding=encoding, is_bigendian=bigendian, height=h, width=w,
                           step=w * raw.itemsize + step_pad, data=b"".join(rows))  # fmt: skip


def test_16uc1_millimetres_and_32fc1_metres_read_the_same_depth() -> None:
    rng = np.random.default_rng(0)
    mm = rng.integers(200, 3000, size=INTR.shape).astype(np.uint16)
    mm[0, 0] = 0  # no reading
    a = depth_from_image(image(mm, "16UC1", step_pad=4), INTR)
    b = depth_from_image(image(mm.astype(np.float32) / 1000.0, "32FC1"), INTR)
    np.testing.assert_allclose(a, mm / 1000.0, atol=1e-12)
    np.testing.assert_allclose(b, a, atol=1e-6)
    assert a[0, 0] == 0.0


@pytest.mark.parametrize(
    ("msg", "words"),
    [
        (image(np.ones((6, 8)), "rgb8"), "not a depth encoding"),
        (image(np.ones((5, 8)), "16UC1"), "CameraInfo says 6x8"),
        (image(np.ones((6, 8)), "16UC1", bigendian=1), "little-endian"),
        (image(np.full((6, 8), np.nan), "32FC1"), "NaN"),
    ],
)
def test_bad_depth_images_are_refused_naming_why(msg: SimpleNamespace, words: str) -> None:
    with pytest.raises(BadMessage, match=words):
        depth_from_image(msg, INTR)


def test_short_image_data_is_refused() -> None:
    msg = image(np.ones((6, 8)), "16UC1")
    msg.data = msg.data[:-2]
    with pytest.raises(BadMessage, match="bytes with step"):
        depth_from_image(msg, INTR)


def test_nan_can_mean_no_reading() -> None:
    d = np.full(INTR.shape, 1.5, dtype=np.float32)
    d[1, 2] = np.nan
    out = depth_from_image(image(d, "32FC1"), INTR, nan_is_no_reading=True)
    assert out[1, 2] == 0.0 and out[0, 0] == pytest.approx(1.5)


def test_camera_info_gives_the_intrinsics() -> None:
    k = [385.0, 0.0, 319.5, 0.0, 386.0, 239.5, 0.0, 0.0, 1.0]
    intr = intrinsics_from_camera_info(SimpleNamespace(k=k, width=640, height=480))
    np.testing.assert_allclose(intr.matrix(), np.reshape(k, (3, 3)))
    with pytest.raises(BadMessage, match="CameraInfo"):
        intrinsics_from_camera_info(SimpleNamespace(k=[0.0] * 9, width=640, height=480))


def test_joint_states_are_taken_by_name() -> None:
    names = [f"joint{i}" for i in range(1, 7)]
    msg = SimpleNamespace(name=["gripper", *reversed(names)], position=[9.0, 6, 5, 4, 3, 2, 1],
                          velocity=[0.0, 0.6, 0.5, 0.4, 0.3, 0.2, 0.1])  # fmt: skip
    q, qd = joints_from_msg(msg, names)
    np.testing.assert_allclose(q, [1, 2, 3, 4, 5, 6])
    assert qd is not None
    np.testing.assert_allclose(qd, [0.1, 0.2, 0.3, 0.4, 0.5, 0.6])
    q2, qd2 = joints_from_msg(SimpleNamespace(name=[], position=[1.0] * 6, velocity=[]), names)
    assert qd2 is None and q2.shape == (6,)
    with pytest.raises(BadMessage, match="lacks joints"):
        joints_from_msg(SimpleNamespace(name=names[:5], position=[0.0] * 5, velocity=[]), names)
    with pytest.raises(BadMessage, match="NaN"):
        joints_from_msg(SimpleNamespace(name=names, position=[0.0] * 5 + [np.nan], velocity=[]), names)


def test_base_frame_twist_moves_the_flange_as_the_body_twist_does() -> None:
    rng = np.random.default_rng(1)
    T = SE3.exp(rng.normal(size=6))
    xi = rng.normal(size=6) * 0.1
    dt = 1e-6
    moved = T @ SE3.exp(dt * xi)  # body twist
    base = twist_in_frame(xi, "base", T.matrix)
    # the flange origin moves with v_base, the orientation turns by w_base (in base axes)
    np.testing.assert_allclose((moved.translation - T.translation) / dt, base[:3], atol=1e-5)
    dR = moved.rotation @ T.rotation.T
    np.testing.assert_allclose(SO3(dR).log() / dt, base[3:], atol=1e-5)
    np.testing.assert_allclose(twist_in_frame(xi, "flange", T.matrix), xi)
    with pytest.raises(ValueError, match="twist_frame"):
        twist_in_frame(xi, "tool", T.matrix)


def test_quaternion_round_trips_through_scipy() -> None:
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(2)
    for _ in range(50):
        R = Rotation.random(random_state=rng)
        q = quaternion_xyzw(R.as_matrix())
        ref = R.as_quat()
        ref = ref if ref[3] >= 0 else -ref
        np.testing.assert_allclose(q, ref, atol=1e-10)


@pytest.mark.parametrize("kind", ["grid", "cloud"])
def test_the_real_frame_moved_reads_through_both_encodings_as_through_the_file(
    reference_dir: Path, kind: MeasureKind
) -> None:
    """The real RealSense target frame, moved by known camera motions, published as ``16UC1``
    (0 = no reading) and as ``32FC1`` (NaN = no reading, REP 118): the node reads the depth the
    file path reads, and one OT solve on it removes the motion as on the file's frame."""
    intr = CameraIntrinsics()
    raw = np.load(reference_dir / "target_square_hole.npz")["depth_image"]
    settings = ImageTermSettings(measure=MeasureSettings(kind=kind))
    target = prepare_target(raw, intr, settings)
    metres = depth_to_metres(raw)
    for name in ("x+2 ry+1", "z-2 rz-3", "y-2 rx+3"):
        z16 = depth_to_z16(warp_depth(metres, intr, MOTIONS[name].matrix))
        via_mm = depth_from_image(image(z16, "16UC1", step_pad=6), intr)
        np.testing.assert_array_equal(via_mm, depth_to_metres(z16))  # the file's decoder, bit for bit
        f32 = np.where(z16 > 0, z16.astype(np.float32) / np.float32(1000.0), np.float32(np.nan))
        via_m = depth_from_image(image(f32, "32FC1"), intr, nan_is_no_reading=True)
        assert np.array_equal(via_m > 0, z16 > 0)  # the same pixels read, NaN as no reading
        np.testing.assert_allclose(via_m, via_mm, atol=1e-7)
        # the same estimate as from the file's z16 (float metres in: the last digits differ)
        from_file = estimate_image_error(z16, intr, target, settings).F
        np.testing.assert_allclose(
            estimate_image_error(via_mm, intr, target, settings).F.matrix, from_file.matrix, atol=1e-6
        )
        t, r = removed(MOTIONS[name], estimate_image_error(via_m, intr, target, settings).F)
        assert t >= 70.0 and r >= 50.0, (name, kind, t, r)
