"""The image error F on the simulator (contraction), on the real reference frames, and edges.

Contraction (docs/equations.md section 3, "transport map T*"): teach at TARGET_Q, then for known rigid camera
motions Delta (up to 2 cm and 3 deg, several directions) render what the moved camera sees,
estimate F and check that applying the correction removes >= 70 % of the translation and of
the rotation error in one solve, for each measure kind. A camera motion Delta (camera frame)
is rendered by keeping the arm at TARGET_Q and moving the feature by
``T_base_cam Delta^-1 T_base_cam^-1`` (checked against moving the arm, below).
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from geoservo.camera_model import CameraIntrinsics, depth_to_metres, depth_to_z16, warp_depth
from geoservo.lie import SE3, SO3
from geoservo.transport.image_error import (
    ImageError,
    ImageTermSettings,
    TargetMeasure,
    estimate_image_error,
    flange_correction,
    prepare_target,
)
from geoservo.transport.measure import (
    EmptyMeasureError,
    MeasureKind,
    MeasureSettings,
    depth_measure,
)
from tests.conftest import TARGET_Q

sim_mod = pytest.importorskip("geoservo.sim.simulator")


def _motion(t_cm: list[float], w_deg: list[float]) -> SE3:
    return SE3.from_rt(SO3.exp(np.radians(w_deg)).matrix, np.asarray(t_cm) / 100.0)


#: camera motions (camera frame): 2 cm and 3 deg in several directions
MOTIONS = {
    "x+2cm, ry-3deg": _motion([2, 0, 0], [0, -3, 0]),
    "x+2cm, ry+3deg": _motion([2, 0, 0], [0, 3, 0]),
    "y-2cm, rx+3deg": _motion([0, -2, 0], [3, 0, 0]),
    "z+2cm, rz+3deg": _motion([0, 0, 2], [0, 0, 3]),
    "z-2cm, rz-3deg": _motion([0, 0, -2], [0, 0, -3]),
    "diag 2cm, 3deg": _motion(list(np.array([1, -1, 1]) * 2 / np.sqrt(3)),
                              list(np.array([1, 1, 1]) * 3 / np.sqrt(3))),
}  # fmt: skip
#: the cloud kind is slower (dense solver): a subset of the motions
CLOUD_MOTIONS = ["x+2cm, ry-3deg", "y-2cm, rx+3deg", "z+2cm, rz+3deg", "diag 2cm, 3deg"]


class Scene:
    def __init__(self) -> None:
        self.sim = sim_mod.Simulator()
        self.sim.reset(TARGET_Q)
        self.T_cam = self.sim.camera_pose()
        # placed as experiment.teach places it
        self.T_feature = self.sim.scene.feature_pose_for(self.T_cam)
        self.sim.set_feature_pose(self.T_feature)
        self.intr = self.sim.camera.intrinsics
        self.target = self.sim.render_depth()
        self.frames: dict[str, np.ndarray] = {}
        self._targets: dict[str, object] = {}
        self._solves: dict[tuple[str, str], ImageError] = {}

    def seen_after(self, delta: SE3) -> np.ndarray:
        """Depth seen by the camera moved by ``delta`` (camera frame), arm kept at target."""
        T = self.T_cam
        self.sim.set_feature_pose(T @ delta.inverse() @ T.inverse() @ self.T_feature)
        depth = self.sim.render_depth()
        self.sim.set_feature_pose(self.T_feature)
        return depth

    def frame(self, name: str) -> np.ndarray:
        if name not in self.frames:
            self.frames[name] = self.seen_after(MOTIONS[name])
        return self.frames[name]

    def prepared(self, kind: MeasureKind) -> tuple[ImageTermSettings, TargetMeasure]:
        settings = ImageTermSettings(measure=MeasureSettings(kind=kind))
        if kind not in self._targets:
            self._targets[kind] = prepare_target(self.target, self.intr, settings)
        return settings, self._targets[kind]  # type: ignore[return-value]

    def solve(self, kind: MeasureKind, name: str) -> ImageError:
        """Cold default-settings estimate for a motion of MOTIONS (cached)."""
        key = (kind, name)
        if key not in self._solves:
            settings, target = self.prepared(kind)
            self._solves[key] = estimate_image_error(self.frame(name), self.intr, target, settings)
        return self._solves[key]


@pytest.fixture(scope="module")
def scene() -> Iterator[Scene]:
    s = Scene()
    yield s
    s.sim.close()


def _removed(delta: SE3, F: SE3) -> tuple[float, float]:
    """Percent of the translation and rotation error removed by moving the camera by F^-1.

    The camera sits at ``T* Delta``; after the correction at ``T* Delta F^-1``; the
    residual offset from the target is ``Delta F^-1``.
    """
    res = delta @ F.inverse()
    t0, r0 = np.linalg.norm(delta.translation), SO3(delta.rotation).angle()
    t1, r1 = np.linalg.norm(res.translation), SO3(res.rotation).angle()
    return float(100.0 * (1 - t1 / t0)), float(100.0 * (1 - r1 / r0))


def test_moving_the_feature_equals_moving_the_camera(scene: Scene) -> None:
    """The render used by the contraction test is what a really moved camera sees."""
    delta = MOTIONS["diag 2cm, 3deg"]
    sim = sim_mod.Simulator()
    try:
        sim.set_feature_pose(scene.T_feature)
        X = sim.camera.T_flange_cam
        g_des = sim.flange_pose_at(TARGET_Q) @ X @ delta @ X.inverse()
        q = TARGET_Q.copy()
        for _ in range(20):  # Newton on the body Jacobian
            sim.reset(q)
            err = (sim.flange_pose().inverse() @ g_des).log()
            if np.linalg.norm(err) < 1e-10:
                break
            q = q + np.linalg.lstsq(sim.body_jacobian(), err, rcond=None)[0]
        sim.reset(q)
        np.testing.assert_allclose(
            (scene.T_cam.inverse() @ sim.camera_pose()).matrix, delta.matrix, atol=1e-8
        )
        moved_arm = sim.render_depth()
    finally:
        sim.close()
    moved_feature = scene.frame("diag 2cm, 3deg")
    both = (moved_arm > 0) & (moved_feature > 0)
    assert both.mean() > 0.99
    diff = np.abs(moved_arm - moved_feature)[both]
    assert np.median(diff) < 1e-4
    assert np.mean(diff > 5e-3) < 0.01  # only pixels on depth edges differ


def _contraction(scene: Scene, kind: MeasureKind, names: list[str]) -> dict[str, tuple[float, float]]:
    out = {}
    for name in names:
        err = scene.solve(kind, name)
        assert err.converged
        out[name] = _removed(MOTIONS[name], err.F)
    return out


@pytest.mark.parametrize("kind", ["grid", "cloud"])
def test_one_solve_removes_most_of_a_known_camera_motion(scene: Scene, kind: MeasureKind) -> None:
    names = list(MOTIONS) if kind == "grid" else CLOUD_MOTIONS
    removed = _contraction(scene, kind, names)
    logging.getLogger(__name__).info("one-solve removal (%s): %s", kind, removed)
    for name, (tr, rot) in removed.items():
        assert tr >= 70.0, f"{kind} {name}: translation {tr:.1f} % removed"
        assert rot >= 70.0, f"{kind} {name}: rotation {rot:.1f} % removed"


def test_points_fit_alone_misses_rotation_about_the_optical_axis(scene: Scene) -> None:
    """Why the default fit is 'edges': one OT map is curl-free (see image_error.joint_fit).

    One re-solve (``refinements=1``): the point fit of a single map sees little of a turn
    about the optical axis; the co-visible re-solves iterate it away, but slowly.
    """
    settings = ImageTermSettings(fit="points", refinements=1)
    target = prepare_target(scene.target, scene.intr, settings)
    name = "z+2cm, rz+3deg"
    err = estimate_image_error(scene.frame(name), scene.intr, target, settings)
    _, rot = _removed(MOTIONS[name], err.F)
    assert rot < 50.0


def test_target_against_itself_gives_identity(scene: Scene) -> None:
    settings, target = scene.prepared("grid")
    err = estimate_image_error(scene.target, scene.intr, target, settings)
    assert np.linalg.norm(err.F.translation) < 1e-4
    assert SO3(err.F.rotation).angle() < np.radians(0.01)
    assert err.target_mass == pytest.approx(1.0) and err.source_mass == pytest.approx(1.0)


@pytest.mark.parametrize("kind", ["grid", "cloud"])
def test_warm_start_from_the_previous_frame(scene: Scene, kind: MeasureKind) -> None:
    settings, target = scene.prepared(kind)
    first = scene.solve(kind, "diag 2cm, 3deg")  # cold
    delta = _motion([0.7, -0.7, 0.7], [1.0, 1.0, 1.0])  # the next frame, nearer the target
    nxt = scene.seen_after(delta)
    warm = estimate_image_error(nxt, scene.intr, target, settings, init=first.potentials)
    assert warm.converged
    assert warm.iterations < first.iterations
    tr, rot = _removed(delta, warm.F)
    assert tr >= 70.0 and rot >= 70.0


@pytest.mark.parametrize("kind", ["grid", "cloud"])
def test_solver_out_of_iterations_is_flagged_not_raised(scene: Scene, kind: MeasureKind) -> None:
    _, target = scene.prepared(kind)
    settings = ImageTermSettings(measure=MeasureSettings(kind=kind), max_iter=1)
    err = estimate_image_error(scene.frame("x+2cm, ry-3deg"), scene.intr, target, settings)
    assert err.converged is False
    assert np.all(np.isfinite(err.F.matrix))
    # one capped sweep per co-visible re-solve (cloud: plus one cold retry of a stalled warm start)
    assert err.refinements == settings.refinements
    assert settings.refinements <= err.iterations <= 2 * settings.refinements


def test_frame_without_the_feature_is_a_clear_error(scene: Scene) -> None:
    settings, target = scene.prepared("grid")
    wall_only = np.where(scene.target > 0.5, scene.target, 0.0)
    with pytest.raises(EmptyMeasureError, match="no valid depth inside the region of interest"):
        estimate_image_error(wall_only, scene.intr, target, settings)
    with pytest.raises(ValueError, match="differ from the target"):
        estimate_image_error(np.zeros((240, 320)), CameraIntrinsics(width=320, height=240), target, settings)


def test_flange_correction_moves_the_flange_to_the_target() -> None:
    rng = np.random.default_rng(0)
    for _ in range(5):
        g = SE3.exp(rng.normal(size=6))
        X = SE3.exp(rng.normal(size=6) * 0.1)
        delta = SE3.exp(rng.normal(size=6) * 0.05)
        # camera at g X, camera target at g X delta^-1, F estimates delta
        g_target = g @ X @ delta.inverse() @ X.inverse()
        np.testing.assert_allclose((g @ flange_correction(delta, X)).matrix, g_target.matrix, atol=1e-12)


# ----- the real RealSense frames -------------------------------------------------------

REAL_INTR = CameraIntrinsics(fx=385.0, fy=385.0, cx=319.5, cy=239.5)


def test_real_frames_go_through_the_pipeline(reference_dir: Path) -> None:
    tgt_raw = np.load(reference_dir / "target_square_hole.npz")["depth_image"]
    # the real initial views hold nothing near the taught plate's depth: the automatic
    # band reports it clearly ...
    auto = ImageTermSettings()
    auto_target = prepare_target(tgt_raw, REAL_INTR, auto)
    raw1 = np.load(reference_dir / "initial_pose_1.npz")["depth_image"]
    with pytest.raises(EmptyMeasureError):
        estimate_image_error(raw1, REAL_INTR, auto_target, auto)
    # ... and with the whole valid range as the band each frame is servoable: the frame
    # against itself seen by a camera turned 2 deg (about x, about y: a pure rotation, so
    # the warp needs no depth beyond the frame's), at 30 x 40. These scenes are 1.5-4 m
    # away, where a turn moves the image by ~7 pixels but a 1 cm shift by < 2: the check
    # is on the rotation (the translation is not observable at this range and cell size).
    whole = ImageTermSettings(measure=MeasureSettings(roi_band=(0.1, 4.0), resolution=(30, 40)))
    removed_rot = []
    for i in range(1, 5):
        raw = np.load(reference_dir / f"initial_pose_{i}.npz")["depth_image"]
        target = prepare_target(raw, REAL_INTR, whole)
        for delta in (_motion([0, 0, 0], [2, 0, 0]), _motion([0, 0, 0], [0, -2, 0])):
            moved = depth_to_z16(warp_depth(depth_to_metres(raw), REAL_INTR, delta.matrix))
            err = estimate_image_error(moved, REAL_INTR, target, whole)
            assert err.converged and np.isfinite(err.cost) and err.source_mass > 0, i
            left = SO3((delta @ err.F.inverse()).rotation).angle()
            removed_rot.append(100.0 * (1.0 - left / SO3(delta.rotation).angle()))
        # invalid pixels never enter: a cell has mass only if enough of its pixels are
        # valid readings (not 0, not 65535, within range)
        meas = depth_measure(raw, REAL_INTR, whole.measure, target.band)
        ok = (raw > 100) & (raw <= 4000) & (raw != 65535)
        frac = ok.reshape(30, 16, 40, 16).mean(axis=(1, 3))
        assert np.all(meas.mass[frac < whole.measure.min_valid_fraction] == 0), i
        assert np.all(meas.mass[frac == 0] == 0), i
    # measured: >= 87 % on frames 1-3, 74 % on frame 4 (the farthest, least textured)
    assert min(removed_rot) >= 60.0, removed_rot
    assert sorted(removed_rot)[2] >= 85.0, removed_rot  # all but frame 4's two


def test_settings_are_frozen_and_checked() -> None:
    s = ImageTermSettings()
    with pytest.raises(dataclasses.FrozenInstanceError):
        s.tol = 1.0  # type: ignore[misc]
    with pytest.raises(ValueError, match="fit must be"):
        ImageTermSettings(fit="lines")  # type: ignore[arg-type]
    assert s.kind == "grid" and s.eps > 0 and s.tau_value > 0


def test_prior_refinements_and_override(scene: Scene) -> None:
    """A prior makes ``prior_refinements`` re-solves; ``refinements=`` overrides both counts."""
    settings, target = scene.prepared("grid")
    name = "x+2cm, ry-3deg"
    delta = MOTIONS[name]
    cold = estimate_image_error(scene.frame(name), scene.intr, target, settings)
    assert cold.refinements == settings.refinements
    warm = estimate_image_error(scene.frame(name), scene.intr, target, settings, prior=cold.F)
    assert warm.refinements == settings.prior_refinements
    # from the cold estimate, one more re-solve keeps (or improves) the contraction
    assert min(_removed(delta, warm.F)) >= min(_removed(delta, cold.F)) - 5.0
    full = estimate_image_error(
        scene.frame(name), scene.intr, target, settings, prior=SE3.identity(), refinements=3
    )
    assert full.refinements == 3
    with pytest.raises(ValueError, match="refinements"):
        estimate_image_error(scene.frame(name), scene.intr, target, settings, refinements=0)
