"""xArm backend against a fake SDK: call sequence, units, error codes, missing extra."""

from __future__ import annotations

import inspect
import sys
from math import pi

import numpy as np
import pytest

from geoservo.hardware.errors import MissingExtraError, UnsafeCommandError, XArmError
from geoservo.hardware.interfaces import Arm
from geoservo.hardware.safety import SafetyConfig
from geoservo.hardware.xarm import (
    XArmBackend,
    XArmConfig,
    flange_to_tcp_twist,
    hint_for,
    pose_from_sdk,
    pose_to_sdk,
    twist_to_sdk_speeds,
)
from geoservo.lie import SE3

from .fakes import READ_ONLY, FakeXArmAPI, fake_factory

SETUP = [
    "__init__",
    "register_error_warn_changed_callback",
    "register_connect_changed_callback",
    "get_err_warn_code",
    "motion_enable",
    "set_mode",
    "set_state",
    "get_reduced_states",
    "set_reduced_max_tcp_speed",
    "set_reduced_max_joint_speed",
    "set_reduced_tcp_boundary",
    "set_fence_mode",
    "set_reduced_mode",
    "get_reduced_states",
    "set_mode",
    "set_state",
]


def make(
    safety: SafetyConfig | None = None, config: XArmConfig | None = None, **fake_kwargs: object
) -> tuple[XArmBackend, list[FakeXArmAPI]]:
    made, factory = fake_factory(**fake_kwargs)
    cfg = config or XArmConfig(ip="192.168.1.185")
    backend = XArmBackend(cfg, factory, safety=safety, sleep=lambda s: None)
    return backend, made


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
    assert setup[4].kwargs["enable"] is True
    assert setup[5].args[0] == 0 and setup[6].kwargs["state"] == 0
    assert setup[-2].args[0] == 5, "Cartesian velocity mode is set_mode(5)"
    assert setup[-1].kwargs["state"] == 0
    # neither the TCP offset nor the payload is overwritten when not given
    assert "set_tcp_offset" not in names and "set_tcp_load" not in names
    assert api.tcp_load == [0.82, [0.0, 0.0, 48.0]]


def test_tcp_offset_and_load_written_when_given_in_mm() -> None:
    safety = SafetyConfig(payload_kg=0.5, payload_com=(0.01, -0.002, 0.03), tcp_offset=(0, 0, 0.1, 0, 0, 0))
    backend, made = make(safety)
    with backend:
        pass
    load = next(c for c in made[0].calls if c.name == "set_tcp_load")
    assert load.args[0] == pytest.approx(0.5)
    assert load.args[1] == pytest.approx([10.0, -2.0, 30.0])
    off = next(c for c in made[0].calls if c.name == "set_tcp_offset")
    assert off.args[0] == pytest.approx([0.0, 0.0, 100.0, 0, 0, 0]) and off.kwargs["is_radian"] is True
    np.testing.assert_allclose(backend.T_flange_tcp[:3, 3], [0, 0, 0.1])


def test_reduced_mode_set_from_the_limits_and_restored() -> None:
    safety = SafetyConfig(linear_speed_limit=0.04, joint_speed_limit=0.2)
    lo, hi = -np.full(6, 2.0), np.full(6, 2.0)
    made, factory = fake_factory()
    backend = XArmBackend(XArmConfig(ip="1.2.3.4"), factory, safety=safety, joint_limits=(lo, hi))
    backend._sleep = lambda s: None
    before = None
    with backend:
        api = made[0]
        before = api.reduced  # replaced by the writes (a list per setting)
        r = api.reduced
        assert r[0] is True and r[5] is True  # reduced mode and fence on
        assert r[2] == pytest.approx(40.0 * 1.25)  # mm/s, above the host limit
        assert r[3] == pytest.approx(0.2 * 1.25)
        assert r[1] == [650, -650, 650, -650, 750, 0]  # [x_max, x_min, ...] mm
        assert r[4][:2] == pytest.approx([-2.0 + 0.025, 2.0 - 0.025])  # half the joint margin
        assert backend.reduced_state is not None and backend.reduced_state.on
    r = made[0].reduced
    assert r[0] is False and r[5] is False and r[2] == 1000.0 and r[3] == 3.14
    assert r[1] == [750, -750, 750, -750, 900, -200]
    names = made[0].names()
    assert names.index("vc_set_cartesian_velocity") < names.index(
        "set_reduced_mode", names.index("set_mode", 6) + 1
    )
    assert before is not None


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
    backend, made = make(config=XArmConfig(ip="1.2.3.4", clear_errors=True), error_code=31, warn_code=2)
    with backend:
        pass
    names = made[0].names()
    assert names.index("clean_error") < names.index("motion_enable")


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
    made, factory = fake_factory(qd=(0.1,) * 6)
    cfg = XArmConfig(ip="1.2.3.4", use_joint_states=False)
    with XArmBackend(cfg, factory, sleep=lambda s: None) as backend:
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
        "release_error_warn_changed_callback": ["callback"],
        "release_connect_changed_callback": ["callback"],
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
    for attr in (*attrs, "version_number", "tcp_offset", "collision_sensitivity"):
        assert isinstance(inspect.getattr_static(XArmAPI, attr), property)
    init = inspect.signature(XArmAPI.__init__).parameters
    assert "is_radian" in init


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
        assert len(api._callbacks["error_warn"]) == 1 and len(api._callbacks["connect"]) == 1
        assert backend.fault is None
        api._callbacks["error_warn"][0]({"error_code": 31, "warn_code": 0})  # the report thread
        assert backend.fault is not None and backend.fault.error_code == 31
        with pytest.raises(XArmError, match=r"C31 \(collision caused abnormal current\)"):
            backend.read_joint_state()  # raised at the next call, though reads report 0
    assert api._callbacks == {"error_warn": [], "connect": []}
    assert "emergency_stop" in api.names()  # the stop after a controller error
