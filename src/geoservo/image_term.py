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
* ``hybrid`` mode: ``u_DC = u_steer + e(g, g*) - e(g, g_img)``: the
  disturbance compensation moves the energy-shaping equilibrium from the
  taught pose ``g*`` to where the image says the target is. Without it the
  stale taught pose holds the arm off a displaced feature. In hybrid mode an
  estimate is only accepted inside a trust region around the current pose
  (far from the target the one-solve estimate is not a contraction), and the
  law is the pose law until one is.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from geoservo.camera_model import CameraIntrinsics
from geoservo.control.gains import Gains
from geoservo.control.passivity import geometric_error
from geoservo.control.steering import steering_acceleration
from geoservo.lie import SE3, SO3
from geoservo.robot.model import ArmTerms
from geoservo.transport.image_error import (
    ImageTermSettings,
    TargetMeasure,
    estimate_image_error,
    flange_correction,
)
from geoservo.transport.measure import EmptyMeasureError

log = logging.getLogger(__name__)
FloatArray = NDArray[np.float64]

OT_UPDATES = ("every_frame", "init")


@dataclass(frozen=True)
class ImageServoSettings:
    """How the image term enters the law.

    Attributes:
        mode: "hybrid" or "image".
        ot_update: "every_frame" (re-solve each frame, warm-started) or "init" (solve until
            one estimate is accepted, then carry it with the arm's motion).
        horizon: ``h`` (s) of the minimum-energy steering.
        trust_translation: (m) largest correction accepted (hybrid) or applied per frame (image).
        trust_rotation: (rad) the same for rotation.
        image: measure and solver settings.
    """

    mode: str = "hybrid"
    ot_update: str = "every_frame"
    horizon: float = 0.5
    trust_translation: float = 0.08
    trust_rotation: float = float(np.radians(8.0))
    image: ImageTermSettings = field(default_factory=ImageTermSettings)

    def __post_init__(self) -> None:
        if self.mode not in ("hybrid", "image"):
            raise ValueError(f"controller.mode for the image term must be hybrid or image, got {self.mode!r}")
        if self.ot_update not in OT_UPDATES:
            raise ValueError(f"controller.ot_update must be one of {OT_UPDATES}, got {self.ot_update!r}")
        if not self.horizon > 0:
            raise ValueError(f"controller.horizon must be positive, got {self.horizon}")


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


class ImageTerm:
    """Holds the image-derived target estimate between frames (its only state)."""

    def __init__(
        self,
        settings: ImageServoSettings,
        target: TargetMeasure,
        T_flange_cam: SE3,
        taught: SE3 | None = None,
    ) -> None:
        if settings.mode == "hybrid" and taught is None:
            raise ValueError("hybrid mode needs the taught target pose")
        self.settings = settings
        self.target = target
        self.T_flange_cam = T_flange_cam
        self.taught = taught
        self.estimate: SE3 | None = None
        #: the taught camera pose as the last accepted image estimate places it (base frame):
        #: the prior of the next frame's estimate
        self._target_cam: SE3 | None = None
        self._potentials: tuple[FloatArray, FloatArray] | None = None
        self._solved = False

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
        """Update the target estimate from a depth frame (camera rate)."""
        if self.settings.ot_update == "init" and self._solved:
            return ImageFrameInfo(accepted=self.estimate is not None)
        t0 = time.perf_counter()
        T_base_cam = T_base_flange @ self.T_flange_cam
        prior = None if self._target_cam is None else self._target_cam.inverse() @ T_base_cam
        try:
            err = estimate_image_error(
                depth_m, intrinsics, self.target, self.settings.image, init=self._potentials,
                prior=prior,
            )  # fmt: skip
        except EmptyMeasureError as exc:
            # the feature is not (yet) in the region of interest: no estimate this frame
            log.debug("image term skipped a frame: %s", exc)
            return ImageFrameInfo(
                ot_ms=1e3 * (time.perf_counter() - t0),
                image_error=float("nan"),
                converged=False,
                accepted=False,
                ran=True,
            )
        ms = 1e3 * (time.perf_counter() - t0)
        F = err.F
        finite = bool(np.all(np.isfinite(F.matrix)))
        image_error = float(np.linalg.norm(F.log())) if finite else float("nan")
        accepted = False
        if err.converged and finite:
            self._potentials = err.potentials
            correction = flange_correction(F, self.T_flange_cam)
            if self.settings.mode == "image":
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

    def wrench(self, terms: ArmTerms, gains: Gains) -> FloatArray:
        """``u_DC`` (6,) at the current state (servo rate); zero before any estimate."""
        if self.estimate is None:
            return np.zeros(6)
        g = terms.T_base_flange
        zeta = (g.inverse() @ self.estimate).log()
        u = terms.Mt @ steering_acceleration(zeta, terms.xi, self.settings.horizon)
        if self.settings.mode == "hybrid":
            assert self.taught is not None
            u = u + geometric_error(g, self.taught, gains) - geometric_error(g, self.estimate, gains)
        return np.asarray(u, dtype=np.float64)
