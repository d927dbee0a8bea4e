"""The paper's metric G = Mt^-1 in the bounded form J_b M^-1 J_b^T (issue 9, item 3)."""

from __future__ import annotations

import numpy as np
import pytest
from tests.conftest import INITIAL_Q, TARGET_Q, random_configurations

from geoservo.metrics import pose_distance
from geoservo.robot import ArmModel, compute_terms, forward_kinematics

# q = 0 is a wrist singularity of the xArm6 (joints 4 and 6 aligned); joint 5 = beta moves
# the arm off it continuously, sigma_min(J_b) growing with beta
SINGULAR_Q = np.zeros(6)


@pytest.fixture(scope="module")
def arm() -> ArmModel:
    return ArmModel.build()


def _near_singular(beta: float) -> np.ndarray:
    q = SINGULAR_Q.copy()
    q[4] = beta
    return q


def test_equals_the_inverse_of_Mt_away_from_singularities(arm: ArmModel) -> None:
    data = arm.create_data()
    checked = 0
    for q in [*random_configurations(30, seed=4), TARGET_Q, *INITIAL_Q.values()]:
        terms = compute_terms(arm, data, q, np.zeros(6))
        if terms.sigma_min < 0.05:  # the damped inverse is exact above 0.02
            continue
        old = np.linalg.inv(terms.Mt)
        np.testing.assert_allclose(terms.Mt_inv, old, rtol=1e-9, atol=1e-9 * np.abs(old).max())
        np.testing.assert_allclose(terms.Mt_inv, terms.Mt_inv.T, atol=0)
        assert np.linalg.eigvalsh(terms.Mt_inv).min() > 0
        checked += 1
    assert checked >= 20


def test_finite_and_continuous_at_and_near_a_singularity(arm: ArmModel) -> None:
    data = arm.create_data()
    target = forward_kinematics(arm, data, TARGET_Q)
    betas = np.concatenate([[0.0], np.geomspace(1e-6, 0.2, 40)])
    metrics, distances, sigmas, old_norms = [], [], [], []
    for beta in betas:
        terms = compute_terms(arm, data, _near_singular(beta), np.zeros(6))
        metrics.append(terms.Mt_inv)
        sigmas.append(terms.sigma_min)
        old_norms.append(float(np.linalg.norm(np.linalg.inv(terms.Mt), 2)))
        distances.append(pose_distance(terms.T_base_flange, target, terms.Mt_inv).geodesic)
    G = np.array(metrics)
    assert sigmas[0] < 1e-9  # exactly singular at q = 0
    assert np.all(np.isfinite(G)) and np.all(np.isfinite(distances))
    # bounded: |J M^-1 J^T| <= |J|^2 / lambda_min(M), which is O(1) for this arm
    norms = np.linalg.norm(G, 2, axis=(1, 2))
    assert norms.max() < 1e3
    # the old inv(Mt) with the damped inverse is what blew up
    assert old_norms[0] > 1e6 * norms[0]
    # continuous: consecutive samples (geometric steps in beta) differ little, and the
    # value at the singularity is the limit of the values approaching it
    steps = np.linalg.norm(np.diff(G, axis=0), 2, axis=(1, 2))
    assert steps.max() < 0.05 * norms.max()
    np.testing.assert_allclose(G[1], G[0], atol=1e-4 * norms[0])
    assert np.abs(np.diff(distances)).max() < 0.05 * max(distances)


def test_continuity_against_a_finite_difference_of_the_configuration(arm: ArmModel) -> None:
    """|G(q + h dq) - G(q)| = O(h) at the singular configuration, in random directions."""
    data = arm.create_data()
    rng = np.random.default_rng(7)
    G0 = compute_terms(arm, data, SINGULAR_Q, np.zeros(6)).Mt_inv
    for _ in range(5):
        dq = rng.normal(size=6)
        dq /= np.linalg.norm(dq)
        d1 = np.linalg.norm(compute_terms(arm, data, 1e-4 * dq, np.zeros(6)).Mt_inv - G0)
        d2 = np.linalg.norm(compute_terms(arm, data, 2e-4 * dq, np.zeros(6)).Mt_inv - G0)
        assert d1 < 1e-2 * np.linalg.norm(G0)
        assert d2 / d1 == pytest.approx(2.0, rel=0.05)  # Lipschitz, first order


def test_distance_is_zero_at_the_target_and_unchanged_by_the_bounded_form(arm: ArmModel) -> None:
    data = arm.create_data()
    target = forward_kinematics(arm, data, TARGET_Q)
    at = compute_terms(arm, data, TARGET_Q, np.zeros(6))
    assert pose_distance(at.T_base_flange, target, at.Mt_inv).geodesic == 0.0
    for q in INITIAL_Q.values():
        terms = compute_terms(arm, data, q, np.zeros(6))
        new = pose_distance(terms.T_base_flange, target, terms.Mt_inv)
        old = pose_distance(terms.T_base_flange, target, np.linalg.inv(terms.Mt))
        assert new.geodesic == pytest.approx(old.geodesic, rel=1e-9)
