"""Rerun recordings: a short simulated run written to .rrd and read back with Rerun's reader.

Skips where rerun-sdk (extra ``[viewer]``) is not installed.
"""

from __future__ import annotations

import dataclasses
import threading
from pathlib import Path
from typing import Any

import numpy as np
import pinocchio as pin
import pytest

from geoservo.camera_model import CameraIntrinsics
from geoservo.lie import SE3
from geoservo.recording.urdf_visuals import _rpy_matrix, read_link_visuals
from geoservo.robot.model import default_urdf_path


def test_urdf_rpy_matches_pinocchio() -> None:
    rng = np.random.default_rng(3)
    for rpy in rng.uniform(-np.pi, np.pi, size=(20, 3)):
        np.testing.assert_allclose(_rpy_matrix(rpy), pin.rpy.rpyToMatrix(*rpy), atol=1e-12)


def test_shipped_urdf_visuals_are_the_links_cylinders() -> None:
    import xml.etree.ElementTree as ET

    visuals = read_link_visuals(default_urdf_path())
    root = ET.parse(default_urdf_path()).getroot()
    cylinders = root.findall("./link/visual/geometry/cylinder")
    assert len(visuals) == len(cylinders) > 0
    assert {v.shape for v in visuals} == {"cylinder"}
    assert all(v.size[0] > 0 and v.size[1] > 0 for v in visuals)


def test_correspondence_pixels_follow_the_working_grid_rays() -> None:
    from geoservo.recording.rerun_recorder import thinned_correspondences
    from geoservo.transport.image_error import ImageError

    full = CameraIntrinsics()
    working = full.resized(40, 30)
    n = 500
    rng = np.random.default_rng(0)
    src = np.stack([rng.integers(0, 30, n), rng.integers(0, 40, n)], axis=1).astype(float)
    img = src + rng.normal(0, 1.0, (n, 2))
    img[::7] = np.nan
    w = rng.uniform(0, 1, n)
    w[::5] = 0.0
    err = ImageError(SE3.identity(), 0.0, 1, 0.0, True, (np.zeros(1), np.zeros(1)), 1.0, 1.0, 0.0,
                     source_cells=src, image_cells=img, map_weights=w)  # fmt: skip
    origins, vectors = thinned_correspondences(err, working, full, max_arrows=50)
    assert origins.shape == vectors.shape == (50, 2)
    assert np.all(np.isfinite(origins)) and np.all(np.isfinite(vectors))
    # a pixel and its working-grid cell lie on the same camera ray
    kept = np.flatnonzero((w > 0) & np.all(np.isfinite(img), axis=1))
    first = src[kept[0]]
    ray_working = ((first[1] - working.cx) / working.fx, (first[0] - working.cy) / working.fy)
    ray_full = ((origins[0, 0] - full.cx) / full.fx, (origins[0, 1] - full.cy) / full.fy)
    np.testing.assert_allclose(ray_full, ray_working, atol=1e-12)
    # the full-resolution image is 16x the 30 x 40 grid: arrows scale by 16
    np.testing.assert_allclose(vectors[0], 16.0 * (img[kept[0]] - first)[::-1], rtol=1e-12)


rr = pytest.importorskip("rerun", reason="rerun-sdk not installed (extra [viewer])")
pytest.importorskip("datafusion", reason="rerun-sdk[catalog] not installed (extra [viewer])")


def _column(table: Any, entity: str, component: str) -> list[Any]:
    name = f"/{entity}:{component}"
    assert name in table.column_names, f"{name} not in {table.column_names}"
    return [v for v in table.column(name).to_pylist() if v is not None]


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Any]:
    """A 0.5 s hybrid run (the disturbance scenario, pose2) recorded to .rrd."""
    from geoservo.recording.sim_run import run_recorded
    from geoservo.scenario import load_scenario

    scenario = load_scenario("disturbance").with_initial(["pose2"])
    scenario = dataclasses.replace(scenario, run=dataclasses.replace(scenario.run, max_time=0.5))
    path = tmp_path_factory.mktemp("rerun") / "run.rrd"
    result, recorder = run_recorded(scenario, path, depth_every=4)
    assert recorder is not None and recorder.dropped == 0 and recorder.error is None
    return path, result


