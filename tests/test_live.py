"""``geoservo teach`` / ``geoservo servo`` on the real simulator, the reference frames and a fake xArm."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from geoservo.cli_live import register
from geoservo.files import load_target
from geoservo.hardware.factory import RealSenseConfig, ReplayConfig, SimCameraConfig, parse_camera
from geoservo.hardware.replay import ReplayCamera
from geoservo.pipeline import Hooks
from geoservo.robot.model import ArmModel, forward_kinematics
from geoservo.servo import RunLog
from geoservo.sim.scene import CameraMount

from .conftest import INITIAL_Q, TARGET_Q
from .hardware.fakes import FakeXArmAPI, fake_factory

TARGET_KEYS = {
    "pose": (4, 4),
    "q_vals": (6, 1),
    "depth_image": (480, 640),
    "depth_m": (480, 640),
    "T_flange_cam": (4, 4),
}
SCALAR_KEYS = ("fx", "fy", "cx", "cy", "width", "height", "depth_scale", "timestamp")


def cli(*argv: str | Path, hooks: Hooks | None = None) -> int:
    p = argparse.ArgumentParser(prog="geoservo")
    sub = p.add_subparsers(dest="command", required=True)
    register(sub)
    args = p.parse_args([str(a) for a in argv])
    return int(args.func(args, hooks=hooks))


def qargs(q: np.ndarray) -> list[str]:
    return [repr(float(x)) for x in q]


def summary_of(out: Path) -> dict[str, Any]:
    return dict(json.loads((out / "summary.json").read_text()))


@pytest.fixture(scope="module")
def taught(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The paper's target taught in the simulator (default --q)."""
    path = tmp_path_factory.mktemp("teach") / "target.npz"
    assert cli("teach", "--arm", "sim", "--camera", "sim", "--out", path) == 0
    return path


_MODEL = ArmModel.build()
_KIN = _MODEL.create_data()


def model_fk(q: np.ndarray) -> np.ndarray:
    """The controller's kinematics in the fake: the model's (0.5 mm from the recorded poses)."""
    return forward_kinematics(_MODEL, _KIN, q).matrix


def xarm_hooks(**fake: Any) -> tuple[list[FakeXArmAPI], Hooks]:
    fake.setdefault("forward_kinematics", model_fk)
    fake.setdefault("q", tuple(INITIAL_Q["pose1"]))
    made, factory = fake_factory(**fake)
    return made, Hooks(api_factory=factory, xarm_sleep=lambda s: None)


# ----- 1. teach -------------------------------------------------------------------


def test_teach_sim_writes_the_reference_layout(taught: Path) -> None:
    with np.load(taught) as d:
        data = {k: d[k] for k in d.files}
    for key, shape in TARGET_KEYS.items():
        assert data[key].shape == shape, key
    for key in SCALAR_KEYS:
        assert data[key].shape == (), key
    assert data["depth_image"].dtype == np.uint16
    assert data["depth_m"].dtype == np.float32
    assert float(data["depth_scale"]) == 0.001
    assert (int(data["width"]), int(data["height"])) == (640, 480)
    np.testing.assert_allclose(data["q_vals"].ravel(), TARGET_Q, atol=0)
    model = ArmModel.build()
    fk = forward_kinematics(model, model.create_data(), data["q_vals"].ravel()).matrix
    np.testing.assert_allclose(data["pose"], fk, atol=1e-12)
    np.testing.assert_allclose(data["T_flange_cam"], CameraMount().T_flange_cam.matrix)
    # uint16 millimetres, 0 exactly where there is no reading
    dm, di = data["depth_m"].astype(np.float64), data["depth_image"]
    assert np.array_equal(di == 0, dm == 0)
    assert np.all(np.abs(di[dm > 0] - 1e3 * dm[dm > 0]) <= 0.5 + 1e-3)
    assert 0.2 < float(np.median(dm[dm > 0])) < 1.0  # the plate / wall ahead of the camera
    t = load_target(taught)
    np.testing.assert_array_equal(t.pose, data["pose"])
    assert t.intrinsics is not None and t.intrinsics.fx == pytest.approx(float(data["fx"]))


