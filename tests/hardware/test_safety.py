"""Pure safety functions: limits, rate limit, finiteness, workspace, watchdogs."""

from __future__ import annotations

from math import pi

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from geoservo.hardware.errors import SafetyError, UnsafeCommandError, WatchdogTripped
from geoservo.hardware.safety import (
    DEPTH_WATCHDOG,
    SafetyConfig,
    SafetyMonitor,
    Watchdog,
    WorkspaceBox,
    check_finite,
    check_workspace,
    clip_torque,
    dls_inverse,
    joint_limit_scale,
    limit_body_velocity,
    rate_limit,
    safety_config,
    singularity_scale,
)

CFG = SafetyConfig()
#: The box of the face tests: +-0.8 m, z in [-0.2, 0.9], no reach sphere.
BOX = WorkspaceBox((-0.8, -0.8, -0.2), (0.8, 0.8, 0.9), reach_center=None)
finite = st.floats(-5.0, 5.0, allow_nan=False, allow_infinity=False)
twists = arrays(np.float64, 6, elements=finite)


class FakeClock:
    def __init__(self, t: float = 100.0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


def test_defaults_are_safe() -> None:
    assert CFG.joint_speed_limit == pytest.approx(pi / 20)
    assert CFG.linear_speed_limit == pytest.approx(0.05)
    assert CFG.angular_speed_limit == pytest.approx(0.2)
    assert CFG.workspace.lower == (-0.65, -0.65, 0.0)
    assert CFG.workspace.upper == (0.65, 0.65, 0.75)
    assert CFG.workspace.reach_radius == pytest.approx(0.7)  # the xArm6's reach
    assert CFG.depth_timeout_ms == pytest.approx(250.0)
    # tied to the real loop: 100 Hz commands, a 5-period watchdog, look-ahead = duration
    assert CFG.command_period_s == pytest.approx(0.01)
    assert CFG.loop_timeout_ms == pytest.approx(50.0)
    assert CFG.lookahead_s == CFG.command_duration_s == pytest.approx(0.5)
    assert SafetyConfig(command_rate_hz=250.0).loop_timeout_ms == pytest.approx(20.0)
    with pytest.raises(ValueError, match="looks like mm/s"):
        SafetyConfig(linear_speed_limit=50.0)
    with pytest.raises(ValueError, match="collision_sensitivity"):
        SafetyConfig(collision_sensitivity=7)
    with pytest.raises(ValueError, match="linear_speed_limit"):
        SafetyConfig(linear_speed_limit=-1.0)
    with pytest.raises(ValueError, match="lower < upper"):
        WorkspaceBox(lower=(0, 0, 0), upper=(1, -1, 1))


def test_error_hierarchy() -> None:
    assert issubclass(UnsafeCommandError, SafetyError)
    assert issubclass(WatchdogTripped, SafetyError)


def test_check_finite() -> None:
    np.testing.assert_array_equal(check_finite([1, 2, 3, 4, 5, 6]), np.arange(1.0, 7.0))
    with pytest.raises(UnsafeCommandError, match=r"twist has non-finite entries at \[1, 4\]"):
        check_finite([0, np.nan, 0, 0, np.inf, 0], "twist")
    with pytest.raises(UnsafeCommandError, match="6 entries"):
        check_finite([0, 0, 0], "twist")
    with pytest.raises(UnsafeCommandError, match="numeric"):
        check_finite(["a"] * 6, "twist")


def test_limit_under_limits_is_unchanged() -> None:
    xi = np.array([0.01, 0.02, -0.01, 0.05, 0.0, -0.05])
    out = limit_body_velocity(xi, None, CFG)
    np.testing.assert_array_equal(out.xi, xi)
    assert out.scale == 1.0 and out.binding == "none"


def test_limit_linear_and_angular() -> None:
    out = limit_body_velocity([0.3, 0.4, 0, 0, 0, 0], None, CFG)
    assert np.linalg.norm(out.xi[:3]) == pytest.approx(0.05)
    assert out.binding == "linear" and out.scale == pytest.approx(0.1)
    out = limit_body_velocity([0.001, 0, 0, 0, 1.0, 0], None, CFG)
    assert np.linalg.norm(out.xi[3:]) == pytest.approx(0.2) and out.binding == "angular"
    np.testing.assert_allclose(out.xi, 0.2 * np.array([0.001, 0, 0, 0, 1.0, 0]))


def test_limit_joint_speeds_through_the_jacobian() -> None:
    J = 0.1 * np.eye(6)  # 1 rad/s of each joint moves the flange 0.1 m/s: qd = 10 xi
    xi = np.array([0.01, 0.0, 0.0, 0.0, 0.0, 0.0])  # -> qd_1 = 0.1 rad/s < pi/20
    out = limit_body_velocity(xi, J, CFG)
    assert out.scale == 1.0
    xi = np.array([0.04, 0.0, 0.0, 0.0, 0.0, 0.0])  # -> qd_1 = 0.4 rad/s > pi/20
    out = limit_body_velocity(xi, J, CFG)
    assert out.binding == "joint"
    assert np.max(np.abs(out.qd)) == pytest.approx(pi / 20, rel=1e-4)
    np.testing.assert_allclose(out.xi, xi * out.scale)


@settings(max_examples=60, deadline=None)
@given(twists, arrays(np.float64, (6, 6), elements=st.floats(-1, 1)))
def test_limit_property(xi: np.ndarray, A: np.ndarray) -> None:
    J = np.eye(6) * 0.5 + 0.2 * A  # well-conditioned enough for the DLS to be near exact
    out = limit_body_velocity(xi, J, CFG)
    assert 0.0 <= out.scale <= 1.0
    np.testing.assert_allclose(out.xi, xi * out.scale)  # same direction
    assert np.linalg.norm(out.xi[:3]) <= CFG.linear_speed_limit * (1 + 1e-9)
    assert np.linalg.norm(out.xi[3:]) <= CFG.angular_speed_limit * (1 + 1e-9)
    qd = dls_inverse(J, CFG.damping) @ out.xi
    assert np.max(np.abs(qd)) <= CFG.joint_speed_limit * (1 + 1e-6)


def test_limit_refuses_bad_jacobian() -> None:
    with pytest.raises(UnsafeCommandError, match="Jacobian"):
        limit_body_velocity(np.zeros(6), np.full((6, 6), np.nan), CFG)
    with pytest.raises(UnsafeCommandError, match=r"\(6, n\)"):
        limit_body_velocity(np.zeros(6), np.eye(3), CFG)


def test_rate_limit_scalar_and_pair() -> None:
    prev = np.zeros(6)
    out = rate_limit([1.0, 0, 0, 0, 0, 0], prev, 0.01)
    np.testing.assert_allclose(out, [0.01, 0, 0, 0, 0, 0])
    out = rate_limit([1.0, 0, 0, 1.0, 0, 0], prev, (0.01, 0.5))
    assert np.linalg.norm(out[:3]) == pytest.approx(0.01)
    assert np.linalg.norm(out[3:]) <= 0.5
    np.testing.assert_allclose(rate_limit([0.001] * 6, prev, 1.0), [0.001] * 6)


@given(twists, twists, st.floats(0.0, 1.0))
def test_rate_limit_property(xi: np.ndarray, prev: np.ndarray, m: float) -> None:
    out = rate_limit(xi, prev, m)
    assert np.linalg.norm(out - prev) <= m + 1e-9
    # on the segment from prev to xi
    d = xi - prev
    if np.linalg.norm(d) > 0:
        s = float(np.dot(out - prev, d) / np.dot(d, d))
        assert -1e-9 <= s <= 1 + 1e-9
        np.testing.assert_allclose(out, prev + s * d, atol=1e-9)


def _pose(p: tuple[float, float, float], R: np.ndarray | None = None) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = p
    if R is not None:
        T[:3, :3] = R
    return T


def test_workspace_inside_edge_and_outside() -> None:
    box = BOX
    xi = np.array([0.05, 0, 0, 0, 0, 0])
    np.testing.assert_array_equal(check_workspace(_pose((0.3, 0, 0.4)), xi, 0.1, box), xi)
    # at the +x face, moving out: refused
    np.testing.assert_array_equal(check_workspace(_pose((0.799, 0, 0.4)), xi, 0.1, box), 0)
    # at the +x face, moving back in: allowed
    np.testing.assert_array_equal(check_workspace(_pose((0.799, 0, 0.4)), -xi, 0.1, box), -xi)
    # outside, moving back towards the box: allowed; moving further out: refused
    np.testing.assert_array_equal(check_workspace(_pose((0.9, 0, 0.4)), -xi, 0.1, box), -xi)
    np.testing.assert_array_equal(check_workspace(_pose((0.9, 0, 0.4)), xi, 0.1, box), 0)


def test_workspace_uses_the_flange_rotation() -> None:
    box = BOX
    Rz = np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])  # flange x axis = base y axis
    xi = np.array([0.05, 0, 0, 0, 0, 0])
    at_y_face = _pose((0.0, 0.799, 0.4), Rz)
    np.testing.assert_array_equal(check_workspace(at_y_face, xi, 0.1, box), 0)
    np.testing.assert_array_equal(check_workspace(_pose((0.0, 0.799, 0.4)), xi, 0.1, box), xi)


