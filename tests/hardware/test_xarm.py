"""xArm backend against a fake SDK: call sequence, units, error codes, missing extra.

The fake and the backend share a virtual clock (the backend's settle pauses and
report waits advance it), so the 5 Hz reports arrive without real waiting.
The sections after the basics follow the issue's defects 1-6.
"""

from __future__ import annotations

import inspect
import json
import logging
import sys
import tempfile
import threading
from math import pi
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from geoservo.hardware.errors import MissingExtraError, UnsafeCommandError, XArmError
from geoservo.hardware.interfaces import Arm
from geoservo.hardware.safety import SafetyConfig
from geoservo.hardware.xarm import (
    CALL_BUDGETS,
    XArmBackend,
    XArmConfig,
    flange_to_tcp_twist,
    hint_for,
    pose_from_sdk,
    pose_to_sdk,
    twist_to_sdk_speeds,
)
from geoservo.hardware.xarm_codes import (
    SDK_GET_TIMEOUT_S,
    SDK_MOTION_ENABLE_TIMEOUT_S,
    SDK_SET_TIMEOUT_S,
    SDK_WAIT_ALL_SLEEP_S,
)
from geoservo.hardware.xarm_settings import ControllerSettings, SettingsStore, default_settings_path
from geoservo.lie import SE3

from .fakes import READ_ONLY, FakeXArmAPI, VirtualClock, fake_factory

SETUP = [
    "__init__",
    "register_error_warn_changed_callback",
    "register_connect_changed_callback",
    "register_report_callback",
    "register_mode_changed_callback",
    "get_err_warn_code",
    "get_reduced_states",  # the user's reduced mode, saved before anything is written
    "motion_enable",
    "set_mode",
    "set_state",
    "set_reduced_max_tcp_speed",
    "set_reduced_max_joint_speed",
    "set_reduced_tcp_boundary",
    "set_fence_mode",
    "set_reduced_mode",
    "get_reduced_states",
    "set_mode",
    "set_state",
]
#: What a fresh fake controller has (FakeXArmAPI's defaults).
FACTORY_REDUCED = [False, [750, -750, 750, -750, 900, -200], 1000.0, 3.14]


def make(
    safety: SafetyConfig | None = None,
    config: XArmConfig | None = None,
    settings_path: Path | None = None,
    **fake_kwargs: Any,
) -> tuple[XArmBackend, list[FakeXArmAPI]]:
    clock = fake_kwargs.pop("clock", None) or VirtualClock()
    made, factory = fake_factory(clock=clock, **fake_kwargs)
    cfg = config or XArmConfig(ip="192.168.1.185")
    path = settings_path or Path(tempfile.mkdtemp(prefix="geoservo-xarm-")) / "xarm.json"
    backend = XArmBackend(cfg, factory, safety=safety, clock=clock, sleep=clock.advance, settings_path=path)
    return backend, made


def after(names: list[str], start: str) -> list[str]:
    """The calls after the first ``start``."""
    return names[names.index(start) + 1 :]


def test_config_defaults_and_validation() -> None:
    cfg = XArmConfig(ip="10.0.0.2")
    assert not cfg.clear_errors and not cfg.dry_run and cfg.use_joint_states is None
    with pytest.raises(ValueError, match="ip"):
        XArmConfig(ip="")
    safety = SafetyConfig()
    assert safety.joint_speed_limit == pytest.approx(pi / 20)
    assert safety.tcp_offset is None and safety.payload_kg is None  # written only when given


def test_backend_is_an_arm() -> None:
    backend, _ = make()
    assert isinstance(backend, Arm)
    assert backend.drives == frozenset({"velocity"})


def test_connect_sequence_before_any_motion() -> None:
    backend, made = make()
    with backend:
        backend.send_body_velocity(np.array([0.01, 0, 0, 0, 0, 0]))
    api = made[0]
    assert api.port == "192.168.1.185" and api.is_radian is True
    names = api.names()
    first_motion = names.index("vc_set_cartesian_velocity")
    assert names[:first_motion] == SETUP
    setup = api.calls[:first_motion]
    assert setup[7].kwargs["enable"] is True
    assert setup[8].args[0] == 0 and setup[9].kwargs["state"] == 0
    assert setup[-2].args[0] == 5, "Cartesian velocity mode is set_mode(5)"
    assert setup[-1].kwargs["state"] == 0
    # neither the TCP offset nor the payload is overwritten when not given
    assert "set_tcp_offset" not in names and "set_tcp_load" not in names
    assert api.true_settings()["tcp_load"] == [0.82, [0.0, 0.0, 48.0]]


def test_tcp_offset_and_load_written_when_given_in_mm() -> None:
    safety = SafetyConfig(payload_kg=0.5, payload_com=(0.01, -0.002, 0.03), tcp_offset=(0, 0, 0.1, 0, 0, 0))
    backend, made = make(safety)
    with backend:
        pass
    load = next(c for c in made[0].calls if c.name == "set_tcp_load")
    assert load.args[0] == pytest.approx(0.5) and load.kwargs["wait"] is True
    assert load.args[1] == pytest.approx([10.0, -2.0, 30.0])
    off = next(c for c in made[0].calls if c.name == "set_tcp_offset")
    assert off.args[0] == pytest.approx([0.0, 0.0, 100.0, 0, 0, 0]) and off.kwargs["is_radian"] is True
    assert off.kwargs["wait"] is True
    np.testing.assert_allclose(backend.T_flange_tcp[:3, 3], [0, 0, 0.1])


