"""The classical baselines in the servo loop: modes ``pbvs``, ``ibvs``, ``dense_depth``.

Each is a :class:`geoservo.servo.FrameLaw`: :meth:`on_frame` measures its features on
each depth frame (camera rate) and :meth:`command` returns the velocity-drive
:class:`~geoservo.control.servo_law.Command` at the servo rate. The laws themselves
(camera body twists) are in :mod:`geoservo.control.classical`; here the camera twist
``v_c`` becomes the flange body twist ``xi_f = Ad_X v_c`` (``X = T_flange_cam``) and is scaled
down uniformly, exactly as :class:`~geoservo.control.servo_law.ServoLaw`'s velocity drive
scales its twists (:func:`geoservo.control.servo_law.speed_scale`: every joint speed, the
linear and the angular speed within the limits).

* ``pbvs``: the current camera pose relative to the taught one, ``c*T_c``, from the arm's
  forward kinematics at the servo rate (``pose = "fk"``: ``c*T_c = (g* X)^-1 g X``); or
  (``pose = "image"``) from the image term's estimate ``F`` on each frame (``c*T_c = F``,
  the OT estimate of :func:`geoservo.transport.image_error.estimate_image_error`), the
  target camera pose ``T_base_cam F^-1`` being held in the base frame between frames and
  the law then run against it with FK at the servo rate.
* ``ibvs``: the hole's four corners, detected in the depth image
  (:func:`geoservo.vision.corners.detect_hole_corners`, tracked: each frame's detection is
  bounded by the previous corners) or given by the simulator (``corners = "truth"``). The
  corner order of the first detection comes from the corners the taught view predicts at
  the current FK pose (the feature assumed where it was taught), then from the previous
  frame. The twist is computed per frame and held (in the camera frame) until the next.
* ``dense_depth``: the whole depth map, per frame, held likewise.

The loop's stop rule is pose mode's: the pose to the taught target within tolerance;
PBVS on the image estimate stops like the image modes instead, when the motion still to
make towards the target it estimates is within the tolerances (:meth:`PBVSLaw.remaining`).
A frame on which the features are not found (the hole not wholly in view, the depth
maps with no common pixel) holds a zero twist.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from geoservo._types import FloatArray
from geoservo.camera_model import CameraIntrinsics, project
from geoservo.control.classical import (
    ClassicalSettings,
    DepthFeature,
    camera_to_flange_twist,
    dense_depth_twist,
    depth_feature,
    ibvs_twist,
    normalized_points,
    pbvs_error,
    pbvs_twist,
)
from geoservo.control.servo_law import Command, SpeedLimits, speed_scale
from geoservo.lie import SE3, SO3
from geoservo.robot.model import ArmTerms
from geoservo.vision.corners import CornersNotFoundError, detect_hole_corners, match_order

if TYPE_CHECKING:
    from geoservo.pipeline import Teaching
    from geoservo.scenario import Scenario
    from geoservo.sim.simulator import Simulator
    from geoservo.transport.image_error import ImageTermSettings, TargetMeasure

log = logging.getLogger(__name__)

#: ground-truth corners: () -> (4, 3) hole corners in the current camera frame (m)
TruthCorners = Callable[[], FloatArray]


def _command(twist: FloatArray, terms: ArmTerms, limits: SpeedLimits) -> Command:
    fallback = not np.all(np.isfinite(twist))
    if fallback:
        log.error("non-finite twist command replaced by zero")
        twist = np.zeros(6)
    scale = speed_scale(twist, terms.J_b_inv, limits)
    z = np.zeros(6)
    return Command(
        drive="velocity",
        tau=z,
        twist=np.asarray(scale * twist, dtype=np.float64),
        u=z,
        u_ES=z,
        u_DI=z,
        u_DC=z,
        u_gravity=z,
        H_d=float("nan"),
        saturated=scale < 1.0,
        safe_fallback=fallback,
    )


class ClassicalLaw:
    """Common part: settings, hand-eye, limits, the held camera twist and the logged error."""

    mode = "classical"

    def __init__(self, settings: ClassicalSettings, T_flange_cam: SE3, limits: SpeedLimits) -> None:
        self.settings = settings
        self.T_flange_cam = T_flange_cam
        self.limits = limits
        self.v_cam = np.zeros(6)
        self.error = float("nan")
        self.features = 0
        self.saturated = False

    def on_frame(self, depth_m: FloatArray, intrinsics: CameraIntrinsics, T_base_flange: SE3) -> None:
        """Measure the features on a camera frame and update the held twist."""

    def camera_twist(self, terms: ArmTerms) -> FloatArray:
        """(6,) camera body twist at this servo step (default: the one held since the last frame)."""
        return self.v_cam

    def command(self, terms: ArmTerms) -> Command:
        """The velocity-drive command (flange body twist, speed-limited) at this servo step."""
        xi = camera_to_flange_twist(self.camera_twist(terms), self.T_flange_cam)
        cmd = _command(xi, terms, self.limits)
        self.saturated = cmd.saturated
        return cmd

    def remaining(self, T_base_flange: SE3) -> tuple[float, float] | None:
        """None: the loop's stop rule is pose mode's (the taught pose); see :class:`PBVSLaw`."""
        return None

    def rows(self) -> dict[str, float]:
        """Per-frame values the servo loop records: ``classical_error`` (the law's error:
        PBVS ``|e|`` in m+rad, IBVS RMS corner error in px, dense depth RMS of ``Z - Z*`` in m),
        ``classical_features`` (corners or pixels used) and ``classical_saturated`` (1 when
        this step's command was scaled to a speed limit)."""
        return {
            "classical_error": self.error,
            "classical_features": float(self.features),
            "classical_saturated": float(self.saturated),
        }


class PBVSLaw(ClassicalLaw):
    """Position-based servo of the camera frame to the taught camera pose."""

    mode = "pbvs"

    def __init__(
        self,
        settings: ClassicalSettings,
        T_flange_cam: SE3,
        limits: SpeedLimits,
        taught: SE3,
        image: tuple[TargetMeasure, ImageTermSettings] | None = None,
    ) -> None:
        super().__init__(settings, T_flange_cam, limits)
        #: the target camera pose in the base frame: the taught one, or the image estimate
        self.target_cam = taught @ T_flange_cam
        self.image = image
        self._potentials: tuple[FloatArray, FloatArray] | None = None

    def on_frame(self, depth_m: FloatArray, intrinsics: CameraIntrinsics, T_base_flange: SE3) -> None:
        if self.image is None:
            return
        from geoservo.transport.image_error import estimate_image_error
        from geoservo.transport.measure import EmptyMeasureError

        target, image_settings = self.image
        T_base_cam = T_base_flange @ self.T_flange_cam
        prior = self.target_cam.inverse() @ T_base_cam
        try:
            err = estimate_image_error(
                depth_m, intrinsics, target, image_settings, init=self._potentials, prior=prior
            )
        except EmptyMeasureError as exc:
            log.debug("pbvs: no image estimate this frame: %s", exc)
            return
        if err.converged and np.all(np.isfinite(err.F.matrix)):
            self._potentials = err.potentials
            self.target_cam = T_base_cam @ err.F.inverse()

    def remaining(self, T_base_flange: SE3) -> tuple[float, float] | None:
        """With the image estimate: (m, rad) from the flange to the flange target it implies
        (``inf`` before the first estimate), so the run stops on the image's target; with FK None."""
        if self.image is None:
            return None
        if self._potentials is None:
            return float("inf"), float("inf")
        rel = T_base_flange.inverse() @ self.target_cam @ self.T_flange_cam.inverse()
        return float(np.linalg.norm(rel.translation)), SO3(rel.rotation).angle()

    def camera_twist(self, terms: ArmTerms) -> FloatArray:
        rel = self.target_cam.inverse() @ terms.T_base_flange @ self.T_flange_cam
        e = pbvs_error(rel)
        self.error = float(np.linalg.norm(e))
        self.features = 6
        return pbvs_twist(rel, self.settings.gain)


class IBVSLaw(ClassicalLaw):
    """Four-point image-based servo on the hole's corners."""

    mode = "ibvs"

    def __init__(
        self,
        settings: ClassicalSettings,
        T_flange_cam: SE3,
        limits: SpeedLimits,
        intrinsics: CameraIntrinsics,
        desired_px: FloatArray,
        desired_z: FloatArray,
        taught: SE3,
        truth: TruthCorners | None = None,
    ) -> None:
        super().__init__(settings, T_flange_cam, limits)
        if settings.corners == "truth" and truth is None:
            raise ValueError("controller.classical.corners = 'truth' needs the simulator's ground truth")
        self.intrinsics = intrinsics
        self.desired_px = np.asarray(desired_px, dtype=np.float64)
        self.desired_z = np.asarray(desired_z, dtype=np.float64)
        self.desired_xy = normalized_points(self.desired_px, intrinsics)
        self.taught_cam = taught @ T_flange_cam
        self.truth = truth
        self.previous: FloatArray | None = None
        self.current_px: FloatArray | None = None

    def _predicted(self, T_base_flange: SE3) -> FloatArray:
        """Where the taught corners would be seen now, the feature unmoved (pixels)."""
        P = self.desired_z[:, None] * np.c_[self.desired_xy, np.ones(4)]
        rel = (T_base_flange @ self.T_flange_cam).inverse() @ self.taught_cam
        return project(rel.apply(P), self.intrinsics)

    def measure(
        self, depth_m: FloatArray, intrinsics: CameraIntrinsics, T_base_flange: SE3
    ) -> tuple[FloatArray, FloatArray] | None:
        """(4, 2) corner pixels and (4,) depths on this frame, in the desired corners' order."""
        if self.settings.corners == "truth":
            assert self.truth is not None
            P = self.truth()
            return project(P, intrinsics), P[:, 2]
        try:
            c = detect_hole_corners(depth_m, intrinsics, prior=self.previous)
        except CornersNotFoundError as exc:
            if self.previous is not None:  # lost track: search the whole image once more
                try:
                    c = detect_hole_corners(depth_m, intrinsics)
                except CornersNotFoundError:
                    log.debug("ibvs: no corners this frame: %s", exc)
                    return None
            else:
                log.debug("ibvs: no corners this frame: %s", exc)
                return None
        reference = self.previous if self.previous is not None else self._predicted(T_base_flange)
        k = match_order(c.pixels, reference)
        px, z = np.roll(c.pixels, -k, axis=0), np.roll(c.depth, -k)
        self.previous = px
        return px, z

    def on_frame(self, depth_m: FloatArray, intrinsics: CameraIntrinsics, T_base_flange: SE3) -> None:
        m = self.measure(depth_m, intrinsics, T_base_flange)
        if m is None or not np.all(m[1] > 0):
            self.v_cam = np.zeros(6)
            self.features = 0
            self.error = float("nan")
            return
        px, z = m
        self.current_px = px
        xy = normalized_points(px, intrinsics)
        self.error = float(np.sqrt(np.mean(np.sum((px - self.desired_px) ** 2, axis=1))))
        self.features = 4
        self.v_cam = ibvs_twist(
            xy, z, self.desired_xy, self.desired_z, self.settings.gain, self.settings.interaction
        )


class DenseDepthLaw(ClassicalLaw):
    """Dense depth-map servo (Teulière & Marchand 2014) towards the taught depth map."""

    mode = "dense_depth"

    def __init__(
        self,
        settings: ClassicalSettings,
        T_flange_cam: SE3,
        limits: SpeedLimits,
        intrinsics: CameraIntrinsics,
        target_depth: FloatArray,
    ) -> None:
        super().__init__(settings, T_flange_cam, limits)
        self.desired = self._feature(target_depth, intrinsics)

    def _feature(self, depth_m: FloatArray, intrinsics: CameraIntrinsics) -> DepthFeature:
        s = self.settings
        return depth_feature(depth_m, intrinsics, s.dense_stride, s.dense_smoothing_px, s.dense_max_jump)

    def on_frame(self, depth_m: FloatArray, intrinsics: CameraIntrinsics, T_base_flange: SE3) -> None:
        step = dense_depth_twist(
            self._feature(depth_m, intrinsics), self.desired, self.settings.gain, self.settings.interaction
        )
        self.v_cam = step.twist
        self.error = step.residual_rms
        self.features = step.pixels


@dataclass(frozen=True)
class TaughtView:
    """What a classical law needs from teaching.

    Attributes:
        T_base_flange: the taught flange pose.
        depth: (H, W) the taught depth map (m).
        corners_cam: (4, 3) the hole corners in the taught camera frame (m), from the
            simulator (IBVS with ``corners = "truth"``), or None.
    """

    T_base_flange: SE3
    depth: FloatArray
    corners_cam: FloatArray | None = None


def sim_teaching_view(
    sim: Simulator, scenario: Scenario, teaching: Teaching
) -> tuple[TaughtView, TruthCorners | None]:
    """The taught view and the simulator's ground-truth corners (None for a recorded twin scene).

    The ground truth is the hole's front-face corners (:meth:`SceneSettings.plate_corners`)
    seen from the simulated camera: at teaching, and live (a callable) during a run.
    """
    if scenario.scene.from_depth is not None:
        return TaughtView(teaching.T_base_flange, teaching.depth), None
    if teaching.T_base_feature is None:  # not taught in the simulator
        return TaughtView(teaching.T_base_flange, teaching.depth), None
    hole = scenario.scene.plate_corners()[4:]
    X = scenario.camera.T_flange_cam
    taught_cam = sim.flange_pose_at(scenario.target_q) @ X
    corners = (taught_cam.inverse() @ teaching.T_base_feature).apply(hole)

    def truth() -> FloatArray:
        return (sim.camera_pose().inverse() @ sim.feature_pose()).apply(hole)

    return TaughtView(teaching.T_base_flange, teaching.depth, corners), truth


def build_classical(
    scenario: Scenario, taught: TaughtView, truth: TruthCorners | None = None
) -> ClassicalLaw | None:
    """The classical law of ``scenario``'s mode (None for modes pose, hybrid, image).

    Args:
        scenario: its ``[controller] mode``, ``drive``, ``limits`` and ``classical`` settings.
        taught: the taught flange pose and depth map.
        truth: the simulator's ground truth corners (IBVS with ``corners = "truth"``).

    Raises:
        ScenarioError: a classical mode with the torque drive, or (IBVS) no hole corners in
            the taught depth map.
    """
    from geoservo.scenario import ScenarioError

    c = scenario.controller
    if not c.traits.classical:
        return None
    if c.drive != "velocity":
        raise ScenarioError(
            f'controller.drive: mode {c.mode} is a kinematic law and needs drive = "velocity" '
            '(it has no torque-drive form); set [controller] drive = "velocity" or --drive velocity'
        )
    s: ClassicalSettings = c.classical
    X = scenario.camera.T_flange_cam_calibrated  # what the controller believes
    intr = scenario.camera.intrinsics
    if c.mode == "pbvs":
        image = None
        if s.pose == "image":
            from geoservo.transport.image_error import prepare_target

            im = c.image.image
            image = (prepare_target(taught.depth, intr, im), im)
        return PBVSLaw(s, X, c.limits, taught.T_base_flange, image)
    if c.mode == "ibvs":
        if s.corners == "truth":
            if truth is None or taught.corners_cam is None:
                raise ScenarioError(
                    "controller.classical.corners: 'truth' needs the simulated square-hole scene "
                    "(not a recorded twin, not hardware); use 'detected'"
                )
            px, z = project(taught.corners_cam, intr), taught.corners_cam[:, 2]
        else:
            try:
                found = detect_hole_corners(taught.depth, intr)
            except CornersNotFoundError as exc:
                raise ScenarioError(
                    f"controller.mode: ibvs found no hole corners in the taught depth map ({exc}); "
                    "teach with the whole hole in view"
                ) from exc
            px, z = found.pixels, found.depth
        return IBVSLaw(s, X, c.limits, intr, px, z, taught.T_base_flange, truth)
    return DenseDepthLaw(s, X, c.limits, intr, taught.depth)


__all__ = [
    "ClassicalLaw",
    "DenseDepthLaw",
    "IBVSLaw",
    "PBVSLaw",
    "TaughtView",
    "TruthCorners",
    "build_classical",
    "sim_teaching_view",
]
