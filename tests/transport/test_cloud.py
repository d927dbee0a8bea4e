"""sinkhorn (point clouds) against POT (``method='sinkhorn'``) and a naive log-domain reference."""

from __future__ import annotations

import dataclasses
import logging
import warnings

import numpy as np
import ot
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from geoservo.transport import CloudTransport, sinkhorn
from tests.transport.naive import (
    cloud_cost,
    marginal_violation,
    naive_unbalanced,
    objective,
    pot_generalized_cost,
)


def _pot(x, a, y, b, eps: float, tau: float):
    C = cloud_cost(x, y)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a numerical warning would void the reference
        P, log = ot.unbalanced.sinkhorn_unbalanced(
            a, b, C, eps, tau, method="sinkhorn", numItermax=200_000, stopThr=1e-14, log=True
        )
    return P, log, C


def _cloud(rng: np.random.Generator, n: int, scale: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Points in a [0, scale]^3 box with log-normal masses."""
    return scale * rng.random((n, 3)), rng.lognormal(size=n) / n


def _depth_cloud(
    rng: np.random.Generator, n: int, shift: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """A plate at 0.45 m with a square hole showing a wall at 0.7 m (metres), depth masses."""
    u = rng.random((n, 2)) * 0.4 - 0.2
    hole = np.all(np.abs(u - 0.02) < 0.06, axis=1)
    z = np.where(hole, 0.7, 0.45)
    pts = np.column_stack([u * (z / 0.45)[:, None], z]) + shift
    return pts, z / n


@settings(max_examples=20, deadline=None)
@given(
    n=st.integers(2, 40),
    m=st.integers(2, 40),
    eps=st.floats(0.05, 1.0),
    tau=st.floats(0.1, 10.0),
    seed=st.integers(0, 2**31 - 1),
)
def test_matches_pot_on_random_clouds(n: int, m: int, eps: float, tau: float, seed: int) -> None:
    rng = np.random.default_rng(seed)
    (x, a), (y, b) = _cloud(rng, n), _cloud(rng, m)
    res = sinkhorn(x, a, y, b, epsilon=eps, tau=tau, tol=1e-11)
    P, log, _ = _pot(x, a, y, b, eps, tau)
    assert res.converged
    np.testing.assert_allclose(res.plan, P, rtol=0, atol=1e-8 * P.max())
    assert res.cost == pytest.approx(pot_generalized_cost(log, P, a, b, eps, tau), rel=1e-9)
    assert res.linear_cost == pytest.approx(float(log["cost"]), rel=1e-8)
    np.testing.assert_allclose(res.f / eps, log["logu"], rtol=0, atol=1e-7)
    np.testing.assert_allclose(res.g / eps, log["logv"], rtol=0, atol=1e-7)


@pytest.mark.parametrize(
    ("n", "m", "eps", "tau"),
    [(100, 300, 0.05, 1.0), (1000, 800, 0.1, 0.5), (500, 500, 0.3, 10.0)],
)
def test_matches_pot_larger_clouds(n: int, m: int, eps: float, tau: float) -> None:
    rng = np.random.default_rng(n + m)
    (x, a), (y, b) = _cloud(rng, n), _cloud(rng, m)
    res = sinkhorn(x, a, y, b, epsilon=eps, tau=tau, tol=1e-10)
    P, log, C = _pot(x, a, y, b, eps, tau)
    assert res.converged and res.marginal_error < 1e-10
    assert res.plan.shape == (n, m)
    np.testing.assert_allclose(res.plan, P, rtol=0, atol=1e-7 * P.max())
    np.testing.assert_allclose(res.source_marginal(), P.sum(1), rtol=1e-7)
    np.testing.assert_allclose(res.target_marginal(), P.sum(0), rtol=1e-7)
    assert res.cost == pytest.approx(objective(P, a, b, C, eps, tau), rel=1e-8)
    assert res.linear_cost == pytest.approx(float(log["cost"]), rel=1e-7)


@pytest.mark.parametrize("tau", [0.05, pytest.param(0.5, marks=pytest.mark.slow)])
def test_small_epsilon_against_naive_log_domain(tau: float) -> None:
    # Depth-like clouds in metres; eps = 1e-3 against costs up to ~0.3: the Gibbs kernel
    # spans exp(-300), and mass moves ~1 cm (cost 1e-4 = eps/10).
    rng = np.random.default_rng(11)
    x, a = _depth_cloud(rng, 120, np.zeros(3))
    y, b = _depth_cloud(rng, 100, np.array([0.01, -0.005, 0.01]))
    eps = 1e-3
    C = cloud_cost(x, y)
    P_ref, f_ref, g_ref = naive_unbalanced(a, b, C, eps, tau, tol=1e-10)
    res = sinkhorn(x, a, y, b, epsilon=eps, tau=tau, tol=1e-10, max_iter=5000)
    assert res.converged
    np.testing.assert_allclose(res.plan, P_ref, rtol=0, atol=1e-8 * P_ref.max())
    np.testing.assert_allclose(res.f, f_ref, rtol=0, atol=1e-9)
    np.testing.assert_allclose(res.g, g_ref, rtol=0, atol=1e-9)
    assert res.cost == pytest.approx(objective(P_ref, a, b, C, eps, tau), rel=1e-8)


def test_small_epsilon_where_pot_plain_sinkhorn_breaks() -> None:
    # A few source points 1.5 away from every target at eps = 1e-3: their kernel rows
    # exp(-C/eps) underflow to 0 in float64 and POT's scaling iteration divides by zero
    # (it stops at iteration 0 and returns the initial plan). Log domain has no such issue.
    rng = np.random.default_rng(12)
    y, b = 0.3 * rng.random((30, 3)), rng.lognormal(size=30) / 30
    x = np.vstack([0.3 * rng.random((35, 3)), 1.5 + 0.1 * rng.random((5, 3))])
    a = rng.lognormal(size=40) / 40
    eps, tau = 1e-3, 0.1
    C = cloud_cost(x, y)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        P_pot = ot.unbalanced.sinkhorn_unbalanced(a, b, C, eps, tau, numItermax=10_000)
    assert any("Numerical errors" in str(w.message) for w in caught)
    P_ref, _, _ = naive_unbalanced(a, b, C, eps, tau, tol=1e-10)
    res = sinkhorn(x, a, y, b, epsilon=eps, tau=tau, tol=1e-10)
    assert res.converged
    assert not np.allclose(P_pot, P_ref, rtol=0, atol=1e-3 * P_ref.max())
    np.testing.assert_allclose(res.plan, P_ref, rtol=0, atol=1e-8 * P_ref.max())


def test_zero_masses_against_naive() -> None:
    rng = np.random.default_rng(13)
    (x, a), (y, b) = _cloud(rng, 50, 0.3), _cloud(rng, 40, 0.3)
    a[::3] = 0.0
    b[1::4] = 0.0
    eps, tau = 2e-3, 0.5
    C = cloud_cost(x, y)
    P_ref, f_ref, g_ref = naive_unbalanced(a, b, C, eps, tau, tol=1e-10)
    res = sinkhorn(x, a, y, b, epsilon=eps, tau=tau, tol=1e-10)
    assert res.converged
    np.testing.assert_allclose(res.plan, P_ref, rtol=0, atol=1e-8 * P_ref.max())
    assert np.all(res.plan[a == 0] == 0) and np.all(res.plan[:, b == 0] == 0)
    # Massless points get the c-transform potentials, like the reference's.
    np.testing.assert_allclose(res.f, f_ref, rtol=0, atol=1e-9)
    np.testing.assert_allclose(res.g, g_ref, rtol=0, atol=1e-9)
    T, mass = res.barycentric_map()
    assert np.all(np.isfinite(T)) and np.all(mass[a == 0] == 0)


@pytest.mark.parametrize("tol", [1e-4, 1e-7])
def test_marginal_error_is_the_violation_of_the_optimality_conditions(tol: float) -> None:
    rng = np.random.default_rng(14)
    x, a = _depth_cloud(rng, 300, np.zeros(3))
    y, b = _depth_cloud(rng, 250, np.array([0.005, 0.0, 0.02]))
    res = sinkhorn(x, a, y, b, epsilon=2e-3, tau=0.3, tol=tol)
    assert res.converged and res.marginal_error < tol
    measured = marginal_violation(res.plan, a, b, res.f, res.g, res.tau)
    assert measured == pytest.approx(res.marginal_error, rel=1e-4, abs=1e-10)


def test_warm_start_from_solution_converges_in_one_or_two_iterations() -> None:
    rng = np.random.default_rng(15)
    x, a = _depth_cloud(rng, 400, np.zeros(3))
    y, b = _depth_cloud(rng, 300, np.array([0.01, 0.0, 0.0]))
    kw = dict(epsilon=1e-3, tau=1.0)
    cold = sinkhorn(x, a, y, b, tol=1e-9, **kw)
    warm = sinkhorn(x, a, y, b, tol=1e-8, init=(cold.f, cold.g), **kw)
    assert cold.iterations > 5
    assert warm.converged and warm.iterations <= 2
    np.testing.assert_allclose(warm.plan, cold.plan, rtol=0, atol=1e-7 * cold.plan.max())


def test_warm_start_from_previous_frame() -> None:
    rng = np.random.default_rng(16)
    x, a = _depth_cloud(rng, 500, np.zeros(3))
    y_prev = x + np.array([0.010, 0.0, 0.005])
    y_now = x + np.array([0.012, 0.0, 0.005])
    kw = dict(epsilon=1e-3, tau=1.0, tol=1e-6)
    prev = sinkhorn(x, a, y_prev, a, **kw)
    cold = sinkhorn(x, a, y_now, a, **kw)
    warm = sinkhorn(x, a, y_now, a, init=(prev.f, prev.g), **kw)
    assert warm.converged and cold.converged
    assert warm.iterations < cold.iterations
    np.testing.assert_allclose(warm.plan, cold.plan, rtol=0, atol=1e-5 * cold.plan.max())


def test_barycentric_map_matches_pot_plan() -> None:
    rng = np.random.default_rng(17)
    (x, a), (y, b) = _cloud(rng, 200), _cloud(rng, 150)
    eps, tau = 0.05, 2.0
    res = sinkhorn(x, a, y, b, epsilon=eps, tau=tau, tol=1e-11)
    P, _, _ = _pot(x, a, y, b, eps, tau)
    T, mass = res.barycentric_map()
    assert T.shape == (200, 3) and mass.shape == (200,)
    np.testing.assert_allclose(T, (P @ y) / P.sum(1)[:, None], rtol=0, atol=1e-8)
    np.testing.assert_allclose(mass, P.sum(1), rtol=1e-8)


def test_barycentric_map_of_a_rigid_translation() -> None:
    rng = np.random.default_rng(18)
    x, a = _depth_cloud(rng, 600, np.zeros(3))
    t = np.array([0.004, -0.003, 0.002])
    res = sinkhorn(x, a, x + t, a, epsilon=3e-5, tau=1.0, max_iter=3000)
    T, mass = res.barycentric_map()
    assert res.converged
    # Entropic blur is sqrt(eps) ~ 5 mm per point, but the mean displacement is exact-ish.
    np.testing.assert_allclose(T - x, np.broadcast_to(t, x.shape), atol=3e-3)
    mean_shift = ((T - x) * mass[:, None]).sum(axis=0) / mass.sum()
    np.testing.assert_allclose(mean_shift, t, atol=1e-4)


def test_cost_is_the_objective_and_linear_cost_the_transport_term() -> None:
    rng = np.random.default_rng(19)
    (x, a), (y, b) = _cloud(rng, 60), _cloud(rng, 45)
    a *= 5.0  # unequal masses
    eps, tau = 0.02, 0.4
    res = sinkhorn(x, a, y, b, epsilon=eps, tau=tau, tol=1e-11)
    C = cloud_cost(x, y)
    assert res.cost == pytest.approx(objective(res.plan, a, b, C, eps, tau), rel=1e-10)
    assert res.linear_cost == pytest.approx(float(np.sum(res.plan * C)), rel=1e-10)
    for scale in (0.99, 1.01):
        assert objective(res.plan * scale, a, b, C, eps, tau) > res.cost


_X = np.zeros((4, 3))
_A = np.ones(4)


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        (dict(x=np.zeros((4, 2))), "x"),
        (dict(y=np.zeros(4)), "y"),
        (dict(x=np.full((4, 3), np.nan)), "x"),
        (dict(a=np.ones(3)), "a"),
        (dict(b=np.ones(5)), "b"),
        (dict(a=-np.ones(4)), "a"),
        (dict(b=np.array([1.0, np.nan, 1.0, 1.0])), "b"),
        (dict(a=np.array([1.0, np.inf, 1.0, 1.0])), "a"),
        (dict(b=np.zeros(4)), "b"),
        (dict(epsilon=0.0), "epsilon"),
        (dict(epsilon=-0.1), "epsilon"),
        (dict(tau=0.0), "tau"),
        (dict(tau=-1.0), "tau"),
        (dict(max_iter=0), "max_iter"),
        (dict(tol=-1.0), "tol"),
        (dict(init=(np.zeros(4), np.zeros(3))), "init"),
    ],
)
def test_bad_inputs_raise_naming_the_argument(kwargs: dict, name: str) -> None:
    args = dict(x=_X, a=_A, y=_X + 0.1, b=_A, epsilon=0.1, tau=1.0) | kwargs
    with pytest.raises(ValueError, match=name):
        sinkhorn(**args)


def test_nonconvergence_is_flagged_and_logged(caplog: pytest.LogCaptureFixture) -> None:
    rng = np.random.default_rng(20)
    (x, a), (y, b) = _cloud(rng, 80), _cloud(rng, 70)
    with caplog.at_level(logging.WARNING, logger="geoservo.transport.cloud"):
        res = sinkhorn(x, a, y, b, epsilon=1e-3, tau=1.0, tol=1e-12, max_iter=3)
    assert not res.converged
    assert res.iterations == 3
    assert res.marginal_error > 1e-12
    assert any("did not converge" in r.getMessage() for r in caplog.records)
    assert np.all(np.isfinite(res.plan)) and np.isfinite(res.cost)


def test_result_is_frozen_and_read_only() -> None:
    res = sinkhorn(_X, _A, _X + 0.1, _A, epsilon=0.1, tau=1.0)
    assert isinstance(res, CloudTransport)
    with pytest.raises(dataclasses.FrozenInstanceError):
        res.cost = 0.0  # type: ignore[misc]
    with pytest.raises(ValueError):
        res.plan[0, 0] = 1.0
