"""The xArm fault table through the real SDK: ``geoservo servo --arm xarm`` on the emulated controller.

Every test runs the command line's ``servo`` (the function ``geoservo servo``
calls) with ``--ip 127.0.0.1 --port-offset K`` against
:class:`geoservo.emulator.XArmEmulator`, so the real ``xarm-python-sdk`` is in the
loop: its threads, its command lock, its waits and timeouts, its report
parsing. Time is real (the loop's own real-time pacer). Each test checks

1. that the arm ends stopped, measured in the emulated controller (not in the host);
2. that the error names the true cause (the stderr line and summary.json);
3. what the controller saw: the writes (none in a dry run, no settings write
   after a fault, the settings restored), in the controller's own log.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

pytest.importorskip("xarm", reason="the xarm extra (xarm-python-sdk) is not installed")

from geoservo.cli_live import register
from geoservo.emulator import ControllerSettings, XArmEmulator
from geoservo.emulator.controller import EmulatedController, Write
from geoservo.emulator.protocol import Reg
from geoservo.pipeline import Hooks
from geoservo.servo import RunLog

from ..conftest import INITIAL_Q
from ..emulator.conftest import emulator_process, free_port_offset

pytestmark = pytest.mark.slow


def cli(*argv: str | Path, hooks: Hooks | None = None) -> int:
    p = argparse.ArgumentParser(prog="geoservo")
    sub = p.add_subparsers(dest="command", required=True)
    register(sub)
    args = p.parse_args([str(a) for a in argv])
    return int(args.func(args, hooks=hooks))


@pytest.fixture(scope="module")
def taught(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("teach") / "target.npz"
    assert cli("teach", "--arm", "sim", "--camera", "sim", "--out", path) == 0
    return path


class Rig:
    """An emulated controller and the ``servo`` command pointed at it."""

    def __init__(self, on_frame: Any = None, **settings: Any) -> None:
        settings.setdefault("q", tuple(INITIAL_Q["pose1"]))
        self.emu = XArmEmulator(port_offset=free_port_offset(), settings=ControllerSettings(**settings))
        self.fault_t: float | None = None
        rig = self

        def frame_hook(k: int, run: RunLog) -> None:
            if on_frame is not None:
                on_frame(k, rig)

        self.hooks = Hooks(on_frame=frame_hook)

    @property
    def c(self) -> EmulatedController:
        return self.emu.controller

    def inject(self, kind: str) -> None:
        self.fault_t = self.c.clock()
        self.emu.inject(kind)

    def args(self) -> list[str]:
        return ["--arm", "xarm", "--ip", "127.0.0.1", "--port-offset", str(self.emu.port_offset)]

    def servo(self, target: Path, out: Path, *extra: str, camera: str | None = None) -> int:
        cam = camera if camera is not None else f"replay:{target}"
        with self.emu:
            rc = cli(
                "servo", *self.args(), "--camera", cam, "--target", target, "--out", out,
                "--no-figures", "-q", *extra, hooks=self.hooks,
            )  # fmt: skip
            time.sleep(0.05)
            self.c.tick()
            self.q_end = self.c.q.copy()
            time.sleep(0.6)  # longer than any duration geoservo sends (0.5 s)
            self.c.tick()
            self.q_later = self.c.q.copy()
        return rc

    # what the controller saw
    def writes(self, register: int | None = None) -> list[Write]:
        return [w for w in self.c.writes if register is None or w.register == register]

    def velocity(self) -> list[Write]:
        return self.writes(Reg.VC_SET_CARTV)

    def moved(self) -> bool:
        return self.c.first_motion_t is not None

    def settings_after_fault(self) -> list[Write]:
        assert self.fault_t is not None
        return [w for w in self.c.writes if w.t > self.fault_t and w.is_setting]


def assert_stopped(rig: Rig) -> None:
    """Measured in the controller: no joint moves at the end, nor after every duration ran out."""
    assert not rig.c.moving, "the controller still moves the arm"
    np.testing.assert_allclose(rig.q_later, rig.q_end, atol=1e-9, err_msg="the arm moved after the run")
    durations = {w.duration for w in rig.velocity()}
    assert durations <= {0.5}, durations  # every command carried the controller-side auto-stop (s)


def assert_whole(out: Path) -> dict[str, Any]:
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


def at_frame(k0: int, kind: str) -> Any:
    def hook(k: int, rig: Rig) -> None:
        if k == k0:
            rig.inject(kind)

    return hook


# ----- a clean run --------------------------------------------------------------------


def test_a_run_with_a_tool_and_collision_sensitivity_connects_and_restores(
    taught: Path, tmp_path: Path
) -> None:
    """The connect that failed on the SDK's own waits (0.5 s in set_tcp_offset, set_collision_sensitivity)."""
    rig = Rig(tcp_offset=(0.0, 0.0, 0.0, 0.0, 0.0, 0.0), collision_sensitivity=3)
    tool = ("--tcp-offset", "0", "0", "0.05", "0", "0", "0")
    flags = (*tool, "--collision-sensitivity", "2", "--payload", "0.3")
    assert rig.servo(taught, tmp_path, "--max-time", "1.5", *flags) == 1  # not converged in 1.5 s
    s = assert_whole(tmp_path)
    assert s["error"] is None
    assert rig.moved()
    assert_stopped(rig)
    offsets = [w.values for w in rig.writes(Reg.SET_TCP_OFFSET)]
    assert offsets[0] == pytest.approx((0.0, 0.0, 50.0, 0.0, 0.0, 0.0))
    # restored: the controller ends with the settings it started with
    assert rig.c.tcp_offset == pytest.approx([0.0] * 6)
    assert rig.c.collision_sensitivity == 3 and rig.c.tcp_load == pytest.approx([0.0] * 4)
    assert rig.c.reduced_on == 0


