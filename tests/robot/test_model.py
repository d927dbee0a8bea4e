"""The arm model against independent references: PoE, MuJoCo, finite differences, real poses.

The kinematics and dynamics comparisons run on both shipped arms: the xArm6 (plant from the
same URDF) and the FR3 (controller from franky-sim's fr3_clean.urdf, plant from MuJoCo
Menagerie's fr3.xml: two independent files of the same arm)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from tests.arms import ARMS, get_arm
from tests.conftest import random_configurations

from geoservo.lie import SE3, SO3
from geoservo.robot import (
    ArmModel,
    ArmParameters,
    body_jacobian,
    compute_terms,
    damped_inverse,
    dynamically_consistent_inverse,
    forward_kinematics,
    gravity_torque,
    mass_matrix,
    potential_energy,
)
from geoservo.robot.poe import ProductOfExponentials
from geoservo.sim import PlantSettings, Simulator


@pytest.fixture(scope="module")
def arm() -> ArmModel:
    return ArmModel.build()


@pytest.mark.parametrize("name", ARMS)
def test_poe_matches_pinocchio(name: str) -> None:
    case = get_arm(name)
    arm = case.model()
    poe = ProductOfExponentials.from_urdf(case.description.urdf, tip=case.description.flange)
    data = arm.create_data()
    for q in case.random_configurations(50):
        np.testing.assert_allclose(
            poe.forward_kinematics(q).matrix, forward_kinematics(arm, data, q).matrix, atol=1e-12
        )
        np.testing.assert_allclose(poe.body_jacobian(q), body_jacobian(arm, data, q), atol=1e-12)


@pytest.mark.parametrize("name", ARMS)
def test_body_jacobian_matches_finite_differences(name: str) -> None:
    case = get_arm(name)
    arm = case.model()
    data = arm.create_data()
    h = 1e-6
    for q in case.random_configurations(20, seed=1):
        g = forward_kinematics(arm, data, q)
        J = body_jacobian(arm, data, q)
        assert J.shape == (6, case.nq)
        for i in range(case.nq):
            dq = np.zeros(case.nq)
            dq[i] = h
            gp = forward_kinematics(arm, data, q + dq)
            gm = forward_kinematics(arm, data, q - dq)
            # xi_b = (g^-1 dg)^vee: central difference of the body-frame log
            fd = ((g.inverse() @ gp).log() - (g.inverse() @ gm).log()) / (2 * h)
            np.testing.assert_allclose(J[:, i], fd, atol=1e-7)


#: (M, G, potential) tolerances pinocchio vs MuJoCo per arm. The xArm's plant is its own
#: URDF; the FR3's is Menagerie's MJCF, whose masses, inertias (diagonalised) and frames
#: are the URDF's rounded to 6 digits: measured here, M agrees to 1.7e-6 kg m^2 and G to
#: 2.7e-5 N m (of up to 30 N m).
_DYN_TOL = {"xarm6": (1e-10, 1e-10, 1e-9), "fr3": (1e-5, 1e-4, 1e-4)}


@pytest.mark.parametrize("name", ARMS)
def test_kinematics_and_dynamics_match_mujoco(name: str) -> None:
    import mujoco

    case = get_arm(name)
    arm = case.model()
    sim = Simulator(PlantSettings(joint_limits=False, arm=case.description))
    tol_M, tol_G, tol_V = _DYN_TOL[name]
    data = arm.create_data()
    rng = np.random.default_rng(2)
    offset: float | None = None  # the two engines may put the zero of potential energy elsewhere
    for q in case.random_configurations(30, seed=3):
        sim.reset(q, rng.normal(size=case.nq))
        np.testing.assert_allclose(
            forward_kinematics(arm, data, q).matrix, sim.flange_pose().matrix, atol=1e-12
        )
        np.testing.assert_allclose(body_jacobian(arm, data, q), sim.body_jacobian(), atol=1e-12)
        M = mass_matrix(arm, data, q)
        np.testing.assert_allclose(M, sim.mass_matrix(), atol=tol_M)
        np.testing.assert_allclose(M, M.T, atol=0)
        assert np.linalg.eigvalsh(M).min() > 0
        sim.data.qvel[:] = 0.0
        mujoco.mj_forward(sim.model, sim.data)
        np.testing.assert_allclose(gravity_torque(arm, data, q), sim.data.qfrc_bias, atol=tol_G)
        # potential energies differ by one constant over all configurations
        pe_mj, _ = sim.mechanical_energy()
        diff = pe_mj - potential_energy(arm, data, q)
        offset = diff if offset is None else offset
        assert diff == pytest.approx(offset, abs=tol_V)
    sim.close()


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


# ----- the redundant arm (FR3): dynamically consistent inverse, null space, gravity by the arm


def test_dynamically_consistent_inverse_against_its_closed_form() -> None:
    """``Jbar = M^-1 J^T (J M^-1 J^T)^-1``, ``Mt = (J M^-1 J^T)^-1``, ``N = I - J^T Jbar^T``:
    the terms against plain inverses; ``J M^-1 N = 0``; the kinetic energy splits."""
    case = get_arm("fr3")
    arm = case.model()
    data = arm.create_data()
    rng = np.random.default_rng(10)
    for q in case.random_configurations(20, seed=11):
        qd = rng.normal(size=7)
        t = compute_terms(arm, data, q, qd, coriolis=True)
        if t.sigma_min < 0.05:
            continue
        M_inv = np.linalg.inv(t.M)
        Lam = np.linalg.inv(t.J_b @ M_inv @ t.J_b.T)
        np.testing.assert_allclose(t.J_b_inv, M_inv @ t.J_b.T @ Lam, rtol=1e-8, atol=1e-10)
        np.testing.assert_allclose(t.J_b @ t.J_b_inv, np.eye(6), atol=1e-10)
        np.testing.assert_allclose(t.Mt, Lam, rtol=1e-8, atol=1e-10)
        np.testing.assert_allclose(t.Mt_inv @ t.Mt, np.eye(6), atol=1e-8)
        N = t.null_projector
        np.testing.assert_allclose(N @ N, N, atol=1e-10)
        np.testing.assert_allclose(t.J_b @ M_inv @ N, 0.0, atol=1e-10)
        assert np.linalg.matrix_rank(N, tol=1e-8) == 1  # one redundant joint
        # the joint kinetic energy is the task part plus the null-space part
        task = 0.5 * float(t.xi @ t.Mt @ t.xi)
        assert t.kinetic_energy == pytest.approx(task + t.null_kinetic_energy, rel=1e-10)
        np.testing.assert_allclose(t.J_b @ t.qd_null, 0.0, atol=1e-10)
        np.testing.assert_allclose(t.momentum, t.Mt @ t.xi, rtol=1e-8, atol=1e-10)
        # the minimum-norm inverse for joint speeds: numpy's pseudo-inverse
        np.testing.assert_allclose(t.joint_speed_inverse, np.linalg.pinv(t.J_b), atol=1e-10)
        assert t.manipulability == pytest.approx(np.sqrt(np.linalg.det(t.J_b @ t.J_b.T)), rel=1e-10)
        assert t.C_t is not None and t.C_t.shape == (6, 6)


def test_null_space_torque_gives_the_flange_no_acceleration_in_mujoco() -> None:
    """An independent engine: ``N tau_0`` (N from pinocchio) applied to MuJoCo's FR3 changes the
    joint acceleration but not the flange's (``J qdd``), at speed and under gravity."""
    import mujoco

    case = get_arm("fr3")
    arm = case.model()
    data = arm.create_data()
    sim = Simulator(PlantSettings(joint_limits=False, arm=case.description))
    rng = np.random.default_rng(12)
    for q in case.random_configurations(10, seed=13):
        qd = rng.normal(scale=0.5, size=7)
        t = compute_terms(arm, data, q, qd)
        if t.sigma_min < 0.05:
            continue
        tau0 = rng.normal(scale=5.0, size=7)
        accel = []
        for tau in (np.zeros(7), t.null_projector @ tau0):
            sim.reset(q, qd)
            sim.data.ctrl[:] = tau
            mujoco.mj_forward(sim.model, sim.data)
            accel.append(sim.data.qacc.copy())
        dqdd = accel[1] - accel[0]
        free = np.linalg.solve(t.M, tau0)  # what tau_0 itself would do
        # the plant's M is the MJCF's (rounded to 1e-6): the flange sees nothing beyond that
        assert np.linalg.norm(t.J_b @ dqdd) < 1e-4 * np.linalg.norm(t.J_b @ free)
        assert np.linalg.norm(dqdd) > 1e-2 * np.linalg.norm(free)  # the joints do move
    sim.close()


