"""The image term of the servo law: depth frame -> OT -> target estimate -> ``u_DC``.

Above both ``geoservo.control`` and ``geoservo.transport`` in the layers: it
turns the optimal-transport image error into the wrench ``u_DC`` of eq.
(vs-pid), ``u = u_ES + u_DI + u_DC``.

On each camera frame (``ot_update = "every_frame"``, warm-started from the
previous frame's potentials) or once at the start (``"init"``, the paper's
Fig. 1), the OT between the current and the taught depth measure gives the
rigid camera motion ``F`` (current -> target camera frame); the flange target
it implies is ``g_img = g X F^-1 X^-1`` (``X = T_flange_cam``). The estimate
is held in the base frame between frames, so the map is carried forward by
the arm's own motion. At the servo rate:

* ``zeta = log(g^-1 g_img)^vee``, the motion still to make;
* steering (eq. udc_control, minimum energy through the Gramian of the
  per-axis double integrator, horizon ``h``): ``u_steer = Mt (6 zeta / h^2 - 4 xi / h)``;
* ``image`` mode: ``u_DC = u_steer`` (with gravity compensation and ``u_DI``);
* ``hybrid`` mode, the law and its energy argument. The energy-shaping
  equilibrium is a target estimate ``g_hat`` that starts at the taught pose
  ``g*`` and follows the accepted image estimates ``g_img`` through a
  rate-limited first-order filter on SE(3), advanced every servo step ``dt``:

      delta = log(g_hat^-1 g_img),  g_hat <- g_hat exp(clip(min(1, dt / h) delta)),

  ``clip`` scaling the step so that its translation is at most
  ``target_rate_translation dt`` and its rotation at most
  ``target_rate_rotation dt``. The law is the pose law towards ``g_hat``:
  ``u = u_ES(g*) + u_DI + u_DC`` with the disturbance compensation
  ``u_DC = e(g, g*) - e(g, g_hat)``, so that ``u = J_b^-T G - p^x xi - e(g, g_hat) - K_d xi``
  exactly. With ``H_d(g, p, g_hat) = 1/2 p^T Mt^-1 p + V(g, g_hat)``
  (eq. hd-desired against ``g_hat``), Theorem 1 gives
  ``dH_d/dt = -xi^T K_d xi <= 0`` while ``g_hat`` is held, and each filter step
  changes ``H_d`` by the energy it injects,
  ``E_k = V(g, g_hat_new) - V(g, g_hat_old)``, which is computed and logged, and bounded:
  ``|E_k| <= (|K_p| |x - x_hat| v_max + |K_R| w_max) dt + O(dt^2)``
  (``v_max, w_max`` the filter's rate limits), so over any interval
  ``H_d(t1) - H_d(t0) <= sum of E_k`` in it. The energy ever injected is at most
  the shaped potential's change along the filter's path from ``g*`` (it is
  zero when the image agrees with the taught pose). An estimate is only accepted
  inside a trust region around the current pose (far from the target the
  one-solve estimate is not a contraction); until one is, ``g_hat = g*`` and the
  law is the pose law. (Before issue 9 ``u_DC`` also carried the steering
  ``u_steer``: a second, ``Mt``-weighted spring and damper with no energy argument.)
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import numpy as np

from geoservo._types import FloatArray
from geoservo.camera_model import CameraIntrinsics
from geoservo.control.gains import Gains
from geoservo.control.modes import OT_UPDATES, OtUpdate, check_choice
from geoservo.control.passivity import geometric_error, shaped_potential
from geoservo.control.steering import steering_acceleration
from geoservo.lie import SE3, SO3
from geoservo.robot.model import ArmTerms
from geoservo.transport.image_error import (
    ImageError,
    ImageTermSettings,
    TargetMeasure,
    estimate_image_error,
    flange_correction,
)
from geoservo.transport.measure import EmptyMeasureError

log = logging.getLogger(__name__)

@dataclass(frozen=True)
class ImageServoSettings:
    """How the image term enters the law.

    Attributes:
        ot_update: "every_frame" (re-solve each frame, warm-started) or "init" (solve until
            one estimate is accepted, then carry it with the arm's motion).
        horizon: ``h`` (s) of the minimum-energy steering (image mode) and the time
            constant of the target filter (hybrid).
        target_rate_translation: (m/s) hybrid: the target estimate moves at most this fast.
        target_rate_rotation: (rad/s) the same for rotation.
        trust_translation: (m) largest correction accepted (hybrid) or applied per frame (image).
            The default 5 cm, 5 deg lies inside the one-solve contraction range measured in
            the README (the trust-region radius table).
        trust_rotation: (rad) the same for rotation.
        image: measure and solver settings.
    """

    ot_update: OtUpdate = "every_frame"
    horizon: float = 0.5
    trust_translation: float = 0.05
    trust_rotation: float = float(np.radians(5.0))
    target_rate_translation: float = 0.05
    target_rate_rotation: float = float(np.radians(5.0))
    image: ImageTermSettings = field(default_factory=ImageTermSettings)

    def __post_init__(self) -> None:
        check_choice(self.ot_update, OT_UPDATES, "controller.ot_update")
        if not self.horizon > 0:
            raise ValueError(f"controller.horizon must be positive, got {self.horizon}")
        for name in ("target_rate_translation", "target_rate_rotation"):
            if not getattr(self, name) > 0:
                raise ValueError(f"controller.{name} must be positive, got {getattr(self, name)}")


@dataclass(frozen=True)
class ImageFrameInfo:
    """What the image term did on one camera frame (zeros where it did not run)."""

    ot_ms: float = 0.0
    iterations: int = 0
    marginal_error: float = 0.0
    cost: float = 0.0
    image_error: float = 0.0
    converged: bool = True
    accepted: bool = False
    ran: bool = False


@dataclass(frozen=True)
class FrameJob:
    """One depth frame to solve, with what the solve needs from the estimate at that frame.

    Attributes:
        depth_m: (H, W) depth, m (0: no reading).
        intrinsics: the camera's.
        T_base_flange: the flange pose when the frame was taken.
        prior: the camera motion the last estimate predicts (current -> target), or ``None``.
        potentials: the previous solve's dual potentials (warm start), or ``None``.
        refinements: the co-visible re-solves to run (``None``: the settings').
    """

    depth_m: FloatArray
    intrinsics: CameraIntrinsics
    T_base_flange: SE3
    prior: SE3 | None
    potentials: tuple[FloatArray, FloatArray] | None
    refinements: int | None


@dataclass(frozen=True)
class FrameSolution:
    """The OT solve of a :class:`FrameJob`: its image error (``None``: the feature was not in
    the region of interest) and its wall time, ms."""

    job: FrameJob
    error: ImageError | None
    ms: float


class ImageTerm:
    """Holds the image-derived target estimate between frames (its only state).

    Args:
        settings: how the term enters the law.
        target: the taught depth measure (:func:`~geoservo.transport.image_error.prepare_target`).
        T_flange_cam: hand-eye transform (camera optical frame in the flange frame).
        taught: the taught flange pose ``g*`` in hybrid mode (the estimate starts there and
            is the law's equilibrium); ``None`` in image mode.
    """

    def __init__(
        self,
        settings: ImageServoSettings,
        target: TargetMeasure,
        T_flange_cam: SE3,
        taught: SE3 | None = None,
    ) -> None:
        self.settings = settings
        self.target = target
        self.T_flange_cam = T_flange_cam
        self.taught = taught
        #: hybrid mode (a taught pose: the estimate is the law's equilibrium) or image mode
        self.hybrid = taught is not None
        self.estimate: SE3 | None = None
        #: the taught camera pose as the last accepted image estimate places it (base frame):
        #: the prior of the next frame's estimate
        self._target_cam: SE3 | None = None
        #: hybrid: the energy-shaping equilibrium in use, ``g_hat`` (starts at ``g*``)
        self.target_in_use: SE3 | None = taught
        self._potentials: tuple[FloatArray, FloatArray] | None = None
        self._solved = False
        #: read-only, for recordings: the :class:`ImageError` of the last frame the OT ran on
        #: (its correspondences ``source_cells`` -> ``image_cells``); None before one
        self.last_error: ImageError | None = None

    def _within_trust(self, correction: SE3) -> bool:
        return (
            float(np.linalg.norm(correction.translation)) <= self.settings.trust_translation
            and SO3(correction.rotation).angle() <= self.settings.trust_rotation
        )

    def _clip(self, correction: SE3) -> SE3:
        zeta = correction.log()
        s = 1.0
        t, r = float(np.linalg.norm(zeta[:3])), float(np.linalg.norm(zeta[3:]))
        if t > self.settings.trust_translation:
            s = min(s, self.settings.trust_translation / t)
        if r > self.settings.trust_rotation:
            s = min(s, self.settings.trust_rotation / r)
        return correction if s == 1.0 else SE3.exp(s * zeta)

    def on_frame(
        self, depth_m: FloatArray, intrinsics: CameraIntrinsics, T_base_flange: SE3
    ) -> ImageFrameInfo:
        """Update the target estimate from a depth frame, at once (:meth:`job`, :meth:`solve`,
        :meth:`apply` in one call; :mod:`geoservo.image_worker` runs the solve elsewhere)."""
        job = self.job(depth_m, intrinsics, T_base_flange)
        if job is None:
            return ImageFrameInfo(accepted=self.estimate is not None)
        return self.apply(self.solve(job))

    def job(self, depth_m: FloatArray, intrinsics: CameraIntrinsics, T_base_flange: SE3) -> FrameJob | None:
        """What one solve needs, taken now (the prior and the warm start of the current estimate);
        ``None`` when there is nothing to solve (``ot_update = "init"`` after its estimate)."""
        if self.settings.ot_update == "init" and self._solved:
            return None
        T_base_cam = T_base_flange @ self.T_flange_cam
        # the prior of the estimate: the last accepted estimate, else (hybrid) the taught pose
        target_cam = self._target_cam
        if target_cam is None and self.taught is not None:
            target_cam = self.taught @ self.T_flange_cam
        prior = None if target_cam is None else target_cam.inverse() @ T_base_cam
        # "init" keeps its one accepted estimate: make it a full (cold-count) estimate
        full = self.settings.image.refinements if self.settings.ot_update == "init" else None
        return FrameJob(depth_m, intrinsics, T_base_flange, prior, self._potentials, full)

    def solve(self, job: FrameJob) -> FrameSolution:
        """The OT solve of ``job`` (the costly part): pure, safe to run on another thread."""
        t0 = time.perf_counter()
        try:
            err: ImageError | None = estimate_image_error(
                job.depth_m, job.intrinsics, self.target, self.settings.image, init=job.potentials,
                prior=job.prior, refinements=job.refinements,
            )  # fmt: skip
        except EmptyMeasureError as exc:
            # the feature is not (yet) in the region of interest: no estimate this frame
            log.debug("image term skipped a frame: %s", exc)
            err = None
        return FrameSolution(job, err, 1e3 * (time.perf_counter() - t0))

    def apply(self, solution: FrameSolution) -> ImageFrameInfo:
        """Take a solve's result into the estimate (cheap; on the control thread).

        The estimate is placed in the base frame from the flange pose *at the frame*
        (``solution.job.T_base_flange``), so a result that arrives later is carried
        forward by the arm's own motion in between.
        """
        err, ms = solution.error, solution.ms
        if err is None:
            return ImageFrameInfo(
                ot_ms=ms, image_error=float("nan"), converged=False, accepted=False, ran=True
            )
        T_base_flange = solution.job.T_base_flange
        T_base_cam = T_base_flange @ self.T_flange_cam
        self.last_error = err
        F = err.F
        finite = bool(np.all(np.isfinite(F.matrix)))
        image_error = float(np.linalg.norm(F.log())) if finite else float("nan")
        accepted = False
        if err.converged and finite:
            self._potentials = err.potentials
            correction = flange_correction(F, self.T_flange_cam)
            if not self.hybrid:
                self.estimate = T_base_flange @ self._clip(correction)
                accepted = True
            elif self._within_trust(correction):
                self.estimate = T_base_flange @ correction
                accepted = True
            if accepted:
                self._target_cam = T_base_cam @ F.inverse()
        # "init": solve until one estimate is accepted (the start may be outside the
        # trust region or the feature outside the region of interest), then never again
        self._solved = accepted
        if not err.converged:
            log.warning(
                "OT did not reach its tolerance (marginal error %.2e after %d iterations); "
                "keeping the previous target estimate",
                err.marginal_error,
                err.iterations,
            )
        return ImageFrameInfo(
            ot_ms=ms,
            iterations=int(err.iterations),
            marginal_error=float(err.marginal_error),
            cost=float(err.cost),
            image_error=image_error,
            converged=bool(err.converged),
            accepted=accepted,
            ran=True,
        )

    def remaining(self, T_base_flange: SE3) -> tuple[float, float] | None:
        """(m, rad) of the motion still to make towards the estimate; None before one."""
        if self.estimate is None:
            return None
        rel = T_base_flange.inverse() @ self.estimate
        return float(np.linalg.norm(rel.translation)), SO3(rel.rotation).angle()

    def advance(self, T_base_flange: SE3, dt: float, gains: Gains) -> float:
        """Hybrid: one servo step of the target filter; returns the energy it injects (J).

        ``E = V(g, g_hat_new) - V(g, g_hat_old)`` at the current pose ``g``: the jump of
        ``H_d`` (against the target in use) that the update causes. Zero in image mode,
        before any accepted estimate, and once ``g_hat`` has reached the estimate.
        """
        if self.target_in_use is None or self.estimate is None:
            return 0.0
        s = self.settings
        old = self.target_in_use
        delta = (old.inverse() @ self.estimate).log()
        step = min(1.0, dt / s.horizon) * delta
        t, r = float(np.linalg.norm(step[:3])), float(np.linalg.norm(step[3:]))
        scale = 1.0
        if t > s.target_rate_translation * dt:
            scale = min(scale, s.target_rate_translation * dt / t)
        if r > s.target_rate_rotation * dt:
            scale = min(scale, s.target_rate_rotation * dt / r)
        if not np.any(step):
            return 0.0
        new = old @ SE3.exp(scale * step)
        self.target_in_use = new
        return shaped_potential(T_base_flange, new, gains) - shaped_potential(T_base_flange, old, gains)

    def energy_offset(self, T_base_flange: SE3, gains: Gains) -> float:
        """``V(g, g_hat) - V(g, g*)`` (J): ``H_d`` against the target in use minus ``H_d``
        against the taught pose (0 outside hybrid mode)."""
        if self.target_in_use is None or self.taught is None:
            return 0.0
        return shaped_potential(T_base_flange, self.target_in_use, gains) - shaped_potential(
            T_base_flange, self.taught, gains
        )

    def wrench(self, terms: ArmTerms, gains: Gains) -> FloatArray:
        """``u_DC`` (6,) at the current state (servo rate); zero before any estimate.

        ``image``: the minimum-energy steering towards the estimate; ``hybrid``: the
        disturbance compensation ``e(g, g*) - e(g, g_hat)`` (see the module docstring).
        """
        g = terms.T_base_flange
        if self.hybrid:
            assert self.taught is not None and self.target_in_use is not None
            return np.asarray(
                geometric_error(g, self.taught, gains) - geometric_error(g, self.target_in_use, gains),
                dtype=np.float64,
            )
        if self.estimate is None:
            return np.zeros(6)
        zeta = (g.inverse() @ self.estimate).log()
        return np.asarray(
            terms.Mt @ steering_acceleration(zeta, terms.xi, self.settings.horizon), dtype=np.float64
        )