# ----- faults mid-run ------------------------------------------------------------------


@pytest.mark.parametrize(
    ("kind", "cause"),
    [
        ("collision", "C31"),
        ("estop", "C1"),
        ("boundary", "C35"),
    ],
)
def test_a_controller_error_mid_run(taught: Path, tmp_path: Path, capsys: Any, kind: str, cause: str) -> None:
    rig = Rig(on_frame=at_frame(4, kind))
    assert rig.servo(taught, tmp_path, "--max-time", "5") == 1
    assert rig.moved()
    assert_stopped(rig)
    s = assert_whole(tmp_path)
    assert cause in s["error"], s["error"]
    assert cause in error_line(capsys)
    assert rig.settings_after_fault() == [], "settings were written to a faulted controller"


def test_a_pulled_cable(taught: Path, tmp_path: Path, capsys: Any) -> None:
    rig = Rig(on_frame=at_frame(4, "cable"))
    assert rig.servo(taught, tmp_path, "--max-time", "8") == 1
    assert rig.moved()
    assert_stopped(rig)  # by duration alone: nothing reached the controller after the pull
    assert rig.c.writes[-1].t <= (rig.fault_t or 0.0) + 1e-3
    s = assert_whole(tmp_path)
    line = error_line(capsys)
    assert "duration" in s["error"] or "link" in s["error"], s["error"]
    assert "link" in line or "no answer" in line


def test_the_report_stream_lost(taught: Path, tmp_path: Path, capsys: Any) -> None:
    rig = Rig(on_frame=at_frame(4, "report-loss"))
    assert rig.servo(taught, tmp_path, "--max-time", "10") == 1
    assert_stopped(rig)
    s = assert_whole(tmp_path)
    assert "report" in s["error"], s["error"]
    assert "report" in error_line(capsys)


def test_a_command_that_hangs(taught: Path, tmp_path: Path, capsys: Any) -> None:
    rig = Rig(on_frame=at_frame(4, "hang"))
    rig.emu.hang_s = 2.0
    assert rig.servo(taught, tmp_path, "--max-time", "5") == 1
    assert_stopped(rig)
    s = assert_whole(tmp_path)
    assert "no answer" in s["error"] or "code 3" in s["error"], s["error"]
    error_line(capsys)


def test_someone_switches_the_mode(taught: Path, tmp_path: Path, capsys: Any) -> None:
    rig = Rig(on_frame=at_frame(4, "mode-switch"))
    assert rig.servo(taught, tmp_path, "--max-time", "5") == 1
    assert_stopped(rig)
    s = assert_whole(tmp_path)
    assert "mode" in s["error"], s["error"]
    assert "mode" in error_line(capsys)


