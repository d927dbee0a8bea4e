"""GuardedArm around the xArm backend (fake SDK): limits, stops, dry-run."""

from __future__ import annotations

import logging
import tempfile
from pathlib import Path

import numpy as np
import pytest

from geoservo.camera_model import CameraIntrinsics
from geoservo.hardware.errors import SafetyError, UnsafeCommandError, WatchdogTripped, XArmError
from geoservo.hardware.guarded import GuardedArm, check_startup_pose
from geoservo.hardware.interfaces import Arm, DepthFrame
from geoservo.hardware.safety import SafetyConfig
from geoservo.hardware.xarm import XArmBackend, XArmConfig
from geoservo.lie import SE3

from .fakes import READ_ONLY, FakeXArmAPI, VirtualClock, fake_factory

ZERO = [0.0] * 6


class FakeClock:
    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


def xarm(
    dry_run: bool = False, safety: SafetyConfig | None = None, **kwargs: object
) -> tuple[XArmBackend, list[FakeXArmAPI]]:
    """The backend on a fake whose clock (the 5 Hz reports) is the backend's, moved by its sleeps."""
    sdk_clock = VirtualClock()
    made, factory = fake_factory(clock=sdk_clock, **kwargs)
    backend = XArmBackend(
        XArmConfig(ip="192.168.1.185", dry_run=dry_run),
        factory,
        safety=safety,
        clock=sdk_clock,
        sleep=sdk_clock.advance,
        settings_path=Path(tempfile.mkdtemp(prefix="geoservo-guarded-")) / "xarm.json",
    )
    return backend, made


def make(
    dry_run: bool = False, clock: FakeClock | None = None, **kwargs: object
) -> tuple[GuardedArm, list[FakeXArmAPI]]:
    backend, made = xarm(dry_run, **kwargs)
    guard = GuardedArm(backend, SafetyConfig(), dry_run=dry_run, clock=clock or FakeClock())
    return guard, made


def _tail(api: FakeXArmAPI) -> list[tuple[str, object]]:
    """The last velocity command and the last call."""
    last_v = api.velocity_calls()[-1]
    return [(last_v.name, last_v.args[0]), (api.calls[-1].name, None)]


def _sent(api: FakeXArmAPI) -> np.ndarray:
    return np.array([c.args[0] for c in api.velocity_calls()])


def test_guarded_is_an_arm() -> None:
    guard, _ = make()
    assert isinstance(guard, Arm)
    assert guard.drives == frozenset({"velocity"})


def test_commands_within_limits_in_mm_per_s_and_clean_exit() -> None:
    clock = FakeClock()
    guard, made = make(clock=clock)
    with guard:
        for _ in range(25):
            clock.t += 0.01  # 100 Hz
            guard.send_body_velocity(np.array([0.5, 0.5, 0.0, 0.0, 0.0, 2.0]))
    api = made[0]
    sent = _sent(api)
    lin_mm = np.linalg.norm(sent[:, :3], axis=1)
    ang = np.linalg.norm(sent[:, 3:], axis=1)
    assert np.all(lin_mm <= 50.0 + 1e-9)  # 0.05 m/s in the SDK's mm/s
    assert np.all(ang <= 0.2 + 1e-12)
    assert len(sent) == 25 + 2  # 25 commands, then zero from stop() and from disconnect()
    assert np.all(np.diff(lin_mm[:25]) >= -1e-9), "ramps up under the acceleration limit"
    assert lin_mm[0] == pytest.approx(2.5)  # 0.25 m/s^2 over 10 ms
    assert lin_mm[19] == pytest.approx(50.0)  # full speed after 0.2 s
    assert _tail(api) == [("vc_set_cartesian_velocity", ZERO), ("disconnect", None)]
    # the setup ran before the first motion command; no error was cleared unasked
    names = api.names()
    i = names.index("vc_set_cartesian_velocity")
    assert {"motion_enable", "set_mode", "set_state", "set_reduced_mode"} <= set(names[:i])
    assert "clean_error" not in names


@pytest.mark.parametrize("exc", [KeyboardInterrupt, ValueError])
def test_any_exception_stops_and_disconnects(exc: type[BaseException]) -> None:
    guard, made = make()
    with pytest.raises(exc), guard:
        guard.send_body_velocity(np.array([0.01, 0, 0, 0, 0, 0]))
        raise exc()
    api = made[0]
    assert _tail(api) == [("vc_set_cartesian_velocity", ZERO), ("disconnect", None)]
    assert api.velocity == ZERO and not api.connected