def test_reduced_mode_set_from_the_limits_and_restored() -> None:
    safety = SafetyConfig(linear_speed_limit=0.04, joint_speed_limit=0.2)
    lo, hi = -np.full(6, 2.0), np.full(6, 2.0)
    clock = VirtualClock()
    made, factory = fake_factory(clock=clock)
    path = Path(tempfile.mkdtemp()) / "xarm.json"
    backend = XArmBackend(
        XArmConfig(ip="1.2.3.4"),
        factory,
        safety=safety,
        joint_limits=(lo, hi),
        clock=clock,
        sleep=clock.advance,
        settings_path=path,
    )
    with backend:
        r = made[0].reduced
        assert r[0] is True and r[5] is True  # reduced mode and fence on
        assert r[2] == pytest.approx(40.0 * 1.25)  # mm/s, above the host limit
        assert r[3] == pytest.approx(0.2 * 1.25)
        assert r[1] == [650, -650, 650, -650, 750, 0]  # [x_max, x_min, ...] mm
        assert r[4][:2] == pytest.approx([-2.0 + 0.025, 2.0 - 0.025])  # half the joint margin
        assert backend.reduced_state is not None and backend.reduced_state.on
        assert path.is_file()  # the user's settings are on disk while the run has its own
    r = made[0].reduced
    assert r[0] is False and r[5] is False and r[2] == 1000.0 and r[3] == 3.14
    assert r[1] == [750, -750, 750, -750, 900, -200]
    names = made[0].names()
    restore = after(names, "vc_set_cartesian_velocity")
    assert restore.index("set_mode") < restore.index("set_reduced_mode")  # restored in position mode
    assert not path.exists(), "the file is removed once the settings are back"


def test_firmware_too_old_is_refused() -> None:
    backend, made = make(version=(1, 7, 3))
    with pytest.raises(XArmError, match=r"firmware 1\.7\.3 is too old.*1\.8\.0.*duration"):
        backend.connect()
    assert set(made[0].names()) <= READ_ONLY  # refused before anything was written
    # 1.8.x: duration works, get_joint_states does not: read with get_servo_angle
    backend, made = make(version=(1, 8, 6))
    with backend:
        backend.read_joint_state()
        backend.send_body_velocity(np.array([0.01, 0, 0, 0, 0, 0]))
    assert "get_servo_angle" in made[0].names() and "get_joint_states" not in made[0].names()
    assert made[0].velocity_calls()[0].kwargs["duration"] == pytest.approx(0.5)
    backend, made = make(axis=7)
    with pytest.raises(XArmError, match="7 axes"):
        backend.connect()


def test_error_present_at_start_is_refused_unless_cleared() -> None:
    backend, made = make(error_code=31)
    with pytest.raises(XArmError, match=r"reports error C31 .*--clear-errors") as info:
        backend.connect()
    assert info.value.error_code == 31
    assert "clean_error" not in made[0].names() and "motion_enable" not in made[0].names()
    backend, made = make(config=XArmConfig(ip="1.2.3.4", clear_errors=True), error_code=31, warn_code=11)
    with backend:
        backend.send_body_velocity(np.array([0.01, 0, 0, 0, 0, 0]))
    names = made[0].names()
    assert names.index("clean_error") < names.index("motion_enable")
    assert "clean_warn" in names and made[0]._true_warn == 0
    assert made[0].velocity_calls(), "the report of the cleared error did not end the run"


def test_tcp_offset_turns_the_flange_twist_into_the_tcp_twist() -> None:
    """Finite difference: moving the flange by exp(xi dt) moves the TCP by exp(xi_tcp dt)."""
    T_ft = SE3.from_xyz_rpy([0.02, -0.01, 0.1], [0.1, -0.2, 0.3]).matrix
    xi = np.array([0.01, -0.02, 0.03, 0.2, -0.1, 0.3])
    dt = 1e-6
    T_bf = SE3.from_xyz_rpy([0.3, 0.1, 0.4], [0.5, 0.2, -0.1]).matrix
    T_bt0 = T_bf @ T_ft
    T_bt1 = T_bf @ SE3.exp(xi * dt).matrix @ T_ft
    fd = SE3(np.linalg.inv(T_bt0) @ T_bt1).log() / dt
    np.testing.assert_allclose(flange_to_tcp_twist(xi, T_ft), fd, atol=1e-6)
    # and the backend sends it when the controller has that TCP offset
    off = [*(1000 * T_ft[:3, 3]), *pose_to_sdk(T_ft)[3:]]
    backend, made = make(tcp_offset=off)
    with backend:
        backend.send_body_velocity(xi)
    sent = np.asarray(made[0].velocity_calls()[0].args[0])
    want = flange_to_tcp_twist(backend.saturate(xi), T_ft)
    np.testing.assert_allclose(sent, [*(1000 * want[:3]), *want[3:]], atol=1e-9)


