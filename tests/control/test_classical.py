"""The classical laws (geoservo.control.classical): interaction matrices against finite
differences, the laws' decay properties in the kinematic limit, frames, settings."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from geoservo.camera_model import CameraIntrinsics, depth_to_metres, project, warp_depth
from geoservo.control.classical import (
    ClassicalSettings,
    camera_to_flange_twist,
    classical_settings,
    dense_depth_twist,
    depth_feature,
    depth_interaction,
    ibvs_twist,
    normalized_points,
    pbvs_error,
    pbvs_twist,
    point_interaction,
)
from geoservo.lie import SE3, SO3

RNG = np.random.default_rng(11)


def _random_twist(rng: np.random.Generator, lin: float = 1.0, ang: float = 1.0) -> np.ndarray:
    return np.concatenate([lin * rng.normal(size=3), ang * rng.normal(size=3)])


# ----- IBVS: the point interaction matrix --------------------------------------------


def test_point_interaction_matches_finite_differences_of_projected_points() -> None:
    rng = np.random.default_rng(1)
    P = np.c_[rng.uniform(-0.2, 0.2, (4, 2)), rng.uniform(0.3, 1.0, 4)]
    xy, Z = P[:, :2] / P[:, 2:], P[:, 2]
    L = point_interaction(xy, Z)
    h = 1e-6
    for _ in range(5):
        v = _random_twist(rng)
        # the camera moves by exp(+-h v) (its body twist v): points in the moved frame
        s_plus = SE3.exp(h * v).inverse().apply(P)
        s_minus = SE3.exp(-h * v).inverse().apply(P)
        fd = ((s_plus[:, :2] / s_plus[:, 2:]) - (s_minus[:, :2] / s_minus[:, 2:])).reshape(-1) / (2 * h)
        np.testing.assert_allclose(L @ v, fd, rtol=1e-6, atol=1e-8)


def test_point_interaction_rejects_bad_depths() -> None:
    with pytest.raises(ValueError, match="positive"):
        point_interaction(np.zeros((2, 2)), np.array([0.5, 0.0]))
    with pytest.raises(ValueError, match="2 points but 3 depths"):
        point_interaction(np.zeros((2, 2)), np.ones(3))


def _square(T_cam_feature: SE3, half: float = 0.04) -> np.ndarray:
    sq = np.array([[1, 1, 0], [1, -1, 0], [-1, -1, 0], [-1, 1, 0]], dtype=float) * [half, half, 1]
    return T_cam_feature.apply(sq)


@pytest.mark.parametrize("interaction", ["current", "desired", "mean"])
def test_ibvs_point_error_decreases_in_the_kinematic_limit(interaction: str) -> None:
    """A camera that follows the IBVS twist exactly: the point error falls monotonically,
    and near the goal at the rate lambda (de/dt = -lambda L L^+ e = -lambda e there)."""
    T_goal = SE3.from_xyz_rpy([0.0, 0.0, 0.4], [0.0, 0.0, 0.0])  # feature in the goal camera frame
    P_star = _square(T_goal)
    xy_star, Z_star = P_star[:, :2] / P_star[:, 2:], P_star[:, 2]
    T_cam = SE3.from_xyz_rpy([0.03, -0.02, -0.05], np.radians([4.0, -6.0, 20.0]))  # camera in goal frame
    gain, dt = 1.0, 0.01
    errors = []
    for _ in range(800):
        P = T_cam.inverse().apply(P_star)
        xy = P[:, :2] / P[:, 2:]
        errors.append(float(np.linalg.norm(xy - xy_star)))
        v = ibvs_twist(xy, P[:, 2], xy_star, Z_star, gain, interaction)
        T_cam = T_cam @ SE3.exp(dt * v)
    e = np.asarray(errors)
    assert np.all(np.diff(e) <= 1e-12)
    assert e[-1] < 1e-3 * e[0]
    rate = -np.diff(np.log(e[-200:])) / dt
    np.testing.assert_allclose(rate, gain, rtol=0.02)
    # the camera is back at the goal: four coplanar points fix the pose
    assert np.linalg.norm(T_cam.translation) < 1e-4
    assert SO3(T_cam.rotation).angle() < 1e-3


def test_ibvs_is_zero_at_the_goal() -> None:
    P = _square(SE3.from_xyz_rpy([0.01, 0.0, 0.5], [0.1, 0.0, 0.3]))
    xy = P[:, :2] / P[:, 2:]
    assert np.allclose(ibvs_twist(xy, P[:, 2], xy, P[:, 2], 1.0, "mean"), 0.0)


def test_normalized_points_invert_the_projection() -> None:
    intr = CameraIntrinsics()
    P = np.c_[RNG.uniform(-0.2, 0.2, (6, 2)), RNG.uniform(0.3, 1.0, 6)]
    np.testing.assert_allclose(normalized_points(project(P, intr), intr), P[:, :2] / P[:, 2:], atol=1e-12)


# ----- PBVS ----------------------------------------------------------------------------


def test_pbvs_pose_error_decays_exponentially_at_lambda() -> None:
    """Kinematic limit: the camera follows v_c exactly (T <- T exp(v dt)); t - t* and theta
    fall as exp(-lambda t), the translation along a straight line in the target frame."""
    gain, dt, steps = 1.5, 1e-3, 3000
    T = SE3.from_xyz_rpy([0.2, -0.1, 0.15], np.radians([30.0, -20.0, 50.0]))  # camera in target frame
    t0 = T.translation.copy()
    pos, rot = [], []
    for _ in range(steps):
        pos.append(float(np.linalg.norm(T.translation)))
        rot.append(SO3(T.rotation).angle())
        T = T @ SE3.exp(dt * pbvs_twist(T, gain))
        direction = T.translation / np.linalg.norm(T.translation)
        assert abs(direction @ t0 / np.linalg.norm(t0) - 1) < 1e-6  # straight line to t*
    time = dt * np.arange(steps)
    for err in (np.asarray(pos), np.asarray(rot)):
        slope = np.polyfit(time, np.log(err), 1)[0]
        np.testing.assert_allclose(-slope, gain, rtol=1e-3)


def test_pbvs_error_is_the_relative_pose() -> None:
    T = SE3.from_xyz_rpy([0.1, 0.2, -0.3], [0.4, -0.2, 1.0])
    e = pbvs_error(T)
    np.testing.assert_allclose(e[:3], T.rotation.T @ T.translation)
    np.testing.assert_allclose(SO3.exp(e[3:]).matrix, T.rotation, atol=1e-12)
    assert np.allclose(pbvs_error(SE3.identity()), 0.0)


def test_camera_twist_becomes_the_same_motion_of_the_flange() -> None:
    X = SE3.from_xyz_rpy([0.01, -0.02, 0.05], [0.1, 0.2, -0.3])
    v = _random_twist(RNG, 0.1, 0.5)
    xi = camera_to_flange_twist(v, X)
    h = 0.3
    # T_base_cam = g X: moving the flange by exp(h xi) moves the camera by X^-1 exp(h xi) X
    np.testing.assert_allclose((X.inverse() @ SE3.exp(h * xi) @ X).matrix, SE3.exp(h * v).matrix, atol=1e-12)


# ----- dense depth ---------------------------------------------------------------------


def _plane_depth(intr: CameraIntrinsics, n: np.ndarray, d: float, T: SE3 | None = None) -> np.ndarray:
    """Depth map of the plane n.P = d (camera frame) seen by a camera moved by T (pose in the
    original frame): closed form Z = d' / (n'.(x, y, 1))."""
    if T is not None:
        n, d = T.rotation.T @ n, d - float(n @ T.translation)
    v, u = np.mgrid[0 : intr.height, 0 : intr.width].astype(float)
    x, y = (u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy
    return np.asarray(d / (n[0] * x + n[1] * y + n[2]), dtype=np.float64)


def _spheres_depth(intr: CameraIntrinsics, T: SE3 | None = None) -> np.ndarray:
    """Nearest of three spheres (closed-form ray intersections) in front of a plane: a scene
    whose depth map fixes all six degrees of freedom."""
    centres = np.array([[-0.08, -0.05, 0.55], [0.09, -0.02, 0.6], [0.0, 0.08, 0.5]])
    radii = np.array([0.07, 0.08, 0.06])
    n, dist = np.array([0.1, -0.05, 1.0]), 0.75
    T = T or SE3.identity()
    Tinv = T.inverse()
    v, u = np.mgrid[0 : intr.height, 0 : intr.width].astype(float)
    rays = np.stack([(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, np.ones_like(u)], -1)
    Z = _plane_depth(intr, n / np.linalg.norm(n), dist / np.linalg.norm(n), T)
    for c, r in zip(Tinv.apply(centres), radii, strict=True):
        a = np.sum(rays * rays, -1)
        b = -2 * rays @ c
        disc = b * b - 4 * a * (c @ c - r * r)
        with np.errstate(invalid="ignore"):
            z = (-b - np.sqrt(disc)) / (2 * a)
        Z = np.where((disc > 0) & (z > 0) & (z < Z), z, Z)
    return Z


def test_depth_interaction_matches_finite_differences_of_exact_depth_maps() -> None:
    """L_Z v against central differences of closed-form depth maps (a tilted plane and
    spheres), with the exact depth gradient: the formula itself, to 1e-5."""
    intr = CameraIntrinsics(width=64, height=48, fx=40.0, fy=40.0, cx=31.5, cy=23.5)
    rng = np.random.default_rng(3)
    n = np.array([0.2, -0.3, 1.0])
    Z = _plane_depth(intr, n, 0.6)
    v, u = np.mgrid[0 : intr.height, 0 : intr.width].astype(float)
    x, y = (u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy
    denom = n[0] * x + n[1] * y + n[2]
    Zx, Zy = -0.6 * n[0] / denom**2, -0.6 * n[1] / denom**2
    L = depth_interaction(x, y, Z, Zx, Zy)
    h = 1e-5
    for _ in range(5):
        tw = _random_twist(rng, 0.3, 0.5)
        fd = (_plane_depth(intr, n, 0.6, SE3.exp(h * tw)) - _plane_depth(intr, n, 0.6, SE3.exp(-h * tw))) / (
            2 * h
        )
        np.testing.assert_allclose(L @ tw, fd.reshape(-1), rtol=1e-5, atol=1e-8)


def test_depth_feature_gradient_and_interaction_on_spheres() -> None:
    """The sampled feature (numerical gradient, discontinuities left out) predicts the depth
    change of a small motion to a few per cent at the usable pixels."""
    intr = CameraIntrinsics(width=320, height=240, fx=192.5, fy=192.5, cx=159.5, cy=119.5)
    f = depth_feature(_spheres_depth(intr), intr, stride=1, smoothing_px=0.0, max_jump=0.01)
    assert 0.5 < f.usable.mean() < 1.0
    rng = np.random.default_rng(5)
    h = 2e-4
    for _ in range(4):
        tw = _random_twist(rng, 0.3, 0.5)
        fd = (_spheres_depth(intr, SE3.exp(h * tw)) - _spheres_depth(intr, SE3.exp(-h * tw))) / (2 * h)
        m = f.usable & (np.abs(fd) < 50)
        pred = depth_interaction(f.x[m], f.y[m], f.Z[m], f.Zx[m], f.Zy[m]) @ tw
        rel = np.linalg.norm(pred - fd[m]) / np.linalg.norm(fd[m])
        assert rel < 0.05, rel


def test_dense_depth_twist_undoes_a_small_motion() -> None:
    """The camera moved by exp(xi) from the goal: the law's twist is ~ -lambda xi (first order)."""
    intr = CameraIntrinsics(width=320, height=240, fx=192.5, fy=192.5, cx=159.5, cy=119.5)
    desired = depth_feature(_spheres_depth(intr), intr, stride=2, smoothing_px=1.0, max_jump=0.01)
    xi = np.array([0.004, -0.003, 0.005, np.radians(0.5), np.radians(-0.4), np.radians(0.8)])
    current = depth_feature(
        _spheres_depth(intr, SE3.exp(xi)), intr, stride=2, smoothing_px=1.0, max_jump=0.01
    )
    step = dense_depth_twist(current, desired, gain=2.0)
    assert step.pixels > 5000
    # one Gauss-Newton step of a first-order model: ~10 % off (rotation about the axis worst)
    assert np.linalg.norm(step.twist + 2.0 * xi) < 0.15 * np.linalg.norm(2.0 * xi)
    assert np.allclose(dense_depth_twist(desired, desired, gain=2.0).twist, 0.0, atol=1e-9)


