"""xArm backend against a fake SDK: call sequence, units, error codes, missing extra."""

from __future__ import annotations

import inspect
import sys
from math import pi

import numpy as np
import pytest

from geoservo.hardware.errors import MissingExtraError, UnsafeCommandError, XArmError
from geoservo.hardware.interfaces import Arm
from geoservo.hardware.xarm import XArmBackend, XArmConfig, hint_for, twist_to_sdk_speeds

from .fakes import FakeXArmAPI, fake_factory

SETUP = [
    "__init__",
    "clean_warn",
    "clean_error",
    "motion_enable",
    "set_mode",
    "set_state",
    "set_tcp_offset",
    "set_tcp_load",
    "set_mode",
    "set_state",
]


def make(**fake_kwargs: object) -> tuple[XArmBackend, list[FakeXArmAPI]]:
    made, factory = fake_factory(**fake_kwargs)
    backend = XArmBackend(XArmConfig(ip="192.168.1.185"), factory, sleep=lambda s: None)
    return backend, made


def test_config_defaults_and_validation() -> None:
    cfg = XArmConfig(ip="10.0.0.2")
    assert cfg.tcp_load_kg == pytest.approx(0.028)
    assert cfg.tcp_load_com == (0.0, 0.0, 0.0)
    assert cfg.joint_speed_limit == pytest.approx(pi / 20)
    assert cfg.linear_speed_limit <= 0.1
    with pytest.raises(ValueError, match="mm/s"):
        XArmConfig(ip="10.0.0.2", linear_speed_limit=50.0)
    with pytest.raises(ValueError, match="ip"):
        XArmConfig(ip="")
    safety = XArmConfig(ip="10.0.0.2", linear_speed_limit=0.02).safety_config(
        depth_timeout_ms=300.0
    )
    assert safety.linear_speed_limit == 0.02 and safety.depth_timeout_ms == 300.0
    assert safety.joint_speed_limit == pytest.approx(pi / 20)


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
    assert setup[3].kwargs["enable"] is True
    assert setup[4].args[0] == 0 and setup[5].kwargs["state"] == 0
    assert setup[8].args[0] == 5, "Cartesian velocity mode is set_mode(5)"
    assert setup[9].kwargs["state"] == 0
    # the TCP load: kg, centre of gravity in mm
    assert setup[7].args[0] == pytest.approx(0.028)
    assert setup[7].args[1] == [0.0, 0.0, 0.0]
    assert setup[6].args[0] == [0.0] * 6 and setup[6].kwargs["is_radian"] is True


def test_tcp_load_com_is_sent_in_mm() -> None:
    made, factory = fake_factory()
    cfg = XArmConfig(ip="1.2.3.4", tcp_load_kg=0.5, tcp_load_com=(0.01, -0.002, 0.03))
    with XArmBackend(cfg, factory, sleep=lambda s: None):
        pass
    load = next(c for c in made[0].calls if c.name == "set_tcp_load")
    assert load.args[0] == pytest.approx(0.5)
    assert load.args[1] == pytest.approx([10.0, -2.0, 30.0])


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
    return [(c.name, c.args[0] if c.args else None) for c in api.calls[-2:]]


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
    backend, made = make(fail={"vc_set_cartesian_velocity": 1}, error_code=24)
    backend.connect()
    made[0].error_code = 24  # the controller raised "speed exceeds limit" after connecting
    with pytest.raises(XArmError) as info:
        backend.send_body_velocity(np.array([0.01, 0, 0, 0, 0, 0]))
    err = info.value
    assert err.call == "vc_set_cartesian_velocity" and err.code == 1
    assert err.error_code == 24 and err.warn_code == 0
    msg = str(err)
    assert "code 1" in msg and "error_code=24" in msg and "speed exceeds limit" in msg
    assert "Hint:" in msg
    with pytest.raises(XArmError):
        backend.disconnect()  # the zero-velocity command fails too: raised after disconnect
    assert "set_state" in made[0].names()[-3:]  # fallback stop set_state(4)
    assert made[0].names()[-1] == "disconnect" and not made[0].connected


def test_connect_failure_names_the_call_and_disconnects() -> None:
    backend, made = make(fail={"set_mode": 9})
    with pytest.raises(XArmError, match=r"set_mode\(0\) failed with code 9"):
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
    assert str(info.value) == (
        "the xArm backend needs the 'xarm' extra: pip install 'geoservo[xarm]'"
    )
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
    }
    for name, params in used.items():
        real = inspect.signature(getattr(XArmAPI, name)).parameters
        for p in params:
            assert p in real, f"XArmAPI.{name} has no parameter {p}"
    for attr in ("connected", "error_code", "warn_code", "mode", "state", "realtime_joint_speeds"):
        assert isinstance(inspect.getattr_static(XArmAPI, attr), property)
    init = inspect.signature(XArmAPI.__init__).parameters
    assert "is_radian" in init
