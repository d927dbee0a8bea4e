"""The pose law: gradient structure, H_d, Theorem 1 along the closed loop, singularities."""

from __future__ import annotations

import logging
from dataclasses import replace

import numpy as np
import pytest
from tests.arms import ARMS, get_arm
from tests.conftest import TARGET_Q

from geoservo.control import Gains, desired_energy, geometric_error
from geoservo.control.integral import IntegralSettings
from geoservo.control.nullspace import NullSpaceSettings
from geoservo.control.passivity import shaped_potential
from geoservo.control.servo_law import LawState, ServoLaw
from geoservo.lie import SE3
from geoservo.robot import ArmModel, body_jacobian, compute_terms, forward_kinematics
from geoservo.sim import PlantSettings, Simulator


@pytest.fixture(scope="module")
def arm() -> ArmModel:
    return ArmModel.build()


def test_geometric_error_is_the_body_gradient_of_the_shaped_potential() -> None:
    """<e, eta> = d/ds V(g exp(s eta)) at s = 0 (finite differences)."""
    rng = np.random.default_rng(0)
    A = rng.normal(size=(3, 3))
    gains = Gains(Kp=np.diag([30.0, 40.0, 50.0]), KR=A @ A.T + np.eye(3), Kd=np.eye(6))
    for _ in range(20):
        g = SE3.exp(rng.normal(size=6))
        target = SE3.exp(rng.normal(size=6))
        e = geometric_error(g, target, gains)
        for i in range(6):
            eta = np.zeros(6)
            eta[i] = 1.0
            h = 1e-6
            fd = (
                shaped_potential(g @ SE3.exp(h * eta), target, gains)
                - shaped_potential(g @ SE3.exp(-h * eta), target, gains)
            ) / (2 * h)
            assert e[i] == pytest.approx(fd, abs=1e-6)


def test_desired_energy_is_nonnegative_and_zero_only_at_target_at_rest(arm: ArmModel) -> None:
    data = arm.create_data()
    target = forward_kinematics(arm, data, TARGET_Q)
    gains = Gains()
    at_rest = compute_terms(arm, data, TARGET_Q, np.zeros(6))
    assert desired_energy(at_rest, target, gains) == pytest.approx(0.0, abs=1e-12)
    moving = compute_terms(arm, data, TARGET_Q, np.full(6, 0.01))
    assert desired_energy(moving, target, gains) > 0
    rng = np.random.default_rng(1)
    for _ in range(20):
        q = TARGET_Q + rng.normal(scale=0.3, size=6)
        assert desired_energy(compute_terms(arm, data, q, np.zeros(6)), target, gains) > 0


def _self_motion(name: str, q: np.ndarray, speed: float) -> np.ndarray | None:
    """A joint velocity of ``speed`` rad/s that does not move the flange (``J_b qd = 0``);
    ``None`` for a 6-joint arm (no self-motion)."""
    arm = get_arm(name).model()
    if not arm.redundant:
        return None
    J = body_jacobian(arm, arm.create_data(), q)
    v = np.linalg.svd(J)[2][-1]  # the right singular vector of the null space
    return speed * v / np.linalg.norm(v)


def _closed_loop(
    name: str, start: str, law: ServoLaw, steps: int = 2000, self_motion: float = 0.0
) -> dict[str, np.ndarray]:
    """The torque law on the arm's simulated plant (no friction, exact model), ``steps`` 1 ms
    steps from rest (plus a self-motion of ``self_motion`` rad/s on a redundant arm): per
    step the law's command and the state it saw."""
    case = get_arm(name)
    arm = case.model()
    sim = Simulator(PlantSettings(joint_damping=(0.0,) * case.nq, arm=case.description))
    data = arm.create_data()
    target = forward_kinematics(arm, data, case.target_q)
    q0 = case.initial_q[start]
    sim.reset(q0, _self_motion(name, q0, self_motion) if self_motion else None)
    state = LawState()
    rows: dict[str, list[float]] = {k: [] for k in ("H_d", "diss_task", "diss_null", "coupling", "P")}
    for _ in range(steps):
        js = sim.joint_state()
        terms = compute_terms(arm, data, js.q, js.qd)
        cmd, state = law.step(terms, target, state)
        rows["H_d"].append(cmd.H_d)
        rows["diss_task"].append(-float(terms.xi @ law.gains.Kd @ terms.xi))
        rows["diss_null"].append(cmd.null_dissipation)
        if terms.redundant and state.posture is not None:
            _, K = law.nullspace.gains(terms.nq)
            dq = terms.q - state.posture
            rows["coupling"].append(float(terms.xi @ terms.J_b_inv.T @ (K * dq)))
            rows["P"].append(0.5 * float(dq @ (K * dq)))
        else:
            rows["coupling"].append(0.0)
            rows["P"].append(0.0)
        sim.set_torque(cmd.tau)
        sim.advance(sim.model.opt.timestep)
    sim.close()
    return {k: np.array(v) for k, v in rows.items()}