def test_a_warning_mid_run_does_not_end_it(taught: Path, tmp_path: Path) -> None:
    rig = Rig(on_frame=at_frame(4, "warning"))
    assert rig.servo(taught, tmp_path, "--max-time", "1.5") == 1  # not converged in 1.5 s, no error
    assert_stopped(rig)
    s = assert_whole(tmp_path)
    assert s["error"] is None, s["error"]
    assert len(rig.velocity()) > 100


def test_ctrl_c(taught: Path, tmp_path: Path, capsys: Any) -> None:
    def interrupt(k: int, r: Rig) -> None:
        if k == 4:
            raise KeyboardInterrupt

    rig = Rig(on_frame=interrupt)
    assert rig.servo(taught, tmp_path, "--max-time", "5") == 130
    assert rig.moved()
    assert_stopped(rig)
    assert rig.velocity()[-1].speeds == pytest.approx((0.0,) * 6)  # the last command is a stop
    s = assert_whole(tmp_path)
    assert s["interrupted"] and s["signal"] == "SIGINT"
    assert "SIGINT" in error_line(capsys)


def test_sigterm(taught: Path, tmp_path: Path, capsys: Any) -> None:
    def terminate(k: int, r: Rig) -> None:
        if k == 4:
            os.kill(os.getpid(), signal.SIGTERM)

    rig = Rig(on_frame=terminate)
    assert rig.servo(taught, tmp_path, "--max-time", "5") == 143
    assert_stopped(rig)
    assert rig.velocity()[-1].speeds == pytest.approx((0.0,) * 6)
    assert "SIGTERM" in error_line(capsys)


# ----- start-up refusals ----------------------------------------------------------------


def test_firmware_too_old_is_refused(taught: Path, tmp_path: Path, capsys: Any) -> None:
    rig = Rig(firmware=(1, 7, 2))
    assert rig.servo(taught, tmp_path) == 1
    assert rig.writes() == []
    assert "firmware 1.7.2 is too old" in assert_whole(tmp_path)["error"]
    assert "(nothing was moved)" in error_line(capsys)


def test_an_error_present_at_start(taught: Path, tmp_path: Path, capsys: Any) -> None:
    rig = Rig(error_code=22)
    assert rig.servo(taught, tmp_path) == 1
    assert rig.writes() == []
    assert "C22" in assert_whole(tmp_path)["error"] and "C22" in error_line(capsys)


def test_a_pressed_estop_is_refused_with_one_line(taught: Path, tmp_path: Path, capsys: Any) -> None:
    rig = Rig(error_code=1)
    assert rig.servo(taught, tmp_path, "--clear-errors") == 1
    assert not rig.moved() and rig.velocity() == []
    line = error_line(capsys)
    assert "emergency stop" in line.lower(), line


def test_model_and_controller_disagree_is_refused(taught: Path, tmp_path: Path) -> None:
    rig = Rig(position_offset_mm=(0.0, 8.0, 0.0))
    assert rig.servo(taught, tmp_path) == 1
    assert not rig.moved()
    assert "8.0 mm from where the controller reports it" in assert_whole(tmp_path)["error"]


def test_a_controller_tcp_offset_is_read_after_the_first_report(taught: Path, tmp_path: Path) -> None:
    """A translational TCP offset on the controller (no --tcp-offset): read, not taken as zero."""
    rig = Rig(tcp_offset=(0.0, 0.0, 40.0, 0.0, 0.0, 0.0))
    assert rig.servo(taught, tmp_path, "--max-time", "1") == 1
    s = assert_whole(tmp_path)
    assert s["error"] is None, s["error"]
    assert rig.moved()
    assert_stopped(rig)


# ----- dry run ------------------------------------------------------------------------


def test_dry_run_writes_nothing(taught: Path, tmp_path: Path) -> None:
    rig = Rig()
    tool = ("--tcp-offset", "0", "0", "0.05", "0", "0", "0")
    flags = (*tool, "--payload", "0.4", "--collision-sensitivity", "2")
    assert rig.servo(taught, tmp_path, "--dry-run", "--max-time", "0.5", *flags) == 1
    assert rig.writes() == [], [(w.register, w.values) for w in rig.writes()]
    assert not rig.moved()
    s = assert_whole(tmp_path)
    assert s["dry_run"] and s["error"] is None and s["dry_run_commands"] >= 40


