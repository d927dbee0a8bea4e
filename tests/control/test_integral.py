"""Integral action (issue 13): task-space Coriolis, anti-windup gate, extended energy along the loop."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest
from tests.arms import ARMS, get_arm
from tests.conftest import INITIAL_Q, TARGET_Q, random_configurations

from geoservo.control import Gains, geometric_error
from geoservo.control.integral import (
    IntegralSettings,
    integral_gate,
    integral_shift,
    rest_gate,
    rest_shift,
)
from geoservo.control.passivity import shaped_potential
from geoservo.control.servo_law import LawState, ServoLaw
from geoservo.lie import SE3
from geoservo.robot import ArmModel, compute_terms, forward_kinematics
from geoservo.scenario import ScenarioError, parse_scenario
from geoservo.sim import PlantSettings, Simulator


@pytest.fixture(scope="module")
def arm() -> ArmModel:
    return ArmModel.build()


def test_task_space_coriolis_matches_pinocchio_dynamics_and_is_skew_compatible(arm: ArmModel) -> None:
    """Mt xi_dot + C_t xi = J_b^-T (tau - G) with qdd from pinocchio's ABA, and Mt_dot - 2 C_t skew."""
    data = arm.create_data()
    rng = np.random.default_rng(3)
    checked = 0
    for q in random_configurations(40, seed=3):
        qd = rng.normal(scale=0.8, size=6)
        terms = compute_terms(arm, data, q, qd, coriolis=True)
        if terms.sigma_min < 0.05:  # the damped inverse is not an inverse there
            continue
        assert terms.C_t is not None
        tau = rng.normal(scale=5.0, size=6)
        qdd = np.asarray(pin.aba(arm.pin_model, data, q, qd, tau)).copy()
        h = 1e-6
        xi_next = compute_terms(arm, data, q + h * qd, qd + h * qdd).xi
        xi_prev = compute_terms(arm, data, q - h * qd, qd - h * qdd).xi
        xi_dot = (xi_next - xi_prev) / (2 * h)
        lhs = terms.Mt @ xi_dot + terms.C_t @ terms.xi
        rhs = terms.J_b_inv.T @ (tau - terms.gravity)
        np.testing.assert_allclose(lhs, rhs, atol=1e-5 * (1 + np.abs(rhs).max()))
        Mt_dot = (
            compute_terms(arm, data, q + h * qd, qd).Mt - compute_terms(arm, data, q - h * qd, qd).Mt
        ) / (2 * h)
        N = Mt_dot - 2 * terms.C_t
        np.testing.assert_allclose(N + N.T, 0.0, atol=1e-5 * (1 + np.abs(Mt_dot).max()))
        checked += 1
    assert checked >= 20
    assert compute_terms(arm, data, TARGET_Q, np.zeros(6)).C_t is None  # only when asked for


def test_gate_only_ever_stops_a_growing_component() -> None:
    """sigma_i < 1 only where z_i e_i >= 0 (what keeps dW/dt <= 0), and the windup rules."""
    s = IntegralSettings(
        Ki=np.full(6, 1.0), radius=0.1, radius_rotation_deg=10.0, limit_force=5.0, limit_moment=1.0
    )
    target = SE3.identity()
    near = SE3.from_rt(np.eye(3), [0.01, 0.0, 0.0])
    far = SE3.from_rt(np.eye(3), [0.5, 0.0, 0.0])
    mid = SE3.from_rt(np.eye(3), [0.15, 0.0, 0.0])
    rng = np.random.default_rng(0)
    for _ in range(200):
        z = rng.normal(size=6)
        e = rng.normal(size=6)
        for pose in (near, mid, far):
            for sat in (False, True):
                sigma = integral_gate(z, e, s, pose, target, sat)
                assert np.all((sigma >= 0) & (sigma <= 1))
                assert np.all(sigma[z * e < 0] == 1.0)
    z = np.array([0.1, 0.0, 0.0, 0.0, 0.0, 0.0])
    e = np.array([1.0, 1.0, 1.0, 1.0, 1.0, 1.0])
    np.testing.assert_array_equal(integral_gate(z, e, s, near, target, False), 1.0)
    np.testing.assert_array_equal(integral_gate(z, e, s, near, target, True), 0.0)  # saturated
    np.testing.assert_array_equal(integral_gate(z, e, s, far, target, False), 0.0)  # beyond 2 radius
    np.testing.assert_allclose(integral_gate(z, e, s, mid, target, False), 0.5)  # the ramp
    at_limit = np.array([6.0, 0.0, 0.0, 0.0, 0.0, 0.0])  # |Ki z|_v = 6 N > 5 N
    sig = integral_gate(at_limit, e, s, near, target, False)
    np.testing.assert_array_equal(sig, [0, 0, 0, 1, 1, 1])
    sig = integral_gate(at_limit, -e, s, near, target, False)  # shrinking: free; the others still held
    np.testing.assert_array_equal(sig, [1, 0, 0, 1, 1, 1])


