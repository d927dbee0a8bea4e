"""Port-Hamiltonian structure and Proposition 1 (energy conservation) on the real simulator."""

from __future__ import annotations

import numpy as np
import pytest
from tests.arms import ARMS, get_arm
from tests.conftest import random_configurations

from geoservo.dynamics import (
    flatten_state,
    gyroscopic_matrix,
    interconnection,
    state_from_joints,
    unflatten_state,
)
from geoservo.dynamics.port_hamiltonian import joint_hamiltonian, pose_coupling
from geoservo.lie import coad
from geoservo.robot import ArmModel
from geoservo.sim import PlantSettings, Simulator


@pytest.fixture(scope="module")
def arm() -> ArmModel:
    return ArmModel.build()


def test_state_layout_round_trip(arm: ArmModel) -> None:
    q = random_configurations(1)[0]
    state, terms = state_from_joints(arm, arm.create_data(), q, np.ones(6))
    x = flatten_state(state)
    assert x.shape == (18,)
    np.testing.assert_array_equal(x[3:6], terms.T_base_flange.rotation[0])  # r1 = first row
    back = unflatten_state(x)
    np.testing.assert_array_equal(back.pose.matrix, state.pose.matrix)
    np.testing.assert_array_equal(back.momentum, state.momentum)


def test_interconnection_is_skew_and_gyroscopic_term_does_no_work(arm: ArmModel) -> None:
    rng = np.random.default_rng(0)
    for q in random_configurations(10, seed=1):
        state, terms = state_from_joints(arm, arm.create_data(), q, rng.normal(size=6))
        Jm = interconnection(state)
        np.testing.assert_allclose(Jm, -Jm.T, atol=1e-14)
        px = gyroscopic_matrix(state.momentum)
        np.testing.assert_allclose(px @ terms.xi, coad(terms.xi) @ state.momentum, atol=1e-12)
        assert abs(terms.xi @ px @ terms.xi) < 1e-10 * (1 + np.linalg.norm(terms.xi) ** 2)


def test_pose_coupling_gives_the_kinematics(arm: ArmModel) -> None:
    """d/dt (pos, r1, r2, r3) = g^x xi, checked by finite differences along the arm's motion."""
    from geoservo.robot import forward_kinematics

    data = arm.create_data()
    q = random_configurations(1, seed=2)[0]
    qd = np.random.default_rng(3).normal(size=6)
    h = 1e-6
    state, terms = state_from_joints(arm, data, q, qd)
    xp = flatten_state(
        unflatten_state(np.r_[_pose_vec(forward_kinematics(arm, data, q + h * qd)), np.zeros(6)])
    )[:12]
    xm = flatten_state(
        unflatten_state(np.r_[_pose_vec(forward_kinematics(arm, data, q - h * qd)), np.zeros(6)])
    )[:12]
    np.testing.assert_allclose((xp - xm) / (2 * h), pose_coupling(state.pose) @ terms.xi, atol=1e-7)


def _pose_vec(g: object) -> np.ndarray:
    R = g.rotation  # type: ignore[attr-defined]
    return np.concatenate([g.translation, R[0], R[1], R[2]])  # type: ignore[attr-defined]


def _free_motion_drift(
    arm: ArmModel, timestep: float, duration: float = 2.0, name: str = "xarm6", plant_energy: bool = False
) -> float:
    """Relative drift of H along free motion (u = 0, no friction, no limits), RK4.

    ``H`` is the controller model's (pinocchio), or with ``plant_energy`` MuJoCo's own. On the
    FR3 the plant is its physics alone (no gravity compensation by the arm, an external force:
    with it, only the kinetic energy would be conserved)."""
    case = get_arm(name)
    plant_arm = case.description.with_overrides(gravity_by_arm=False)
    sim = Simulator(PlantSettings(timestep=timestep, integrator="RK4", joint_limits=False, arm=plant_arm))
    data = arm.create_data()
    qd0 = np.array([0.3, -0.2, 0.4, 0.5, -0.3, 0.6, -0.4])[: case.nq]
    sim.reset(case.initial_q["pose1"], qd0)
    sim.set_torque(np.zeros(case.nq))

    def energy() -> float:
        if plant_energy:
            return float(sum(sim.mechanical_energy()))
        return joint_hamiltonian(arm, data, sim.data.qpos, sim.data.qvel)

    H0 = energy()
    worst, kinetic_max = 0.0, 0.0
    steps = round(duration / timestep)
    for _ in range(steps):
        sim.advance(timestep)
        qd = sim.data.qvel
        worst = max(worst, abs(energy() - H0))
        kinetic_max = max(kinetic_max, 0.5 * float(qd @ sim.mass_matrix() @ qd))
    sim.close()
    return worst / kinetic_max


@pytest.mark.parametrize("name", ARMS)
def test_proposition_1_free_motion_conserves_energy(name: str) -> None:
    """|H(t) - H(0)| / max kinetic energy < 1e-6 over 2 s at 1 ms.

    docs/equations.md section 3, eq. (pH-manip). H is pinocchio's (the controller's model);
    on the FR3 the plant is the MJCF, whose inertias are the URDF's rounded to 1e-6.
    """
    drift = _free_motion_drift(get_arm(name).model(), 0.001, name=name)
    assert drift < 1e-6


@pytest.mark.parametrize("name", ARMS)
def test_energy_drift_falls_at_the_integrators_order(name: str) -> None:
    """The drift is the integrator's: it falls at RK4's order. On the FR3 in the plant's own
    energy: pinocchio's differs from the MJCF's by the rounding of its inertias (a floor of
    1.4e-7 over 0.5 s, measured), which would hide the integrator's error."""
    arm = get_arm(name).model()
    own = name != "xarm6"
    d4 = _free_motion_drift(arm, 0.002, duration=0.5, name=name, plant_energy=own)
    d2 = _free_motion_drift(arm, 0.001, duration=0.5, name=name, plant_energy=own)
    # RK4: halving the step divides the error by about 2^4; allow 2^3 for pre-asymptotic effects
    # (the FR3's, in MuJoCo's own energy: 8.0 measured at these steps, 8.0 again from 1 to 0.5 ms)
    assert d4 / d2 > (8.0 if name == "xarm6" else 7.0)