def test_the_rate_the_controller_sees(taught: Path, tmp_path: Path) -> None:
    """Commands at the 100 Hz command rate, as the controller logs them (`geoservo xarm-emulator --log`).

    The emulator runs in its own process, as a control box is its own machine (in this
    process it would share the interpreter lock with the loop). Each request waits the
    controller's 2 ms reply; the loop holds the period (median 10 ms) but a law step that
    overruns its 4 ms period delays the command after it, so the mean rate is below 100 Hz
    (86 Hz measured on a 2-core machine): the test asserts the period and a floor of 70 Hz.
    """
    q0 = map(repr, INITIAL_Q["pose1"].tolist())
    with emulator_process(tmp_path / "controller.json", "--q", *q0) as (k, record):
        rc = cli(
            "servo", "--arm", "xarm", "--ip", "127.0.0.1", "--port-offset", str(k), "--camera",
            f"replay:{taught}", "--target", taught, "--out", tmp_path / "out", "--no-figures", "-q",
            "--max-time", "2",
        )  # fmt: skip
    assert rc == 1 and assert_whole(tmp_path / "out")["error"] is None
    writes = record["writes"]
    t = np.array([w["t"] for w in writes if w["register"] == Reg.VC_SET_CARTV][1:-2])
    dt = np.diff(t)
    assert np.median(dt) == pytest.approx(0.010, rel=0.1)
    assert (len(t) - 1) / (t[-1] - t[0]) > 70.0
    assert all(w["values"][7] == pytest.approx(0.5) for w in writes if w["register"] == Reg.VC_SET_CARTV)


def test_teach_on_the_emulator_is_read_only(taught: Path, tmp_path: Path) -> None:
    rig = Rig()
    with rig.emu:
        rc = cli(
            "teach", *rig.args(), "--camera", f"replay:{taught}", "--out", tmp_path / "t.npz", hooks=rig.hooks
        )
    assert rc == 0
    assert rig.writes() == []
    with np.load(tmp_path / "t.npz") as d:
        np.testing.assert_allclose(d["q_vals"].ravel(), INITIAL_Q["pose1"], atol=1e-5)


def test_the_scenarios_arm_table_reaches_the_emulator(taught: Path, tmp_path: Path) -> None:
    """``[arm] ip`` and ``port_offset`` in the scenario stand for ``--ip`` and ``--port-offset``."""
    import geoservo.live as live

    rig = Rig()
    scenario = tmp_path / "s.toml"
    paper = (Path(live.__file__).parent / "scenarios" / "paper.toml").read_text()
    scenario.write_text(paper + f"\n[arm]\nip = '127.0.0.1'\nport_offset = {rig.emu.port_offset}\n")
    out = tmp_path / "out"
    with rig.emu:
        rc = cli(
            "servo", "--arm", "xarm", "--scenario", scenario, "--camera", f"replay:{taught}",
            "--target", taught, "--out", out, "--no-figures", "-q", "--max-time", "0.5", hooks=rig.hooks,
        )  # fmt: skip
    assert rc == 1 and assert_whole(out)["error"] is None
    assert len(rig.velocity()) > 20