def test_settings_validate_with_clear_messages() -> None:
    with pytest.raises(ValueError, match=r"controller\.Ki"):
        IntegralSettings(Ki=np.array([1.0, -1.0, 0, 0, 0, 0]))
    with pytest.raises(ValueError, match=r"controller\.Ki"):
        IntegralSettings(Ki=np.ones(5))
    full_kd = Gains(Kd=np.full((6, 6), 0.1) + np.eye(6))
    with pytest.raises(ValueError, match="diagonal Kd"):
        ServoLaw(gains=full_kd, integral=IntegralSettings(Ki=np.ones(6)))
    with pytest.raises(ValueError, match=r"controller\.integral\.Ki_rest"):
        IntegralSettings(Ki_rest=np.array([1.0, 1.0, 1.0, 1.0, 1.0, np.nan]))
    with pytest.raises(ValueError, match=r"controller\.integral\.rest_speed"):
        IntegralSettings(rest_speed=0.0)
    assert not IntegralSettings(Ki=np.zeros(6)).enabled
    np.testing.assert_array_equal(IntegralSettings(Ki=np.zeros(6)).rest_gains, 0.0)  # Ki = 0: both off
    assert not ServoLaw(integral=IntegralSettings(), drive="velocity").uses_integral
    np.testing.assert_allclose(
        integral_shift(IntegralSettings(Ki=np.full(6, 2.0)), Gains()), [0.1, 0.1, 0.1, 2.0, 2.0, 2.0]
    )


def test_rest_gate_winds_only_near_the_target_at_rest_and_within_its_limit() -> None:
    """The at-rest integrator: full rate at rest within rest_radius, none while moving faster
    than rest_speed or beyond twice the radius, none past its limit; shrinking always free."""
    s = IntegralSettings(Ki_rest=np.full(6, 10.0), rest_radius=0.01, rest_limit_force=2.0)
    target = SE3.identity()
    near = SE3.from_rt(np.eye(3), [0.005, 0.0, 0.0])
    far = SE3.from_rt(np.eye(3), [0.05, 0.0, 0.0])
    z = np.full(6, 0.01)
    e = np.full(6, 0.1)
    rest = np.zeros(6)
    moving = np.array([10 * s.rest_speed, 0, 0, 0, 0, 0])
    np.testing.assert_array_equal(rest_gate(z, e, s, near, target, False, rest), 1.0)
    assert np.all(rest_gate(z, e, s, near, target, False, moving) < 0.01)
    np.testing.assert_array_equal(rest_gate(z, e, s, far, target, False, rest), 0.0)
    np.testing.assert_array_equal(rest_gate(z, e, s, near, target, True, rest), 0.0)
    at_limit = np.array([0.3, 0.0, 0.0, 0.0, 0.0, 0.0])  # |Ki_rest z|_v = 3 N > 2 N
    np.testing.assert_array_equal(rest_gate(at_limit, e, s, near, target, False, rest), [0, 0, 0, 1, 1, 1])
    np.testing.assert_array_equal(rest_gate(-z, e, s, far, target, True, moving), 1.0)  # shrinking
    np.testing.assert_allclose(rest_shift(s, Gains()), [0.5, 0.5, 0.5, 10.0, 10.0, 10.0])