def test_teach_xarm_keeps_invalid_pixels_zero(tmp_path: Path, reference_dir: Path) -> None:
    made, hooks = xarm_hooks()
    out = tmp_path / "t.npz"
    frame = reference_dir / "initial_pose_1.npz"
    cam = f"replay:{frame}"
    rc = cli("teach", "--arm", "xarm", "--ip", "10.0.0.2", "--camera", cam, "--out", out, hooks=hooks)
    assert rc == 0
    api = made[0]
    assert not api.connected and api.velocity == [0.0] * 6
    with np.load(out) as d, np.load(frame) as ref:
        np.testing.assert_allclose(d["q_vals"].ravel(), api.q[:6])
        raw = ref["depth_image"]
        invalid = (raw == 0) | (raw == 65535)
        assert invalid.any() and (~invalid).any()
        assert np.array_equal(d["depth_image"] == 0, invalid)
        assert np.array_equal(d["depth_image"][~invalid], raw[~invalid])


# ----- 2. servo in the simulator: the loop of `geoservo run` ----------------------


@pytest.mark.slow
def test_servo_sim_converges_like_run_experiment(taught: Path, tmp_path: Path, paper_run: Path) -> None:
    out = tmp_path / "out"
    rc = cli(
        "servo", "--arm", "sim", "--camera", "sim", "--target", taught,
        "--start", *qargs(INITIAL_Q["pose1"]), "--out", out, "--no-figures", "-q",
    )  # fmt: skip
    assert rc == 0
    s = summary_of(out)
    (r,) = s["runs"]
    assert r["converged"] and s["converged"]
    assert r["final_position_error_m"] < 1e-3
    assert np.degrees(r["final_rotation_error_rad"]) < 0.1
    assert s["drive"] == "torque" and s["start_q"] == pytest.approx(INITIAL_Q["pose1"].tolist())
    ref = next(run for run in summary_of(paper_run)["runs"] if run["name"] == "pose1")  # geoservo run
    assert ref["converged"] and r["steps"] == ref["steps"]
    assert abs(r["final_position_error_m"] - ref["final_position_error_m"]) < 1e-9
    assert abs(r["final_rotation_error_rad"] - ref["final_rotation_error_rad"]) < 1e-9
    with np.load(out / "trajectories.npz") as traj, np.load(paper_run / "trajectories.npz") as ref_traj:
        assert traj["target_depth"].shape == (480, 640)
        np.testing.assert_allclose(traj["servo_q"][-1], ref_traj["pose1_q"][-1], atol=1e-9)


# ----- 3. replay of the real reference frames -------------------------------------


@pytest.mark.slow
def test_servo_replays_the_reference_frames(reference_dir: Path, tmp_path: Path) -> None:
    frames = ",".join(str(reference_dir / f"initial_pose_{i}.npz") for i in range(1, 5))
    out = tmp_path / "out"
    rc = cli(
        "servo", "--arm", "sim", "--camera", f"replay:{frames}",
        "--target", reference_dir / "target_square_hole.npz", "--max-time", "2", "--out", out, "-q",
    )  # fmt: skip
    s = summary_of(out)
    # the replayed frames do not follow the arm; the pose law cannot reach the taught
    # pose from initial_pose_1's joints in 2 s: exit 1 (not converged), no error
    assert rc == 1 and not s["converged"] and not s["runs"][0]["converged"]
    assert s["error"] is None and not s["interrupted"]
    with np.load(reference_dir / "initial_pose_1.npz") as first:
        assert s["start_q"] == pytest.approx(first["q_vals"].ravel().tolist())
    (r,) = s["runs"]
    assert r["steps"] >= 60  # 2 s at 30 Hz: the four frames looped
    with np.load(out / "trajectories.npz") as traj:
        assert traj["target_depth"].shape == (480, 640)
        assert traj["servo_depth"].shape[1:] == (480, 640)
        assert np.all(traj["target_depth"] >= 0)
        err = traj["servo_position_error"]
        assert err[-1] < 0.2 * err[0]  # the pose law drove the simulated arm towards the target
    figures = list((out / "figures").glob("*.png"))
    assert figures


