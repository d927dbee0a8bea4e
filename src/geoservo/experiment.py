"""The paper's experiment in simulation: teach the target, servo from every initial pose.

``run_experiment(scenario)`` builds the MuJoCo world and the controller's
(independent) pinocchio model, teaches the target (moves the arm to the
target joint angles, places the feature, records the target depth map),
applies the scenario's feature displacement, then runs Algorithm 1 from each
initial pose through :func:`geoservo.servo.run_servo`.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike

from geoservo._types import FloatArray
from geoservo.baselines import build_classical, sim_teaching_view
from geoservo.control.servo_law import ServoLaw
from geoservo.lie import SE3
from geoservo.robot.model import ArmModel, forward_kinematics
from geoservo.scenario import Scenario, ScenarioError
from geoservo.servo import LoopSettings, RunLog, run_servo
from geoservo.sim.scene import feature_in_view
from geoservo.sim.simulator import SimArm, SimCamera, SimPacer, Simulator

if TYPE_CHECKING:
    from geoservo.image_term import ImageTerm

log = logging.getLogger(__name__)


@dataclass
class Teaching:
    """What was taught at the target: flange pose, feature pose and depth map."""

    T_base_flange: SE3
    T_base_feature: SE3
    depth: FloatArray


@dataclass
class ExperimentResult:
    scenario: Scenario
    teaching: Teaching
    runs: list[RunLog]

    def trajectories(self) -> dict[str, np.ndarray]:
        """All arrays in the trajectories.npz layout (plus ``target_depth``)."""
        out: dict[str, np.ndarray] = {"target_depth": self.teaching.depth.astype(np.float32)}
        out["T_base_flange_target"] = self.teaching.T_base_flange.matrix
        for run in self.runs:
            out.update(run.arrays())
        return out


def loop_settings(scenario: Scenario) -> LoopSettings:
    c, r = scenario.controller, scenario.run
    return LoopSettings(
        servo_rate_hz=c.servo_rate,
        camera_rate_hz=c.camera_rate_hz,
        max_time=r.max_time,
        tol_geodesic=r.tol_geodesic,
        tol_position=r.tol_position,
        tol_rotation_deg=r.tol_rotation_deg,
        snapshot_steps=r.snapshot_steps,
    )


def build_law(scenario: Scenario, model: ArmModel) -> ServoLaw:
    c = scenario.controller
    return ServoLaw(
        gains=c.gains,
        drive=c.drive,
        dt=1.0 / c.servo_rate,
        effort_limits=model.effort_limits,
        limits=c.limits,
        pose_term=c.mode != "image",
        integral=c.integral,
    )


def build_image_term(scenario: Scenario, target_depth: FloatArray, taught: SE3) -> ImageTerm | None:
    """The image term of modes hybrid and image (None in pose mode), taught on ``target_depth``."""
    c = scenario.controller
    if c.mode not in ("hybrid", "image"):
        return None
    from geoservo.image_term import ImageServoSettings, ImageTerm
    from geoservo.scenario import image_settings
    from geoservo.transport.image_error import prepare_target

    image = image_settings(scenario.transport)
    target = prepare_target(target_depth, scenario.camera.intrinsics, image)
    settings = ImageServoSettings(
        mode=c.mode,
        ot_update=c.ot_update,
        horizon=c.horizon,
        trust_translation=c.trust_translation,
        trust_rotation=float(np.radians(c.trust_rotation_deg)),
        target_rate_translation=c.target_rate_translation,
        target_rate_rotation=float(np.radians(c.target_rate_rotation_deg)),
        image=image,
    )
    return ImageTerm(settings, target, scenario.camera.T_flange_cam, taught if c.mode == "hybrid" else None)


def validate(scenario: Scenario, model: ArmModel) -> None:
    """Joint vectors within limits (errors name the field)."""
    try:
        model.check_joint_vector(scenario.target_q, "target.q")
        for i, pose in enumerate(scenario.initial):
            model.check_joint_vector(pose.q, f"initial[{i}].q ({pose.name})")
    except ValueError as exc:
        raise ScenarioError(str(exc)) from exc


def place_feature(sim: Simulator, scenario: Scenario, q: ArrayLike) -> SE3:
    """Put the arm at rest at ``q`` and the feature where the scenario says, seen from there.

    Returns ``T_base_feature``.

    Raises:
        ScenarioError: if the whole plate is not in view from ``q``.
    """
    sim.reset(np.asarray(q, dtype=np.float64))
    T_cam = sim.camera_pose()
    T_feature = scenario.scene.feature_pose_for(T_cam)
    whole, frac = feature_in_view(T_cam, T_feature, scenario.scene, scenario.camera.intrinsics)
    if not whole and scenario.scene.from_depth is not None:
        raise ScenarioError(
            f"scene.from_depth: only {100 * frac:.0f} % of the recorded scene is in view at the "
            "target pose; set target.q to the recording's joint angles (its q_vals)"
        )
    if not whole:
        raise ScenarioError(
            "scene.feature_pose: the feature is not (wholly) in view of the camera at the "
            "target pose; place it in front of the target camera (or omit feature_pose)"
        )
    sim.set_feature_pose(T_feature)
    return T_feature


def teach(sim: Simulator, scenario: Scenario, model: ArmModel) -> Teaching:
    """Move to the target, place the feature, record the target depth map.

    Raises:
        ScenarioError: if the whole plate is not in view at the target.
    """
    q = np.asarray(scenario.target_q)
    T_feature = place_feature(sim, scenario, q)
    depth = sim.render_depth()
    T_target = forward_kinematics(model, model.create_data(), q)
    return Teaching(T_target, T_feature, depth)


def sensor_noise(scenario: Scenario) -> Callable[[FloatArray], FloatArray] | None:
    """RealSense-like depth noise for the simulated camera, or None (the default)."""
    sigma, dropout = scenario.noise
    if sigma == 0 and dropout == 0:
        return None
    from geoservo.sim.noise import add_sensor_noise

    rng = np.random.default_rng(scenario.seed)

    def noise(depth: FloatArray) -> FloatArray:
        return add_sensor_noise(depth, rng, sigma_at_1m=sigma, dropout=dropout)

    return noise


def run_experiment(
    scenario: Scenario,
    on_frame: Callable[[str, int, RunLog], None] | None = None,
) -> ExperimentResult:
    """Run every initial pose of ``scenario`` in simulation."""
    model = ArmModel.build(scenario.model)
    validate(scenario, model)
    sim = Simulator(scenario.plant, scenario.camera, scenario.scene)
    try:
        teaching = teach(sim, scenario, model)
        T_feature_now = scenario.scene.feature_offset @ teaching.T_base_feature
        sim.set_feature_pose(T_feature_now)
        law = build_law(scenario, model)
        settings = loop_settings(scenario)
        noise = sensor_noise(scenario)
        taught_view, truth = sim_teaching_view(sim, scenario, teaching)
        runs = []
        for pose in scenario.initial:
            sim.reset(np.asarray(pose.q))
            _, frac = feature_in_view(
                sim.camera_pose(), T_feature_now, scenario.scene, scenario.camera.intrinsics
            )
            if frac == 0.0:
                log.warning("%s: the feature is not in view at the initial pose", pose.name)
            arm, camera, pacer = SimArm(sim), SimCamera(sim, noise=noise), SimPacer(sim)
            image_term = build_image_term(scenario, teaching.depth, teaching.T_base_flange)
            frame_law = build_classical(scenario, taught_view, truth)
            with arm:
                cb = None
                if on_frame is not None:

                    def cb(k: int, run: RunLog, _n: str = pose.name) -> None:
                        on_frame(_n, k, run)

                runs.append(
                    run_servo(
                        pose.name,
                        arm,
                        camera,
                        pacer,
                        model,
                        teaching.T_base_flange,
                        law,
                        settings,
                        on_frame=cb,
                        image_term=image_term,
                        frame_law=frame_law,
                    )
                )
        return ExperimentResult(scenario, teaching, runs)
    finally:
        sim.close()
