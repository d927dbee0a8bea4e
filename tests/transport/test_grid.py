"""sinkhorn_grid against POT (dense, ``method='sinkhorn'``) and a naive log-domain reference."""

from __future__ import annotations

import dataclasses
import logging
import warnings

import numpy as np
import ot
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from geoservo.transport import GridTransport, sinkhorn_grid
from tests.transport.naive import (
    grid_cost,
    marginal_violation,
    naive_unbalanced,
    objective,
    pot_generalized_cost,
)


def _pot(A: np.ndarray, B: np.ndarray, spacing: float, eps: float, tau: float):
    C = grid_cost(A.shape, spacing)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a numerical warning would void the reference
        P, log = ot.unbalanced.sinkhorn_unbalanced(
            A.ravel(), B.ravel(), C, eps, tau, method="sinkhorn",
            numItermax=200_000, stopThr=1e-14, log=True,
        )  # fmt: skip
    return P, log, C


def _hist(rng: np.random.Generator, shape: tuple[int, int], floor: float = 0.05) -> np.ndarray:
    return rng.lognormal(size=shape) * (floor + rng.random(shape))


def _assert_matches_dense(res: GridTransport, P: np.ndarray, rtol: float) -> None:
    scale = P.max()
    np.testing.assert_allclose(res.dense_plan(), P, rtol=0, atol=rtol * scale)
    np.testing.assert_allclose(res.source_marginal().ravel(), P.sum(1), rtol=rtol, atol=0)
    np.testing.assert_allclose(res.target_marginal().ravel(), P.sum(0), rtol=rtol, atol=0)


@settings(max_examples=25, deadline=None)
@given(
    H=st.integers(2, 12),
    W=st.integers(2, 12),
    eps=st.floats(0.05, 1.0),
    tau=st.floats(0.1, 10.0),
    seed=st.integers(0, 2**31 - 1),
)
def test_matches_pot_on_random_grids(H: int, W: int, eps: float, tau: float, seed: int) -> None:
    rng = np.random.default_rng(seed)
    A, B = _hist(rng, (H, W)), _hist(rng, (H, W))
    spacing = 1.0 / max(H, W)
    res = sinkhorn_grid(A, B, epsilon=eps, tau=tau, spacing=spacing, tol=1e-11)
    P, log, _ = _pot(A, B, spacing, eps, tau)
    assert res.converged
    _assert_matches_dense(res, P, 1e-8)
    expected = pot_generalized_cost(log, P, A.ravel(), B.ravel(), eps, tau)
    assert res.cost == pytest.approx(expected, rel=1e-9)
    assert res.linear_cost == pytest.approx(float(log["cost"]), rel=1e-8)
    # POT's potentials are log u = f / eps, log v = g / eps (up to its 1e-300 guard).
    np.testing.assert_allclose(res.f.ravel() / eps, log["logu"], rtol=0, atol=1e-7)
    np.testing.assert_allclose(res.g.ravel() / eps, log["logv"], rtol=0, atol=1e-7)


@pytest.mark.parametrize(
    ("eps", "tau", "seed"),
    [
        pytest.param(0.05, 1.0, 0, marks=pytest.mark.slow),
        (0.2, 0.3, 1),
        pytest.param(0.5, 10.0, 2, marks=pytest.mark.slow),
    ],
)
def test_matches_pot_40x40(eps: float, tau: float, seed: int) -> None:
    rng = np.random.default_rng(seed)
    A, B = _hist(rng, (40, 40)), _hist(rng, (40, 40))
    res = sinkhorn_grid(A, B, epsilon=eps, tau=tau, spacing=1 / 40, tol=1e-10)
    P, log, C = _pot(A, B, 1 / 40, eps, tau)
    assert res.converged and res.marginal_error < 1e-10
    _assert_matches_dense(res, P, 1e-7)
    assert res.cost == pytest.approx(objective(P, A.ravel(), B.ravel(), C, eps, tau), rel=1e-9)
    assert res.linear_cost == pytest.approx(float(log["cost"]), rel=1e-8)


