"""ReplayCamera on the real reference frames, and save_recording round trips."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from geoservo.camera_model import CameraIntrinsics
from geoservo.hardware.errors import EndOfRecording, RecordingError
from geoservo.hardware.interfaces import DepthCamera, DepthFrame
from geoservo.hardware.replay import ReplayCamera, save_recording

REF = Path(__file__).resolve().parents[2].parent / "shared" / "reference"
NAMES = [f"initial_pose_{k}.npz" for k in range(1, 5)] + ["target_square_hole.npz"]

needs_ref = pytest.mark.skipif(
    not all((REF / n).exists() for n in NAMES),
    reason=f"reference frames not found under {REF} (the shared/reference checkout)",
)


def ref_paths() -> list[Path]:
    return [REF / n for n in NAMES]


@needs_ref
def test_plays_the_reference_frames_in_metres() -> None:
    cam = ReplayCamera(ref_paths())
    assert isinstance(cam, DepthCamera)
    assert len(cam) == 5
    with cam:
        frames = [cam.read_depth() for _ in range(5)]
    for path, frame in zip(ref_paths(), frames, strict=True):
        raw = np.load(path)["depth_image"]
        assert frame.depth.shape == (480, 640) and frame.depth.dtype == np.float64
        valid = (raw != 0) & (raw != 65535)
        np.testing.assert_allclose(frame.depth[valid], raw[valid] * 0.001)
        assert np.all(frame.depth[~valid] == 0.0)
        assert frame.intrinsics == CameraIntrinsics()
    # the target frame has saturated pixels: they must read as 0, not 65.5 m
    target_raw = np.load(ref_paths()[-1])["depth_image"]
    assert np.any(target_raw == 65535)
    assert frames[-1].depth.max() < 65.0


@needs_ref
def test_timestamps_follow_the_rate_and_no_loop_ends() -> None:
    cam = ReplayCamera(ref_paths(), rate_hz=10.0)
    frames = [cam.read_depth() for _ in range(5)]
    t = np.array([f.t for f in frames])
    np.testing.assert_allclose(np.diff(t), 0.1)
    assert [f.index for f in frames] == [0, 1, 2, 3, 4]
    assert cam.exhausted
    with pytest.raises(EndOfRecording, match="5 frame"):
        cam.read_depth()
    cam.rewind()
    assert cam.read_depth().index == 0


@needs_ref
def test_loop_continues_with_increasing_time() -> None:
    cam = ReplayCamera(ref_paths(), rate_hz=30.0, loop=True)
    frames = [cam.read_depth() for _ in range(12)]
    t = np.array([f.t for f in frames])
    np.testing.assert_allclose(np.diff(t), 1 / 30.0)
    assert [f.index for f in frames] == list(range(12))
    np.testing.assert_array_equal(frames[5].depth, frames[0].depth)
    assert not cam.exhausted


@needs_ref
def test_first_q_and_pose() -> None:
    data = np.load(REF / "target_square_hole.npz")
    cam = ReplayCamera(REF / "target_square_hole.npz")
    q, pose = cam.first_q(), cam.first_pose()
    assert q is not None and pose is not None
    assert q.shape == (6,) and pose.shape == (4, 4)
    np.testing.assert_allclose(q, data["q_vals"].reshape(-1))
    np.testing.assert_allclose(pose, data["pose"])
    # the target q of docs/equations.md section 5
    np.testing.assert_allclose(
        q, [2.097886, 0.724312, -0.839503, 2.169444, 1.516691, -3.031637], atol=1e-5
    )


@needs_ref
def test_reference_directory_names_the_file_without_depth() -> None:
    # the directory also holds the servo runs pose_*.npz, which carry no depth image
    with pytest.raises(RecordingError, match=r"pose_1\.npz: missing key 'depth_image'"):
        ReplayCamera(REF)


@needs_ref
def test_round_trip_of_reference_frames(tmp_path: Path) -> None:
    src = ReplayCamera(ref_paths(), rate_hz=30.0)
    frames = [src.read_depth() for _ in range(5)]
    q = np.stack([ReplayCamera(p).first_q() for p in ref_paths()])  # type: ignore[misc]
    poses = np.stack([ReplayCamera(p).first_pose() for p in ref_paths()])  # type: ignore[misc]
    out = save_recording(tmp_path / "run", frames, q=q, poses=poses)
    assert out.name == "run.npz" and out.exists()
    back = ReplayCamera(out)
    assert len(back) == 5
    got = [back.read_depth() for _ in range(5)]
    for a, b in zip(frames, got, strict=True):
        np.testing.assert_allclose(b.depth, a.depth, atol=1e-12)
        assert b.t == pytest.approx(a.t) and b.intrinsics == a.intrinsics
    np.testing.assert_allclose(back.first_q(), q[0])  # type: ignore[arg-type]
    np.testing.assert_allclose(back.first_pose(), poses[0])  # type: ignore[arg-type]
    np.testing.assert_allclose(back.q_at(3), q[3])  # type: ignore[arg-type]


def _synthetic(k: int, intr: CameraIntrinsics, t0: float = 5.0) -> list[DepthFrame]:
    rng = np.random.default_rng(0)
    frames = []
    for i in range(k):
        d = rng.uniform(0.2, 3.0, intr.shape)
        d[rng.random(intr.shape) < 0.2] = 0.0
        frames.append(DepthFrame(t=t0 + 0.05 * i, depth=d, intrinsics=intr, index=100 + i))
    return frames


def test_round_trip_keeps_own_intrinsics_and_times(tmp_path: Path) -> None:
    intr = CameraIntrinsics().scaled(0.125)  # 80 x 60
    frames = _synthetic(4, intr)
    path = save_recording(tmp_path / "small.npz", frames, depth_dtype="uint16")
    cam = ReplayCamera(path)  # default intrinsics are 640x480: the file's own override them
    assert cam.intrinsics == intr
    got = [cam.read_depth() for _ in range(4)]
    for a, b in zip(frames, got, strict=True):
        np.testing.assert_allclose(b.depth, a.depth, atol=0.0005 + 1e-12)  # 1 mm units
        assert np.array_equal(b.depth == 0, a.depth == 0)
    np.testing.assert_allclose([f.t for f in got], [f.t for f in frames])
    f32 = save_recording(tmp_path / "f32.npz", frames, depth_dtype="float32")
    got32 = ReplayCamera(f32).read_depth()
    np.testing.assert_allclose(got32.depth, frames[0].depth, rtol=1e-6)


def test_single_frame_file_with_intrinsics_keys(tmp_path: Path) -> None:
    img = np.zeros((60, 80), np.uint16)
    img[10, 10] = 2000
    path = tmp_path / "one.npz"
    np.savez(
        path,
        depth_image=img,
        fx=50.0,
        fy=51.0,
        cx=39.5,
        cy=29.5,
        width=80,
        height=60,
        depth_scale=0.0001,
    )
    frame = ReplayCamera(path).read_depth()
    assert frame.intrinsics.fx == 50.0 and frame.intrinsics.shape == (60, 80)
    assert frame.depth[10, 10] == pytest.approx(0.2)
    # float metres are taken as metres; NaN becomes invalid
    fl = np.full((480, 640), 1.5)
    fl[0, 0] = np.nan
    np.savez(tmp_path / "float.npz", depth_image=fl)
    f = ReplayCamera(tmp_path / "float.npz").read_depth()
    assert f.depth[0, 0] == 0.0 and f.depth[1, 1] == 1.5


def test_clear_errors(tmp_path: Path) -> None:
    np.savez(tmp_path / "stack.npz", depth=np.zeros((2, 480, 640), np.uint16))
    with pytest.raises(RecordingError, match=r"stack\.npz.*missing key 't'"):
        ReplayCamera(tmp_path / "stack.npz")
    np.savez(tmp_path / "small.npz", depth_image=np.zeros((60, 80), np.uint16))
    with pytest.raises(RecordingError, match=r"small\.npz: depth images are 60x80"):
        ReplayCamera(tmp_path / "small.npz")
    np.savez(tmp_path / "ints.npz", depth_image=np.zeros((480, 640), np.int32))
    with pytest.raises(RecordingError, match="dtype int32"):
        ReplayCamera(tmp_path / "ints.npz")
    with pytest.raises(FileNotFoundError):
        ReplayCamera(tmp_path / "nope.npz")
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(RecordingError, match=r"no \.npz"):
        ReplayCamera(empty)
    with pytest.raises(ValueError, match="q must be"):
        save_recording(tmp_path / "x", _synthetic(2, CameraIntrinsics()), q=np.zeros((3, 6)))


def test_directory_of_recordings_in_name_order(tmp_path: Path) -> None:
    intr = CameraIntrinsics().scaled(0.125)
    save_recording(tmp_path / "b.npz", _synthetic(2, intr, t0=1.0))
    save_recording(tmp_path / "a.npz", _synthetic(3, intr, t0=0.0))
    cam = ReplayCamera(tmp_path)
    assert [p.name for p in cam.paths] == ["a.npz", "b.npz"]
    t = [cam.read_depth().t for _ in range(5)]
    assert t == pytest.approx([0.0, 0.05, 0.1, 1.0, 1.05])


def test_realtime_pacing_uses_the_clock(tmp_path: Path) -> None:
    intr = CameraIntrinsics().scaled(0.125)
    path = save_recording(tmp_path / "r.npz", _synthetic(3, intr, t0=0.0))
    now = [0.0]
    slept: list[float] = []

    def sleep(s: float) -> None:
        slept.append(s)
        now[0] += s

    cam = ReplayCamera(path, realtime=True, clock=lambda: now[0], sleep=sleep)
    for _ in range(3):
        cam.read_depth()
    assert slept == pytest.approx([0.05, 0.05])
