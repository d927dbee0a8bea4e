"""The image term on rendered frames: update policies, trust region, u_DC, bad frames."""

from __future__ import annotations

import numpy as np
import pytest

from geoservo.control import Gains
from geoservo.control.passivity import energy_shaping, shaped_potential
from geoservo.control.steering import min_energy_input
from geoservo.experiment import teach
from geoservo.image_term import ImageServoSettings, ImageTerm
from geoservo.lie import SE3, SO3
from geoservo.robot import ArmModel, ArmTerms, compute_terms
from geoservo.scenario import load_scenario
from geoservo.sim import Simulator
from geoservo.transport.image_error import ImageTermSettings, prepare_target


@pytest.fixture(scope="module")
def world() -> dict:
    scenario = load_scenario()
    model = ArmModel.build()
    sim = Simulator(scenario.plant, scenario.camera, scenario.scene)
    taught = teach(sim, scenario, model)
    sim.set_feature_pose(taught.T_base_feature)
    image = ImageTermSettings()
    target = prepare_target(taught.depth, scenario.camera.intrinsics, image)
    # a frame from slightly off the target: move the feature instead of the arm
    D = SE3.from_xyz_rpy([0.01, -0.005, 0.0], [0.0, 0.0, 0.02])
    sim.set_feature_pose(D @ taught.T_base_feature)
    shifted = sim.render_depth()
    sim.close()
    return {
        "scenario": scenario,
        "model": model,
        "taught": taught,
        "target": target,
        "image": image,
        "shifted": shifted,
        "D": D,
    }


def _term(world: dict, mode: str = "hybrid", **kw: object) -> ImageTerm:
    s = ImageServoSettings(image=world["image"], **kw)  # type: ignore[arg-type]
    taught = world["taught"].T_base_flange if mode == "hybrid" else None
    return ImageTerm(s, world["target"], world["scenario"].camera.T_flange_cam, taught)


def test_taught_image_gives_the_identity(world: dict) -> None:
    """The teaching-time bias (prepare_target) is small and removed: the taught image -> I."""
    B = world["target"].bias_inverse.inverse()
    assert np.linalg.norm(B.translation) < 2e-3
    assert np.degrees(SO3(B.rotation).angle()) < 0.5
    term = _term(world, mode="hybrid")
    g = world["taught"].T_base_flange
    info = term.on_frame(world["taught"].depth, world["scenario"].camera.intrinsics, g)
    assert info.accepted and term.estimate is not None
    rel = g.inverse() @ term.estimate
    assert np.linalg.norm(rel.translation) < 0.1 * np.linalg.norm(B.translation) + 1e-5


def test_estimate_points_towards_the_moved_feature(world: dict) -> None:
    term = _term(world, mode="hybrid")
    g = world["taught"].T_base_flange
    info = term.on_frame(world["shifted"], world["scenario"].camera.intrinsics, g)
    assert info.ran and info.converged and info.accepted and info.ot_ms > 0
    true_target = world["D"] @ g
    before = np.linalg.norm((g.inverse() @ true_target).translation)
    assert term.estimate is not None
    after = np.linalg.norm((term.estimate.inverse() @ true_target).translation)
    assert after < 0.3 * before  # one solve removes at least 70 % of the error


def test_init_solves_once_and_every_frame_each_frame(world: dict) -> None:
    intr = world["scenario"].camera.intrinsics
    g = world["taught"].T_base_flange
    once = _term(world, ot_update="init")
    assert once.on_frame(world["shifted"], intr, g).ran
    assert not once.on_frame(world["shifted"], intr, g).ran
    every = _term(world, ot_update="every_frame")
    first = every.on_frame(world["shifted"], intr, g)
    second = every.on_frame(world["shifted"], intr, g)
    assert first.ran and second.ran
    assert second.iterations <= first.iterations  # warm-started from the first frame


def test_hybrid_rejects_estimates_outside_the_trust_region(world: dict) -> None:
    term = _term(world, mode="hybrid", trust_translation=1e-4, trust_rotation=1e-4)
    info = term.on_frame(world["shifted"], world["scenario"].camera.intrinsics, world["taught"].T_base_flange)
    assert info.ran and not info.accepted and term.estimate is None
    terms = compute_terms(
        world["model"], world["model"].create_data(), world["scenario"].target_q, np.zeros(6)
    )
    np.testing.assert_array_equal(term.wrench(terms, Gains()), np.zeros(6))


def test_image_mode_clips_to_the_trust_region(world: dict) -> None:
    term = _term(world, mode="image", trust_translation=0.002, trust_rotation=np.radians(0.1))
    g = world["taught"].T_base_flange
    assert term.on_frame(world["shifted"], world["scenario"].camera.intrinsics, g).accepted
    assert term.estimate is not None
    rel = g.inverse() @ term.estimate
    assert np.linalg.norm(rel.log()[:3]) <= 0.002 + 1e-9


