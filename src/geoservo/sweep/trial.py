"""Run one trial with one controller through the one pipeline, and score it.

A worker process keeps one simulator (plant, renderer: one EGL context per process) per
plant and scene it has met (:class:`WorldCache`) and reuses it trial after trial.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Any

import numpy as np

from geoservo.lie import SE3
from geoservo.metrics import rotation_angle
from geoservo.pipeline import SimulatedDevices, Start, build_controller, servo_runs
from geoservo.scenario import InitialPose, Scenario, with_overrides
from geoservo.sim.noise import SensorNoise
from geoservo.sweep.config import SweepConfig
from geoservo.sweep.sampling import Trial

if TYPE_CHECKING:
    from geoservo.servo import RunLog
    from geoservo.sim.simulator import Simulator

log = logging.getLogger(__name__)


def trial_scenario(config: SweepConfig, trial: Trial, controller: str) -> Scenario:
    """The base scenario with ``trial``'s perturbations, run by ``controller``."""
    base = with_overrides(config.base, mode=controller)
    return replace(
        base,
        name=f"{config.name}-{trial.index:05d}-{controller}",
        seed=trial.noise_seed,
        initial=(InitialPose(f"trial{trial.index}", trial.start_q),),
        noise=SensorNoise(trial.noise_sigma_at_1m, trial.dropout),
        model=replace(base.model, mass_scale=trial.mass_scale),
        camera=replace(base.camera, hand_eye_error=trial.E_hand_eye, latency_ms=trial.latency_ms),
        scene=replace(base.scene, feature_offset=trial.T_feature_offset @ base.scene.feature_offset),
    )


@dataclass
class WorldCache:
    """Simulators of this process, keyed by plant and scene (the feature's offset and the
    camera's calibration error and latency change per trial without a rebuild)."""

    sims: dict[Any, Simulator] = field(default_factory=dict)

    def get(self, scenario: Scenario) -> Simulator:
        from geoservo.sim.simulator import Simulator

        camera = replace(scenario.camera, hand_eye_error=SE3.identity(), latency_ms=0.0)
        scene = replace(scenario.scene, feature_offset=SE3.identity())
        key = repr((scenario.plant, camera.intrinsics, camera.T_flange_cam.matrix.tobytes(), scene))
        if key not in self.sims:
            self.sims[key] = Simulator(scenario.plant, camera, scene)
        return self.sims[key]

    def close(self) -> None:
        for sim in self.sims.values():
            sim.close()
        self.sims.clear()


def _time_within(run: RunLog, T_true: SE3, pos: float, rot_deg: float) -> tuple[float, float, float]:
    """Final position (m) and rotation (deg) errors to ``T_true``, and the first time from which
    the run stayed within ``pos`` / ``rot_deg`` of it (NaN if it never settled)."""
    poses = np.asarray(run.rows["T_base_flange"])
    t = np.asarray(run.rows["t"], dtype=np.float64)
    p = np.linalg.norm(poses[:, :3, 3] - T_true.translation, axis=1)
    r = np.degrees([rotation_angle(T[:3, :3], T_true.rotation) for T in poses])
    inside = (p < pos) & (r < rot_deg)
    settled = math.nan
    if inside[-1]:
        outside = np.nonzero(~inside)[0]
        settled = float(t[outside[-1] + 1] if outside.size else t[0])
    return float(p[-1]), float(r[-1]), settled


def run_trial(config: SweepConfig, trial: Trial, controller: str, cache: WorldCache) -> dict[str, Any]:
    """One row of the trial table: the trial's factors, the controller and its result.

    Never raises for a run that fails: the failure is the row's ``failure`` (a bad scenario,
    a safety stop, a simulator error), and ``converged`` is false.
    """
    row: dict[str, Any] = {"trial": trial.index, "controller": controller, **trial.factors()}
    wall0 = time.perf_counter()
    try:
        scenario = trial_scenario(config, trial, controller)
        ctrl = build_controller(scenario)
        devices = SimulatedDevices(
            scenario, ctrl.model, np.asarray(scenario.target_q), sim=cache.get(scenario)
        )
        start = Start(scenario.initial[0].name, np.asarray(trial.start_q))
        (outcome,) = servo_runs(ctrl, devices.teaching, devices, [start], safety=scenario.safety)
        devices.close()
    except Exception as exc:  # a failing trial is a result, not a crash of the sweep
        log.warning("trial %d, %s: %s", trial.index, controller, exc)
        return {**row, **_failed(f"{type(exc).__name__}: {exc}")}
    run = outcome.run
    if run is None or not run.rows:
        return {**row, **_failed(f"no frame: {outcome.error}")}
    T_true = trial.T_feature_offset @ devices.teaching.T_base_flange
    pos, rot, settled = _time_within(run, T_true, config.success_position, config.success_rotation_deg)
    success = outcome.error is None and pos < config.success_position and rot < config.success_rotation_deg
    failure = ""
    if outcome.error is not None:
        failure = f"{type(outcome.error).__name__}: {outcome.error}"
    elif not success:
        first = float(np.linalg.norm(np.asarray(run.rows["T_base_flange"][0])[:3, 3] - T_true.translation))
        failure = (
            "diverged" if pos > 1.5 * first else ("stalled" if run.converged else "not converged in max_time")
        )
    compute = np.asarray(run.rows.get("compute_ms", [np.nan]), dtype=np.float64)
    return {
        **row,
        "converged": bool(success),
        "final_position_error_m": pos,
        "final_rotation_error_deg": rot,
        "time_to_converge_s": settled,
        "run_time_s": float(run.rows["t"][-1]),
        "compute_ms_median": float(np.median(compute)),
        "saturated_steps": int(run.saturated_steps),
        "failure": failure,
        "wall_s": time.perf_counter() - wall0,
    }


def _failed(reason: str) -> dict[str, Any]:
    return {
        "converged": False,
        "final_position_error_m": math.nan,
        "final_rotation_error_deg": math.nan,
        "time_to_converge_s": math.nan,
        "run_time_s": math.nan,
        "compute_ms_median": math.nan,
        "saturated_steps": 0,
        "failure": " ".join(reason.split()),
        "wall_s": math.nan,
    }


__all__ = ["WorldCache", "run_trial", "trial_scenario"]