def test_camera_specs() -> None:
    assert parse_camera("sim") == SimCameraConfig()
    assert isinstance(parse_camera("realsense"), RealSenseConfig)
    spec = parse_camera("replay:a.npz,dir/,b.npz")
    assert isinstance(spec, ReplayConfig) and spec.paths == (Path("a.npz"), Path("dir"), Path("b.npz"))
    assert str(spec) == "replay:a.npz,dir,b.npz"
    for bad in ("replay:", "webcam"):
        with pytest.raises(ValueError, match=r"replay|camera"):
            parse_camera(bad)


# ----- 4. record, then replay the recording ---------------------------------------


def test_record_then_replay(taught: Path, tmp_path: Path) -> None:
    rec = tmp_path / "rec"
    start = INITIAL_Q["pose2"]
    rc = cli(
        "servo", "--target", taught, "--start", *qargs(start), "--max-time", "0.3",
        "--record", rec, "--out", tmp_path / "a", "--no-figures", "-q",
    )  # fmt: skip
    assert rc == 1  # not converged in 0.3 s
    steps = summary_of(tmp_path / "a")["runs"][0]["steps"]
    files = sorted(rec.glob("recording_*.npz"))
    assert files
    cam = ReplayCamera(rec)
    assert len(cam) == steps
    q0 = cam.first_q()
    assert q0 is not None
    np.testing.assert_allclose(q0, start, atol=1e-12)
    first = cam.read_depth()
    assert first.depth.shape == (480, 640) and np.any(first.depth > 0)
    # the recording replays; the simulated arm starts at its first recorded q
    rc = cli(
        "servo", "--camera", f"replay:{rec}", "--target", taught, "--max-time", "0.2",
        "--out", tmp_path / "b", "--no-figures", "-q",
    )  # fmt: skip
    assert rc == 1
    s = summary_of(tmp_path / "b")
    assert s["error"] is None and s["start_q"] == pytest.approx(start.tolist())
    # recording into a folder that already holds npz files is refused before anything moves
    assert cli("servo", "--target", taught, "--record", rec, "--out", tmp_path / "c", "-q") == 2


# ----- 5. fake xArm: dry run, NaN, Ctrl-C -----------------------------------------


def xarm_servo(taught: Path, out: Path, hooks: Hooks, *extra: str) -> int:
    """``geoservo servo`` on the fake xArm in real time. The loop watchdog is widened to
    1 s here: inside the full suite the real-time loop stalled past 5 periods once
    (81-130 ms in a CI run; not when these tests run alone), and these tests check other
    faults; the watchdog itself is tested on a virtual clock in tests/test_live_faults.py."""
    return cli(
        "servo", "--arm", "xarm", "--ip", "10.0.0.2", "--camera", f"replay:{taught}",
        "--target", taught, "--out", out, "--no-figures", "-q", "--watchdog-periods", "100",
        *extra, hooks=hooks,
    )  # fmt: skip


def sent_speeds(api: FakeXArmAPI) -> list[list[float]]:
    return [list(c.args[0]) for c in api.velocity_calls()]


def test_dry_run_sends_no_motion(taught: Path, tmp_path: Path) -> None:
    made, hooks = xarm_hooks()
    rc = xarm_servo(taught, tmp_path / "out", hooks, "--dry-run", "--max-time", "0.3")
    assert rc == 1  # the arm does not move, so it cannot converge
    (api,) = made
    assert "get_joint_states" in api.names() and "set_mode" not in api.names()
    assert sent_speeds(api) == []  # a dry run sends nothing, not even a stop
    assert api.velocity == [0.0] * 6 and not api.connected
    s = summary_of(tmp_path / "out")
    assert s["dry_run"] and s["drive"] == "velocity" and s["error"] is None
    assert s["safety"]["loop_timeout_ms"] == pytest.approx(1000.0)  # --watchdog-periods 100 reached it
    assert s["runs"][0]["steps"] >= 5