def test_recording_reads_back_with_one_row_per_camera_frame(recorded: tuple[Path, Any]) -> None:
    from rerun.chunk import RrdReader

    from geoservo.recording.rerun_recorder import SERIES

    path, result = recorded
    run = result.runs[0]
    frames = len(run.rows["t"])
    assert frames >= 10
    store = RrdReader(path).stream().collect()
    table = store.reader(index="frame").to_arrow_table()
    assert sorted(v for v in table.column("frame").to_pylist() if v is not None) == list(range(frames))
    R = run.name
    for key, entity in SERIES.items():
        values = np.asarray(_column(table, f"{R}/series/{entity}", "Scalars:scalars"), dtype=float)
        expected = np.asarray(run.rows[key], dtype=float).reshape(frames, -1)
        assert values.shape == expected.shape, key
        np.testing.assert_allclose(values, expected, rtol=1e-12, err_msg=key)
    # the arm: every link posed every frame; link6 (the flange frame) at the loop's T_base_flange
    for v in read_link_visuals(default_urdf_path()):
        assert len(_column(table, f"{R}/world/arm/{v.link}", "Transform3D:translation")) == frames
    flange = np.asarray(_column(table, f"{R}/world/arm/link6", "Transform3D:translation"))[:, 0]
    T = np.asarray(run.rows["T_base_flange"])
    np.testing.assert_allclose(flange, T[:, :3, 3], atol=1e-6)
    # the camera pose follows the flange through the hand-eye transform
    X = result.scenario.camera.T_flange_cam.matrix
    cam = np.asarray(_column(table, f"{R}/world/camera", "Transform3D:translation"))[:, 0]
    np.testing.assert_allclose(cam, (T @ X)[:, :3, 3], atol=1e-6)
    # depth frames every 4th camera frame; correspondences on every frame the OT solved
    depth = _column(table, f"{R}/world/camera/image/depth", "DepthImage:buffer")
    assert len(depth) == len(range(0, frames, 4))
    solved = int(np.sum(np.asarray(run.rows["ot_iterations"]) > 0))
    assert solved > 0
    arrows = _column(table, f"{R}/world/camera/image/correspondences", "Arrows2D:vectors")
    assert len(arrows) == solved
    assert 0 < max(len(a) for a in arrows) <= 80
    in_use = _column(table, f"{R}/world/target/in_use", "Transform3D:translation")
    assert len(in_use) == frames


def test_recording_holds_the_static_scene(recorded: tuple[Path, Any]) -> None:
    from rerun.chunk import RrdReader

    path, result = recorded
    R = result.runs[0].name
    static = RrdReader(path).stream().collect().reader(index=None).to_arrow_table()
    intr = result.scenario.camera.intrinsics
    res = _column(static, f"{R}/world/camera/image", "Pinhole:resolution")
    assert res == [[[intr.width, intr.height]]]
    taught_depth = _column(static, f"{R}/world/taught_camera/image/depth", "DepthImage:buffer")
    mm = np.asarray(taught_depth[0][0], dtype=np.uint8).view(np.uint16).reshape(intr.shape)
    np.testing.assert_allclose(mm / 1e3, result.teaching.depth, atol=5e-4 + 1e-9)
    taught = np.asarray(_column(static, f"{R}/world/target/taught", "Transform3D:translation"))
    np.testing.assert_allclose(taught[0, 0], result.teaching.T_base_flange.translation, atol=1e-6)
    cylinders = [
        _column(static, f"{R}/world/arm/{v.link}/visual_0", "Cylinders3D:radii")
        for v in read_link_visuals(default_urdf_path())
    ]
    assert all(len(c) == 1 for c in cylinders)


def test_a_slow_logger_drops_frames_instead_of_blocking(tmp_path: Path) -> None:
    from geoservo.recording.rerun_recorder import RerunRecorder
    from geoservo.robot.model import ArmModel
    from geoservo.servo import RunLog

    model = ArmModel.build()
    recorder = RerunRecorder(tmp_path / "slow.rrd", model, CameraIntrinsics(), SE3.identity(), queue_size=2)
    release = threading.Event()
    logged: list[int] = []

    def slow_log(frame: Any) -> None:  # the logging side stalls (e.g. a slow disk)
        release.wait(timeout=30)
        logged.append(frame.k)

    recorder._log = slow_log  # type: ignore[method-assign]
    run = RunLog("r")
    for k in range(10):
        run.append(t=0.01 * k, q=np.zeros(6), T_base_flange=np.eye(4), u=np.zeros(6), geodesic=1.0,
                   position_error=0.1, rotation_error=0.1, H_d=1.0, kinetic=0.0, compute_ms=1.0)  # fmt: skip
        recorder.on_frame(k, run)  # returns at once although the logger is stalled
    assert recorder.dropped >= 10 - 3  # at most one frame in the logger and two queued
    release.set()
    recorder.close()
    assert len(logged) + recorder.dropped == 10
    assert logged == sorted(logged) and logged[0] == 0


