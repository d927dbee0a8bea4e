"""The paper's pH model (eq. pH-manip) as its own ODE: Prop. 1, Theorem 1, and its gap to the arm."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest
from tests.arms import ARMS, get_arm
from tests.conftest import INITIAL_Q, TARGET_Q, random_configurations

from geoservo.control import Gains, geometric_error
from geoservo.dynamics.ph_ode import (
    PortHamiltonianSystem,
    SpringPotential,
    simulate,
)
from geoservo.dynamics.port_hamiltonian import PortHamiltonianState, pose_coupling
from geoservo.lie import SE3
from geoservo.ph_vs_arm import (
    arm_momentum_rate,
    compare,
    desired_energy_along,
    free_motion_ratio,
    pose_law,
    simulate_arm,
)
from geoservo.robot import ArmModel, compute_terms, forward_kinematics


@pytest.fixture(scope="module")
def arm() -> ArmModel:
    return ArmModel.build()


@pytest.fixture(scope="module", params=ARMS)
def start(request: pytest.FixtureRequest) -> tuple[PortHamiltonianSystem, SE3, SE3, str]:
    """The paper scene on each arm: Mt at pose 1 (on the FR3 the redundant arm's task-space
    mass ``(J M^-1 J^T)^-1``), the taught target."""
    case = get_arm(request.param)
    arm = case.model()
    data = arm.create_data()
    terms = compute_terms(arm, data, case.initial_q["pose1"], np.zeros(case.nq))
    return (
        PortHamiltonianSystem(terms.Mt),
        terms.T_base_flange,
        forward_kinematics(arm, data, case.target_q),
        case.name,
    )


def test_spring_potential_gradient_maps_to_the_geometric_error() -> None:
    """g^x^T dV/d(pos, r1, r2, r3) = e(g, g*), and the gradient matches finite differences."""
    rng = np.random.default_rng(0)
    A = rng.normal(size=(3, 3))
    gains = Gains(Kp=np.diag([30.0, 40.0, 50.0]), KR=A @ A.T + np.eye(3), Kd=np.eye(6))
    for _ in range(10):
        g, target = SE3.exp(rng.normal(size=6)), SE3.exp(rng.normal(size=6))
        V = SpringPotential(target, gains.Kp, gains.KR)
        grad = V.gradient(g)
        np.testing.assert_allclose(pose_coupling(g).T @ grad, geometric_error(g, target, gains), atol=1e-12)
        # the gradient in the 12 flattened coordinates (rotation rows perturbed as plain vectors)
        h = 1e-6
        for i in range(12):
            d = np.zeros(12)
            d[i] = h
            gp, gm = np.array(g.matrix), np.array(g.matrix)
            gp[:3, 3] += d[:3]
            gp[:3, :3] += d[3:].reshape(3, 3)
            gm[:3, 3] -= d[:3]
            gm[:3, :3] -= d[3:].reshape(3, 3)
            fd = (V.value(SE3(gp)) - V.value(SE3(gm))) / (2 * h)
            assert grad[i] == pytest.approx(fd, abs=1e-6)


def _free_drift(system: PortHamiltonianSystem, pose: SE3, dt: float, duration: float) -> float:
    p0 = system.Mt @ np.array([0.2, -0.1, 0.15, 0.8, -0.5, 1.2])
    traj = simulate(system, PortHamiltonianState(pose, p0), duration, dt)
    return float(np.abs(traj.H - traj.H[0]).max() / traj.H[0])


def test_proposition_1_on_the_ph_ode(start: tuple[PortHamiltonianSystem, SE3, SE3, str]) -> None:
    """u = 0: H conserved to integration error, free body and in a spring field; the error
    falls at RK4's order; the interconnection does it (no dissipation anywhere)."""
    system, pose, target, name = start
    sprung = PortHamiltonianSystem(system.Mt, SpringPotential(target, 40 * np.eye(3), 4 * np.eye(3)))
    for s in (system, sprung):
        d1 = _free_drift(s, pose, 0.001, 2.0)
        assert d1 < 1e-9
        d_coarse = _free_drift(s, pose, 0.02, 2.0)
        d_fine = _free_drift(s, pose, 0.01, 2.0)
        assert d_coarse / d_fine > 10.0  # 2^4 = 16 asymptotically
    # the momentum actually moves (the gyroscopic term is not zero): a real test of J
    traj = simulate(system, PortHamiltonianState(pose, system.Mt @ np.ones(6)), 0.5, 0.001)
    assert np.linalg.norm(traj.momentum(-1) - traj.momentum(0)) > 0.1 * np.linalg.norm(traj.momentum(0))
    # the rotation stays orthogonal to RK4's error: 1e-9 on the xArm; 1.6e-9 measured on the
    # FR3 (its lighter task-space mass turns the same twist's gyroscopic term faster)
    assert traj.orthogonality.max() < (1e-9 if name == "xarm6" else 2e-9)