def test_the_plant_compensates_gravity_on_an_arm_that_does() -> None:
    """FR3 (``gravity_by_arm``): at rest under zero torque it stays; the plant's compensation is
    pinocchio's G(q); a payload the controller does not know is not compensated."""
    case = get_arm("fr3")
    arm = case.model()
    data = arm.create_data()
    q0 = case.target_q
    sim = Simulator(PlantSettings(arm=case.description))
    sim.reset(q0)
    sim.set_torque(np.zeros(7))
    sim.advance(1.0)
    assert np.abs(sim.data.qpos - q0).max() < 1e-6
    np.testing.assert_allclose(sim.data.qfrc_gravcomp, gravity_torque(arm, data, q0), atol=1e-4)
    sim.close()
    loaded = Simulator(PlantSettings(arm=case.description, payload_mass=0.5, payload_com=(0.0, 0.0, 0.05)))
    loaded.reset(q0)
    loaded.set_torque(np.zeros(7))
    loaded.advance(0.2)
    assert np.abs(loaded.data.qpos - q0).max() > 1e-3  # the unknown load pulls it down
    loaded.close()
    # the xArm6 does not compensate: at rest under zero torque it falls
    xarm = Simulator(PlantSettings())
    xarm.reset(get_arm("xarm6").target_q)
    xarm.set_torque(np.zeros(6))
    xarm.advance(0.2)
    assert np.abs(xarm.data.qpos - get_arm("xarm6").target_q).max() > 1e-2
    xarm.close()


