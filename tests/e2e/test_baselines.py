"""The classical baselines end to end (issue 11 item 1): the paper scenario in the velocity
drive, the real simulator, renderer and servo loop; each checked against its law's property.

Measured (README, examples/baselines_table.py): PBVS converges from all four paper poses;
IBVS on the detected corners from poses 1, 3 and 4 (pose 2 starts with three hole corners
below the image), to the corners' pixel precision; IBVS on the simulator's exact corners
from all four; dense depth only near the target (from the paper's poses it falls into a
local minimum of the depth residual).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from geoservo.control.classical import ClassicalSettings
from geoservo.experiment import ExperimentResult, run_experiment
from geoservo.scenario import InitialPose, Scenario, load_scenario

pytestmark = pytest.mark.slow


def _scenario(mode: str, max_time: float = 30.0, **classical: object) -> Scenario:
    s = load_scenario("paper")
    c = replace(s.controller, mode=mode, drive="velocity", classical=ClassicalSettings(**classical))
    return replace(s, controller=c, run=replace(s.run, max_time=max_time, snapshot_steps=(0,)))


@pytest.fixture(scope="module")
def pbvs() -> ExperimentResult:
    return run_experiment(_scenario("pbvs"))


def test_pbvs_converges_from_the_four_paper_poses(pbvs: ExperimentResult) -> None:
    s = pbvs.scenario.run
    for run in pbvs.runs:
        assert run.converged, run.name
        assert run.last("position_error") < s.tol_position
        assert np.degrees(run.last("rotation_error")) < s.tol_rotation_deg
        assert np.all(np.isnan(np.asarray(run.rows["H_d"])))  # no energy in a kinematic law
        assert np.all(np.asarray(run.rows["u"]) == 0)


def test_pbvs_error_decays_at_lambda_once_unsaturated(pbvs: ExperimentResult) -> None:
    """Kinematic limit: when no speed limit scales the twist, |e| = |(R^T (t - t*), theta u)|
    falls as exp(-lambda t); the slope of log |e| over the unsaturated rows is -lambda."""
    gain = pbvs.scenario.controller.classical.gain
    for run in pbvs.runs:
        t = np.asarray(run.rows["t"])
        e = np.asarray(run.rows["classical_error"])
        free = np.asarray(run.rows["classical_saturated"]) == 0
        first = int(np.argmax(free & (np.cumsum(~free[::-1])[::-1] == 0)))  # from the last saturated row on
        sel = np.arange(len(t)) >= first + 3
        sel &= e > 1e-3
        assert sel.sum() > 30, run.name
        slope = np.polyfit(t[sel], np.log(e[sel]), 1)[0]
        assert -slope == pytest.approx(gain, rel=0.1), (run.name, slope)
        assert np.all(np.diff(e[sel]) < 0)


@pytest.fixture(scope="module")
def ibvs_detected() -> ExperimentResult:
    s = _scenario("ibvs", max_time=20.0, corners="detected")  # below a pixel by 7-12 s
    return run_experiment(s.with_initial(["pose1", "pose3", "pose4"]))


def test_ibvs_on_detected_corners_reaches_the_target_to_pixel_precision(
    ibvs_detected: ExperimentResult,
) -> None:
    """The corner error falls from 100+ px to below a pixel; the pose then sits within what
    four pixel-quantised corners resolve (measured 3.5, 9.1, 5.2 mm and 0.50, 1.57, 0.89 deg:
    the hole spans 100 px at the target, and a translation along x with a rotation about y
    moves its corners by the same pixels to first order, so ~1 cm and ~1.5 deg along that
    combination leave the detected corners on the same pixels)."""
    runs = {r.name: r for r in ibvs_detected.runs}
    for name in ("pose1", "pose3", "pose4"):
        run = runs[name]
        e = np.asarray(run.rows["classical_error"])
        assert np.asarray(run.rows["classical_features"]).min() == 4, name
        assert e[0] > 50 and e[-1] < 1.0, (name, e[0], e[-1])
        assert run.last("position_error") < 1.5e-2, name
        assert np.degrees(run.last("rotation_error")) < 2.0, name


def test_ibvs_does_not_move_without_the_corners() -> None:
    """pose2: three hole corners below the image, the hole not found: no features, a zero twist."""
    result = run_experiment(_scenario("ibvs", max_time=1.0, corners="detected").with_initial(["pose2"]))
    run = result.runs[0]
    assert not run.converged
    assert np.asarray(run.rows["classical_features"]).max() == 0
    assert np.all(np.asarray(run.rows["classical_error"]) != np.asarray(run.rows["classical_error"]))  # NaN
    assert run.last("position_error") == pytest.approx(run.rows["position_error"][0], abs=1e-4)


@pytest.fixture(scope="module")
def ibvs_truth() -> ExperimentResult:
    return run_experiment(_scenario("ibvs", corners="truth"))


def test_ibvs_on_exact_corners_converges_and_the_point_error_falls(ibvs_truth: ExperimentResult) -> None:
    for run in ibvs_truth.runs:
        assert run.converged, run.name
        e = np.asarray(run.rows["classical_error"])
        assert e[-1] < 1e-2 * e[0], run.name
        assert np.all(np.diff(e) < 0), run.name  # every frame (measured: strictly, all four poses)


def test_dense_depth_residual_falls_near_the_target() -> None:
    """Dense depth's own regime: a start ~1 cm, ~4 deg from the target. The depth residual and
    the pose error fall by an order of magnitude in 8 s."""
    s = _scenario("dense_depth", max_time=8.0, interaction="mean")
    q = np.asarray(s.target_q) + np.array([0.03, -0.03, 0.03, 0.05, -0.05, 0.05])
    result = run_experiment(replace(s, initial=(InitialPose("near", tuple(q)),)))
    run = result.runs[0]
    e = np.asarray(run.rows["classical_error"])
    pos = np.asarray(run.rows["position_error"])
    rot = np.asarray(run.rows["rotation_error"])
    assert e[0] > 0.05 and e[-1] < 0.1 * e[0]
    assert pos[-1] < 0.2 * pos[0] and rot[-1] < 0.1 * rot[0]
    assert np.asarray(run.rows["classical_features"]).min() > 10_000


def test_pbvs_on_the_image_estimate_follows_the_moved_feature() -> None:
    """pose = "image": c*T_c is the image term's F. The disturbance scenario moves the
    feature 3.7 cm after teaching; from the taught pose PBVS servoes onto the moved feature
    (measured 0.44 mm, 0.027 deg in 4.5 s) and stops on the image's target, not the taught pose."""
    from geoservo.lie import SE3, SO3

    s = load_scenario("disturbance")
    c = replace(s.controller, mode="pbvs", drive="velocity", classical=ClassicalSettings(pose="image"))
    s = replace(
        s,
        initial=(InitialPose("taught", s.target_q),),
        controller=c,
        run=replace(s.run, max_time=15.0, snapshot_steps=(0,)),
    )
    result = run_experiment(s)
    run = result.runs[0]
    assert run.converged
    rel = SE3(np.asarray(run.rows["T_base_flange"][-1])).inverse() @ (
        s.scene.feature_offset @ result.teaching.T_base_flange
    )
    assert np.linalg.norm(rel.translation) < 2e-3
    assert np.degrees(SO3(rel.rotation).angle()) < 0.5
    assert run.last("position_error") > 0.03  # away from the taught pose
    assert run.last("remaining_position") < s.run.tol_position