def test_sdk_pose_round_trip() -> None:
    T = SE3.from_xyz_rpy([0.3, -0.1, 0.25], [3.0, -0.4, 1.2]).matrix
    np.testing.assert_allclose(pose_from_sdk(pose_to_sdk(T)), T, atol=1e-12)


def test_velocity_units_mm_per_s_and_tool_frame() -> None:
    backend, made = make()
    xi = np.array([0.01, -0.02, 0.03, 0.05, 0.0, -0.1])
    with backend:
        backend.send_body_velocity(xi)
    call = made[0].velocity_calls()[0]
    assert call.args[0] == pytest.approx([10.0, -20.0, 30.0, 0.05, 0.0, -0.1])
    assert call.kwargs["is_radian"] is True
    assert call.kwargs["is_tool_coord"] is True
    assert call.kwargs["duration"] == pytest.approx(0.5)
    assert twist_to_sdk_speeds(xi) == pytest.approx([10.0, -20.0, 30.0, 0.05, 0.0, -0.1])


def test_backend_saturates_to_its_limits_keeping_direction() -> None:
    backend, made = make()
    xi = np.array([1.0, 1.0, 0.0, 0.0, 0.0, 0.01])  # 1.41 m/s: far over 0.05 m/s
    with backend:
        backend.send_body_velocity(xi)
        backend.send_body_velocity(np.array([0, 0, 0, 2.0, 0, 0]))
    sent = [np.asarray(c.args[0]) for c in made[0].velocity_calls()]
    v = sent[0][:3] / 1000.0
    assert np.linalg.norm(v) == pytest.approx(0.05)
    np.testing.assert_allclose(
        sent[0] / np.linalg.norm(sent[0][:3]),
        np.asarray(twist_to_sdk_speeds(xi)) / (np.linalg.norm(xi[:3]) * 1000.0),
    )
    assert np.linalg.norm(sent[1][3:]) == pytest.approx(0.2)
    for s in sent:
        assert np.linalg.norm(s[:3]) <= 50.0 + 1e-9  # mm/s
        assert np.linalg.norm(s[3:]) <= 0.2 + 1e-12


def test_read_joint_state_radians() -> None:
    q = (0.1, 0.2, -0.3, 0.4, 0.5, -0.6)
    qd = (0.01, 0.0, -0.02, 0.0, 0.0, 0.03)
    backend, made = make(q=q, qd=qd)
    with backend:
        st = backend.read_joint_state()
    np.testing.assert_allclose(st.q, q)
    np.testing.assert_allclose(st.qd, qd)
    call = next(c for c in made[0].calls if c.name == "get_joint_states")
    assert call.kwargs["is_radian"] is True


def test_read_joint_state_servo_angle_fallback() -> None:
    """Below 1.9.0 the speeds are report-fed (``realtime_joint_speeds``): read after a full report."""
    backend, made = make(
        config=XArmConfig(ip="1.2.3.4", use_joint_states=False), qd=(0.1,) * 6, first_report_s=0.3
    )
    with backend:
        st = backend.read_joint_state()
    assert st.q.shape == (6,) and st.qd == pytest.approx([0.1] * 6)
    call = next(c for c in made[0].calls if c.name == "get_servo_angle")
    assert call.kwargs["is_radian"] is True


def _tail(api: FakeXArmAPI) -> list[tuple[str, list[float] | None]]:
    """The last velocity command and the last call."""
    last_v = api.velocity_calls()[-1]
    return [(last_v.name, last_v.args[0]), (api.calls[-1].name, None)]


def test_normal_exit_zero_velocity_then_disconnect() -> None:
    backend, made = make()
    with backend:
        backend.send_body_velocity(np.array([0.01, 0, 0, 0, 0, 0]))
    assert _tail(made[0]) == [("vc_set_cartesian_velocity", [0.0] * 6), ("disconnect", None)]
    assert made[0].velocity == [0.0] * 6 and not made[0].connected


@pytest.mark.parametrize("exc", [KeyboardInterrupt, RuntimeError])
def test_exit_on_exception_zero_velocity_then_disconnect(exc: type[BaseException]) -> None:
    backend, made = make()
    with pytest.raises(exc), backend:
        backend.send_body_velocity(np.array([0.02, 0, 0, 0, 0, 0]))
        raise exc()
    assert _tail(made[0]) == [("vc_set_cartesian_velocity", [0.0] * 6), ("disconnect", None)]
    assert made[0].velocity == [0.0] * 6


def test_nan_command_stops_and_raises() -> None:
    backend, made = make()
    with backend:
        backend.send_body_velocity(np.array([0.01, 0, 0, 0, 0, 0]))
        with pytest.raises(UnsafeCommandError, match="non-finite"):
            backend.send_body_velocity(np.array([np.nan, 0, 0, 0, 0, 0]))
        assert made[0].velocity == [0.0] * 6
    for c in made[0].velocity_calls():
        assert np.all(np.isfinite(c.args[0]))


