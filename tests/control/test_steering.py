"""Gramian steering: closed forms vs numerics, and exact arrival at t + h."""

from __future__ import annotations

import numpy as np
from scipy.integrate import solve_ivp
from scipy.interpolate import CubicSpline

from geoservo.control.steering import (
    double_integrator,
    min_energy_input,
    min_energy_state,
    steering_acceleration,
    transition_and_gramian,
)

A_DI = np.array([[0.0, 1.0], [0.0, 0.0]])
B_DI = np.array([[0.0], [1.0]])


def test_gramian_closed_form_matches_numerics() -> None:
    for h in (0.1, 0.5, 2.0):
        Phi, W = transition_and_gramian(A_DI, B_DI, h)
        Phi_c, W_c = double_integrator(h)
        np.testing.assert_allclose(Phi, Phi_c, atol=1e-12)
        np.testing.assert_allclose(W, W_c, rtol=1e-10, atol=1e-14)
        # against the defining integral by quadrature
        s = np.linspace(0.0, h, 4001)
        integrand = np.array(
            [
                (Phi_c @ np.linalg.inv(double_integrator(si)[0] if si > 0 else np.eye(2)) @ B_DI)
                @ (Phi_c @ np.linalg.inv(double_integrator(si)[0] if si > 0 else np.eye(2)) @ B_DI).T
                for si in s
            ]
        )
        np.testing.assert_allclose(np.trapezoid(integrand, s, axis=0), W_c, rtol=1e-6)


def test_min_energy_input_reaches_the_target_exactly() -> None:
    rng = np.random.default_rng(0)
    # a damped oscillator and the double integrator
    for A in (A_DI, np.array([[0.0, 1.0], [-4.0, -0.5]])):
        x0, xf, h = rng.normal(size=2), rng.normal(size=2), 0.8
        ts = np.linspace(0.0, h, 401)
        us = np.array([min_energy_input(A, B_DI, x0, xf, h, t)[0] for t in ts])

        # the input is smooth (sums of exponentials): cubic interpolation of 401 samples
        spline = CubicSpline(ts, us)

        def rhs(t: float, x: np.ndarray, A: np.ndarray = A, spline: CubicSpline = spline) -> np.ndarray:
            return A @ x + B_DI[:, 0] * spline(t)

        sol = solve_ivp(rhs, (0.0, h), x0, rtol=1e-10, atol=1e-12, dense_output=True)
        np.testing.assert_allclose(sol.y[:, -1], xf, atol=1e-7)
        # the interpolant T_t is the trajectory
        for t in (0.2, 0.4, 0.6):
            np.testing.assert_allclose(min_energy_state(A, B_DI, x0, xf, h, t), sol.sol(t), atol=1e-7)


def test_time_to_go_form_is_the_gramian_input() -> None:
    rng = np.random.default_rng(1)
    for _ in range(10):
        e, v, h = rng.normal(), rng.normal(), rng.uniform(0.2, 2.0)
        u = min_energy_input(A_DI, B_DI, [e, v], [0.0, 0.0], h)[0]
        # zeta = -e is the remaining motion to the target
        assert np.isclose(steering_acceleration(np.full(6, -e), np.full(6, v), h)[0], u)


def test_receding_horizon_steering_converges_on_the_linear_model() -> None:
    z, v, h, dt = np.array([0.05, -0.02, 0.01, 0.1, 0.0, -0.05]), np.zeros(6), 0.5, 1e-3
    for _ in range(5000):
        a = steering_acceleration(z, v, h)
        v = v + dt * a
        z = z - dt * v
    assert np.abs(z).max() < 1e-6 and np.abs(v).max() < 1e-6
