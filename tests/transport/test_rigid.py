"""weighted_procrustes: exact recovery, noise, weights, reflections, errors."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from geoservo.lie import SE3, SO3
from geoservo.transport.rigid import weighted_procrustes


def _random_motion(rng: np.random.Generator, angle: float = np.pi) -> SE3:
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    return SE3.from_rt(SO3.exp(axis * rng.uniform(0, angle)).matrix, rng.normal(size=3))


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(3, 60))
def test_recovers_random_rigid_motions_exactly(seed: int, n: int) -> None:
    rng = np.random.default_rng(seed)
    F = _random_motion(rng, angle=3.1)
    X = rng.normal(size=(n, 3))
    w = rng.uniform(0.1, 2.0, size=n)
    est = weighted_procrustes(X, F.apply(X), w)
    np.testing.assert_allclose(est.matrix, F.matrix, atol=1e-8)
    assert np.linalg.det(est.rotation) == pytest.approx(1.0)


def test_noise_gives_a_close_estimate() -> None:
    rng = np.random.default_rng(1)
    F = _random_motion(rng, angle=0.5)
    X = rng.uniform(-0.2, 0.2, size=(2000, 3)) + np.array([0.0, 0.0, 0.5])
    Y = F.apply(X) + rng.normal(scale=1e-3, size=X.shape)
    est = weighted_procrustes(X, Y, np.ones(len(X)))
    err = est.inverse() @ F
    assert np.linalg.norm(err.translation) < 3e-4
    assert SO3(err.rotation).angle() < 3e-3


def test_weights_select_the_points() -> None:
    rng = np.random.default_rng(2)
    F = _random_motion(rng)
    X = rng.normal(size=(30, 3))
    Y = F.apply(X)
    Y[20:] += rng.normal(size=(10, 3))  # outliers ...
    w = np.r_[np.ones(20), np.zeros(10)]  # ... without weight
    np.testing.assert_allclose(weighted_procrustes(X, Y, w).matrix, F.matrix, atol=1e-9)


def test_closed_form_translation_and_planar_rotation() -> None:
    # square in the z = 0 plane turned by 90 deg about z and shifted: R and t by hand
    X = np.array([[1, 0, 0], [0, 1, 0], [-1, 0, 0], [0, -1, 0]], dtype=float)
    Rz = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1]], dtype=float)
    t = np.array([0.3, -0.2, 0.1])
    est = weighted_procrustes(X, X @ Rz.T + t)
    np.testing.assert_allclose(est.rotation, Rz, atol=1e-12)
    np.testing.assert_allclose(est.translation, t, atol=1e-12)
    # pure translation: the weighted centroid difference
    w = np.array([1.0, 2.0, 3.0, 4.0])
    shift = weighted_procrustes(X, X + t, w)
    np.testing.assert_allclose(shift.matrix, SE3.from_rt(np.eye(3), t).matrix, atol=1e-12)


def test_mirror_data_gives_a_rotation_not_a_reflection() -> None:
    rng = np.random.default_rng(3)
    X = rng.normal(size=(50, 3))
    Y = X * np.array([1.0, 1.0, -1.0])  # a reflection: no rotation maps X onto Y
    est = weighted_procrustes(X, Y, np.ones(50))
    assert np.linalg.det(est.rotation) == pytest.approx(1.0)
    np.testing.assert_allclose(est.rotation @ est.rotation.T, np.eye(3), atol=1e-12)


@pytest.mark.parametrize(
    ("X", "Y", "w", "match"),
    [
        (np.zeros((4, 2)), np.zeros((4, 2)), None, "X must be an"),
        (np.zeros((4, 3)), np.zeros((5, 3)), None, "Y must have the shape"),
        (np.zeros((4, 3)), np.zeros((4, 3)), np.ones(3), "one weight per point"),
        (np.zeros((4, 3)), np.zeros((4, 3)), -np.ones(4), "non-negative"),
        (np.zeros((4, 3)), np.zeros((4, 3)), np.zeros(4), "sum to zero"),
        (np.full((4, 3), np.nan), np.zeros((4, 3)), None, "finite"),
    ],
)
def test_bad_inputs(X: np.ndarray, Y: np.ndarray, w: np.ndarray | None, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        weighted_procrustes(X, Y, w)