def test_depth_interaction_on_the_real_frame_predicts_warped_depth(reference_dir: Path) -> None:
    """The real RealSense frame, moved by known small camera motions (camera_model.warp_depth):
    on the plate's usable pixels L_Z v dt predicts the warped-minus-original depth."""
    intr = CameraIntrinsics(max_range=4.0)
    real = depth_to_metres(np.load(reference_dir / "target_square_hole.npz")["depth_image"])
    # the RealSense's 1 mm steps make a raw gradient noisy: the law's default 2 px blur
    f = depth_feature(real, intr, stride=1, smoothing_px=2.0, max_jump=0.01)
    rng = np.random.default_rng(7)
    for _ in range(3):
        tw = _random_twist(rng, 0.01, np.radians(0.5))
        plus, minus = warp_depth(real, intr, SE3.exp(tw).matrix), warp_depth(real, intr, SE3.exp(-tw).matrix)
        fd = (plus - minus) / 2
        m = f.usable & (plus > 0) & (minus > 0) & (np.abs(fd) < 0.05)
        assert m.sum() > 50_000
        pred = depth_interaction(f.x[m], f.y[m], f.Z[m], f.Zx[m], f.Zy[m]) @ tw
        err = np.median(np.abs(pred - fd[m]))
        assert err < 0.12 * np.median(np.abs(fd[m])), (err, np.median(np.abs(fd[m])))  # 6-8 % measured


