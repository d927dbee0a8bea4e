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
    SafetyConfig,
    SafetyMonitor,
    Watchdog,
    WorkspaceBox,
    check_finite,
    check_workspace,
    clip_torque,
    dls_inverse,
    limit_body_velocity,
    rate_limit,
)

CFG = SafetyConfig()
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
    assert CFG.workspace.lower == (-0.8, -0.8, -0.2)
    assert CFG.workspace.upper == (0.8, 0.8, 0.9)
    assert CFG.depth_timeout_ms == pytest.approx(500.0)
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
    box = WorkspaceBox()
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
    box = WorkspaceBox()
    Rz = np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])  # flange x axis = base y axis
    xi = np.array([0.05, 0, 0, 0, 0, 0])
    at_y_face = _pose((0.0, 0.799, 0.4), Rz)
    np.testing.assert_array_equal(check_workspace(at_y_face, xi, 0.1, box), 0)
    np.testing.assert_array_equal(check_workspace(_pose((0.0, 0.799, 0.4)), xi, 0.1, box), xi)


def test_workspace_box_distance() -> None:
    box = WorkspaceBox()
    assert box.contains((0, 0, 0)) and not box.contains((0, 0, 1.0))
    assert box.distance((0, 0, 1.0)) == pytest.approx(0.1)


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
    for _ in range(10):
        clock.t += 0.05
        outs.append(mon.filter(want).xi)
    outs_a = np.asarray(outs)
    steps = np.diff(np.vstack([np.zeros(6), outs_a]), axis=0)
    assert np.all(np.linalg.norm(steps[:, :3], axis=1) <= CFG.max_linear_delta + 1e-12)
    assert np.all(np.linalg.norm(steps[:, 3:], axis=1) <= CFG.max_angular_delta + 1e-12)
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
    clock.t += 0.45
    mon.filter(np.zeros(6))  # 450 ms < 100 + 400 ms
    clock.t += 0.55
    with pytest.raises(WatchdogTripped, match="loop-period"):
        mon.filter(np.zeros(6))
    mon.reset()
    mon.feed_depth(index=1)
    clock.t += 0.3
    mon.feed_depth(index=1)  # same frame again: not fresh
    clock.t += 0.3
    with pytest.raises(WatchdogTripped, match="depth"):
        mon.check_watchdogs()
    mon.feed_depth(index=2)
    mon.check_watchdogs()


def test_monitor_workspace_zeroes() -> None:
    mon = SafetyMonitor(CFG, FakeClock())
    out = mon.filter(np.array([0.01, 0, 0, 0, 0, 0]), None, _pose((0.8, 0.0, 0.4)))
    np.testing.assert_array_equal(out.xi, 0)
    assert out.binding == "workspace"