@pytest.mark.parametrize("tau", [0.05, 0.3])
def test_small_epsilon_against_naive_log_domain(tau: float) -> None:
    # eps = 1e-3 with costs in [0, 1.2]: exp(-C/eps) spans 1e-500, beyond float64 (POT's
    # scaling-domain 'sinkhorn' cannot represent this kernel); the reference is log-domain.
    # Neighbouring pixels cost 0.016 = 16 eps, so mass does move (a blob shifted by 2, 2).
    rng = np.random.default_rng(3)
    shape = (6, 8)
    spacing = 1 / 8
    ii, jj = np.mgrid[0:6, 0:8]
    A = np.exp(-((ii - 2) ** 2 + (jj - 3) ** 2) / 3) + 0.05 * rng.random(shape)
    B = np.exp(-((ii - 3) ** 2 + (jj - 5) ** 2) / 3) + 0.05 * rng.random(shape)
    eps = 1e-3
    C = grid_cost(shape, spacing)
    assert np.exp(-C.max() / eps) == 0.0
    P_ref, f_ref, g_ref = naive_unbalanced(A.ravel(), B.ravel(), C, eps, tau, tol=1e-10)
    res = sinkhorn_grid(A, B, epsilon=eps, tau=tau, spacing=spacing, tol=1e-10, max_iter=5000)
    assert res.converged
    np.testing.assert_allclose(res.dense_plan(), P_ref, rtol=0, atol=1e-8 * P_ref.max())
    np.testing.assert_allclose(res.f.ravel(), f_ref, rtol=0, atol=1e-9)
    np.testing.assert_allclose(res.g.ravel(), g_ref, rtol=0, atol=1e-9)
    assert res.cost == pytest.approx(objective(P_ref, A.ravel(), B.ravel(), C, eps, tau), rel=1e-8)
    off_diagonal = P_ref.sum() - np.trace(P_ref)
    assert off_diagonal > 0.1 * P_ref.sum()  # the test problem really transports


def test_zero_mass_pixels_against_naive() -> None:
    # Depth-like measures restricted to a region of interest: most pixels carry no mass.
    rng = np.random.default_rng(4)
    shape = (9, 11)
    A = np.zeros(shape)
    B = np.zeros(shape)
    A[2:6, 1:7] = 0.4 + 0.1 * rng.random((4, 6))
    B[3:8, 4:10] = 0.5 + 0.1 * rng.random((5, 6))
    eps, tau, spacing = 3e-3, 0.5, 1 / 11
    C = grid_cost(shape, spacing)
    P_ref, f_ref, g_ref = naive_unbalanced(A.ravel(), B.ravel(), C, eps, tau)
    res = sinkhorn_grid(A, B, epsilon=eps, tau=tau, spacing=spacing, tol=1e-10, max_iter=5000)
    assert res.converged
    P = res.dense_plan()
    np.testing.assert_allclose(P, P_ref, rtol=0, atol=1e-6 * P_ref.max())
    assert np.all(P[A.ravel() == 0, :] == 0) and np.all(P[:, B.ravel() == 0] == 0)
    # Potentials of massless pixels are the c-transforms, like the reference's.
    np.testing.assert_allclose(res.f.ravel(), f_ref, rtol=0, atol=1e-8)
    np.testing.assert_allclose(res.g.ravel(), g_ref, rtol=0, atol=1e-8)


@pytest.mark.parametrize("tol", [1e-4, 1e-7])
def test_marginal_error_is_the_violation_of_the_optimality_conditions(tol: float) -> None:
    rng = np.random.default_rng(5)
    A, B = _hist(rng, (10, 12)), _hist(rng, (10, 12))
    res = sinkhorn_grid(A, B, epsilon=0.01, tau=0.7, spacing=1 / 12, tol=tol)
    assert res.converged
    assert res.marginal_error < tol
    measured = marginal_violation(
        res.dense_plan(), A.ravel(), B.ravel(), res.f.ravel(), res.g.ravel(), res.tau
    )
    assert measured == pytest.approx(res.marginal_error, rel=1e-4, abs=1e-10)