def test_nan_command_stops_arm_and_raises() -> None:
    guard, made = make()
    with pytest.raises(UnsafeCommandError, match="non-finite"), guard:
        guard.send_body_velocity(np.array([0.01, 0, 0, 0, 0, 0]))
        guard.send_body_velocity(np.array([0.01, np.nan, 0, 0, 0, 0]))
    api = made[0]
    sent = _sent(api)
    assert np.all(np.isfinite(sent))
    assert list(sent[1]) == ZERO, "the NaN command was replaced by a stop"
    assert api.names()[-1] == "disconnect"


def _frame(index: int) -> DepthFrame:
    return DepthFrame(t=0.0, depth=np.zeros((4, 4)), intrinsics=CameraIntrinsics(), index=index)


def test_watchdog_trip_stops_arm() -> None:
    clock = FakeClock()
    guard, made = make(clock=clock)
    with pytest.raises(WatchdogTripped, match="depth"), guard:
        guard.feed_depth(_frame(1))
        clock.t += 0.1
        guard.send_body_velocity(np.array([0.01, 0, 0, 0, 0, 0]))
        clock.t += 0.3
        guard.feed_depth(_frame(1))  # the same frame again: the camera has stalled
        guard.send_body_velocity(np.array([0.01, 0, 0, 0, 0, 0]))
        clock.t += 0.3  # 600 ms since the last new frame
        guard.send_body_velocity(np.array([0.02, 0, 0, 0, 0, 0]))
    api = made[0]
    sent = _sent(api)
    assert len(sent) >= 3 and list(sent[-1]) == ZERO
    assert list(sent[2]) == ZERO, "the command after the trip was a stop"
    assert api.names()[-1] == "disconnect"


def test_check_watchdogs_stops_arm() -> None:
    clock = FakeClock()
    guard, made = make(clock=clock)
    with guard:
        guard.feed_depth(_frame(1))
        clock.t += 1.0
        with pytest.raises(WatchdogTripped):
            guard.check_watchdogs()
        assert made[0].velocity_calls()[-1].args[0] == ZERO


def test_dry_run_never_forwards_motion(caplog: pytest.LogCaptureFixture) -> None:
    clock = FakeClock()
    guard, made = make(dry_run=True, clock=clock)
    with caplog.at_level(logging.INFO, logger="geoservo.hardware.guarded"), guard:
        st = guard.read_joint_state()
        assert st.q.shape == (6,)
        for _ in range(15):
            clock.t += 0.01  # 15 commands at 100 Hz: past the 0.1 s ramp
            guard.send_body_velocity(np.array([0.02, 0, 0, 0, 0, 0.1]))
    api = made[0]
    assert "get_joint_states" in api.names()
    assert set(api.names()) <= READ_ONLY, set(api.names()) - READ_ONLY
    assert api.velocity_calls() == [], "dry run sent a velocity command"
    assert guard.commands_sent == 0
    msgs = [r.getMessage() for r in caplog.records if "dry-run: would send" in r.getMessage()]
    assert len(msgs) == 15 and "verdict: limited by accel" in msgs[0]
    assert len(guard.dry_run_log) == 15 and guard.dry_run_log[-1][1] == "none"
    assert guard.last_command is not None and guard.last_command.xi[0] == pytest.approx(0.02)


def test_joint_limit_with_jacobian() -> None:
    backend, made = xarm()
    cfg = SafetyConfig(linear_accel_limit=100.0, angular_accel_limit=100.0)
    J = 0.1 * np.eye(6)
    guard = GuardedArm(backend, cfg, jacobian=lambda q: J, clock=FakeClock())
    with guard:
        guard.read_joint_state()
        guard.send_body_velocity(np.array([0.04, 0, 0, 0, 0, 0]))
    sent = _sent(made[0])[0]
    qd = np.linalg.solve(J, np.concatenate([sent[:3] / 1000.0, sent[3:]]))
    assert np.max(np.abs(qd)) == pytest.approx(np.pi / 20, rel=1e-4)
    assert guard.last_command is not None and guard.last_command.binding == "joint"


def test_workspace_with_forward_kinematics() -> None:
    backend, made = xarm()
    T = np.eye(4)
    T[:3, 3] = (0.0, 0.0, 0.7499)  # just under the ceiling of the box (z <= 0.75 m)
    cfg = SafetyConfig(linear_accel_limit=100.0)
    clock = FakeClock()
    guard = GuardedArm(backend, cfg, forward_kinematics=lambda q: T, clock=clock)
    with guard:
        guard.send_body_velocity(np.array([0, 0, 0.01, 0, 0, 0]))  # up: refused
        clock.t += 0.01
        guard.send_body_velocity(np.array([0, 0, -0.01, 0, 0, 0]))  # down: allowed
    sent = _sent(made[0])
    assert list(sent[0]) == ZERO
    assert sent[1][2] == pytest.approx(-10.0)


