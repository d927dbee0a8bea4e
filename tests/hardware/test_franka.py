"""The Franka backend and its 1 kHz loop against franky-sim, through the real libfranka (pylibfranka).

``franky-sim -s mujoco`` runs in its own process for the module (as a robot is its own
machine) and serves libfranka's TCP + UDP protocol on the first free loopback address
(127.0.0.1, else 127.0.0.2, ...), so modules and sessions side by side each get their own.
It adds gravity compensation to the commanded torques and clips them, as the FR3 does.

The plumbing is checked with controllers of the tests' own (zero torque, a joint PD),
independent of geoservo's law. No wall-clock assertions: timings go to the summaries.
"""

from __future__ import annotations

import sys
import threading
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest

from geoservo.hardware.errors import MissingExtraError
from geoservo.hardware.franka import FrankaBackend, FrankaConfig, FrankaError, FrankaState
from geoservo.hardware.franka_loop import (
    CallbackTimer,
    ControlLoop,
    CycleGuard,
    Finish,
    LoopSettings,
    Sample,
)
from geoservo.hardware.franka_sim import franky_sim as run_franky_sim
from geoservo.hardware.franka_sim import unavailable
from geoservo.hardware.safety import WorkspaceBox

#: libfranka's joint impedance example gains (N m/rad, N m s/rad).
KP = np.array([600.0, 600.0, 600.0, 600.0, 250.0, 150.0, 50.0])
KD = np.array([50.0, 50.0, 50.0, 50.0, 30.0, 25.0, 15.0])
#: an integral term near the target against franky-sim's joint friction (up to 1.1 N m), N m/(rad s).
KI = np.array([10000.0, 10000.0, 10000.0, 10000.0, 5000.0, 3000.0, 1000.0])


@pytest.fixture(scope="module")
def franky_sim() -> Iterator[str]:
    """The address of a franky-sim server running for this module (its own process)."""
    why = unavailable()
    if why is not None:
        pytest.skip(why)
    with run_franky_sim() as host:
        yield host


@pytest.fixture
def backend(franky_sim: str) -> Iterator[FrankaBackend]:
    b = FrankaBackend(FrankaConfig(franky_sim))
    with b:
        yield b