def _pose_law(name: str, **nullspace: object) -> ServoLaw:
    """The pose law alone (no integral action) as the scenario builds it for the arm."""
    arm = get_arm(name).model()
    return ServoLaw(
        integral=IntegralSettings(Ki=np.zeros(6)),
        gravity_by_arm=arm.gravity_by_arm,
        nullspace=NullSpaceSettings(**nullspace),  # type: ignore[arg-type]
    )


@pytest.mark.parametrize("name", ARMS)
def test_theorem_1_along_the_simulated_closed_loop(name: str) -> None:
    """Exact model, no friction: H_d never rises beyond integration error and
    dH_d/dt = -xi^T K_d xi (finite differences along the MuJoCo trajectory).

    On the FR3 (7 joints, gravity compensated by the plant) ``H_d`` is the task-space
    ``H_d`` plus the null-space kinetic energy, and
    ``dH_d/dt = -xi^T K_d xi - qd_n^T D_n qd_n`` (docs/equations.md, Theorem 1 on a redundant arm).
    """
    law = _pose_law(name)
    run = _closed_loop(name, "pose2", law, self_motion=0.5)
    dt = 0.001
    Hd_arr = run["H_d"]
    diss = run["diss_task"] + run["diss_null"]
    assert Hd_arr[-1] < 0.5 * Hd_arr[0]
    assert np.diff(Hd_arr).max() < 1e-7 * Hd_arr[0]
    rate = (Hd_arr[2:] - Hd_arr[:-2]) / (2 * dt)
    err = np.abs(rate - diss[1:-1])
    # the torque is held over each 1 ms step (zero-order hold): agreement to O(dt)
    assert err.max() < 1e-2 * np.abs(diss).max()
    assert np.median(err) < 1e-3 * np.abs(diss).max()
    if name == "fr3":  # not vacuous: the arm starts with a self-motion that the damping takes out
        assert np.abs(run["diss_null"]).max() > 0.05 * np.abs(run["diss_task"]).max()


def test_null_space_posture_spring_power_balance_on_the_fr3() -> None:
    """With the posture spring on (``K_n = 5 N m/rad``, posture the target's joint angles),
    the recorded ``H_d`` (which then holds the posture potential ``P``) obeys the exact balance
    ``d(H_d + P)/dt = -xi^T K_d xi - qd_n^T D_n qd_n + xi^T Jbar^T K_n (q - q_0)``: the last
    term, the only one without a sign, is what the projected spring costs passivity.
    Measured: ``H_d + P`` falls from 1.88 J to 0.002 J in 4 s, its rises add up to 2.4e-3 J
    (0.13 % of the start), the coupling reaches 1.6 W against 1.3 W of dissipation. (With
    the posture at the start instead, the task motion winds the spring: +0.48 J.)"""
    case = get_arm("fr3")
    law = _pose_law("fr3", damping=2.0, stiffness=5.0, posture=tuple(case.target_q))
    run = _closed_loop("fr3", "pose2", law, self_motion=0.5)
    dt = 0.001
    E = run["H_d"]  # includes P
    rate = (E[2:] - E[:-2]) / (2 * dt)
    balance = run["diss_task"] + run["diss_null"] + run["coupling"]
    err = np.abs(rate - balance[1:-1])
    assert err.max() < 1e-2 * np.abs(balance).max()
    assert np.median(err) < 1e-3 * np.abs(balance).max()
    assert np.abs(run["coupling"]).max() > 0.1 * np.abs(balance).max()  # not vacuous
    assert E[-1] < 0.05 * E[0]
    assert np.clip(np.diff(E), 0.0, None).sum() < 0.01 * E[0]