# ----- settings ------------------------------------------------------------------------


def test_classical_settings_parse_and_name_the_bad_field() -> None:
    s = classical_settings({"gain": 2, "interaction": "mean", "corners": "truth", "dense_stride": 2})
    assert s == ClassicalSettings(gain=2.0, interaction="mean", corners="truth", dense_stride=2)
    with pytest.raises(ValueError, match=r"controller\.classical: unknown key 'gian'"):
        classical_settings({"gian": 1.0})
    with pytest.raises(ValueError, match=r"controller\.classical\.interaction: must be one of"):
        classical_settings({"interaction": "median"})
    with pytest.raises(ValueError, match=r"controller\.classical\.gain: expected a positive"):
        classical_settings({"gain": -1.0})
    with pytest.raises(ValueError, match=r"controller\.classical\.dense_stride: expected an integer"):
        classical_settings({"dense_stride": 1.5})


def test_scenario_reads_the_classical_table_and_modes() -> None:
    from geoservo.scenario import ScenarioError, load_scenario, parse_scenario

    base = {"target": {"q": [0.0] * 6}, "initial": [{"name": "a", "q": [0.0] * 6}]}
    s = parse_scenario({**base, "controller": {"mode": "ibvs", "classical": {"interaction": "desired"}}})
    assert s.controller.mode == "ibvs" and s.controller.classical.interaction == "desired"
    with pytest.raises(ScenarioError, match=r"controller\.classical\.corners"):
        parse_scenario({**base, "controller": {"classical": {"corners": "guess"}}})
    paper = load_scenario("paper")
    from geoservo.baselines import TaughtView, build_classical

    torque = replace(paper, controller=replace(paper.controller, mode="pbvs", drive="torque"))
    with pytest.raises(ScenarioError, match=r'controller\.drive: mode pbvs .* drive = "velocity"'):
        build_classical(torque, TaughtView(SE3.identity(), np.zeros((480, 640))))
    assert build_classical(paper, TaughtView(SE3.identity(), np.zeros((480, 640)))) is None