def test_workspace_box_distance() -> None:
    box = BOX
    assert box.contains((0, 0, 0)) and not box.contains((0, 0, 1.0))
    assert box.distance((0, 0, 1.0)) == pytest.approx(0.1)
    # the default: box and reach sphere (0.7 m about the shoulder at z = 0.267 m)
    ws = WorkspaceBox()
    assert ws.contains((0.0, 0.6, 0.267)) and not ws.contains((0.6, 0.6, 0.267))  # a corner, out of reach
    assert ws.distance((0.6, 0.6, 0.267)) == pytest.approx(np.hypot(0.6, 0.6) - 0.7)
    assert ws.distance((0.0, 0.3, -0.05)) == pytest.approx(0.05)  # below the mounting plane


def test_paper_poses_flange_and_camera_are_inside_the_default_workspace() -> None:
    """The recorded xArm6 poses (reference data) are inside the default box, camera included."""
    from geoservo.robot.model import ArmModel, forward_kinematics
    from geoservo.scenario import load_scenario

    model, s = ArmModel.build(), load_scenario()
    data = model.create_data()
    cam = s.camera.T_flange_cam.translation
    for q in [s.target_q, *(p.q for p in s.initial)]:
        T = forward_kinematics(model, data, np.asarray(q)).matrix
        assert CFG.workspace.contains(T[:3, 3]) and CFG.workspace.contains(T[:3, :3] @ cam + T[:3, 3])
        # and moving on at full speed for the look-ahead does not trip it
        xi = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
        np.testing.assert_array_equal(
            check_workspace(T, xi, CFG.lookahead_s, CFG.workspace, [[0, 0, 0], cam]), xi
        )