def test_singular_configuration_gives_finite_bounded_command_and_warning(
    arm: ArmModel, caplog: pytest.LogCaptureFixture
) -> None:
    data = arm.create_data()
    q = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0])  # wrist singular: joints 4 and 6 aligned
    terms = compute_terms(arm, data, q, np.full(6, 0.5), coriolis=True)
    assert terms.sigma_min < 0.02
    target = forward_kinematics(arm, data, TARGET_Q)
    for drive in ("torque", "velocity"):
        law = ServoLaw(drive=drive, effort_limits=arm.effort_limits, dt=0.004)
        with caplog.at_level(logging.WARNING):
            cmd, _ = law.step(terms, target, LawState(np.full(6, 0.1)))
        assert "singularit" in caplog.text
        assert np.all(np.isfinite(cmd.tau)) and np.all(np.isfinite(cmd.twist))
        assert np.all(np.abs(cmd.tau) <= arm.effort_limits + 1e-12)
        if drive == "velocity":
            qd = terms.J_b_inv @ cmd.twist
            assert np.abs(qd).max() <= law.limits.joint_speed + 1e-9


def test_nonfinite_state_never_sends_nan(arm: ArmModel, caplog: pytest.LogCaptureFixture) -> None:
    data = arm.create_data()
    target = forward_kinematics(arm, data, TARGET_Q)
    terms = compute_terms(arm, data, TARGET_Q, np.zeros(6))
    bad = LawState(np.array([np.nan, 0, 0, 0, 0, 0]))
    law = ServoLaw(drive="velocity")
    with caplog.at_level(logging.ERROR):
        cmd, nxt = law.step(terms, target, bad)
    assert cmd.safe_fallback and np.all(cmd.twist == 0) and np.all(np.isfinite(nxt.xi_ref))


def test_gravity_by_the_arm_and_the_null_space_term_in_one_step() -> None:
    """One torque step on the FR3: without gravity (the arm's business), ``tau = J^T (u_ES + u_DI)
    + N tau_0`` with ``u_gravity = 0``; with the law adding gravity, ``tau`` grows by ``G``
    exactly; the null-space part is ``N (-D_n qd_n - K_n (q - q_0))`` and does not change the
    task-space wrench. On the xArm6 there is no null-space term."""
    case = get_arm("fr3")
    arm = case.model()
    data = arm.create_data()
    rng = np.random.default_rng(5)
    q, qd = case.initial_q["pose1"], rng.normal(scale=0.3, size=7)
    terms = compute_terms(arm, data, q, qd)
    target = forward_kinematics(arm, data, case.target_q)
    ns = NullSpaceSettings(damping=1.5, stiffness=3.0, posture=tuple(case.target_q))
    by_arm = ServoLaw(integral=IntegralSettings(Ki=np.zeros(6)), gravity_by_arm=True, nullspace=ns)
    by_law = replace(by_arm, gravity_by_arm=False)
    a, state = by_arm.step(terms, target, LawState())
    b, _ = by_law.step(terms, target, LawState())
    np.testing.assert_array_equal(a.u_gravity, 0.0)
    np.testing.assert_allclose(b.u_gravity, terms.J_b_inv.T @ terms.gravity)
    np.testing.assert_allclose(b.tau - a.tau, terms.gravity, atol=1e-12)
    tau0 = -1.5 * terms.qd_null - 3.0 * (q - case.target_q)
    assert a.tau_null is not None
    np.testing.assert_allclose(a.tau_null, terms.null_projector @ tau0, atol=1e-12)
    np.testing.assert_allclose(a.tau - a.tau_null, terms.J_b.T @ (a.u_ES + a.u_DI), atol=1e-10)
    np.testing.assert_allclose(terms.J_b_inv.T @ a.tau_null, 0.0, atol=1e-10)  # no task-space wrench
    assert a.null_dissipation == pytest.approx(-1.5 * float(terms.qd_null @ terms.qd_null))
    np.testing.assert_array_equal(state.posture, case.target_q)
    x = get_arm("xarm6")
    xd = x.model().create_data()
    xt = compute_terms(x.model(), xd, x.initial_q["pose1"], np.full(6, 0.1), coriolis=True)
    cmd, xs = ServoLaw().step(xt, forward_kinematics(x.model(), xd, x.target_q), LawState())
    assert cmd.tau_null is None and cmd.null_dissipation == 0.0 and xs.posture is None