def test_warm_start_from_solution_converges_in_one_or_two_iterations() -> None:
    rng = np.random.default_rng(6)
    A, B = _hist(rng, (20, 25)), _hist(rng, (20, 25))
    kw = dict(epsilon=0.005, tau=1.0, spacing=1 / 25)
    cold = sinkhorn_grid(A, B, tol=1e-9, **kw)
    warm = sinkhorn_grid(A, B, tol=1e-8, init=(cold.f, cold.g), **kw)
    assert cold.iterations > 5
    assert warm.converged and warm.iterations <= 2
    np.testing.assert_allclose(warm.dense_plan(), cold.dense_plan(), rtol=1e-7, atol=0)


def test_warm_start_from_previous_frame() -> None:
    # A depth-like plate with a square hole, the target moved by one pixel between frames.
    def plate(dr: int, dc: int) -> np.ndarray:
        img = np.full((30, 40), 0.45)
        img[10 + dr : 20 + dr, 12 + dc : 22 + dc] = 0.7
        return img

    kw = dict(epsilon=3e-3, tau=1.0, spacing=1 / 40, tol=1e-6)
    prev = sinkhorn_grid(plate(0, 0), plate(2, 3), **kw)
    cold = sinkhorn_grid(plate(0, 0), plate(2, 4), **kw)
    warm = sinkhorn_grid(plate(0, 0), plate(2, 4), init=(prev.f, prev.g), **kw)
    assert warm.converged and cold.converged
    assert warm.iterations < cold.iterations
    P_cold = cold.dense_plan()
    np.testing.assert_allclose(warm.dense_plan(), P_cold, rtol=0, atol=1e-5 * P_cold.max())


def test_barycentric_map_matches_dense_pot_plan() -> None:
    rng = np.random.default_rng(7)
    shape = (9, 13)
    A, B = _hist(rng, shape), _hist(rng, shape)
    eps, tau, spacing = 0.05, 2.0, 1 / 13
    res = sinkhorn_grid(A, B, epsilon=eps, tau=tau, spacing=spacing, tol=1e-11)
    P, _, _ = _pot(A, B, spacing, eps, tau)
    ii, jj = np.mgrid[0 : shape[0], 0 : shape[1]]
    y = np.stack([ii.ravel(), jj.ravel()], axis=1).astype(float)
    T_ref = (P @ y) / P.sum(1)[:, None]
    rows, cols, mass = res.barycentric_map()
    assert rows.shape == cols.shape == mass.shape == shape
    np.testing.assert_allclose(rows.ravel(), T_ref[:, 0], rtol=0, atol=1e-8)
    np.testing.assert_allclose(cols.ravel(), T_ref[:, 1], rtol=0, atol=1e-8)
    np.testing.assert_allclose(mass.ravel(), P.sum(1), rtol=1e-8, atol=0)


def test_barycentric_map_of_a_translation_at_small_epsilon() -> None:
    # A blob moved by (2, -3) pixels; at eps = 1e-4 (0.25 px^2) the entropic blur is small
    # and T(x) = x + (2, -3) on the blob.
    ii, jj = np.mgrid[0:40, 0:50]

    def blob(r: float, c: float) -> np.ndarray:
        return np.exp(-((ii - r) ** 2 + (jj - c) ** 2) / 18.0) + 1e-9

    res = sinkhorn_grid(blob(18, 25), blob(20, 22), epsilon=1e-4, tau=10.0, spacing=1 / 50)
    rows, cols, mass = res.barycentric_map()
    core = blob(18, 25) > 0.3
    assert res.converged
    np.testing.assert_allclose(rows[core] - ii[core], 2.0, atol=0.03)
    np.testing.assert_allclose(cols[core] - jj[core], -3.0, atol=0.03)
    assert np.sum((rows - ii) * mass) / mass.sum() == pytest.approx(2.0, abs=0.01)


def test_large_grid_never_forms_the_dense_plan() -> None:
    # 120 x 160 pixels: the dense plan would take 2.9 GB; the separable solver needs kB.
    ii, jj = np.mgrid[0:120, 0:160]
    A = 0.45 + 0.25 * ((ii > 40) & (ii < 80) & (jj > 50) & (jj < 100))
    B = np.roll(A, (2, 3), axis=(0, 1))
    res = sinkhorn_grid(A, B, epsilon=2e-3, tau=1.0, spacing=1 / 160, tol=1e-6)
    assert res.converged and res.marginal_error < 1e-6
    assert np.isfinite(res.cost)
    assert res.source_marginal().sum() == pytest.approx(res.target_marginal().sum(), rel=1e-5)