def test_failed_send_stops_and_raises() -> None:
    guard, made = make(fail={"vc_set_cartesian_velocity": 12})
    with pytest.raises(XArmError, match="code 12"), guard:
        guard.send_body_velocity(np.array([0.01, 0, 0, 0, 0, 0]))
    api = made[0]
    assert api.names()[-1] == "disconnect" and not api.connected
    assert "emergency_stop" in api.names(), "fell back to emergency_stop() when zero velocity failed"
    assert guard.stop_failures, "the stop's own failure is kept beside the cause"


def test_timed_out_send_says_how_the_arm_stops_and_sends_nothing_more() -> None:
    """Code 3 (the SDK's reply timeout): a dead link; the stop is not queued behind it, no second error."""
    guard, made = make(fail={"vc_set_cartesian_velocity": 3})
    with pytest.raises(XArmError, match=r"code 3.*controller stops the arm by itself 0\.50 s") as info, guard:
        guard.send_body_velocity(np.array([0.01, 0, 0, 0, 0, 0]))
    assert "Hint:" in str(info.value)
    api = made[0]
    assert api.names().count("vc_set_cartesian_velocity") == 1 and "emergency_stop" not in api.names()
    assert guard.stop_failures == []


def test_torque_not_offered_by_velocity_arm() -> None:
    guard, _ = make()
    with guard, pytest.raises(NotImplementedError):
        guard.send_joint_torque(np.zeros(6))


def test_workspace_guards_the_controllers_tcp_point() -> None:
    """The controller checks its boundary at the TCP: with a 0.2 m tool the host checks that point too."""
    safety = SafetyConfig(linear_accel_limit=100.0, tcp_offset=(0, 0, 0.2, 0, 0, 0))
    backend, made = xarm(safety=safety)
    T = np.eye(4)
    T[:3, 3] = (0.0, 0.0, 0.5499)  # flange well inside; the TCP 0.2 m above it, just under the 0.75 m ceiling
    clock = FakeClock()
    guard = GuardedArm(backend, safety, forward_kinematics=lambda q: T, clock=clock)
    with guard:
        np.testing.assert_allclose(guard.points_flange, [[0, 0, 0], [0, 0, 0.2]])
        guard.send_body_velocity(np.array([0, 0, 0.01, 0, 0, 0]))  # up: the TCP would cross the ceiling
        clock.t += 0.01
        guard.send_body_velocity(np.array([0, 0, -0.01, 0, 0, 0]))  # down: allowed
    sent = _sent(made[0])
    assert list(sent[0]) == ZERO and sent[1][2] == pytest.approx(-10.0)
    assert guard.limits_hit["workspace"] == 1


def test_startup_check_compares_the_orientation_too() -> None:
    T = SE3.from_xyz_rpy([0.3, 0.1, 0.4], [3.0, 0.1, -0.5]).matrix
    assert check_startup_pose(T, T, 0.005) == pytest.approx(0.0)
    turned = T @ SE3.from_xyz_rpy([0, 0, 0], [0, 0, 0.1]).matrix  # a rotation-only TCP offset, same position
    with pytest.raises(
        SafetyError, match=r"TCP orientation is 5\.73 deg from the controller's.*roll, pitch, yaw"
    ):
        check_startup_pose(T, turned, 0.005)
    assert check_startup_pose(T, turned, 0.005, tolerance_rad=0.2) == pytest.approx(0.0, abs=1e-12)


def test_startup_check_with_a_rotation_only_tcp_offset_read_after_the_first_report() -> None:
    """The controller's tool frame turned 0.3 rad: read from the report, FK x T_flange_tcp agrees."""

    def fk(q: np.ndarray) -> np.ndarray:
        return SE3.from_xyz_rpy([0.3, 0.0, 0.3], [np.pi, 0.0, 0.0]).matrix

    backend, _ = xarm(first_report_s=0.4, tcp_offset=[0, 0, 0, 0, 0, 0.3], forward_kinematics=fk)
    with backend:
        js = backend.read_joint_state()
        check_startup_pose(fk(js.q) @ backend.T_flange_tcp, backend.tcp_pose(), 0.005)
        with pytest.raises(SafetyError, match="orientation"):  # what reading it too early gave
            check_startup_pose(fk(js.q), backend.tcp_pose(), 0.005)
