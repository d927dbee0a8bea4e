"""Group axioms and exp/log round trips for SO(3) and SE(3) (docs/equations.md section 3, eq. (se3))."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.linalg import expm, logm

from geoservo.lie import SE3, SO3, ad, coad, hat, skew, unskew, vee
from geoservo.lie.so3 import project_to_so3

finite = st.floats(-1.0, 1.0, allow_nan=False, allow_infinity=False)
vec3 = st.tuples(finite, finite, finite).map(np.array)
# Angles below pi (log is unique there), plus near-identity samples at several scales.
scale = st.sampled_from([1e-9, 1e-6, 1e-4, 1e-2, 0.5, 1.0, 2.0, 3.0])


@st.composite
def twists(draw: st.DrawFn) -> np.ndarray:
    v = draw(vec3) * draw(st.sampled_from([1e-6, 0.1, 1.0]))
    w = draw(vec3)
    n = np.linalg.norm(w)
    if n > 0:
        w = w / n * draw(scale)
    return np.concatenate([v, w])


@st.composite
def poses(draw: st.DrawFn) -> SE3:
    return SE3.exp(draw(twists()))


@settings(max_examples=200, deadline=None)
@given(twists())
def test_exp_matches_matrix_exponential(xi: np.ndarray) -> None:
    np.testing.assert_allclose(SE3.exp(xi).matrix, expm(hat(xi)), atol=1e-12)


@settings(max_examples=200, deadline=None)
@given(twists())
def test_log_exp_round_trip(xi: np.ndarray) -> None:
    np.testing.assert_allclose(SE3.exp(xi).log(), xi, atol=1e-9)


@settings(max_examples=200, deadline=None)
@given(poses())
def test_exp_log_round_trip(g: SE3) -> None:
    np.testing.assert_allclose(SE3.exp(g.log()).matrix, g.matrix, atol=1e-12)


@settings(max_examples=100, deadline=None)
@given(poses(), poses(), poses())
def test_group_axioms(a: SE3, b: SE3, c: SE3) -> None:
    np.testing.assert_allclose(((a @ b) @ c).matrix, (a @ (b @ c)).matrix, atol=1e-12)
    np.testing.assert_allclose((a @ a.inverse()).matrix, np.eye(4), atol=1e-12)
    np.testing.assert_allclose((a.inverse() @ a).matrix, np.eye(4), atol=1e-12)
    np.testing.assert_allclose((a @ SE3.identity()).matrix, a.matrix, atol=0)
    R = (a @ b).rotation
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)


@settings(max_examples=100, deadline=None)
@given(poses(), twists())
def test_adjoint_conjugation(g: SE3, xi: np.ndarray) -> None:
    lhs = hat(g.adjoint() @ xi)
    rhs = g.matrix @ hat(xi) @ g.inverse().matrix
    np.testing.assert_allclose(lhs, rhs, atol=1e-12)
    # exp(Ad_g xi) = g exp(xi) g^-1
    np.testing.assert_allclose(
        SE3.exp(g.adjoint() @ xi).matrix, (g @ SE3.exp(xi) @ g.inverse()).matrix, atol=1e-10
    )


@settings(max_examples=100, deadline=None)
@given(twists(), twists(), twists())
def test_ad_is_the_bracket_and_coad_its_dual(
    xi: np.ndarray, eta: np.ndarray, mu: np.ndarray
) -> None:
    X, Y = hat(xi), hat(eta)
    np.testing.assert_allclose(ad(xi) @ eta, vee(X @ Y - Y @ X), atol=1e-12)
    np.testing.assert_allclose((coad(xi) @ mu) @ eta, mu @ (ad(xi) @ eta), atol=1e-12)
    # <xi, ad*_xi p> = 0: the gyroscopic term does no work
    assert abs(xi @ (coad(xi) @ mu)) < 1e-12


def test_ad_is_derivative_of_Ad() -> None:
    rng = np.random.default_rng(0)
    xi, eta = rng.normal(size=6), rng.normal(size=6)
    h = 1e-6
    fd = (SE3.exp(h * xi).adjoint() - SE3.exp(-h * xi).adjoint()) / (2 * h)
    np.testing.assert_allclose(fd @ eta, ad(xi) @ eta, atol=1e-8)


@settings(max_examples=100, deadline=None)
@given(vec3, scale)
def test_so3_log_matches_scipy(w: np.ndarray, s: float) -> None:
    n = np.linalg.norm(w)
    if n == 0:
        return
    w = w / n * s
    R = SO3.exp(w)
    np.testing.assert_allclose(R.log(), w, atol=1e-9)
    np.testing.assert_allclose(unskew(np.real(logm(R.matrix))), w, atol=1e-6)


def test_log_near_pi() -> None:
    for axis in np.eye(3):
        for theta in (np.pi - 1e-7, np.pi - 1e-5, np.pi - 1e-3):
            w = axis * theta
            np.testing.assert_allclose(SO3.exp(w).log(), w, atol=1e-6)
    # exactly pi: either sign of the axis is a valid log; exp of it must reproduce R
    R = SO3.exp(np.array([0.0, np.pi, 0.0]))
    np.testing.assert_allclose(SO3.exp(R.log()).matrix, R.matrix, atol=1e-12)


def test_hat_vee_inverse() -> None:
    xi = np.arange(1.0, 7.0)
    np.testing.assert_array_equal(vee(hat(xi)), xi)
    np.testing.assert_allclose(skew([1, 2, 3]) @ [4, 5, 6], np.cross([1, 2, 3], [4, 5, 6]))


def test_from_matrix_projects_rounded_appendix_pose() -> None:
    # The paper's Appendix C target pose, rounded to 2 decimals: not a rotation as printed.
    g = np.array(
        [
            [0.01, 0.07, -1.0, -0.27],
            [0.01, 1.0, 0.07, 0.31],
            [1.0, -0.01, 0.01, 0.038],
            [0, 0, 0, 1],
        ]
    )
    with pytest.raises(ValueError, match="project=True"):
        SE3.from_matrix(g, atol=1e-6)
    T = SE3.from_matrix(g, project=True)
    np.testing.assert_allclose(T.rotation.T @ T.rotation, np.eye(3), atol=1e-12)
    assert np.linalg.det(T.rotation) == pytest.approx(1.0)
    assert np.abs(T.rotation - g[:3, :3]).max() < 0.02
    # projection of a reflection-contaminated matrix still yields det +1
    assert np.linalg.det(project_to_so3(np.diag([1.0, 1.0, -1.0]))) == pytest.approx(1.0)


def test_values_are_immutable() -> None:
    g = SE3.identity()
    with pytest.raises(ValueError):
        g.matrix[0, 0] = 2.0
    with pytest.raises(AttributeError):
        g.matrix = np.eye(4)  # type: ignore[misc]


def test_rpy_convention() -> None:
    # R = Rz(yaw) Ry(pitch) Rx(roll)
    r, p, y = 0.1, -0.2, 0.3
    R = SO3.from_rpy(r, p, y).matrix
    expected = SO3.exp([0, 0, y]).matrix @ SO3.exp([0, p, 0]).matrix @ SO3.exp([r, 0, 0]).matrix
    np.testing.assert_allclose(R, expected, atol=1e-14)