def test_cost_is_the_objective_and_linear_cost_the_transport_term() -> None:
    rng = np.random.default_rng(8)
    shape = (7, 9)
    A, B = 3.0 * _hist(rng, shape), 0.2 * _hist(rng, shape)  # very unequal masses
    eps, tau, spacing = 0.02, 0.4, 1 / 9
    res = sinkhorn_grid(A, B, epsilon=eps, tau=tau, spacing=spacing, tol=1e-11)
    C = grid_cost(shape, spacing)
    P = res.dense_plan()
    assert res.cost == pytest.approx(objective(P, A.ravel(), B.ravel(), C, eps, tau), rel=1e-10)
    assert res.linear_cost == pytest.approx(float(np.sum(P * C)), rel=1e-10)
    # ... and the optimum: perturbing the plan does not lower the objective.
    for scale in (0.99, 1.01):
        assert objective(P * scale, A.ravel(), B.ravel(), C, eps, tau) > res.cost


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        (dict(A=np.ones((3, 4)), B=np.ones((4, 3))), "A and B"),
        (dict(A=np.ones(12), B=np.ones(12)), "A"),
        (dict(A=-np.ones((3, 4)), B=np.ones((3, 4))), "A"),
        (dict(A=np.ones((3, 4)), B=np.full((3, 4), np.nan)), "B"),
        (dict(A=np.full((3, 4), np.inf), B=np.ones((3, 4))), "A"),
        (dict(A=np.zeros((3, 4)), B=np.ones((3, 4))), "A"),
        (dict(A=np.ones((3, 4)), B=np.ones((3, 4)), epsilon=0.0), "epsilon"),
        (dict(A=np.ones((3, 4)), B=np.ones((3, 4)), epsilon=-1.0), "epsilon"),
        (dict(A=np.ones((3, 4)), B=np.ones((3, 4)), tau=0.0), "tau"),
        (dict(A=np.ones((3, 4)), B=np.ones((3, 4)), tau=np.nan), "tau"),
        (dict(A=np.ones((3, 4)), B=np.ones((3, 4)), spacing=0.0), "spacing"),
        (dict(A=np.ones((3, 4)), B=np.ones((3, 4)), max_iter=0), "max_iter"),
        (dict(A=np.ones((3, 4)), B=np.ones((3, 4)), tol=0.0), "tol"),
        (dict(A=np.ones((3, 4)), B=np.ones((3, 4)), init=(np.zeros(12), np.zeros((3, 4)))), "init"),
    ],
)
def test_bad_inputs_raise_naming_the_argument(kwargs: dict, name: str) -> None:
    args = dict(epsilon=0.1, tau=1.0) | kwargs
    with pytest.raises(ValueError, match=name):
        sinkhorn_grid(**args)


def test_nonconvergence_is_flagged_and_logged(caplog: pytest.LogCaptureFixture) -> None:
    rng = np.random.default_rng(9)
    A, B = _hist(rng, (15, 15)), _hist(rng, (15, 15))
    with caplog.at_level(logging.WARNING, logger="geoservo.transport.grid"):
        res = sinkhorn_grid(A, B, epsilon=1e-3, tau=1.0, spacing=1 / 15, tol=1e-12, max_iter=4)
    assert not res.converged
    assert res.iterations == 4
    assert res.marginal_error > 1e-12
    assert any("did not converge" in r.getMessage() for r in caplog.records)
    assert np.all(np.isfinite(res.f)) and np.isfinite(res.cost)


def test_result_is_frozen() -> None:
    res = sinkhorn_grid(np.ones((3, 3)), np.ones((3, 3)), epsilon=0.1, tau=1.0)
    with pytest.raises(dataclasses.FrozenInstanceError):
        res.cost = 0.0  # type: ignore[misc]
    with pytest.raises(ValueError):
        res.f[0, 0] = 1.0