def test_theorem_1_on_the_ph_ode(start: tuple[PortHamiltonianSystem, SE3, SE3, str]) -> None:
    """u = u_ES + u_DI on the paper's model: H_d non-increasing, dH_d/dt = -xi^T K_d xi, converges."""
    system, pose, target, _ = start
    gains = Gains()
    dt = 0.001
    traj = simulate(system, PortHamiltonianState(pose, np.zeros(6)), 8.0, dt, pose_law(target, gains))
    Hd = desired_energy_along(traj, system, target, gains)
    assert np.diff(Hd).max() < 1e-9 * Hd[0]
    assert Hd[-1] < 1e-4 * Hd[0]
    xi = np.array([np.linalg.solve(system.Mt, traj.momentum(k)) for k in range(len(traj.t))])
    diss = -np.einsum("ki,ij,kj->k", xi, gains.Kd, xi)
    rate = (Hd[2:] - Hd[:-2]) / (2 * dt)
    assert np.abs(rate - diss[1:-1]).max() < 2e-2 * np.abs(diss).max()
    assert np.linalg.norm(traj.pose(-1).translation - target.translation) < 1e-3


def test_arm_momentum_rate_matches_a_finite_difference_of_the_flow(arm: ArmModel) -> None:
    """Independent check of the exact dp/dt: integrate the arm +-h and difference p."""
    data = arm.create_data()
    rng = np.random.default_rng(3)
    for q in random_configurations(5, seed=5):
        qd = rng.normal(scale=0.5, size=6)
        tau = rng.normal(size=6)
        qdd = pin.aba(arm.pin_model, data, q, qd, tau)
        h = 1e-5

        # a second-order Taylor step of the flow is enough for a central difference
        p_plus, p_minus = (
            compute_terms(arm, data, q + s * qd + 0.5 * s * s * qdd, qd + s * qdd).momentum
            for s in (h, -h)
        )
        fd = (p_plus - p_minus) / (2 * h)
        exact = arm_momentum_rate(arm, arm.create_data(), q, qd, qdd)
        np.testing.assert_allclose(exact, fd, rtol=1e-4, atol=1e-5 * np.abs(exact).max())


def test_the_paper_model_misses_part_of_the_arms_momentum_rate(arm: ArmModel) -> None:
    """Measured gap, not an identity: in free motion at zero gravity the arm's dp/dt is not
    p^x xi (the Mt(q) rate is missing), and along a closed-loop run the two systems part."""
    true, paper = free_motion_ratio(arm, INITIAL_Q["pose1"], np.full(6, 0.3))
    assert np.linalg.norm(true - paper) > 0.2 * np.linalg.norm(true)
    gains = Gains()
    data = arm.create_data()
    target = forward_kinematics(arm, data, TARGET_Q)
    run = simulate_arm(arm, INITIAL_Q["pose2"], target, gains, duration=1.0)
    assert run.residual.shape == (1001, 6) and np.all(np.isfinite(run.residual))
    gaps = compare(arm, "pose2", INITIAL_Q["pose2"], TARGET_Q, gains, duration=1.0, arm_run=run)
    assert {g.frozen_at for g in gaps} == {"initial", "target"}
    for g in gaps:
        assert g.max_position_gap > 1e-3  # they differ by more than a millimetre ...
        assert g.max_position_gap < 0.1  # ... but follow the same law towards the target
        assert 0.0 < g.residual_rms < 1.0