def test_workspace_guards_the_camera_too() -> None:
    """The flange stays inside but a camera 0.1 m ahead of it would leave: refused."""
    box = BOX
    T = _pose((0.7, 0.0, 0.4))  # flange 0.1 m from the +x face
    xi = np.array([0.1, 0, 0, 0, 0, 0])  # 0.05 m in the 0.5 s look-ahead
    assert np.array_equal(check_workspace(T, xi, 0.5, box), xi)  # flange only: fine
    cam = [[0.0, 0.0, 0.0], [0.08, 0.0, 0.0]]  # camera 8 cm ahead along flange x
    np.testing.assert_array_equal(check_workspace(T, xi, 0.5, box, cam), 0)
    # rotation alone swings the camera: w x r = (0, 0, 1) x (0.08, 0, 0) = (0, 0.08, 0) m/s
    T2 = _pose((0.0, 0.77, 0.4))
    spin = np.array([0, 0, 0, 0, 0, 1.0])
    np.testing.assert_array_equal(check_workspace(T2, spin, 0.5, box), spin)
    np.testing.assert_array_equal(check_workspace(T2, spin, 0.5, box, cam), 0)


def test_monitor_guards_a_tcp_point_under_rotation() -> None:
    """A 0.2 m tool: a pure rotation that keeps the flange in place swings the TCP out of the box.

    The controller checks its TCP boundary (the same box) at the TCP, so the
    host guards that point too (``GuardedArm`` adds ``T_flange_tcp``'s origin).
    """
    box = WorkspaceBox(reach_center=None)  # y in [-0.65, 0.65]
    cfg = SafetyConfig(linear_accel_limit=100.0, angular_accel_limit=100.0, workspace=box)
    tcp = [0.0, 0.0, 0.2]
    T = _pose((0.0, -0.64, 0.5))  # flange and TCP 1 cm inside the -y face
    # about flange x at 0.2 rad/s: w x r = (0.2, 0, 0) x (0, 0, 0.2) = (0, -0.04, 0) m/s, 2 cm in 0.5 s
    spin = np.array([0, 0, 0, 0.2, 0, 0])
    assert box.contains(T[:3, 3] + tcp)
    np.testing.assert_array_equal(check_workspace(T, spin, cfg.lookahead_s, box), spin)  # flange only
    np.testing.assert_array_equal(check_workspace(T, spin, cfg.lookahead_s, box, [[0, 0, 0], tcp]), 0)
    clock = FakeClock()
    monitor = SafetyMonitor(cfg, clock, points_flange=[[0, 0, 0], tcp])
    out = monitor.filter(spin, T_base_flange=T)
    assert out.binding == "workspace" and np.all(out.xi == 0)
    clock.t += 0.01
    back = monitor.filter(-spin, T_base_flange=T)  # swinging the TCP back inside is allowed
    np.testing.assert_allclose(back.xi, -spin)


