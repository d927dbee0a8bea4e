"""Fault injection through the real ``geoservo servo`` path, on the SDK-like fakes.

Every test runs the CLI entry (the same function ``geoservo servo`` calls) on
a fake xArm whose controller integrates the commanded tool twist on a virtual
clock (the loop's pacer), and checks three things:

1. the arm ends stopped: the last velocity command is zero, or an emergency
   stop was issued, or (a dead link: no stop can be sent) the run ended only
   once the controller's ``duration`` had run out (every command carried it);
2. the reported error names the real cause (stderr line and summary.json);
3. nothing is half-written: summary.json parses, trajectories.npz (if any)
   loads, no temporary file is left in the output folder.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import geoservo.live as live
from geoservo.cli_live import register
from geoservo.control.servo_law import Command
from geoservo.pipeline import Hooks
from geoservo.robot.model import ArmModel, body_jacobian, forward_kinematics
from geoservo.servo import RunLog

from .conftest import INITIAL_Q
from .hardware.fakes import READ_ONLY, FakeFrame, FakeXArmAPI, fake_factory, make_fake_rs

MODEL = ArmModel.build()
_KIN = MODEL.create_data()
ZERO = [0.0] * 6


def model_fk(q: np.ndarray) -> np.ndarray:
    return forward_kinematics(MODEL, _KIN, q).matrix


def model_jacobian(q: np.ndarray) -> np.ndarray:
    return body_jacobian(MODEL, _KIN, q)


class VirtualPacer:
    """The loop's clock: ``wait`` advances time instead of sleeping.

    It holds a period like :class:`geoservo.servo.RealTimePacer`: time spent in
    the step (the fake's request latency, :meth:`advance`) counts against it,
    and a step that overran starts the next one at once.
    """

    def __init__(self) -> None:
        self.t = 1000.0
        self._next: float | None = None
        self.overruns = 0
        self.waits: list[float] = []

    def now(self) -> float:
        return self.t

    def advance(self, dt: float) -> None:
        self.t += dt

    def wait(self, duration: float) -> None:
        self.waits.append(self.t)
        self._next = self.t + duration if self._next is None else self._next + duration
        if self._next > self.t:
            self.t = self._next
        else:
            self.overruns += 1
            self._next = self.t


def cli(*argv: str | Path, hooks: Hooks | None = None) -> int:
    p = argparse.ArgumentParser(prog="geoservo")
    sub = p.add_subparsers(dest="command", required=True)
    register(sub)
    args = p.parse_args([str(a) for a in argv])
    return int(args.func(args, hooks=hooks))


@pytest.fixture(autouse=True)
def state_dir(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """Where the backend keeps the controller's original settings: per test."""
    path = tmp_path / "state"
    monkeypatch.setenv("GEOSERVO_STATE_DIR", str(path))
    return path


@pytest.fixture(scope="module")
def taught(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("teach") / "target.npz"
    assert cli("teach", "--arm", "sim", "--camera", "sim", "--out", path) == 0
    return path


class Rig:
    """A fake xArm (and optionally a fake RealSense) on one virtual clock."""

    def __init__(self, on_frame: Any = None, rs: Any = None, **fake: Any) -> None:
        self.pacer = VirtualPacer()
        fake.setdefault("q", tuple(INITIAL_Q["pose1"]))
        fake.setdefault("forward_kinematics", model_fk)
        fake.setdefault("jacobian", model_jacobian)
        fake.setdefault("joint_limits", (MODEL.lower_limits, MODEL.upper_limits))
        self.made, factory = fake_factory(clock=self.pacer.now, advance=self.pacer.advance, **fake)
        rig = self

        def frame_hook(k: int, run: RunLog) -> None:
            if on_frame is not None:
                on_frame(k, rig)

        self.hooks = Hooks(
            api_factory=factory,
            xarm_sleep=self.pacer.advance,  # the settle pauses and report waits take virtual time
            on_frame=frame_hook,
            pacer=self.pacer,
            rs_module=rs,
        )

    @property
    def api(self) -> FakeXArmAPI:
        return self.made[0]

    def servo(self, target: Path, out: Path, *extra: str, camera: str | None = None) -> int:
        cam = camera if camera is not None else f"replay:{target}"
        return cli(
            "servo", "--arm", "xarm", "--ip", "10.0.0.2", "--camera", cam, "--target", target,
            "--out", out, "--no-figures", "-q", *extra, hooks=self.hooks,
        )  # fmt: skip


def sent(api: FakeXArmAPI) -> list[list[float]]:
    return [list(c.args[0]) for c in api.velocity_calls()]


def moved(api: FakeXArmAPI) -> bool:
    return any(any(v != 0.0 for v in s) for s in sent(api))


def assert_stopped(api: FakeXArmAPI, by_duration: bool = False) -> None:
    """The last velocity command is zero, or an emergency stop was issued.

    ``by_duration``: no stop could be sent (a dead link); the controller's own
    auto-stop ran out before geoservo returned (the arm was at rest then).
    """
    if by_duration:
        assert api.velocity_at(api.clock()) == ZERO, "geoservo returned while the arm still moved"
    else:
        estopped = "emergency_stop" in api.names()
        last_zero = bool(sent(api)) and sent(api)[-1] == ZERO
        assert last_zero or estopped, "the arm was left without a stop"
    # the controller also stops by itself: every command carried duration (0.5 s)
    assert all(c.kwargs["duration"] == pytest.approx(0.5) for c in api.velocity_calls())
    assert api.velocity_at(api.clock() + 0.5 + 1e-6) == ZERO and not api.connected


def assert_whole(out: Path) -> dict[str, Any]:
    """summary.json parses, trajectories.npz loads, no temporary file is left."""
    summary = dict(json.loads((out / "summary.json").read_text()))
    if (out / "trajectories.npz").exists():
        with np.load(out / "trajectories.npz") as traj:
            assert all(traj[k].size >= 0 for k in traj.files)
    leftovers = [p.name for p in out.rglob("*") if p.name.startswith(".") or p.suffix == ".tmp"]
    assert leftovers == []
    return summary


def error_line(capsys: Any) -> str:
    lines = [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("geoservo:")]
    assert len(lines) == 1, lines
    return lines[0]


# ----- faults mid-run ------------------------------------------------------------


def test_link_dies_mid_run(taught: Path, tmp_path: Path, capsys: Any) -> None:
    rig = Rig(on_frame=lambda k, r: r.api.kill_link() if k == 3 else None)
    assert rig.servo(taught, tmp_path, "--max-time", "5") == 1
    api = rig.api
    assert moved(api)
    # nothing can be sent on a closed link (the SDK's emergency_stop would only spin 3 s): duration stops it
    assert_stopped(api, by_duration=True)
    assert "emergency_stop" not in api.names()
    s = assert_whole(tmp_path)
    assert "link to the control box was lost" in s["error"]
    assert "stops the arm by itself 0.50 s after the last velocity command" in s["error"]
    assert "link to the control box was lost" in error_line(capsys)
    assert s["runs"][0]["steps"] == 4


def test_a_call_that_blocks_2_s_is_a_dead_link(taught: Path, tmp_path: Path, capsys: Any) -> None:
    def hang(k: int, r: Rig) -> None:
        if k == 3:
            r.api.block["get_joint_states"] = 2.0  # the next read hangs for 2 s

    rig = Rig(on_frame=hang)
    try:
        rc = rig.servo(taught, tmp_path, "--max-time", "5", "--call-timeout", "0.05")
    finally:
        rig.api.release_blocked()
    assert rc == 1
    api = rig.api
    assert moved(api)
    # the stop would queue behind the hung read on the SDK's one command lock: nothing more is sent
    hung = max(i for i, c in enumerate(api.calls) if c.name == "get_joint_states")
    assert {c.name for c in api.calls[hung + 1 :]} <= READ_ONLY
    assert_stopped(api, by_duration=True)
    s = assert_whole(tmp_path)
    assert "get_joint_states" in s["error"] and "no answer within 0.05 s" in s["error"]
    assert "the controller stops the arm by itself 0.50 s after the last velocity command" in s["error"]
    assert "get_joint_states" in error_line(capsys)


def test_collision_mid_run_keeps_the_collision_as_the_cause(
    taught: Path, tmp_path: Path, capsys: Any
) -> None:
    rig = Rig(on_frame=lambda k, r: r.api.collide() if k == 3 else None)
    assert rig.servo(taught, tmp_path, "--max-time", "5") == 1
    api = rig.api
    assert moved(api)
    assert_stopped(api)
    assert api.names().count("emergency_stop") >= 1 and api.state == 4
    s = assert_whole(tmp_path)
    assert "error_code=31" in s["error"] and "collision" in s["error"]
    line = error_line(capsys)
    assert "collision" in line and "may be moving" not in line
    # the stop's own failure (state 4) is beside the cause, never in its place
    assert "vc_set_cartesian_velocity(zero)" not in s["error"]
    # the controller's settings are not rewritten after a fault
    assert api.names().count("set_reduced_mode") == 1


def test_report_stream_lost_mid_run(taught: Path, tmp_path: Path, capsys: Any) -> None:
    """The report socket dies (``reported: False``): blind to collisions, the run ends; the stop goes out."""
    rig = Rig(on_frame=lambda k, r: r.api.lose_reports() if k == 3 else None)
    assert rig.servo(taught, tmp_path, "--max-time", "5") == 1
    assert moved(rig.api) and sent(rig.api)[-1] == ZERO
    assert_stopped(rig.api)
    s = assert_whole(tmp_path)
    assert "report stream lost" in s["error"] and "report stream lost" in error_line(capsys)
    assert s["runs"][0]["steps"] == 4


def test_someone_switches_to_teach_mode_mid_run(taught: Path, tmp_path: Path, capsys: Any) -> None:
    rig = Rig(on_frame=lambda k, r: r.api.switch_mode(2) if k == 3 else None)
    assert rig.servo(taught, tmp_path, "--max-time", "5") == 1
    s = assert_whole(tmp_path)
    assert "mode 2 (joint teaching mode)" in s["error"] and "mode 2" in error_line(capsys)
    # whoever switched it has the arm: geoservo leaves the controller alone (no restore)
    assert rig.api.names().count("set_reduced_mode") == 1 and rig.api.true_settings()["mode"] == 2


def test_collision_reported_by_the_callback(taught: Path, tmp_path: Path) -> None:
    """The report thread's error callback ends the run even before a move command fails."""

    def collide_quietly(k: int, r: Rig) -> None:
        if k == 3:
            r.api._true_error = 31  # the controller's error, reported at the next 5 Hz tick
            r.api.fail["vc_set_cartesian_velocity"] = 0  # (moves would still be accepted)

    rig = Rig(on_frame=collide_quietly)
    assert rig.servo(taught, tmp_path, "--max-time", "5") == 1
    s = assert_whole(tmp_path)
    assert "the controller reported error C31 (collision caused abnormal current)" in s["error"]
    assert "emergency_stop" in rig.api.names()
    # reported within one report period (0.2 s) of the fault, at 30 camera frames/s
    assert s["runs"][0]["steps"] <= 4 + 7


def test_nan_from_the_law(taught: Path, tmp_path: Path, monkeypatch: Any, capsys: Any) -> None:
    import geoservo.pipeline as pipeline

    real_build = pipeline.build_law

    class PoisonedLaw:
        """The real law, whose twist turns NaN after 40 steps."""

        def __init__(self, law: Any) -> None:
            self._law = law
            self.n = 0

        def __getattr__(self, name: str) -> Any:
            return getattr(self._law, name)

        def step(self, *args: Any, **kwargs: Any) -> Any:
            cmd, st = self._law.step(*args, **kwargs)
            self.n += 1
            if self.n > 40:
                cmd = Command(**{**cmd.__dict__, "twist": np.full(6, np.nan)})
            return cmd, st

    def poisoned_build(scenario: Any, model: Any) -> Any:
        return PoisonedLaw(real_build(scenario, model))

    monkeypatch.setattr(pipeline, "build_law", poisoned_build)
    rig = Rig()
    assert rig.servo(taught, tmp_path, "--max-time", "5") == 1
    api = rig.api
    assert moved(api) and sent(api)[-1] == ZERO
    assert all(np.all(np.isfinite(v)) for v in sent(api)), "NaN reached the arm"
    assert_stopped(api)
    s = assert_whole(tmp_path)
    assert s["error"].startswith("UnsafeCommandError") and "non-finite" in s["error"]
    assert "UnsafeCommandError" in error_line(capsys)


def test_ctrl_c(taught: Path, tmp_path: Path, capsys: Any) -> None:
    def interrupt(k: int, r: Rig) -> None:
        if k == 3:
            raise KeyboardInterrupt

    rig = Rig(on_frame=interrupt)
    assert rig.servo(taught, tmp_path, "--max-time", "5") == 130
    assert moved(rig.api) and sent(rig.api)[-1] == ZERO
    assert_stopped(rig.api)
    s = assert_whole(tmp_path)
    assert s["interrupted"] and s["signal"] == "SIGINT" and s["error"] is None
    assert "SIGINT" in error_line(capsys)


def test_sigterm(taught: Path, tmp_path: Path, capsys: Any) -> None:
    def terminate(k: int, r: Rig) -> None:
        if k == 3:
            os.kill(os.getpid(), signal.SIGTERM)

    previous = signal.getsignal(signal.SIGTERM)
    rig = Rig(on_frame=terminate)
    assert rig.servo(taught, tmp_path, "--max-time", "5") == 143
    assert signal.getsignal(signal.SIGTERM) is previous, "the SIGTERM handler was not restored"
    assert moved(rig.api) and sent(rig.api)[-1] == ZERO
    assert_stopped(rig.api)
    s = assert_whole(tmp_path)
    assert s["interrupted"] and s["signal"] == "SIGTERM"
    assert "SIGTERM" in error_line(capsys)


# ----- the camera ----------------------------------------------------------------


def _frames(n: int) -> list[FakeFrame]:
    data = np.full((480, 640), 500, dtype=np.uint16)
    return [FakeFrame(data, 33.3 * k, k) for k in range(n)]


def test_camera_stops_delivering(taught: Path, tmp_path: Path, capsys: Any) -> None:
    holder: dict[str, VirtualPacer] = {}
    rs, state = make_fake_rs(_frames(6), sleep=lambda s: holder["pacer"].wait(s))
    rig = Rig(rs=rs)
    holder["pacer"] = rig.pacer
    assert rig.servo(taught, tmp_path, "--max-time", "5", camera="realsense") == 1
    assert moved(rig.api) and sent(rig.api)[-1] == ZERO
    assert_stopped(rig.api)
    assert state.wait_timeouts[-1] == 250  # waits no longer than the depth watchdog
    assert state.stopped == 1
    s = assert_whole(tmp_path)
    assert s["error"].startswith("TimeoutError") and "no RealSense frame within 250 ms" in s["error"]
    assert "no RealSense frame" in error_line(capsys)


def test_camera_frames_stale(taught: Path, tmp_path: Path, capsys: Any) -> None:
    rs, _ = make_fake_rs(_frames(6), repeat_last=True)
    rig = Rig(rs=rs)
    assert rig.servo(taught, tmp_path, "--max-time", "5", camera="realsense") == 1
    assert moved(rig.api) and sent(rig.api)[-1] == ZERO
    assert_stopped(rig.api)
    s = assert_whole(tmp_path)
    assert "depth watchdog tripped" in s["error"] and "limit 250 ms" in s["error"]
    assert "WatchdogTripped" in error_line(capsys)
    # frame 5 was the last new one: tripped 250 ms (about 8 frames at 30 Hz) later
    assert 6 + 6 <= s["runs"][0]["steps"] <= 6 + 9


# ----- limits --------------------------------------------------------------------


@pytest.mark.slow
def test_workspace_box_is_never_left(taught: Path, tmp_path: Path) -> None:
    """The target (flange at z = 39 mm) is below a box floor at z = 0.32 m: the arm holds above it."""
    rig = Rig()
    box = ("-0.6", "-0.6", "0.32", "0.6", "0.6", "0.75")
    assert rig.servo(taught, tmp_path, "--max-time", "4", "--workspace", *box) == 1
    api = rig.api
    assert moved(api) and sent(api)[-1] == ZERO
    assert_stopped(api)
    s = assert_whole(tmp_path)
    assert s["error"] is None and not s["converged"]
    assert s["limits_hit"].get("workspace", 0) > 0
    assert "workspace" in s["last_limit_reason"]
    with np.load(tmp_path / "trajectories.npz") as traj:
        T = traj["servo_T_base_flange"]
    cam = np.einsum("kij,j->ki", T[:, :3, :3], np.array([0.0, 0.0, 0.02])) + T[:, :3, 3]
    assert T[0, 2, 3] > 0.335 and T[:, 2, 3].min() >= 0.32 and cam[:, 2].min() >= 0.32
    assert T[-1, 2, 3] < 0.332, "it did move down towards the floor"


@pytest.mark.slow
def test_joint_limit_approached_slows_before_c23(tmp_path: Path) -> None:
    """A target 0.022 rad inside joint 3's limit: the arm stops 0.05 rad short; C23 is never raised."""
    q_target = INITIAL_Q["pose1"].copy()
    q_target[1], q_target[2] = -0.6, 0.17  # joint 3's upper limit is 0.192 rad
    q_start = q_target.copy()
    q_start[2] = -0.3
    target = tmp_path / "target.npz"
    assert cli("teach", "--arm", "sim", "--q", *map(repr, q_target.tolist()), "--out", target) == 0
    rig = Rig(q=tuple(q_start))
    out = tmp_path / "out"
    assert rig.servo(target, out, "--max-time", "6") == 1
    api = rig.api
    assert_stopped(api)
    s = assert_whole(out)
    assert s["error"] is None and api._true_error == 0, "the controller raised C23"
    assert s["limits_hit"].get("joint_limit", 0) > 0
    with np.load(out / "trajectories.npz") as traj:
        q3 = traj["servo_q"][:, 2]
    hi = MODEL.upper_limits[2]
    assert q3.max() <= hi - 0.05 + 2e-3 and q3.max() > hi - 0.1  # held at the margin


# ----- start-up refusals -----------------------------------------------------------


def test_firmware_too_old_is_refused(taught: Path, tmp_path: Path, capsys: Any) -> None:
    rig = Rig(version=(1, 7, 2))
    assert rig.servo(taught, tmp_path) == 1
    api = rig.api
    assert api.velocity_calls() == [] and set(api.names()) <= READ_ONLY
    s = assert_whole(tmp_path)
    assert "firmware 1.7.2 is too old" in s["error"] and s["runs"] == []
    line = error_line(capsys)
    assert "firmware 1.7.2" in line and "(nothing was moved)" in line


def test_error_present_at_start(taught: Path, tmp_path: Path, capsys: Any) -> None:
    rig = Rig(error_code=22)
    assert rig.servo(taught, tmp_path / "a") == 1
    assert rig.api.velocity_calls() == [] and set(rig.api.names()) <= READ_ONLY
    s = assert_whole(tmp_path / "a")
    assert "reports error C22 (self-collision error)" in s["error"] and "--clear-errors" in s["error"]
    assert "C22" in error_line(capsys)
    # with --clear-errors it clears and runs
    rig = Rig(error_code=22)
    assert rig.servo(taught, tmp_path / "b", "--clear-errors", "--max-time", "0.3") == 1
    names = rig.api.names()
    assert names.index("clean_error") < names.index("motion_enable") and moved(rig.api)
    assert assert_whole(tmp_path / "b")["error"] is None


def test_model_and_controller_disagree_is_refused(taught: Path, tmp_path: Path) -> None:
    rig = Rig(position_offset_mm=(0.0, 8.0, 0.0))  # the controller's TCP 8 mm off the model's
    assert rig.servo(taught, tmp_path) == 1
    assert not moved(rig.api)  # only the stop on the way out
    s = assert_whole(tmp_path)
    assert "8.0 mm from where the controller reports it" in s["error"]


# ----- dry run, reduced mode, the rate split -------------------------------------------


def test_dry_run_changes_no_state(taught: Path, tmp_path: Path) -> None:
    rig = Rig()
    ref = FakeXArmAPI()  # the state a fresh controller has
    before = (ref.true_settings(), ref.state)
    flags = (
        "--tcp-offset",
        "0",
        "0",
        "0.05",
        "0",
        "0",
        "0",
        "--payload",
        "0.4",
        "--collision-sensitivity",
        "2",
    )
    assert rig.servo(taught, tmp_path, "--dry-run", "--max-time", "0.5", *flags) == 1
    api = rig.api
    assert set(api.names()) <= READ_ONLY, sorted(set(api.names()) - READ_ONLY)
    assert api.velocity_calls() == [] and "emergency_stop" not in api.names()
    assert (api.true_settings(), api.state) == before
    s = assert_whole(tmp_path)
    assert s["dry_run"] and s["error"] is None
    assert s["dry_run_commands"] >= 45  # 100 Hz for 0.5 s, each with its verdict
    assert s["dry_run_limited"] > 0  # the acceleration ramp at least
    with np.load(tmp_path / "trajectories.npz") as traj:  # the stream it would have sent
        twists, verdicts = traj["dry_run_twist"], traj["dry_run_binding"]
    assert twists.shape == (s["dry_run_commands"], 6) and np.all(np.isfinite(twists))
    assert verdicts[0] == "accel" and np.linalg.norm(twists[:, :3], axis=1).max() <= 0.05 + 1e-12


def test_reduced_mode_written_and_restored_around_a_run(taught: Path, tmp_path: Path) -> None:
    before = FakeXArmAPI().reduced
    seen: dict[str, Any] = {}

    def look(k: int, r: Rig) -> None:
        if k == 2:
            seen["during"] = list(r.api.reduced)

    rig2 = Rig(on_frame=look)
    flags = ("--max-speed", "0.03", "--collision-sensitivity", "5")
    assert rig2.servo(taught, tmp_path, "--max-time", "0.3", *flags) == 1
    during = seen["during"]
    assert during[0] is True and during[2] == pytest.approx(30.0 * 1.25)
    assert during[1] == [650, -650, 650, -650, 750, 0]
    lo, hi = MODEL.lower_limits, MODEL.upper_limits
    np.testing.assert_allclose(during[4][:12:2], lo + 0.025)
    np.testing.assert_allclose(during[4][1:12:2], hi - 0.025)
    assert rig2.api.reduced == before
    sens = [c.args[0] for c in rig2.api.calls if c.name == "set_collision_sensitivity"]
    assert sens == [5, 3] and rig2.api.true_settings()["collision_sensitivity"] == 3  # set, then restored
    assert_stopped(rig2.api)


def test_controller_is_read_and_commanded_at_100_hz_while_the_law_runs_at_250(
    taught: Path, tmp_path: Path
) -> None:
    rig = Rig()
    assert rig.servo(taught, tmp_path, "--max-time", "2") == 1
    api = rig.api
    t_cmd = np.array([c.t for c in api.velocity_calls()])
    t_read = np.array([c.t for c in api.calls if c.name == "get_joint_states"])
    span = t_cmd[-2] - t_cmd[0]
    assert (len(t_cmd) - 2) / span == pytest.approx(100.0, rel=0.03)
    assert np.diff(t_cmd[:-3]).min() >= 0.008 - 1e-9  # never two commands within one 250 Hz step
    assert (len(t_read) - 2) / (t_read[-2] - t_read[0]) == pytest.approx(100.0, rel=0.03)
    s = assert_whole(tmp_path)
    assert s["safety"]["servo_rate_hz"] == 250.0 and s["safety"]["command_rate_hz"] == 100.0
    # --command-rate changes it
    rig = Rig()
    assert rig.servo(taught, tmp_path / "b", "--max-time", "1", "--command-rate", "50") == 1
    t_cmd = np.array([c.t for c in rig.api.velocity_calls()])
    assert (len(t_cmd) - 2) / (t_cmd[-2] - t_cmd[0]) == pytest.approx(50.0, rel=0.05)


# ----- settings: scenario < target file < flags; teach is read-only ---------------------


def test_safety_settings_layers_and_teach_is_read_only(taught: Path, tmp_path: Path, capsys: Any) -> None:
    scenario = tmp_path / "s.toml"
    scenario.write_text(
        (Path(live.__file__).parent / "scenarios" / "paper.toml").read_text()
        + "\n[safety]\nlinear_speed_limit = 0.03\npayload_kg = 0.2\ncommand_rate_hz = 50.0\n"
    )
    # teach on the xArm: reads only, stores the tool given on its command line in the target
    rig = Rig()
    target = tmp_path / "t.npz"
    flags = (
        "--tcp-offset",
        "0",
        "0",
        "0.0",
        "0",
        "0",
        "0",
        "--payload",
        "0.35",
        "--payload-com",
        "0",
        "0",
        "0.03",
    )
    rc = cli(
        "teach", "--arm", "xarm", "--ip", "10.0.0.2", "--camera", f"replay:{taught}",
        "--out", target, "--scenario", scenario, *flags, hooks=rig.hooks,
    )  # fmt: skip
    assert rc == 0
    assert set(rig.api.names()) <= READ_ONLY
    with np.load(target) as d:
        assert float(d["safety_payload_kg"]) == 0.35
        np.testing.assert_allclose(d["safety_payload_com"], [0, 0, 0.03])
        assert "safety_linear_speed_limit" not in d.files  # only what was given
    # servo: scenario (0.03 m/s, 50 Hz) < target file (0.35 kg) < flags (--max-speed 0.02)
    rig = Rig(q=tuple(INITIAL_Q["pose2"]))  # taught at pose1, starts at pose2
    out = tmp_path / "out"
    rc = rig.servo(target, out, "--scenario", scenario, "--max-time", "1.0", "--max-speed", "0.02")
    assert rc == 1
    load = next(c for c in rig.api.calls if c.name == "set_tcp_load")
    assert load.args[0] == pytest.approx(0.35) and load.args[1] == pytest.approx([0.0, 0.0, 30.0])
    s = assert_whole(out)
    assert s["safety"]["linear_speed_limit"] == 0.02 and s["safety"]["command_rate_hz"] == 50.0
    speeds = np.array(sent(rig.api))
    assert np.linalg.norm(speeds[:, :3], axis=1).max() <= 20.0 + 1e-9
    tcp_speed = next(c for c in rig.api.calls if c.name == "set_reduced_max_tcp_speed")
    assert tcp_speed.args[0] == pytest.approx(25.0)  # the flag's 20 mm/s, 25 % above on the controller
    # a bad flag value: one line, exit 2, nothing written
    assert rig.servo(target, tmp_path / "bad", "--max-speed", "20") == 2
    assert "looks like mm/s" in error_line(capsys)
    assert not (tmp_path / "bad").exists()


@pytest.mark.parametrize("command_rate", [100.0, 250.0])
def test_the_command_rate_the_controller_sustains(taught: Path, tmp_path: Path, command_rate: float) -> None:
    """The fake's latency model: each blocking request takes 2.5 ms (an assumed LAN round trip).

    A read and a command per controller period: at 250 Hz that is 5 ms of
    requests in a 4 ms period, so neither the commands nor the 250 Hz law
    hold their rate; at 100 Hz it is 5 ms in 10 ms (the link busy half the
    time) and both do, the read and the command in different law steps.
    """
    rig = Rig(latency_s=0.0025)
    out = tmp_path / "out"
    assert rig.servo(taught, out, "--max-time", "1", "--command-rate", str(command_rate)) == 1
    cmds = [c.t for c in rig.api.velocity_calls()][:-2]  # without the two stops at the end
    t0, t1 = cmds[0], cmds[-1]
    command_hz = (len(cmds) - 1) / (t1 - t0)
    law_hz = sum(t0 <= t < t1 for t in rig.pacer.waits) / (t1 - t0)
    requests = sum(t0 <= c.t < t1 for c in rig.api.calls)
    busy = requests * 0.0025 / (t1 - t0)  # fraction of the time the controller link is busy
    print(
        f"command {command_rate:.0f} Hz: got {command_hz:.1f} Hz, law {law_hz:.1f} Hz, busy {busy:.2f}, "
        f"overruns {rig.pacer.overruns}"
    )
    if command_rate == 100.0:
        assert command_hz == pytest.approx(100.0, rel=0.02) and law_hz == pytest.approx(250.0, rel=0.02)
        assert rig.pacer.overruns == 0 and busy == pytest.approx(0.5, rel=0.05)
    else:
        # half the commands are lost and the law misses its period every other step
        assert command_hz < 0.5 * 250.0 and law_hz < 0.9 * 250.0 and rig.pacer.overruns > 100
    assert assert_whole(out)["error"] is None