def test_the_rehearsal_converges_with_a_tool_and_the_camera_following_the_arm(
    taught: Path, tmp_path: Path
) -> None:
    """``--camera sim`` renders at the joint angles the (emulated) arm reports: the loop closes.

    With a TCP offset that rotates the tool frame, the twist goes out in the TCP frame and the
    emulator turns it back: a wrong frame would not converge. Measured in the controller (its
    final joint angles, in its own log); the emulator runs in its own process.
    """
    from geoservo.files import load_target
    from geoservo.robot.model import ArmModel, forward_kinematics

    tool = ("--tcp-offset", "0.01", "0", "0.08", "0", "0.4", "0.2")
    out = tmp_path / "out"
    q0 = map(repr, INITIAL_Q["pose2"].tolist())
    with emulator_process(tmp_path / "controller.json", "--q", *q0) as (k, record):
        rc = cli(
            "servo", "--arm", "xarm", "--ip", "127.0.0.1", "--port-offset", str(k), "--camera", "sim",
            "--target", taught, "--out", out, "--no-figures", "-q", "--max-time", "25", "--mode", "pose",
            *tool,
        )  # fmt: skip
    s = assert_whole(out)
    assert rc == 0 and s["error"] is None and s["converged"], s
    final = record["final"]
    assert not final["moving"] and final["error_code"] == 0
    model = ArmModel.build()
    T_reached = forward_kinematics(model, model.create_data(), final["q"]).matrix
    T_taught = load_target(taught).pose
    assert T_taught is not None
    err_mm = 1000.0 * np.linalg.norm(T_reached[:3, 3] - T_taught[:3, 3])
    cos = (np.trace(T_reached[:3, :3].T @ T_taught[:3, :3]) - 1.0) / 2.0
    err_deg = float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))
    assert err_mm < 2.0 and err_deg < 0.2, (err_mm, err_deg)
    # the offset went to the controller, and was put back afterwards
    offsets = [w["values"] for w in record["writes"] if w["register"] == Reg.SET_TCP_OFFSET]
    assert offsets[0] == pytest.approx([10.0, 0.0, 80.0, 0.0, 0.4, 0.2], abs=1e-4)
    assert final["tcp_offset"] == pytest.approx([0.0] * 6)


# ----- the rest of the fault table: the law, the camera, the host, the limits ----------------


def test_nan_from_the_law_never_reaches_the_controller(
    taught: Path, tmp_path: Path, monkeypatch: Any, capsys: Any
) -> None:
    import geoservo.pipeline as pipeline
    from geoservo.control.servo_law import Command

    real_build = pipeline.build_law

    class PoisonedLaw:
        """The real law, whose twist turns NaN after 40 steps."""

        def __init__(self, law: Any) -> None:
            self._law, self.n = law, 0

        def __getattr__(self, name: str) -> Any:
            return getattr(self._law, name)

        def step(self, *args: Any, **kwargs: Any) -> Any:
            cmd, st = self._law.step(*args, **kwargs)
            self.n += 1
            if self.n > 40:
                cmd = Command(**{**cmd.__dict__, "twist": np.full(6, np.nan)})
            return cmd, st

    def poisoned(scenario: Any, model: Any) -> Any:
        return PoisonedLaw(real_build(scenario, model))

    monkeypatch.setattr(pipeline, "build_law", poisoned)
    rig = Rig()
    assert rig.servo(taught, tmp_path, "--max-time", "5") == 1
    assert rig.moved()
    assert_stopped(rig)
    assert all(np.all(np.isfinite(w.speeds)) for w in rig.velocity()), "NaN reached the controller"
    assert "non-finite" in assert_whole(tmp_path)["error"]
    assert "UnsafeCommandError" in error_line(capsys)


def _fake_camera(repeat_last: bool) -> Any:
    from .fakes import FakeFrame, make_fake_rs

    data = np.full((480, 640), 500, dtype=np.uint16)
    rs, _state = make_fake_rs([FakeFrame(data, 33.3 * k, k) for k in range(8)], repeat_last=repeat_last)
    return rs


@pytest.mark.parametrize(
    ("repeat_last", "causes"),
    [(False, ("no RealSense frame", "depth watchdog")), (True, ("depth watchdog",))],
)
def test_the_camera_stops_or_goes_stale(
    taught: Path, tmp_path: Path, capsys: Any, repeat_last: bool, causes: tuple[str, ...]
) -> None:
    """The camera (a stand-in module: the arm is under test here) stops; the arm stops.

    A camera that stops delivering is caught by whichever comes first: its own 250 ms wait
    (on the camera thread) or the depth watchdog of the same 250 ms; either names the camera."""
    rig = Rig()
    rig.hooks = Hooks(rs_module=_fake_camera(repeat_last), on_frame=rig.hooks.on_frame)
    assert rig.servo(taught, tmp_path, "--max-time", "5", camera="realsense") == 1
    assert rig.moved()
    assert_stopped(rig)
    assert rig.velocity()[-1].speeds == pytest.approx((0.0,) * 6)
    error = assert_whole(tmp_path)["error"]
    assert any(cause in error for cause in causes), error
    line = error_line(capsys)
    assert any(cause.split()[-1] in line for cause in causes), line