def test_redundant_damped_inverse_is_the_pseudo_inverse_and_bounded() -> None:
    rng = np.random.default_rng(14)
    J = rng.normal(size=(6, 7))
    inv, smin = damped_inverse(J)
    assert inv.shape == (7, 6) and smin > 0.02
    np.testing.assert_allclose(inv, np.linalg.pinv(J), atol=1e-10)
    Js = J.copy()
    Js[5] = Js[4]  # rank 5: singular
    inv_s, smin_s = damped_inverse(Js)
    assert smin_s < 1e-12 and np.all(np.isfinite(inv_s))
    assert np.linalg.norm(inv_s, 2) <= 1.0 / (2 * 0.05) + 1e-9
    M = np.diag(rng.uniform(0.2, 1.0, size=7))
    jbar, _ = dynamically_consistent_inverse(Js, M)
    assert np.all(np.isfinite(jbar))


def test_joint_vectors_are_checked_against_the_arm() -> None:
    fr3_model = get_arm("fr3").model()
    assert fr3_model.nq == 7 and fr3_model.redundant and fr3_model.gravity_by_arm
    with pytest.raises(ValueError, match=r"q: expected 7 joint angles \(rad\) for arm 'fr3', got 6"):
        fr3_model.check_joint_vector(np.zeros(6))
    with pytest.raises(ValueError, match="q: joint 4"):
        fr3_model.check_joint_vector(np.zeros(7))  # joint 4 must be negative
    with pytest.raises(ValueError, match="armature must be 7 non-negative values"):
        ArmParameters(arm=get_arm("fr3").description, armature=(0.1,) * 6)