def _closed_loop(
    arm: ArmModel,
    law: ServoLaw,
    q0: np.ndarray,
    z0: np.ndarray,
    steps: int,
    zr0: np.ndarray | None = None,
    target_q: np.ndarray = TARGET_Q,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    sim = Simulator(PlantSettings(joint_damping=(0.0,) * arm.nq, arm=arm.arm))
    data = arm.create_data()
    target = forward_kinematics(arm, data, target_q)
    shift = integral_shift(law.integral, law.gains)
    shift_r = rest_shift(law.integral, law.gains)
    sim.reset(q0)
    state = LawState(z=z0, z_rest=np.zeros(6) if zr0 is None else zr0)
    W, diss, zs, zrs = [], [], [], []
    for _ in range(steps):
        js = sim.joint_state()
        terms = compute_terms(arm, data, js.q, js.qd, coriolis=True)
        cmd, state_next = law.step(terms, target, state)
        w = terms.xi + shift * state.z + shift_r * state.z_rest
        W.append(cmd.H_ext)
        diss.append(-float(w @ law.gains.Kd @ w) + cmd.null_dissipation)
        zs.append(state.z)
        zrs.append(state.z_rest)
        state = state_next
        sim.set_torque(cmd.tau)
        sim.advance(law.dt)
    sim.close()
    return np.array(W), np.array(diss), np.array(zs), np.array(zrs)


@pytest.mark.parametrize("name", ARMS)
def test_extended_energy_never_increases_along_the_simulated_closed_loop(name: str) -> None:
    """Exact model, no friction: W = 1/2 w^T Mt w + V + 1/2 z^T Lambda z + 1/2 z_r^T Lambda_r z_r
    never rises and dW/dt = -w^T K_d w with both gates open (finite differences along the
    MuJoCo run), with both integrators started away from zero so that every term of u_I matters."""
    case = get_arm(name)
    arm = case.model()
    integral = IntegralSettings(  # gates always open: the balance is an equality
        Ki=np.array([1.5, 1.5, 1.5, 0.5, 0.5, 0.5]),  # the two together: 3 / 1 (the zero-order
        radius=10.0,  # hold's error grows with the total gain)
        radius_rotation_deg=1000.0,
        speed=1e6,
        angular_speed=1e6,
        Ki_rest=np.array([1.5, 1.5, 1.5, 0.5, 0.5, 0.5]),
        rest_radius=10.0,
        rest_radius_rotation_deg=1000.0,
        rest_speed=1e6,
        rest_angular_speed=1e6,
        rest_limit_force=1e3,
        rest_limit_moment=1e3,
    )
    law = ServoLaw(effort_limits=arm.effort_limits, integral=integral, gravity_by_arm=arm.gravity_by_arm)
    z0 = np.array([0.5, -0.3, 0.4, 0.05, -0.05, 0.02])
    zr0 = np.array([-0.1, 0.2, 0.1, -0.02, 0.03, 0.01])
    W, diss, zs, zrs = _closed_loop(arm, law, case.initial_q["pose1"], z0, 1500, zr0, case.target_q)
    dt = law.dt
    assert W[-1] < 0.5 * W[0]
    assert np.diff(W).max() < 1e-7 * W[0]
    rate = (W[2:] - W[:-2]) / (2 * dt)
    err = np.abs(rate - diss[1:-1])
    # the torque is held over each 1 ms step (zero-order hold): agreement to O(dt)
    assert err.max() < 1e-2 * np.abs(diss).max()
    assert np.median(err) < 3e-3 * np.abs(diss).max()
    assert np.abs(zs[-1] - z0).max() > 0.1  # the integrators did move
    assert np.abs(zrs[-1] - zr0).max() > 0.1


def test_gate_keeps_the_energy_non_increasing_when_it_closes(arm: ArmModel) -> None:
    """Default speed gates, small regions and low force limits (the main gate closes on growing
    components; the at-rest one, far from the target, lets its non-zero start only shrink):
    W still never rises."""
    integral = IntegralSettings(
        Ki=np.full(6, 2.0),
        radius=0.05,
        radius_rotation_deg=5.0,
        limit_force=2.0,
        Ki_rest=np.full(6, 10.0),
        rest_limit_force=1.0,
    )
    law = ServoLaw(effort_limits=arm.effort_limits, integral=integral)
    z0 = np.array([0.2, 0.1, -0.1, 0.02, 0.0, -0.02])
    zr0 = np.array([0.05, -0.05, 0.02, 0.01, 0.0, 0.01])
    W, _, zs, zrs = _closed_loop(arm, law, INITIAL_Q["pose3"], z0, 1000, zr0)
    assert np.diff(W).max() < 1e-7 * W[0]
    assert np.linalg.norm(2.0 * zs[:, :3], axis=1).max() < 2.0 + 0.05  # the force limit holds
    assert np.linalg.norm(10.0 * zrs[:, :3], axis=1).max() < 1.0 + 0.05


def test_the_integrator_runs_on_the_error_to_the_target_in_use(arm: ArmModel) -> None:
    """Hybrid moves the law's equilibrium to the image estimate: z integrates e(g, g_t), not e(g, g*)."""
    data = arm.create_data()
    taught = forward_kinematics(arm, data, TARGET_Q)
    estimate = taught @ SE3.exp(np.array([0.02, -0.01, 0.01, 0.02, 0.0, -0.03]))
    terms = compute_terms(arm, data, TARGET_Q, np.zeros(6), coriolis=True)
    integral = IntegralSettings(Ki=np.full(6, 1.0))
    law = ServoLaw(effort_limits=arm.effort_limits, integral=integral)
    _, to_taught = law.step(terms, taught, LawState())
    np.testing.assert_allclose(to_taught.z, 0.0, atol=1e-12)  # at the taught pose at rest: no error
    cmd, to_estimate = law.step(terms, taught, LawState(), target_in_use=estimate)
    e_estimate = geometric_error(terms.T_base_flange, estimate, law.gains)
    np.testing.assert_allclose(to_estimate.z, law.dt * e_estimate)
    # the extended energy is measured against the target in use too (z = 0: W = V(g, g_t))
    assert cmd.H_ext == pytest.approx(shaped_potential(terms.T_base_flange, estimate, law.gains))


def test_at_rest_keys_parse_from_a_scenario_with_clear_errors() -> None:
    """``[controller.integral] Ki_rest`` (6 values or one number) and the ``rest_*`` keys."""
    pose1 = {"name": "pose1", "q": INITIAL_Q["pose1"].tolist()}
    base = {"target": {"q": TARGET_Q.tolist()}, "initial": [pose1]}
    s = parse_scenario(base).controller.integral
    np.testing.assert_allclose(s.Ki_rest, IntegralSettings().Ki_rest)
    table = {"Ki_rest": 2.0, "rest_limit_force": 5.0, "rest_radius": 0.02, "rest_speed": 0.001}
    s = parse_scenario({**base, "controller": {"integral": table}}).controller.integral
    np.testing.assert_allclose(s.Ki_rest, 2.0)
    assert (s.rest_limit_force, s.rest_radius, s.rest_speed) == (5.0, 0.02, 0.001)
    with pytest.raises(ScenarioError, match=r"controller\.integral\.Ki_rest"):
        parse_scenario({**base, "controller": {"integral": {"Ki_rest": [1, 2, 3]}}})
    with pytest.raises(ScenarioError, match=r"controller\.integral\.rest_radius"):
        parse_scenario({**base, "controller": {"integral": {"rest_radius": 0}}})