def test_joint_limit_scale_ramps_to_zero_before_the_limit() -> None:
    cfg = SafetyConfig(joint_margin=0.05, joint_slow_zone=0.25)
    lo, hi = -np.ones(6), np.ones(6)
    fast = np.full(6, 0.0)
    fast[2] = cfg.joint_speed_limit
    # far from the limit: untouched
    assert joint_limit_scale(np.zeros(6), fast, lo, hi, cfg) == (1.0, None)
    # half-way through the slow zone: half speed, joint 3 named
    q = np.zeros(6)
    q[2] = 1.0 - 0.05 - 0.125
    s, j = joint_limit_scale(q, fast, lo, hi, cfg)
    assert s == pytest.approx(0.5) and j == 2
    # inside the margin: no motion towards the limit, but away from it is free
    q[2] = 0.97
    assert joint_limit_scale(q, fast, lo, hi, cfg)[0] == 0.0
    assert joint_limit_scale(q, -fast, lo, hi, cfg) == (1.0, None)
    # the allowed speed, not the commanded one, is what is bounded
    s, _ = joint_limit_scale(np.array([0, 0, 0.9, 0, 0, 0]), 10 * fast, lo, hi, cfg)
    assert s * 10 * cfg.joint_speed_limit == pytest.approx(cfg.joint_speed_limit * (0.1 - 0.05) / 0.25)


def test_singularity_scale() -> None:
    cfg = SafetyConfig(singular_sigma=0.05)
    J = np.diag([1.0, 1.0, 1.0, 1.0, 1.0, 0.02])
    s, sigma = singularity_scale(J, cfg)
    assert sigma == pytest.approx(0.02) and s == pytest.approx(0.4)
    assert singularity_scale(np.eye(6), cfg) == (1.0, pytest.approx(1.0))