def test_sdk_error_code_becomes_xarm_error() -> None:
    backend, made = make(fail={"vc_set_cartesian_velocity": 1})
    backend.connect()
    made[0]._true_error = 24  # the controller raised "speed exceeds limit" after connecting
    assert made[0].error_code == 0, "the cached code lags (5 Hz report)"
    with pytest.raises(XArmError) as info:
        backend.send_body_velocity(np.array([0.01, 0, 0, 0, 0, 0]))
    err = info.value
    assert err.call == "vc_set_cartesian_velocity" and err.code == 1
    assert err.error_code == 24 and err.warn_code == 0
    msg = str(err)
    assert "code 1" in msg and "error_code=24" in msg and "speed exceeds limit" in msg
    assert "Hint:" in msg
    backend.disconnect()  # the zero-velocity stop fails too (state 4): emergency_stop, not a new error
    assert "emergency_stop" in made[0].names()  # the fallback stop
    assert made[0].names()[-1] == "disconnect" and not made[0].connected


def test_connect_failure_names_the_call_and_disconnects() -> None:
    backend, made = make(fail={"set_mode": 51})
    with pytest.raises(XArmError, match=r"set_mode\(0\) failed with code 51"):
        backend.connect()
    assert made[0].names()[-1] == "disconnect"
    assert "vc_set_cartesian_velocity" not in made[0].names()
    assert not backend.settings_store.path.exists()  # nothing was written: nothing to keep


def test_unreachable_arm() -> None:
    backend, _ = make(reachable=False)
    with pytest.raises(XArmError, match="check the IP address"):
        backend.connect()

    def raising_factory(ip: str, is_radian: bool = False) -> FakeXArmAPI:
        raise Exception(f"can not connect to port/ip {ip}")  # what the SDK raises

    backend2 = XArmBackend(XArmConfig(ip="10.9.9.9"), raising_factory, sleep=lambda s: None)
    with pytest.raises(XArmError, match="can not connect"):
        backend2.connect()


def test_commands_need_a_connection_and_velocity_drive() -> None:
    backend, _ = make()
    with pytest.raises(XArmError, match="connect"):
        backend.send_body_velocity(np.zeros(6))
    with pytest.raises(NotImplementedError, match="velocity"):
        backend.send_joint_torque(np.zeros(6))
    backend.stop()  # a no-op when not connected
    backend.disconnect()


def test_hint_for_codes() -> None:
    assert "emergency stop" in hint_for(-9)
    assert "speed exceeds limit" in hint_for(1, 24)
    assert hint_for(None) == ""


def test_missing_extra(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "xarm", None)
    monkeypatch.setitem(sys.modules, "xarm.wrapper", None)
    with pytest.raises(MissingExtraError) as info:
        XArmBackend(XArmConfig(ip="1.2.3.4"))
    assert isinstance(info.value, ImportError)
    assert str(info.value) == ("the xArm backend needs the 'xarm' extra: pip install 'geoservo[xarm]'")
    assert info.value.extra == "xarm"


def test_fake_matches_the_real_sdk_signatures() -> None:
    """Only where the extra is installed: the fake's methods exist with these parameters."""
    try:
        from xarm.wrapper import XArmAPI
    except ImportError:
        pytest.skip("xarm-python-sdk not installed (the 'xarm' extra)")
    report_flags = [
        "report_cartesian",
        "report_joints",
        "report_state",
        "report_error_code",
        "report_warn_code",
        "report_mtable",
        "report_mtbrake",
        "report_cmd_num",
    ]
    used = {
        "clean_warn": [],
        "clean_error": [],
        "motion_enable": ["enable"],
        "set_mode": ["mode"],
        "set_state": ["state"],
        "set_tcp_offset": ["offset", "is_radian", "wait"],
        "set_tcp_load": ["weight", "center_of_gravity", "wait"],
        "get_joint_states": ["is_radian"],
        "get_servo_angle": ["is_radian"],
        "vc_set_cartesian_velocity": ["speeds", "is_radian", "is_tool_coord", "duration"],
        "disconnect": [],
        "get_err_warn_code": [],
        "get_position": ["is_radian"],
        "get_version": [],
        "emergency_stop": [],
        "get_reduced_states": ["is_radian"],
        "set_reduced_mode": ["on"],
        "set_fence_mode": ["on"],
        "set_reduced_max_tcp_speed": ["speed"],
        "set_reduced_max_joint_speed": ["speed", "is_radian"],
        "set_reduced_tcp_boundary": ["boundary"],
        "set_reduced_joint_range": ["joint_range", "is_radian"],
        "set_collision_sensitivity": ["value"],
        "set_self_collision_detection": ["on_off"],
        "register_error_warn_changed_callback": ["callback"],
        "register_connect_changed_callback": ["callback"],
        "register_mode_changed_callback": ["callback"],
        "register_report_callback": ["callback", *report_flags],
        "release_error_warn_changed_callback": ["callback"],
        "release_connect_changed_callback": ["callback"],
        "release_mode_changed_callback": ["callback"],
        "release_report_callback": ["callback"],
    }
    for name, params in used.items():
        real = inspect.signature(getattr(XArmAPI, name)).parameters
        for p in params:
            assert p in real, f"XArmAPI.{name} has no parameter {p}"
    for name, params in used.items():  # the fake takes the same parameters
        fake = inspect.signature(getattr(FakeXArmAPI, name)).parameters
        for p in params:
            assert p in fake, f"FakeXArmAPI.{name} has no parameter {p}"
    attrs = ("connected", "error_code", "warn_code", "mode", "state", "realtime_joint_speeds", "axis")
    report_fed = ("tcp_offset", "tcp_load", "collision_sensitivity", "self_collision_params")
    for attr in (*attrs, "version_number", *report_fed):
        assert isinstance(inspect.getattr_static(XArmAPI, attr), property)
    for attr in ("mode", *report_fed):  # the fake's report-fed values are properties too
        assert isinstance(inspect.getattr_static(FakeXArmAPI, attr), property)
    init = inspect.signature(XArmAPI.__init__).parameters
    assert "is_radian" in init
    # no command asks the controller for the TCP offset or the mode: they are report-fed
    assert not hasattr(XArmAPI, "get_tcp_offset") and not hasattr(XArmAPI, "get_mode")