def test_command_keeps_the_speed_limits_and_the_direction() -> None:
    """The classical command goes through ServoLaw's speed_scale: joint, linear and angular
    limits hold, the twist keeps its direction."""
    from geoservo.baselines import PBVSLaw
    from geoservo.control.servo_law import SpeedLimits
    from geoservo.robot.model import ArmModel, compute_terms

    model = ArmModel.build()
    q = np.array([2.097886, 0.724312, -0.839503, 2.169444, 1.516691, -3.031637])
    terms = compute_terms(model, model.create_data(), q, np.zeros(6))
    limits = SpeedLimits(joint_speed=0.2, linear_speed=0.05, angular_speed=0.3)
    X = SE3.from_rt(np.eye(3), [0.0, 0.0, 0.02])
    far = terms.T_base_flange @ SE3.from_xyz_rpy([0.3, -0.2, 0.1], [0.5, 0.2, -0.4])
    law = PBVSLaw(ClassicalSettings(gain=5.0), X, limits, far)
    cmd = law.command(terms)
    raw = camera_to_flange_twist(law.camera_twist(terms), X)
    assert cmd.saturated and cmd.drive == "velocity"
    assert np.abs(terms.J_b_inv @ cmd.twist).max() <= limits.joint_speed + 1e-12
    assert np.linalg.norm(cmd.twist[:3]) <= limits.linear_speed + 1e-12
    assert np.linalg.norm(cmd.twist[3:]) <= limits.angular_speed + 1e-12
    cos = cmd.twist @ raw / (np.linalg.norm(cmd.twist) * np.linalg.norm(raw))
    assert cos > 1 - 1e-12
    near = PBVSLaw(
        ClassicalSettings(gain=0.1), X, SpeedLimits(), terms.T_base_flange @ SE3.exp(1e-3 * np.ones(6))
    )
    small = near.command(terms)
    assert not small.saturated
    np.testing.assert_allclose(small.twist, camera_to_flange_twist(near.camera_twist(terms), X))


def test_summary_of_a_baseline_run_has_the_law_error_and_no_ot_keys() -> None:
    """results.run_summary on the rows a frame law records (PBVS on F: remaining_* but no OT)."""
    from geoservo.results import format_table, run_summary, summary
    from geoservo.servo import RunLog

    run = RunLog("p")
    for k in range(3):
        run.append(
            t=0.1 * k, position_error=0.01 / (k + 1), rotation_error=0.02, geodesic=0.1, loop_ms=5.0,
            classical_error=0.5 / (k + 1), remaining_position=0.002, remaining_rotation=0.001,
        )  # fmt: skip
    out = run_summary(run)
    assert out["final_classical_error"] == pytest.approx(0.5 / 3)
    assert out["final_image_position_error_m"] == pytest.approx(0.002)
    assert "ot_ms_median" not in out
    assert "p" in format_table(summary("s", [run]))
