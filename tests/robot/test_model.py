"""The arm model against independent references: PoE, MuJoCo, finite differences, real poses."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from tests.conftest import random_configurations

from geoservo.lie import SE3, SO3
from geoservo.robot import (
    ArmModel,
    ArmParameters,
    body_jacobian,
    compute_terms,
    damped_inverse,
    forward_kinematics,
    gravity_torque,
    mass_matrix,
    potential_energy,
)
from geoservo.robot.model import default_urdf_path
from geoservo.robot.poe import ProductOfExponentials
from geoservo.sim import PlantSettings, Simulator


@pytest.fixture(scope="module")
def arm() -> ArmModel:
    return ArmModel.build()


@pytest.fixture(scope="module")
def sim() -> Simulator:
    return Simulator(PlantSettings(joint_limits=False))


def test_poe_matches_pinocchio(arm: ArmModel) -> None:
    poe = ProductOfExponentials.from_urdf(default_urdf_path())
    data = arm.create_data()
    for q in random_configurations(50):
        np.testing.assert_allclose(
            poe.forward_kinematics(q).matrix, forward_kinematics(arm, data, q).matrix, atol=1e-12
        )
        np.testing.assert_allclose(poe.body_jacobian(q), body_jacobian(arm, data, q), atol=1e-12)


def test_body_jacobian_matches_finite_differences(arm: ArmModel) -> None:
    data = arm.create_data()
    h = 1e-6
    for q in random_configurations(20, seed=1):
        g = forward_kinematics(arm, data, q)
        J = body_jacobian(arm, data, q)
        for i in range(6):
            dq = np.zeros(6)
            dq[i] = h
            gp = forward_kinematics(arm, data, q + dq)
            gm = forward_kinematics(arm, data, q - dq)
            # xi_b = (g^-1 dg)^vee: central difference of the body-frame log
            fd = ((g.inverse() @ gp).log() - (g.inverse() @ gm).log()) / (2 * h)
            np.testing.assert_allclose(J[:, i], fd, atol=1e-7)


def test_kinematics_and_dynamics_match_mujoco(arm: ArmModel, sim: Simulator) -> None:
    import mujoco

    data = arm.create_data()
    rng = np.random.default_rng(2)
    offset: float | None = None  # the two engines may put the zero of potential energy elsewhere
    for q in random_configurations(30, seed=3):
        sim.reset(q, rng.normal(size=6))
        np.testing.assert_allclose(
            forward_kinematics(arm, data, q).matrix, sim.flange_pose().matrix, atol=1e-12
        )
        np.testing.assert_allclose(body_jacobian(arm, data, q), sim.body_jacobian(), atol=1e-12)
        M = mass_matrix(arm, data, q)
        np.testing.assert_allclose(M, sim.mass_matrix(), atol=1e-10)
        np.testing.assert_allclose(M, M.T, atol=0)
        assert np.linalg.eigvalsh(M).min() > 0
        sim.data.qvel[:] = 0.0
        mujoco.mj_forward(sim.model, sim.data)
        np.testing.assert_allclose(gravity_torque(arm, data, q), sim.data.qfrc_bias, atol=1e-10)
        # potential energies differ by one constant over all configurations
        pe_mj, _ = sim.mechanical_energy()
        diff = pe_mj - potential_energy(arm, data, q)
        offset = diff if offset is None else offset
        assert diff == pytest.approx(offset, abs=1e-9)


def test_arm_model_reproduces_recorded_real_poses(arm: ArmModel, reference_dir: Path) -> None:
    """All 800 recorded (joints, pose) pairs of the real runs: within 1 mm and 0.1 deg.

    Exception measured here: on a handful of samples where the arm turned a joint
    by more than 3 deg between two samples (the first steps of a run), the pose
    and the joint angles were read at slightly different instants by the SDK,
    and the rotation differs by up to 0.13 deg; those are held to 0.15 deg.
    """
    data = arm.create_data()
    n = 0
    pos_mm, rot_deg, fast = [], [], []
    for k in range(1, 5):
        rec = np.load(reference_dir / f"pose_{k}.npz")
        joints = rec["joints"][:, :, 0].astype(np.float64)
        step = np.abs(np.diff(joints, axis=0, prepend=joints[:1])).max(axis=1)
        step_next = np.abs(np.diff(joints, axis=0, append=joints[-1:])).max(axis=1)
        for q, T, s1, s2 in zip(joints, rec["pose_vals"], step, step_next, strict=True):
            g = forward_kinematics(arm, data, q)
            T_real = SE3.from_matrix(T.astype(np.float64), project=True)
            pos_mm.append(1e3 * float(np.linalg.norm(g.translation - T_real.translation)))
            rot_deg.append(float(np.degrees(SO3(g.rotation.T @ T_real.rotation).angle())))
            fast.append(max(s1, s2) > np.radians(3.0))
            n += 1
    assert n == 800
    pos, rot, moving = np.array(pos_mm), np.array(rot_deg), np.array(fast)
    assert pos.max() < 1.0
    assert rot[~moving].max() < 0.1
    assert rot.max() < 0.15
    assert moving.sum() < 60  # 48 of 800 samples, all in the first steps
    assert np.median(rot) < 0.01


def test_task_space_terms_are_consistent(arm: ArmModel) -> None:
    data = arm.create_data()
    rng = np.random.default_rng(4)
    for q in random_configurations(10, seed=5):
        qd = rng.normal(size=6)
        terms = compute_terms(arm, data, q, qd)
        if terms.sigma_min < 0.05:
            continue
        # kinetic energy is the same in joint and task space (eq. kinetic)
        assert terms.kinetic_energy == pytest.approx(0.5 * qd @ terms.M @ qd, rel=1e-9)
        np.testing.assert_allclose(terms.momentum, terms.Mt @ terms.xi, rtol=1e-8, atol=1e-9)
        assert np.linalg.eigvalsh(terms.Mt).min() > 0


def test_damped_inverse_is_exact_away_from_and_bounded_at_singularities() -> None:
    rng = np.random.default_rng(6)
    J = rng.normal(size=(6, 6))
    inv, smin = damped_inverse(J)
    assert smin > 0.02
    np.testing.assert_allclose(inv @ J, np.eye(6), atol=1e-9)
    Js = J.copy()
    Js[:, 5] = Js[:, 4]  # exactly singular
    inv_s, smin_s = damped_inverse(Js)
    assert smin_s < 1e-12
    assert np.all(np.isfinite(inv_s))
    assert np.linalg.norm(inv_s, 2) <= 1.0 / (2 * 0.05) + 1e-9  # max of s/(s^2+l^2)


def test_parameters_validate_and_perturb(arm: ArmModel) -> None:
    with pytest.raises(ValueError, match="armature"):
        ArmParameters(armature=(0.1, 0.1))
    heavy = ArmModel.build(ArmParameters(mass_scale=1.5))
    q = random_configurations(1, seed=7)[0]
    g1 = gravity_torque(arm, arm.create_data(), q)
    g2 = gravity_torque(heavy, heavy.create_data(), q)
    np.testing.assert_allclose(g2, 1.5 * g1, rtol=1e-9, atol=1e-12)
    with pytest.raises(ValueError, match="q: joint 3"):
        arm.check_joint_vector([0, 0, 1.0, 0, 0, 0])
    with pytest.raises(ValueError, match="expected 6"):
        arm.check_joint_vector([0, 0, 0])