def test_firmware_read_from_the_version_string_when_not_reported() -> None:
    """``version_number`` is (0, 0, 0) until parsed: fall back to get_version()'s string."""

    class Unparsed(FakeXArmAPI):
        @property
        def version_number(self) -> tuple[int, ...]:
            return (0, 0, 0)

        @property
        def version(self) -> str:
            return "6,9,XI1303K20A1234,AC1300K20A0987,v1.7.4"

    made: list[FakeXArmAPI] = []

    def factory(ip: str, is_radian: bool = False) -> FakeXArmAPI:
        made.append(Unparsed(ip, is_radian=is_radian))
        return made[-1]

    backend = XArmBackend(XArmConfig(ip="1.2.3.4"), factory, sleep=lambda s: None)
    with pytest.raises(XArmError, match=r"firmware 1\.7\.4 is too old"):
        backend.connect()
    assert "get_version" in made[0].names()


def test_sdk_callbacks_registered_on_connect_and_released_on_disconnect() -> None:
    backend, made = make()
    with backend:
        api = made[0]
        assert all(len(cbs) == 1 for cbs in api._callbacks.values())
        assert backend.fault is None
        api._callbacks["error_warn"][0]({"error_code": 31, "warn_code": 0})  # the report thread
        assert backend.fault is not None and backend.fault.error_code == 31
        with pytest.raises(XArmError, match=r"C31 \(collision caused abnormal current\)"):
            backend.read_joint_state()  # raised at the next call, though reads report 0
    assert all(cbs == [] for cbs in api._callbacks.values())
    assert "emergency_stop" in api.names()  # the stop after a controller error


# ----- 1. connect calls get the SDK's own waits as their budget -------------------------------


def test_call_budgets_follow_the_sdks_own_waits() -> None:
    b = {k: v.seconds for k, v in CALL_BUDGETS.items()}
    loop = SafetyConfig().call_timeout_s
    assert all(v > loop for v in b.values()), "every connect call may take longer than a loop call"
    # set_tcp_offset(wait=True): wait_all_task_finish (check_feedback, idle polls, sleep(0.5)), the setter
    assert b["set_tcp_offset"] >= SDK_SET_TIMEOUT_S + SDK_WAIT_ALL_SLEEP_S + SDK_SET_TIMEOUT_S
    # set_collision_sensitivity always waits, then the setter, then set_state(0)
    assert b["set_collision_sensitivity"] >= b["set_tcp_offset"] + SDK_SET_TIMEOUT_S + SDK_GET_TIMEOUT_S
    assert b["motion_enable"] >= SDK_MOTION_ENABLE_TIMEOUT_S  # motion_en: max(SET_TIMEOUT, 5) s
    assert b["set_state"] >= SDK_SET_TIMEOUT_S + SDK_GET_TIMEOUT_S  # set_state, then get_state
    for key, budget in CALL_BUDGETS.items():
        assert "x3/" in budget.source or "uxbus_cmd" in budget.source, key


def test_connect_calls_wait_as_long_as_the_sdk_does_loop_calls_do_not() -> None:
    """The SDK waits >= 0.5 s inside these calls (here 0.4 s each, over the 0.25 s loop timeout)."""
    waits = {
        "motion_enable": 0.4,
        "set_tcp_offset": 0.4,
        "set_tcp_load": 0.4,
        "set_collision_sensitivity": 0.4,
    }
    safety = SafetyConfig(tcp_offset=(0, 0, 0.05, 0, 0, 0), payload_kg=0.3, collision_sensitivity=2)
    backend, made = make(safety, delay_s=waits)
    with backend:  # --tcp-offset, --payload and --collision-sensitivity connect
        made[0].delay_s = {"get_joint_states": 0.4}  # a 100 Hz call that slow is a dead link
        with pytest.raises(XArmError, match=r"no answer within 0\.25 s \(safety\.call_timeout_s\)"):
            backend.read_joint_state()
    assert [c.args[0] for c in made[0].calls if c.name == "set_collision_sensitivity"] == [2]


