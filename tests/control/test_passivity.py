"""The pose law: gradient structure, H_d, Theorem 1 along the closed loop, singularities."""

from __future__ import annotations

import logging

import numpy as np
import pytest
from tests.conftest import INITIAL_Q, TARGET_Q

from geoservo.control import Gains, desired_energy, geometric_error, pose_control
from geoservo.control.passivity import shaped_potential
from geoservo.control.servo_law import LawState, ServoLaw
from geoservo.lie import SE3
from geoservo.robot import ArmModel, compute_terms, forward_kinematics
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


def test_theorem_1_along_the_simulated_closed_loop(arm: ArmModel) -> None:
    """Exact model, no friction: H_d never rises beyond integration error and
    dH_d/dt = -xi^T K_d xi (finite differences along the MuJoCo trajectory)."""
    sim = Simulator(PlantSettings(joint_damping=(0.0,) * 6))
    data = arm.create_data()
    target = forward_kinematics(arm, data, TARGET_Q)
    gains = Gains()
    dt = sim.model.opt.timestep
    sim.reset(INITIAL_Q["pose2"])
    Hd, dissipation = [], []
    for _ in range(2000):  # 2 s: the fast part of the transient
        js = sim.joint_state()
        terms = compute_terms(arm, data, js.q, js.qd)
        out = pose_control(terms, target, gains)
        Hd.append(out.H_d)
        dissipation.append(-float(terms.xi @ gains.Kd @ terms.xi))
        sim.set_torque(out.tau)
        sim.advance(dt)
    sim.close()
    Hd_arr, diss = np.array(Hd), np.array(dissipation)
    assert Hd_arr[-1] < 0.5 * Hd_arr[0]
    assert np.diff(Hd_arr).max() < 1e-7 * Hd_arr[0]
    rate = (Hd_arr[2:] - Hd_arr[:-2]) / (2 * dt)
    err = np.abs(rate - diss[1:-1])
    # the torque is held over each 1 ms step (zero-order hold): agreement to O(dt)
    assert err.max() < 1e-2 * np.abs(diss).max()
    assert np.median(err) < 1e-3 * np.abs(diss).max()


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