def _break_at(k0: int, action: Any) -> tuple[list[FakeXArmAPI], Hooks]:
    made, base = xarm_hooks()

    def on_frame(k: int, run: RunLog) -> None:
        if k == k0:
            action(made[0])

    return made, Hooks(api_factory=base.api_factory, xarm_sleep=base.xarm_sleep, on_frame=on_frame)


def test_nan_joint_state_stops_and_disconnects(taught: Path, tmp_path: Path, capsys: Any) -> None:
    def poison(api: FakeXArmAPI) -> None:
        api.q[0] = float("nan")

    made, hooks = _break_at(3, poison)
    rc = xarm_servo(taught, tmp_path / "out", hooks, "--max-time", "5")
    assert rc == 1
    (api,) = made
    assert any(any(v != 0.0 for v in s) for s in sent_speeds(api))  # it was moving
    assert sent_speeds(api)[-1] == [0.0] * 6
    assert api.velocity == [0.0] * 6 and not api.connected
    s = summary_of(tmp_path / "out")
    assert "non-finite" in s["error"] and s["runs"][0]["steps"] == 4
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("geoservo: error: XArmError")


def test_ctrl_c_stops_and_disconnects(taught: Path, tmp_path: Path) -> None:
    def interrupt(api: FakeXArmAPI) -> None:
        raise KeyboardInterrupt

    made, hooks = _break_at(3, interrupt)
    rc = xarm_servo(taught, tmp_path / "out", hooks, "--max-time", "5")
    assert rc == 130
    (api,) = made
    assert any(any(v != 0.0 for v in s) for s in sent_speeds(api))
    assert api.velocity == [0.0] * 6 and not api.connected
    s = summary_of(tmp_path / "out")
    assert s["interrupted"] and not s["converged"]
    assert (tmp_path / "out" / "trajectories.npz").is_file()


# ----- 6. one-line errors, exit 2 -------------------------------------------------


def one_line_error(capsys: Any) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert err[0].startswith("geoservo: error: ")
    return err[0]


def test_servo_carries_the_image_modes(taught: Path, tmp_path: Path) -> None:
    """hybrid through the same live loop: the image-term arrays are recorded."""
    code = cli(
        "servo",
        "--target",
        taught,
        "--mode",
        "hybrid",
        "--max-time",
        "0.5",
        "--out",
        tmp_path,
        "--no-figures",
        "-q",
    )
    # 0.5 s (16 frames) from pose1, ~19 cm from the target: not converged, exit 1
    assert code == 1 and not summary_of(tmp_path)["converged"]
    traj = np.load(tmp_path / "trajectories.npz")
    for key in ("u_DC", "ot_ms", "ot_iterations", "ot_marginal_error", "image_error"):
        assert f"servo_{key}" in traj.files
        assert traj[f"servo_{key}"].shape[0] == traj["servo_t"].shape[0] == 16
    assert traj["servo_ot_ms"].max() > 0
    err = traj["servo_position_error"]
    assert err[-1] < err[0]  # hybrid starts in the pose law: it moved towards the target


def test_missing_xarm_extra(taught: Path, tmp_path: Path, capsys: Any, monkeypatch: Any) -> None:
    monkeypatch.setitem(sys.modules, "xarm", None)
    monkeypatch.setitem(sys.modules, "xarm.wrapper", None)
    args = ("--arm", "xarm", "--ip", "10.0.0.2", "--camera", f"replay:{taught}")
    assert cli("servo", *args, "--target", taught, "--out", tmp_path, "-q") == 2
    assert "'xarm' extra" in one_line_error(capsys)