@pytest.mark.parametrize("rate_hz", [250.0, 100.0])
def test_accel_limit_in_physical_units_at_250_and_100_hz(rate_hz: float) -> None:
    """The same physical ramp (m/s^2, rad/s^2) at either loop rate."""
    cfg = SafetyConfig(command_rate_hz=rate_hz)
    clock = FakeClock()
    mon = SafetyMonitor(cfg, clock)
    want = np.array([1.0, 0, 0, 0, 0, 1.0])
    dt = 1.0 / rate_hz
    outs, ts = [], []
    for _ in range(int(0.5 * rate_hz)):
        clock.t += dt
        outs.append(mon.filter(want).xi)
        ts.append(clock.t)
    v = np.linalg.norm(np.asarray(outs)[:, :3], axis=1)
    w = np.linalg.norm(np.asarray(outs)[:, 3:], axis=1)
    a_lin = np.diff(np.concatenate([[0.0], v])) / dt
    a_ang = np.diff(np.concatenate([[0.0], w])) / dt
    assert a_lin.max() <= cfg.linear_accel_limit * (1 + 1e-9)
    assert a_ang.max() <= cfg.angular_accel_limit * (1 + 1e-9)
    # 0.05 m/s at 0.25 m/s^2: full speed after 0.2 s, at either rate
    t_full = ts[int(np.argmax(v >= cfg.linear_speed_limit - 1e-12))] - (ts[0] - dt)
    assert t_full == pytest.approx(cfg.linear_speed_limit / cfg.linear_accel_limit, abs=dt + 1e-9)
    assert v.max() == pytest.approx(cfg.linear_speed_limit)


def test_accel_limit_ignores_a_late_command_gap() -> None:
    """A late command may change by at most one period's worth (not the whole gap's)."""
    cfg = SafetyConfig()
    clock = FakeClock()
    mon = SafetyMonitor(cfg, clock)
    clock.t += 0.01
    first = mon.filter(np.array([1.0, 0, 0, 0, 0, 0])).xi
    clock.t += 0.04  # 4 periods late (inside the 5-period watchdog)
    second = mon.filter(np.array([1.0, 0, 0, 0, 0, 0])).xi
    assert np.linalg.norm(second - first) == pytest.approx(cfg.linear_accel_limit * 0.01)


def test_safety_table_parsing() -> None:
    cfg = safety_config(
        {
            "linear_speed_limit": 0.03,
            "workspace_lower": [-0.5, -0.5, 0.05],
            "workspace_upper": [0.5, 0.5, 0.6],
            "tcp_offset": [0, 0, 0.1, 0, 0, 0],
            "payload_kg": 0.3,
            "reduced_mode": False,
            "collision_sensitivity": 2,
            "command_rate_hz": None,  # not given: keeps the base value
        }
    )
    assert cfg.linear_speed_limit == 0.03 and cfg.command_rate_hz == 100.0
    assert cfg.workspace.lower == (-0.5, -0.5, 0.05) and cfg.workspace.upper == (0.5, 0.5, 0.6)
    assert cfg.tcp_offset == (0, 0, 0.1, 0, 0, 0) and cfg.payload_kg == 0.3
    assert cfg.reduced_mode is False and cfg.collision_sensitivity == 2
    # layers: a later source overrides only what it gives
    top = safety_config({"payload_kg": 0.5}, cfg)
    assert top.payload_kg == 0.5 and top.linear_speed_limit == 0.03
    for bad, match in [
        ({"max_speed": 1}, r"unknown key\(s\) \['max_speed'\]"),
        ({"linear_speed_limit": "fast"}, "safety.linear_speed_limit: expected a number"),
        ({"tcp_offset": [0, 0, 100, 0, 0, 0]}, "looks like mm"),
        ({"workspace_lower": [1, 1, 1]}, "lower < upper"),
        ({"reduced_mode": 1}, "safety.reduced_mode: expected true or false"),
        ({"collision_sensitivity": 9}, "integer 0-5"),
    ]:
        with pytest.raises(ValueError, match=match):
            safety_config(bad)


def test_clip_torque() -> None:
    np.testing.assert_allclose(clip_torque([100, -100, 1, 0, 0, 0], 50), [50, -50, 1, 0, 0, 0])
    with pytest.raises(UnsafeCommandError):
        clip_torque([np.nan] * 6, 50)