def test_view_errors_name_the_problem(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from geoservo.cli import main
    from geoservo.cli_view import recordings_in

    assert main(["view", str(tmp_path / "missing.rrd")]) == 2
    assert "no such file" in capsys.readouterr().err
    assert main(["view", str(tmp_path)]) == 2
    assert "no .rrd recording" in capsys.readouterr().err
    (tmp_path / "b.rrd").write_bytes(b"")
    (tmp_path / "a.rrd").write_bytes(b"")
    (tmp_path / "notes.txt").write_text("x")
    assert [p.name for p in recordings_in(tmp_path)] == ["a.rrd", "b.rrd"]
    assert main(["view", str(tmp_path / "notes.txt")]) == 2
    assert "not a Rerun recording" in capsys.readouterr().err


@pytest.mark.slow
def test_run_and_servo_record_with_the_rerun_flag(tmp_path: Path) -> None:
    """``--rerun FILE`` on both front doors: one series row per camera frame of the run."""
    from rerun.chunk import RrdReader

    from geoservo.cli import main

    paper = Path(__file__).resolve().parents[1] / "src" / "geoservo" / "scenarios" / "paper.toml"
    scenario = tmp_path / "short.toml"
    scenario.write_text(paper.read_text() + "\n[run]\nmax_time = 0.3\n")
    target = tmp_path / "t.npz"
    assert main(["teach", "--scenario", str(scenario), "--out", str(target)]) == 0
    doors = {
        "pose1": ["run", "--scenario", str(scenario), "--pose", "pose1"],
        "servo": ["servo", "--scenario", str(scenario), "--target", str(target)],
    }
    for name, argv in doors.items():
        out, rrd = tmp_path / name, tmp_path / f"{name}.rrd"
        assert main([*argv, "--out", str(out), "--rerun", str(rrd), "--no-figures", "-q"]) == 1  # 0.3 s
        with np.load(out / "trajectories.npz") as traj:
            frames = traj[f"{name}_t"].shape[0]
        table = RrdReader(rrd).stream().collect().reader(index="frame").to_arrow_table()
        values = _column(table, f"{name}/series/position_error", "Scalars:scalars")
        assert len(values) == frames >= 9, name


@pytest.mark.slow
def test_recording_is_off_the_control_path_and_the_bench_pairs_its_frames(tmp_path: Path) -> None:
    """A recorded run is the unrecorded run (every array but the wall-clock timings is
    bit-identical), and ``geoservo bench --rerun``'s row pairs the same frames."""
    from geoservo.recording.overhead import overhead_rows, recording_overhead
    from geoservo.recording.sim_run import run_recorded
    from geoservo.scenario import load_scenario

    timing = ("loop_ms", "read_ms", "compute_ms", "ot_ms")
    scenario = load_scenario("disturbance").with_initial(["pose2"])
    fixed = dataclasses.replace(scenario.controller, image_compute_s=0.008)  # repeatable solves
    run = dataclasses.replace(scenario.run, max_time=0.4)
    short = dataclasses.replace(scenario, run=run, controller=fixed)
    plain, _ = run_recorded(short, None)
    recorded, recorder = run_recorded(short, tmp_path / "r.rrd")
    assert recorder is not None and recorder.dropped == 0
    a, b = plain.runs[0].rows, recorded.runs[0].rows
    assert a.keys() == b.keys()
    for key in a:
        if key not in timing:
            np.testing.assert_array_equal(np.asarray(a[key]), np.asarray(b[key]), err_msg=key)
    samples = recording_overhead(scenario, "pose2", 0.4, 1)
    frames = len(a["compute_ms"]) - 1  # the first frame of each run is left out
    assert len(samples["with"]["compute_ms"]) == len(samples["without"]["compute_ms"]) == frames
    assert samples["dropped"] == 0 and samples["megabytes"] > 0
    (row,) = overhead_rows(scenario, "pose2", 0.4, 1)
    assert row["frames"] == frames and row["dropped"] == 0
    assert row["ratio"] == pytest.approx(row["peer_median_ms"] / row["median_ms"])
    assert 0 < row["median_ms"] <= row["p95_ms"] and 0 < row["peer_median_ms"] <= row["peer_p95_ms"]


def test_bench_rerun_refuses_a_pose_the_scenario_lacks(capsys: pytest.CaptureFixture[str]) -> None:
    from geoservo.cli import main

    assert main(["bench", "--rerun", "--pose", "pose9"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "no pose named ['pose9']" in err
    with pytest.raises(SystemExit) as exc:  # one benchmark family per call
        main(["bench", "--rerun", "--ros"])
    assert exc.value.code == 2