class JointPD:
    """``tau = Kp (q_ref - q) - Kd (dq - dq_ref) + Ki z`` (the robot adds gravity) along a
    minimum-jerk path from where the first sample finds the arm to ``target`` (at most ``speed``
    rad/s on average, in the robot's time), the integral ``z`` of the error winding once the path
    has ended (it takes the joint friction); :class:`Finish` once within ``tol`` and still."""

    def __init__(
        self, target: np.ndarray, tol: float = 2e-4, finish: bool = True, speed: float = 0.4
    ) -> None:
        self.target = np.asarray(target, dtype=np.float64)
        self.tol = tol
        self.finish = finish
        self.speed = speed
        self.cycles = 0
        self._start: tuple[float, np.ndarray, float] | None = None
        self._z = np.zeros(7)

    def reference(self, t: float, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if self._start is None:
            self._start = (t, q.copy(), max(0.2, float(np.abs(self.target - q).max()) / self.speed))
        t0, q0, T = self._start
        x = min(max((t - t0) / T, 0.0), 1.0)
        s, ds = 10 * x**3 - 15 * x**4 + 6 * x**5, (30 * x**2 - 60 * x**3 + 30 * x**4) / T
        return q0 + s * (self.target - q0), ds * (self.target - q0)

    def __call__(self, s: Sample) -> np.ndarray:
        self.cycles += 1
        q_ref, dq_ref = self.reference(s.robot_t, s.q)
        err = self.target - s.q
        if self.finish and np.abs(err).max() < self.tol and np.abs(s.dq).max() < 0.005:
            raise Finish("at the target")
        assert self._start is not None
        if s.robot_t >= self._start[0] + self._start[2]:  # the path has ended: wind the integral
            self._z = np.clip(self._z + err * s.duration_s, -3.0 / KI, 3.0 / KI)
        return KP * (q_ref - s.q) - KD * (s.dq - dq_ref) + KI * self._z


def zero(s: Sample) -> np.ndarray:
    return np.zeros(7)


def move_to(backend: FrankaBackend, q: np.ndarray, tol: float = 2e-4, max_cycles: int = 20000) -> ControlLoop:
    """Drive the arm to ``q`` with the joint PD; returns the ended loop."""
    loop = backend.run(JointPD(q, tol), LoopSettings(max_cycles=max_cycles))
    assert loop.wait(max_cycles / 400 + 10)
    loop.join()
    loop.check()
    return loop


# ----- without the simulator -----------------------------------------------------------


def test_config_checks_and_realtime_choice() -> None:
    assert not FrankaConfig("127.0.0.1").enforce_realtime
    assert not FrankaConfig("localhost").enforce_realtime
    assert FrankaConfig("172.16.0.2").enforce_realtime
    assert not FrankaConfig("172.16.0.2", realtime="ignore").enforce_realtime
    assert FrankaConfig("127.0.0.1", realtime="enforce").enforce_realtime
    with pytest.raises(ValueError, match=r"franka\.ip"):
        FrankaConfig("")
    with pytest.raises(ValueError, match="realtime"):
        FrankaConfig("127.0.0.1", realtime="sometimes")  # type: ignore[arg-type]


def test_without_the_extra_connect_names_it(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "pylibfranka", None)
    with pytest.raises(MissingExtraError, match=r"pip install 'geoservo\[franka\]'"):
        FrankaBackend(FrankaConfig("127.0.0.1")).connect()


def test_timer_counts_overruns_and_missed_robot_cycles() -> None:
    t = CallbackTimer(16, step_budget_ms=0.9, period_budget_ms=1.5)
    for i in range(40):
        t.record(
            0.2 if i % 10 else 1.2, None if i == 0 else (1.0 if i % 20 else 3.0), 1e-3 if i % 20 else 3e-3
        )
    s = t.summary()
    assert s["cycles"] == 40 and s["step_overruns"] == 4 and s["period_overruns"] == 1
    assert s["missed_robot_cycles"] == 2 * 2  # two states 3 ms after the previous one
    assert s["step_ms"]["max"] == 1.2 and s["period_ms"]["max"] == 3.0
    assert s["step_ms"]["p50"] == pytest.approx(0.2)


class _FakeModel:
    """libfranka's Model for the guard: a fixed zero Jacobian (column-major 6 x 7)."""

    def __init__(self, J: np.ndarray) -> None:
        self.J = J

    def zero_jacobian(self, state: Any) -> list[float]:
        return list(self.J.reshape(-1, order="F"))


class _State:
    def __init__(self, F_T_EE: np.ndarray) -> None:
        self.F_T_EE = list(F_T_EE.reshape(-1, order="F"))


def _sample(q: np.ndarray, dq: np.ndarray, O_T_EE: np.ndarray, F_T_EE: np.ndarray) -> Sample:
    return Sample(0, 0.0, 0.0, q, dq, O_T_EE, 1e-3, _State(F_T_EE))


def test_guard_verdicts() -> None:
    q = np.array([0.0, 0.0, 0.0, -1.57, 0.0, 1.57, 0.785])
    T = np.eye(4)
    T[:3, 3] = [0.5, 0.0, 0.5]
    F_T_EE = np.eye(4)
    F_T_EE[2, 3] = 0.1
    J = np.zeros((6, 7))
    J[0, 0] = 1.0  # joint 1 moves the end effector along x at 1 m/rad
    settings = LoopSettings(
        joint_speed_limit=0.5,
        linear_speed_limit=0.1,
        angular_speed_limit=0.5,
        workspace=WorkspaceBox(lower=(-0.6, -0.6, 0.0), upper=(0.6, 0.6, 0.8), reach_center=None),
        lookahead_s=2.0,
    )
    guard = CycleGuard(settings, _FakeModel(J))
    still = np.zeros(7)
    assert guard.check(_sample(q, still, T, F_T_EE), np.zeros(7)) == ""
    assert "non-finite" in guard.check(_sample(q, still, T, F_T_EE), np.full(7, np.nan))
    dq = still.copy()
    dq[2] = 0.8
    assert "joint 3" in guard.check(_sample(q, dq, T, F_T_EE), np.zeros(7))
    dq = still.copy()
    dq[0] = 0.15
    assert "m/s" in guard.check(_sample(q, dq, T, F_T_EE), np.zeros(7))
    dq[0] = 0.09  # slow enough, but 2 s ahead the end effector is past x = 0.6
    assert "workspace" in guard.check(_sample(q, dq, T, F_T_EE), np.zeros(7))
    near = q.copy()
    near[3] = -0.12  # joint 4's upper limit is -0.1169
    dq = still.copy()
    dq[3] = 0.01
    assert "joint 4" in guard.check(_sample(near, dq, T, F_T_EE), np.zeros(7))
    dq[3] = -0.01  # moving out of the margin is allowed
    assert guard.check(_sample(near, dq, T, F_T_EE), np.zeros(7)) == ""


# ----- against franky-sim --------------------------------------------------------------


def test_connect_and_read_the_state(backend: FrankaBackend) -> None:
    s = backend.read_state()
    assert s.q.shape == (7,) and s.dq.shape == (7,) and s.mode == "Idle" and s.errors == ""
    R = s.O_T_EE[:3, :3]
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-9)
    # the Franka Hand's TCP: 0.1034 m along the flange z, -45 deg about it (libfranka's F_T_EE)
    np.testing.assert_allclose(s.F_T_EE[:3, 3], [0.0, 0.0, 0.1034], atol=1e-9)
    np.testing.assert_allclose(backend.T_flange_tcp, s.F_T_EE)
    np.testing.assert_allclose(s.O_T_F @ s.F_T_EE, s.O_T_EE, atol=1e-12)
    js = backend.read_joint_state()
    np.testing.assert_allclose(js.q, s.q, atol=1e-3)
    np.testing.assert_allclose(backend.tcp_pose(), s.O_T_EE, atol=1e-3)
    # the camera thread's view of the arm: the last state read, no call to libfranka
    latest = backend.read_state()
    np.testing.assert_array_equal(backend.last_joint_state().q, latest.q)