def test_hybrid_u_dc_moves_the_equilibrium_to_the_target_in_use(world: dict) -> None:
    """hybrid: u_ES(g*) + u_DC = u_ES(g_hat), the pose law towards the target in use."""
    term = _term(world, mode="hybrid", horizon=0.7)
    terms = _perturbed_terms(world)
    est = world["D"] @ world["taught"].T_base_flange
    term.estimate = est
    gains = Gains()
    # before the filter moves, g_hat = g*: no compensation
    np.testing.assert_array_equal(term.wrench(terms, gains), np.zeros(6))
    term.target_in_use = est
    u_es_taught = energy_shaping(terms, world["taught"].T_base_flange, gains)[1]
    u_es_hat = energy_shaping(terms, est, gains)[1]
    np.testing.assert_allclose(u_es_taught + term.wrench(terms, gains), u_es_hat, atol=1e-10)
    assert np.linalg.norm(u_es_hat - u_es_taught) > 0.1  # not vacuous: the equilibrium moved


def test_image_u_dc_is_the_gramian_minimum_energy_input(world: dict) -> None:
    """image: u_DC = Mt a, a the minimum-energy input of the per-axis double integrator that
    brings the remaining motion zeta = log(g^-1 g_img) and the twist to rest in h, computed
    from the Gramian (Van Loan's block exponential), not from the time-to-go formula."""
    h = 0.7
    img = _term(world, mode="image", horizon=h)
    terms = _perturbed_terms(world)
    est = world["D"] @ world["taught"].T_base_flange
    img.estimate = est
    zeta = (terms.T_base_flange.inverse() @ est).log()
    A, B = np.array([[0.0, 1.0], [0.0, 0.0]]), np.array([[0.0], [1.0]])
    # per axis: state (motion made so far minus the motion to make, velocity) -> (0, 0)
    a = np.array([min_energy_input(A, B, [-zeta[i], terms.xi[i]], [0.0, 0.0], h)[0] for i in range(6)])
    u_dc = img.wrench(terms, Gains())
    np.testing.assert_allclose(u_dc, terms.Mt @ a, rtol=1e-8, atol=1e-10)
    assert np.linalg.norm(u_dc) > 1e-3


def _perturbed_terms(world: dict) -> ArmTerms:
    """Arm terms near the target, moving (seeded)."""
    model = world["model"]
    rng = np.random.default_rng(0)
    q = np.asarray(world["scenario"].target_q) + rng.normal(scale=0.02, size=6)
    return compute_terms(model, model.create_data(), q, rng.normal(scale=0.1, size=6))


def test_target_filter_is_rate_limited_and_logs_the_energy_it_injects(world: dict) -> None:
    """Each step: g_hat moves towards the estimate by at most v dt, w dt; the returned
    energy is V(g, g_hat_new) - V(g, g_hat_old) and obeys the stated bound; g_hat reaches
    the estimate."""
    v, w, dt = 0.05, np.radians(5.0), 0.001
    term = _term(world, mode="hybrid", target_rate_translation=v, target_rate_rotation=w)
    gains = Gains()
    taught = world["taught"].T_base_flange
    est = world["D"] @ taught
    g = taught @ SE3.exp(np.array([0.01, -0.02, 0.005, 0.02, 0.0, -0.01]))  # the arm, elsewhere
    assert term.advance(g, dt, gains) == 0.0  # no estimate yet: g_hat = g*, nothing injected
    term.estimate = est
    total = 0.0
    Kp, KR = np.linalg.norm(gains.Kp, 2), np.linalg.norm(gains.KR, 2)
    for _ in range(3000):
        old = term.target_in_use
        assert old is not None
        E = term.advance(g, dt, gains)
        new = term.target_in_use
        assert new is not None
        step = (old.inverse() @ new).log()
        assert np.linalg.norm(step[:3]) <= v * dt * (1 + 1e-9)
        assert np.linalg.norm(step[3:]) <= w * dt * (1 + 1e-9)
        jump = shaped_potential(g, new, gains) - shaped_potential(g, old, gains)
        assert abs(E - jump) <= 1e-15
        bound = (Kp * np.linalg.norm(g.translation - old.translation) * v + KR * w) * dt
        assert abs(E) <= bound * 1.01 + 1e-12
        total += E
    final = term.target_in_use
    assert final is not None
    assert np.linalg.norm((final.inverse() @ est).log()) < 1e-4
    # the injections add up to the change of the shaped potential at this pose
    assert total == pytest.approx(
        shaped_potential(g, final, gains) - shaped_potential(g, taught, gains), rel=1e-9
    )
    assert term.energy_offset(g, gains) == pytest.approx(total, rel=1e-9)


def test_bad_frames_never_give_a_command(world: dict) -> None:
    intr = world["scenario"].camera.intrinsics
    g = world["taught"].T_base_flange
    term = _term(world, mode="image")
    for bad in (np.zeros(intr.shape), np.full(intr.shape, np.nan)):
        info = term.on_frame(bad, intr, g)
        assert info.ran and not info.accepted
        assert term.estimate is None
    with pytest.raises(ValueError, match=r"shape|size"):
        term.on_frame(np.zeros((10, 10)), intr, g)