def test_missing_realsense_extra(tmp_path: Path, capsys: Any, monkeypatch: Any) -> None:
    monkeypatch.setitem(sys.modules, "pyrealsense2", None)
    assert cli("teach", "--camera", "realsense", "--out", tmp_path / "t.npz") == 2
    assert "'realsense' extra" in one_line_error(capsys)
    assert not (tmp_path / "t.npz").exists()


def test_bad_target_files(taught: Path, tmp_path: Path, capsys: Any) -> None:
    missing = tmp_path / "nope.npz"
    assert cli("servo", "--target", missing, "--out", tmp_path / "o", "-q") == 2
    assert str(missing) in one_line_error(capsys)
    with np.load(taught) as d:
        data = {k: d[k] for k in d.files}
    no_pose = tmp_path / "no_pose.npz"
    np.savez(no_pose, **{k: v for k, v in data.items() if k != "pose"})
    assert cli("servo", "--target", no_pose, "--out", tmp_path / "o", "-q") == 2
    line = one_line_error(capsys)
    assert str(no_pose) in line and "'pose'" in line
    no_q = tmp_path / "no_q.npz"
    np.savez(no_q, **{k: v for k, v in data.items() if k != "q_vals"})
    assert cli("servo", "--target", no_q, "--out", tmp_path / "o", "-q") == 2
    assert "'q_vals'" in one_line_error(capsys)
    not_npz = tmp_path / "junk.npz"
    not_npz.write_text("not an archive")
    assert cli("servo", "--target", not_npz, "--out", tmp_path / "o", "-q") == 2
    assert str(not_npz) in one_line_error(capsys)


def test_bad_option_combinations(taught: Path, tmp_path: Path, capsys: Any) -> None:
    _, hooks = xarm_hooks()
    base = ("servo", "--target", taught, "--out", tmp_path, "-q")
    teach = ("teach", "--out", tmp_path / "t.npz", "--arm", "xarm", "--camera", "sim", "--ip", "1.2.3.4")
    assert cli(*teach, hooks=hooks) == 2
    assert "--camera sim" in one_line_error(capsys)
    cam = f"replay:{taught}"
    assert cli(*base, "--arm", "xarm", "--camera", cam, hooks=hooks) == 2
    assert "--ip" in one_line_error(capsys)
    xarm = ("--arm", "xarm", "--camera", cam, "--ip", "1.2.3.4")
    assert cli(*base, *xarm, "--drive", "torque", hooks=hooks) == 2
    assert "velocity" in one_line_error(capsys)
    assert cli(*base, "--start", "9", "0", "0", "0", "0", "0") == 2
    assert "--start" in one_line_error(capsys)


def test_teach_realsense_discards_warmup_frames(tmp_path: Path) -> None:
    from .hardware.fakes import FakeFrame, make_fake_rs

    frames = [FakeFrame(np.full((480, 640), 400 + k, dtype=np.uint16), 33.3 * k, k) for k in range(40)]
    frames[-1].data[:10] = 0  # the kept frame: 10 rows without a reading
    rs, state = make_fake_rs(frames[-31:])
    made, base = xarm_hooks()
    hooks = Hooks(api_factory=base.api_factory, xarm_sleep=base.xarm_sleep, rs_module=rs)
    out = tmp_path / "t.npz"
    assert (
        cli("teach", "--arm", "xarm", "--ip", "10.0.0.2", "--camera", "realsense", "--out", out, hooks=hooks)
        == 0
    )
    assert state.started == state.stopped == 1 and not state.frames  # 30 discarded, 1 kept
    assert not made[0].connected
    with np.load(out) as d:
        assert float(d["fx"]) == pytest.approx(383.2) and float(d["cy"]) == pytest.approx(238.4)
        assert d["depth_image"][0, 0] == 0 and d["depth_image"][200, 300] == 439
        assert d["depth_m"][200, 300] == pytest.approx(0.439)