def test_the_host_loop_stalls(taught: Path, tmp_path: Path, capsys: Any) -> None:
    def stall(k: int, rig: Rig) -> None:
        if k == 4:
            time.sleep(0.3)  # the host hangs for six loop watchdog periods

    rig = Rig(on_frame=stall)
    assert rig.servo(taught, tmp_path, "--max-time", "5") == 1
    assert rig.moved()
    assert_stopped(rig)
    assert "watchdog" in assert_whole(tmp_path)["error"]
    assert "WatchdogTripped" in error_line(capsys)


def test_the_workspace_box_is_never_left(taught: Path, tmp_path: Path) -> None:
    """The target (flange at z = 39 mm) is below a box floor at z = 0.32 m: the arm holds above it,
    and the controller's own fence (the same box, at the TCP) is never reached."""
    rig = Rig()
    box = ("-0.6", "-0.6", "0.32", "0.6", "0.6", "0.75")
    assert rig.servo(taught, tmp_path, "--max-time", "4", "--workspace", *box) == 1
    assert rig.moved()
    assert_stopped(rig)
    s = assert_whole(tmp_path)
    assert s["error"] is None and s["limits_hit"].get("workspace", 0) > 0
    assert not any("C35" in e for _, e in rig.c.events)
    fences = [w.values for w in rig.writes(Reg.SET_LIMIT_XYZ)]
    assert fences[0] == (600, -600, 600, -600, 750, 320)  # the box, mm, as the controller's TCP boundary


def test_a_joint_limit_is_approached_slowly_and_c23_never_raised(tmp_path: Path) -> None:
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
    assert_stopped(rig)
    s = assert_whole(out)
    assert s["error"] is None and rig.c.error_code == 0, "the controller raised C23"
    assert s["limits_hit"].get("joint_limit", 0) > 0
    hi = rig.c.upper_limits[2]
    assert hi - 0.1 < rig.q_later[2] <= hi - 0.05 + 2e-3  # slowed inside the margin, measured there


def test_the_reduced_mode_during_a_run_and_after(taught: Path, tmp_path: Path) -> None:
    seen: dict[str, Any] = {}

    def look(k: int, rig: Rig) -> None:
        if k == 3:
            c = rig.c
            seen.update(on=c.reduced_on, speed=c.reduced_tcp_speed, fence=c.fence_on)
            seen["box"] = list(c.reduced_boundary)

    rig = Rig(on_frame=look)
    assert rig.servo(taught, tmp_path, "--max-time", "0.5", "--max-speed", "0.03") == 1
    assert seen["on"] == 1 and seen["fence"] == 1
    assert seen["speed"] == pytest.approx(30.0 * 1.25, rel=1e-6)  # 25 % above the host's flange limit
    assert seen["box"] == [650, -650, 650, -650, 750, 0]
    assert rig.c.reduced_on == 0 and rig.c.fence_on == 0  # restored


def test_hybrid_on_the_emulator_solves_off_the_control_thread(taught: Path, tmp_path: Path) -> None:
    """Hybrid mode on a real (emulated) arm: the OT solves run in the image worker process, the
    loop never waits for one, and the run still closes in on the target.

    The loop watchdog gets 20 periods (200 ms) as the ROS hybrid test does: with the renderer,
    the SDK's threads, the emulator and the worker on two cores, the default 50 ms tripped
    on a loaded machine (52 ms measured)."""
    out = tmp_path / "out"
    q0 = map(repr, INITIAL_Q["pose1"].tolist())
    with emulator_process(tmp_path / "controller.json", "--q", *q0) as (k, _record):
        rc = cli(
            "servo", "--arm", "xarm", "--ip", "127.0.0.1", "--port-offset", str(k), "--camera", "sim",
            "--target", taught, "--out", out, "--no-figures", "-q", "--max-time", "4", "--mode", "hybrid",
            "--watchdog-periods", "20",
        )  # fmt: skip
    s = assert_whole(out)
    assert rc == 1 and s["error"] is None, s["error"]
    (run,) = s["runs"]
    image = run["image"]
    assert image["solves"] > 10 and image["on_control_thread"] is False and image["worker"] == "process"
    assert image["latency_ms_median"] > 0
    with np.load(out / "trajectories.npz") as traj:
        err = traj["servo_position_error"]
    assert err[-1] < err[0]
