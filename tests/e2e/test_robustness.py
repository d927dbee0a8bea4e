"""The torque drive under model error (issue 13): real MuJoCo plant, the controller's model off it.

What runs (chosen to check each property once, on the smallest set of runs; the
full matrix, all cases x four poses x both modes, is measured in the README):

* ``pose`` mode, all four paper poses, four plant/model mismatches; the armature
  errors ride with the mass errors (both at once, the stricter check):
  ``mass_scale 0.8`` + armature -20 % + RealSense-like noise (the issue's case),
  ``mass_scale 1.2`` + armature +20 %, a 0.3 kg payload 5 cm off the flange axis,
  and joint friction in the plant only, Coulomb (``frictionloss`` 0.3 N m on
  joints 1-3, 0.1 N m on 4-6) with viscous 0.5 N m s/rad: the case where the arm
  sticks and the at-rest integrator matters. Pose mode does not look at the depth
  image, so these runs render a 160x120 camera (same field of view).
* ``hybrid`` mode (full 640x480 camera and the OT term): the issue's case from all
  four poses (from the sagged pose the feature left the region of interest before
  the integral action), and one or two poses of each other case (the slowest ones
  in pose mode, measured).
* The integral action off, the issue's case, pose1: it still sags (the failure).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from geoservo.control.integral import IntegralSettings
from geoservo.experiment import ExperimentResult, run_experiment
from geoservo.robot.model import DEFAULT_ARMATURE, ArmParameters
from geoservo.scenario import Scenario, load_scenario
from geoservo.sim import PlantSettings
from geoservo.sim.scene import CameraMount

pytestmark = pytest.mark.slow

ARMATURE = np.array(DEFAULT_ARMATURE)
ISSUE = load_scenario("model_error")  # shipped: mass_scale 0.8, armature -20 %, noise
CASES: dict[str, dict] = {
    "mass0.8_armature-20_noise": {"model": ISSUE.model, "noise": ISSUE.noise},
    "mass1.2_armature+20": {"model": ArmParameters(mass_scale=1.2, armature=tuple(1.2 * ARMATURE))},
    "payload0.3kg_5cm": {"plant": PlantSettings(payload_mass=0.3, payload_com=(0.05, 0.0, 0.03))},
    "joint_friction": {
        "plant": PlantSettings(joint_damping=(0.5,) * 6, frictionloss=(0.3, 0.3, 0.3, 0.1, 0.1, 0.1))
    },
}
HYBRID = {  # case -> poses
    "mass0.8_armature-20_noise": ["pose1", "pose2", "pose3", "pose4"],
    "mass1.2_armature+20": ["pose4"],
    "payload0.3kg_5cm": ["pose1"],
    "joint_friction": ["pose2", "pose3"],
}


def _scenario(
    case: str, mode: str, poses: list[str], small_camera: bool, max_time: float = 30.0, **controller: object
) -> Scenario:
    s = load_scenario()
    spec = CASES[case]
    s = replace(
        s,
        model=spec.get("model", s.model),
        plant=spec.get("plant", s.plant),
        noise=spec.get("noise", s.noise),
        controller=replace(s.controller, mode=mode, **controller),  # type: ignore[arg-type]
        run=replace(s.run, snapshot_steps=(0,), max_time=max_time),
    ).with_initial(poses)
    if small_camera:
        intr = s.camera.intrinsics.resized(160, 120)
        s = replace(s, camera=CameraMount(intrinsics=intr, T_flange_cam=s.camera.T_flange_cam))
    return s


def _final_errors(result: ExperimentResult) -> list[tuple[str, bool, float, float]]:
    return [
        (r.name, r.converged, 1e3 * r.last("position_error"), float(np.degrees(r.last("rotation_error"))))
        for r in result.runs
    ]


@pytest.fixture(scope="module", params=list(CASES))
def pose_mode_case(request: pytest.FixtureRequest) -> tuple[str, ExperimentResult]:
    case = str(request.param)
    return case, run_experiment(_scenario(case, "pose", ["pose1", "pose2", "pose3", "pose4"], True))


def test_pose_mode_converges_from_all_four_poses_under_model_error(
    pose_mode_case: tuple[str, ExperimentResult],
) -> None:
    case, result = pose_mode_case
    assert [r.name for r in result.runs] == ["pose1", "pose2", "pose3", "pose4"]
    for name, _converged, mm, deg in _final_errors(result):
        assert mm < 1.0 and deg < 0.1, (case, name, mm, deg)
    limit = IntegralSettings().limit_force + IntegralSettings().rest_limit_force
    for run in result.runs:  # the integrators carry the model error at the end, within their limits
        u_I = np.asarray(run.rows["u_I"][-1])
        assert np.all(np.isfinite(u_I)) and np.linalg.norm(u_I[:3]) <= limit + 1.0


@pytest.mark.parametrize("case", list(HYBRID))
def test_hybrid_mode_converges_under_model_error(case: str) -> None:
    result = run_experiment(_scenario(case, "hybrid", HYBRID[case], False))
    assert [r.name for r in result.runs] == HYBRID[case]
    for name, _converged, mm, deg in _final_errors(result):
        assert mm < 1.0 and deg < 0.1, (case, name, mm, deg)


def test_without_the_integral_action_the_torque_drive_sags() -> None:
    off = IntegralSettings(Ki=np.zeros(6))
    scenario = _scenario("mass0.8_armature-20_noise", "pose", ["pose1"], True, 5.0, integral=off)
    result = run_experiment(scenario)
    (name, converged, mm, _deg) = _final_errors(result)[0]
    assert not converged and mm > 100.0, (name, mm)