# ----- 2. the user's originals: restored only when clean, kept on disk until then -------------


def test_no_restore_after_a_fault_reported_by_a_failed_command(caplog: pytest.LogCaptureFixture) -> None:
    """C31 arrives as the velocity command's code 1 before the error callback: still no restore."""
    backend, made = make(SafetyConfig(collision_sensitivity=5))
    backend.connect()
    api = made[0]
    api.collide()
    api.fail["vc_set_cartesian_velocity"] = 1  # the command fails before any report
    with pytest.raises(XArmError, match="error_code=31"):
        backend.send_body_velocity(np.array([0.01, 0, 0, 0, 0, 0]))
    with caplog.at_level(logging.ERROR):
        backend.disconnect()
    written = [n for n in after(api.names(), "vc_set_cartesian_velocity") if n not in READ_ONLY]
    assert written == ["emergency_stop"]  # the controller has stopped the arm; no setting written
    assert api.reduced[0] is True  # left as geoservo set it
    assert "left as geoservo set them (the controller reports error C31" in caplog.text
    saved = SettingsStore(backend.settings_store.path, "x").load()
    assert saved is not None and saved.reduced is not None and not saved.reduced.on
    assert saved.collision_sensitivity == 3


def test_the_originals_survive_a_run_that_could_not_restore(tmp_path: Path) -> None:
    """Run 1 faults; run 2 finds geoservo's leftovers on the controller and restores the file's values."""
    path = tmp_path / "xarm.json"
    safety = SafetyConfig(collision_sensitivity=5, tcp_offset=(0, 0, 0.1, 0, 0, 0))
    backend, made = make(safety, settings_path=path, tcp_offset=[1.0, 2.0, 3.0, 0.0, 0.0, 0.0])
    with pytest.raises(XArmError, match="C31"), backend:  # the fault no call raised: raised on the way out
        made[0]._callbacks["error_warn"][0]({"error_code": 31, "warn_code": 0})
        made[0].collide()
    data = json.loads(path.read_text())
    assert data["settings"]["collision_sensitivity"] == 3 and data["settings"]["tcp_offset"][:3] == [1, 2, 3]
    leftover = made[0].true_settings()
    assert leftover["collision_sensitivity"] == 5 and leftover["reduced"][0] is True

    def second_controller(api: FakeXArmAPI) -> None:  # the same arm, error cleared, leftovers on it
        api.reduced = [list(v) if isinstance(v, list) else v for v in leftover["reduced"]]
        api._collision_sensitivity = leftover["collision_sensitivity"]
        api._tcp_offset = list(leftover["tcp_offset"])

    clock = VirtualClock()
    made2, factory = fake_factory(clock=clock)

    def factory2(ip: str, is_radian: bool = False) -> FakeXArmAPI:
        api = factory(ip, is_radian=is_radian)
        second_controller(api)
        return api

    backend2 = XArmBackend(
        XArmConfig(ip="192.168.1.185"),
        factory2,
        safety=safety,
        clock=clock,
        sleep=clock.advance,
        settings_path=path,
    )
    with backend2:
        assert backend2.originals is not None and backend2.originals.collision_sensitivity == 3
    got = made2[0].true_settings()
    assert got["collision_sensitivity"] == 3 and got["tcp_offset"] == [1.0, 2.0, 3.0, 0.0, 0.0, 0.0]
    assert got["reduced"][:4] == FACTORY_REDUCED
    assert not path.exists()


def test_tcp_offset_payload_and_collision_settings_restored_in_the_sdks_order() -> None:
    safety = SafetyConfig(
        tcp_offset=(0, 0, 0.1, 0, 0, 0.2),
        payload_kg=0.4,
        payload_com=(0, 0, 0.02),
        collision_sensitivity=5,
        self_collision_detection=False,
    )
    backend, made = make(safety, tcp_offset=[0.0, 0.0, 60.0, 0.0, 0.0, 0.0])
    api = made  # filled on connect
    with backend:
        during = api[0].true_settings()
        assert during["tcp_offset"] == pytest.approx([0, 0, 100, 0, 0, 0.2]) and during["tcp_load"][0] == 0.4
    got = api[0].true_settings()
    assert got["tcp_offset"] == [0.0, 0.0, 60.0, 0.0, 0.0, 0.0]
    assert got["tcp_load"] == [0.82, [0.0, 0.0, 48.0]]
    assert got["collision_sensitivity"] == 3 and got["self_collision"] is True
    assert got["reduced"][:4] == FACTORY_REDUCED
    calls = api[0].calls
    i0 = max(i for i, c in enumerate(calls) if c.name == "vc_set_cartesian_velocity")
    tail = [c for c in calls[i0 + 1 :] if c.name not in READ_ONLY]
    order = [c.name for c in tail]
    assert order[:2] == ["set_mode", "set_state"] and tail[0].args[0] == 0  # position mode, ready
    assert order.index("set_reduced_mode") < order.index("set_tcp_offset") < order.index("set_tcp_load")
    assert order.index("set_tcp_load") < order.index("set_collision_sensitivity")
    assert order[-1] == "set_state"
    for c in tail:
        if c.name in ("set_tcp_offset", "set_tcp_load"):
            assert c.kwargs["wait"] is True
    assert not backend.settings_store.path.exists()