def test_the_loop_runs_n_cycles_and_times_itself(backend: FrankaBackend) -> None:
    loop = backend.run(zero, LoopSettings(max_cycles=500))
    assert loop.wait(30)
    loop.join()
    loop.check()
    summary = loop.summary()
    assert summary["cycles"] == 500 and summary["finished"]
    assert summary["stop_reason"] == "max_cycles (500)"
    for key in ("step_ms", "period_ms"):
        stats = summary[key]
        assert 0 < stats["p50"] <= stats["p99"] <= stats["max"]
    assert loop.thread_ident is not None and loop.thread_ident != threading.get_ident()
    assert backend.read_state().mode == "Idle"


def test_zero_torque_holds_the_arm_still(backend: FrankaBackend) -> None:
    q0 = backend.read_state().q
    loop = backend.run(zero, LoopSettings(max_cycles=1000))
    assert loop.wait(30)
    loop.join()
    last = loop.latest()
    assert last is not None
    # the robot compensates gravity itself: zero torque leaves the arm where it is
    np.testing.assert_allclose(last[0].q, q0, atol=0.01)
    assert np.abs(last[0].dq).max() < 0.05


def test_a_joint_pd_moves_the_arm_to_a_target(backend: FrankaBackend) -> None:
    q0 = backend.read_state().q
    target = q0 + np.array([0.1, -0.1, 0.1, 0.1, -0.1, 0.1, 0.2])
    loop = move_to(backend, target)
    assert loop.info.finished and loop.info.reason == "at the target"
    s = backend.read_state()
    np.testing.assert_allclose(s.q, target, atol=0.01)
    loop = move_to(backend, q0)
    np.testing.assert_allclose(backend.read_state().q, q0, atol=0.01)


def test_finish_from_the_controller_ends_the_motion_and_another_can_start(backend: FrankaBackend) -> None:
    calls = [0]

    def finish_at_100(s: Sample) -> np.ndarray:
        calls[0] += 1
        if s.k == 100:
            raise Finish("done at 100")
        return np.zeros(7)

    loop = backend.run(finish_at_100)
    assert loop.wait(30)
    loop.join()
    assert loop.failure is None and loop.info.finished and loop.info.reason == "done at 100"
    assert calls[0] == 101 and loop.timer.cycles == 101
    assert backend.read_state().mode == "Idle"
    again = backend.run(zero, LoopSettings(max_cycles=10))
    assert again.wait(30)
    assert again.info.finished


def test_an_error_in_the_controller_ramps_down_and_finishes(backend: FrankaBackend) -> None:
    q0 = backend.read_state().q
    push = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 2.0])

    def fails_at_50(s: Sample) -> np.ndarray:
        if s.k == 50:
            raise RuntimeError("the law broke")
        return push - KD * s.dq

    loop = backend.run(fails_at_50, LoopSettings(record_torques=True))
    assert loop.wait(30)
    loop.join()
    assert isinstance(loop.failure, RuntimeError) and "the law broke" in str(loop.failure)
    assert loop.info.finished and "RuntimeError" in loop.info.reason
    # the torque changed at most 1 N m per cycle (1000 N m/s), up and down, and ended at zero
    written = loop.written_torques()
    assert np.abs(np.diff(written, axis=0)).max() <= 1.0 + 1e-9
    assert written[:, 6].max() > 1.5 and np.all(written[-1] == 0)
    assert loop.info.ramp_cycles == len(written) - 50 >= np.ceil(np.abs(written[49]).max())
    assert backend.read_state().mode == "Idle"
    move_to(backend, q0)