def test_watchdog_trips_and_feeds() -> None:
    clock = FakeClock()
    wd = Watchdog(500, clock, name="depth watchdog")
    wd.check()
    clock.t += 0.4
    wd.check()
    clock.t += 0.2  # 600 ms since construction, never fed
    with pytest.raises(WatchdogTripped, match="depth watchdog tripped: started"):
        wd.check()
    wd.feed()
    wd.check()
    clock.t += 0.3
    wd.feed(clock.t - 0.25)  # a frame stamped 250 ms ago on the same clock
    assert wd.age_ms() == pytest.approx(250.0)
    clock.t += 0.3
    assert wd.expired()
    with pytest.raises(WatchdogTripped, match="last fed 550 ms ago, limit 500 ms"):
        wd.check()
    with pytest.raises(ValueError):
        Watchdog(0)


def test_monitor_chain_ramps_within_limits() -> None:
    clock = FakeClock()
    mon = SafetyMonitor(CFG, clock)
    want = np.array([1.0, 0, 0, 0, 0, 1.0])
    outs = []
    for _ in range(40):
        clock.t += 0.01
        outs.append(mon.filter(want).xi)
    outs_a = np.asarray(outs)
    steps = np.diff(np.vstack([np.zeros(6), outs_a]), axis=0)
    dv, dw = CFG.max_delta(0.01)
    assert np.all(np.linalg.norm(steps[:, :3], axis=1) <= dv + 1e-12)
    assert np.all(np.linalg.norm(steps[:, 3:], axis=1) <= dw + 1e-12)
    assert np.all(np.linalg.norm(outs_a[:, :3], axis=1) <= CFG.linear_speed_limit + 1e-12)
    assert np.all(np.linalg.norm(outs_a[:, 3:], axis=1) <= CFG.angular_speed_limit + 1e-12)
    # it reaches the limit after enough steps, pointing where asked
    assert np.linalg.norm(outs_a[-1][:3]) == pytest.approx(CFG.linear_speed_limit)


def test_monitor_watchdogs() -> None:
    clock = FakeClock()
    mon = SafetyMonitor(CFG, clock)
    clock.t += 10.0
    mon.check_watchdogs()  # nothing armed yet: no camera, no command
    mon.filter(np.zeros(6))
    clock.t += 0.045
    mon.filter(np.zeros(6))  # 45 ms < 5 periods of 10 ms
    clock.t += 0.055
    with pytest.raises(
        WatchdogTripped, match="loop-period watchdog tripped: last fed 55 ms ago, limit 50 ms"
    ) as loop_trip:
        mon.filter(np.zeros(6))
    assert loop_trip.value.watchdog == "loop-period watchdog"
    mon.reset()
    mon.feed_depth(index=1)
    clock.t += 0.3
    mon.feed_depth(index=1)  # same frame again: not fresh
    clock.t += 0.3
    with pytest.raises(WatchdogTripped, match="depth") as depth_trip:
        mon.check_watchdogs()
    assert depth_trip.value.watchdog == DEPTH_WATCHDOG  # which stream went quiet, for the caller
    mon.feed_depth(index=2)
    mon.check_watchdogs()


def test_monitor_workspace_zeroes() -> None:
    mon = SafetyMonitor(CFG, FakeClock())
    out = mon.filter(np.array([0.01, 0, 0, 0, 0, 0]), None, _pose((0.65, 0.0, 0.3)))
    np.testing.assert_array_equal(out.xi, 0)
    assert out.binding == "workspace"


def test_scenario_safety_table() -> None:
    import tomllib
    from importlib import resources

    from geoservo.scenario import ScenarioError, parse_scenario

    base = tomllib.loads((resources.files("geoservo") / "scenarios" / "paper.toml").read_text())
    s = parse_scenario({**base, "safety": {"linear_speed_limit": 0.02, "workspace_upper": [0.5, 0.5, 0.6]}})
    assert s.safety.linear_speed_limit == 0.02 and s.safety.workspace.upper == (0.5, 0.5, 0.6)
    assert parse_scenario(base).safety is None  # no [safety] table: the simulated arm runs unguarded
    with pytest.raises(ScenarioError, match=r"safety: unknown key\(s\) \['speed'\]"):
        parse_scenario({**base, "safety": {"speed": 1.0}})
    with pytest.raises(ScenarioError, match=r"safety\.payload_kg must be 0-5 kg"):
        parse_scenario({**base, "safety": {"payload_kg": 28.0}})