def test_dry_run_restores_nothing_and_saves_nothing(caplog: pytest.LogCaptureFixture, tmp_path: Path) -> None:
    path = tmp_path / "xarm.json"
    safety = SafetyConfig(collision_sensitivity=5, tcp_offset=(0, 0, 0.1, 0, 0, 0), payload_kg=0.2)
    backend, made = make(safety, XArmConfig(ip="1.2.3.4", dry_run=True), settings_path=path)
    with backend:
        backend.send_body_velocity(np.array([0.01, 0, 0, 0, 0, 0]))
    assert set(made[0].names()) <= READ_ONLY and not path.exists()
    # a file left by an unrestored run: logged, kept, nothing written
    SettingsStore(path, "1.2.3.4").save(ControllerSettings(collision_sensitivity=1))
    backend, made = make(safety, XArmConfig(ip="1.2.3.4", dry_run=True), settings_path=path)
    with caplog.at_level(logging.WARNING), backend:
        pass
    assert set(made[0].names()) <= READ_ONLY and path.exists()
    assert "did not restore" in caplog.text


def test_default_settings_path_per_controller(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.delenv("GEOSERVO_STATE_DIR", raising=False)
    monkeypatch.setenv("XDG_STATE_HOME", str(tmp_path))
    assert default_settings_path("192.168.1.185") == tmp_path / "geoservo" / "xarm_192.168.1.185.json"
    assert default_settings_path("127.0.0.1", 10000).name == "xarm_127.0.0.1_p10000.json"
    monkeypatch.setenv("GEOSERVO_STATE_DIR", str(tmp_path / "s"))
    assert default_settings_path("10.0.0.2") == tmp_path / "s" / "xarm_10.0.0.2.json"


# ----- 3. link loss: the report stream, timed-out calls, no stuck threads ----------------------


def test_report_stream_lost_is_a_fault() -> None:
    backend, made = make()
    with backend:
        backend.send_body_velocity(np.array([0.01, 0, 0, 0, 0, 0]))
        made[0].lose_reports()  # {'connected': True, 'reported': False}
        assert backend.fault is not None and "report stream lost" in str(backend.fault)
        with pytest.raises(XArmError, match=r"report stream lost.*collision would go unseen"):
            backend.read_joint_state()
    assert made[0].velocity_calls()[-1].args[0] == [0.0] * 6  # the control link still takes the stop


def _sdk_threads() -> int:
    return sum(1 for t in threading.enumerate() if t.name.startswith("xarm-sdk"))


def test_a_timed_out_call_is_a_dead_link_and_no_stop_piles_up(caplog: pytest.LogCaptureFixture) -> None:
    backend, made = make()
    api = made  # filled on connect
    backend.connect()
    try:
        backend.send_body_velocity(np.array([0.01, 0, 0, 0, 0, 0]))
        before = _sdk_threads()
        api[0].block["get_joint_states"] = 30.0  # hangs, holding the SDK's command lock
        with pytest.raises(XArmError) as info:
            backend.read_joint_state()
        msg = str(info.value)
        assert info.value.code == 3 and "no answer within 0.25 s" in msg
        assert (
            "the controller stops the arm by itself 0.50 s after the last velocity command (duration)" in msg
        )
        n = len(api[0].calls)
        with caplog.at_level(logging.ERROR):
            for _ in range(5):
                backend.stop()  # no second error, nothing queued behind the hung call
                backend.emergency_stop()
            backend.disconnect()
        assert [c.name for c in api[0].calls[n:] if c.name not in READ_ONLY] == []
        assert _sdk_threads() <= before + 1, "one call is left hanging, no more"
        assert "no stop sent" in caplog.text and "left as geoservo set them" in caplog.text
        assert backend.settings_store.path.exists()  # the originals wait for the next connect
    finally:
        api[0].release_blocked()


def test_sdk_code_3_is_a_dead_link_too() -> None:
    backend, made = make(fail={"vc_set_cartesian_velocity": 3})
    backend.connect()
    with pytest.raises(XArmError, match=r"code 3.*stops the arm by itself 0\.50 s after the last"):
        backend.send_body_velocity(np.array([0.01, 0, 0, 0, 0, 0]))
    backend.stop()
    backend.disconnect()  # no second error from the stop
    assert made[0].names().count("vc_set_cartesian_velocity") == 1 and "emergency_stop" not in made[0].names()


def test_link_lost_no_stop_can_be_sent() -> None:
    backend, made = make()
    backend.connect()
    backend.send_body_velocity(np.array([0.01, 0, 0, 0, 0, 0]))
    made[0].kill_link()
    with pytest.raises(XArmError, match=r"link to the control box was lost.*0\.50 s after the last"):
        backend.read_joint_state()
    backend.disconnect()  # the stop cannot be sent: one log line, no second error
    assert "emergency_stop" not in made[0].names()


def test_a_fault_no_call_raised_is_raised_by_disconnect() -> None:
    backend, made = make()
    backend.connect()
    made[0].lose_reports()
    with pytest.raises(XArmError, match="report stream lost"):
        backend.disconnect()
    assert not made[0].connected


# ----- 4. report-fed values: read after the first report; rotation counts ----------------------


def test_the_tcp_offset_is_read_after_the_first_report() -> None:
    """The SDK's tcp_offset holds zeros until the first 5 Hz report: the backend waits for it."""
    clock = VirtualClock()
    offset = [0.0, 0.0, 100.0, 0.0, 0.0, 0.3]  # a tool 10 cm out, turned 0.3 rad about z
    backend, made = make(clock=clock, first_report_s=0.35, tcp_offset=offset)
    t0 = clock()
    with backend:
        assert clock() - t0 >= 0.35
        np.testing.assert_allclose(backend.T_flange_tcp, pose_from_sdk(offset), atol=1e-12)
    assert made[0].reports >= 1


def test_no_report_is_refused() -> None:
    backend, made = make(first_report_s=1e9)
    with pytest.raises(XArmError, match=r"first report failed; no report from the controller within 3\.0 s"):
        backend.connect()
    assert set(made[0].names()) <= READ_ONLY


# ----- 5. the fence in the controller's terms: the TCP speed -------------------------------------


def test_reduced_tcp_speed_is_the_host_limits_at_the_tcp_point() -> None:
    safety = SafetyConfig(linear_speed_limit=0.05, angular_speed_limit=0.2, tcp_offset=(0, 0.0, 0.2, 0, 0, 0))
    backend, made = make(safety)
    with backend:
        pass
    speed = next(c for c in made[0].calls if c.name == "set_reduced_max_tcp_speed").args[0]
    assert speed == pytest.approx(1000 * (0.05 + 0.2 * 0.2) * 1.25)  # |v| + |w| |r|, 25 % above


# ----- 6. recovery and modes ---------------------------------------------------------------------


def test_an_engaged_emergency_stop_is_refused_naming_it() -> None:
    backend, made = make(config=XArmConfig(ip="1.2.3.4", clear_errors=True), estop=True)
    with pytest.raises(XArmError) as info:
        backend.connect()
    msg = str(info.value)
    assert "C1 (emergency stop button pushed) is still set after clean_error()" in msg
    assert "release the emergency stop" in msg and "\n" not in msg
    assert "motion_enable" not in made[0].names() and "set_mode" not in made[0].names()


def test_a_servo_error_is_cleared_after_motion_enable() -> None:
    backend, made = make(config=XArmConfig(ip="1.2.3.4", clear_errors=True), error_code=12)
    with backend:
        backend.send_body_velocity(np.array([0.01, 0, 0, 0, 0, 0]))
    names = made[0].names()
    assert names.index("motion_enable") < names.index("clean_error")
    assert made[0]._true_error == 0 and made[0].velocity_calls()


def test_the_mode_is_read_back_after_set_mode_5() -> None:
    backend, made = make(ignore_mode=True)  # the controller stays in mode 0
    with pytest.raises(XArmError, match=r"reports mode 0 \(position control mode\).*do nothing"):
        backend.connect()
    assert made[0].velocity_calls() == []
    assert made[0].reduced[0] is False  # what was written is restored


def test_a_mode_change_mid_run_is_a_fault(caplog: pytest.LogCaptureFixture) -> None:
    clock = VirtualClock()
    backend, made = make(clock=clock)
    backend.connect()
    backend.send_body_velocity(np.array([0.01, 0, 0, 0, 0, 0]))
    made[0].switch_mode(2)  # someone puts the arm in teach mode from xArm Studio
    clock.advance(0.25)
    with pytest.raises(XArmError, match=r"left Cartesian velocity mode 5 for mode 2 \(joint teaching mode\)"):
        backend.read_joint_state()
    with caplog.at_level(logging.ERROR):
        backend.disconnect()
    assert "someone else changed the controller's mode" in caplog.text  # left alone: someone has it
    assert made[0].true_settings()["mode"] == 2


def test_a_warning_does_not_stop_the_run(caplog: pytest.LogCaptureFixture) -> None:
    """With warning 11 flagged the raw setters return 2 (executed): logged, not an error."""
    backend, made = make(warn_code=11)
    with caplog.at_level(logging.WARNING), backend:
        backend.send_body_velocity(np.array([0.01, 0, 0, 0, 0, 0]))
    assert made[0].reduced[0] is False and made[0].velocity_calls()
    assert "warning 11 (controller command buffer full)" in caplog.text and "returned code 2" in caplog.text
    assert "clean_warn" not in made[0].names()  # cleared only with --clear-errors


def test_a_warning_the_call_raised_is_a_rejection() -> None:
    backend, made = make(warn_on={"set_reduced_tcp_boundary": 12})
    with pytest.raises(XArmError, match=r"set_reduced_tcp_boundary failed with code 2.*raised warning 12"):
        backend.connect()
    assert made[0].velocity_calls() == []