def test_a_stop_request_ramps_the_torque_down(backend: FrankaBackend) -> None:
    q0 = backend.read_state().q
    held = JointPD(q0 + np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.3]), finish=False)
    loop = backend.run(held, LoopSettings())
    while held.cycles < 400 and not loop.wait(0.05):
        pass
    assert not loop.done, loop.summary()
    torque = np.abs(loop.latest()[1]).max()  # type: ignore[index]
    backend.stop("the test says stop")
    assert loop.done and loop.info.finished and loop.info.reason == "the test says stop"
    assert loop.failure is None
    assert loop.info.ramp_cycles >= int(torque)  # 1 N m per cycle down to zero
    move_to(backend, q0)


def test_a_speed_verdict_ends_the_motion(backend: FrankaBackend) -> None:
    q0 = backend.read_state().q
    far = q0 + np.array([0.4, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    loop = backend.run(JointPD(far), LoopSettings(joint_speed_limit=0.05))
    assert loop.wait(30)
    loop.join()
    assert loop.failure is None and loop.info.finished
    assert loop.info.verdict.startswith("joint 1 at") and loop.info.reason.startswith("safety:")
    move_to(backend, q0)


def test_a_workspace_verdict_before_anything_moves(backend: FrankaBackend) -> None:
    box = WorkspaceBox(lower=(-0.2, -0.2, 0.0), upper=(0.2, 0.2, 0.3), reach_center=None)
    q0 = backend.read_state().q
    loop = backend.run(JointPD(q0 + 0.2, finish=False), LoopSettings(workspace=box))
    assert loop.wait(30)
    assert "workspace" in loop.info.verdict
    assert loop.timer.cycles == 1  # refused on the first cycle: nothing was commanded
    np.testing.assert_allclose(backend.read_state().q, q0, atol=1e-3)


def test_a_libfranka_error_ends_the_loop_in_one_line(backend: FrankaBackend) -> None:
    loop = backend.run(zero)
    loop.wait(0.1)
    backend.robot.stop()  # preempts the motion: the next readOnce raises ControlException
    assert loop.wait(10)
    assert isinstance(loop.failure, FrankaError)
    msg = str(loop.failure)
    assert "readOnce()" in msg and "ControlException" in msg and "Hint:" in msg and "\n" not in msg
    with pytest.raises(FrankaError):
        loop.check()


def test_a_wrong_address_is_one_line(franky_sim: str) -> None:
    with pytest.raises(FrankaError) as info:
        FrankaBackend(FrankaConfig("127.255.0.77")).connect()
    msg = str(info.value)
    assert "Robot('127.255.0.77', kIgnore)" in msg and "NetworkException" in msg and "franky-sim" in msg
    assert "\n" not in msg


def test_a_second_loop_or_a_torque_outside_it_is_refused(backend: FrankaBackend) -> None:
    with pytest.raises(FrankaError, match="only inside its 1 kHz loop"):
        backend.send_joint_torque(np.zeros(7))
    loop = backend.run(zero)
    try:
        with pytest.raises(FrankaError, match="already running"):
            backend.run(zero)
    finally:
        backend.stop()
    assert loop.info.finished


def test_dry_run_commands_nothing(franky_sim: str) -> None:
    with FrankaBackend(FrankaConfig(franky_sim, dry_run=True)) as b:
        assert isinstance(b.read_state(), FrankaState)
        with pytest.raises(FrankaError, match="dry run"):
            b.run(zero)


# ----- geoservo bench's rows -----------------------------------------------------------


def test_bench_law_rows_and_the_proposal_gives_the_same_terms() -> None:
    if unavailable() is not None:
        pytest.skip(str(unavailable()))
    from geoservo.hardware.franka_bench import law_rows

    rows = law_rows(100)
    assert [r["name"].split(":")[0].strip() for r in rows] == ["FR3 law", "of it", "of it", "proposal"]
    for r in rows:
        assert 0 < r["median_ms"] <= r["p99_ms"] <= r["max_ms"]
    assert rows[-1]["largest_difference"] < 1e-10


@pytest.mark.slow
def test_bench_callback_rows_against_franky_sim() -> None:
    if unavailable() is not None:
        pytest.skip(str(unavailable()))
    from geoservo.hardware.franka_bench import callback_rows

    rows = callback_rows(300)
    assert len(rows) == 4 and not any("skipped" in r for r in rows)
    for r in rows:
        assert r["cycles"] == 300 and 0 < r["median_ms"] <= r["p99_ms"] <= r["max_ms"]
        assert 0 < r["period_p50_ms"] <= r["period_p99_ms"] <= r["period_max_ms"]
    assert rows[2]["solves"] > 0 and rows[3]["solves"] > 0
