"""The paper's experiment in simulation: teach the target, servo from every initial pose.

``run_experiment(scenario)`` is :mod:`geoservo.pipeline` with the simulated world: the
controller's (independent) pinocchio model and law (:func:`~geoservo.pipeline.build_controller`),
the MuJoCo world with the target taught at the scenario's target joint angles and the
feature then moved by its ``feature_offset`` (:class:`~geoservo.pipeline.SimulatedDevices`),
and Algorithm 1 from each initial pose (:func:`~geoservo.pipeline.servo_runs`).
``geoservo run`` calls it; ``geoservo servo --arm sim`` runs the same pipeline from a
target file.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from geoservo.hardware.safety import SafetyConfig
from geoservo.pipeline import (
    RunObserver,
    RunOutcome,
    SimulatedDevices,
    Start,
    Teaching,
    build_controller,
    build_law,
    loop_settings,
    place_feature,
    servo_runs,
    teach_in_simulator,
    trajectories,
)
from geoservo.scenario import Scenario
from geoservo.servo import RunLog

log = logging.getLogger(__name__)

#: The teaching in the simulator (the name earlier releases had).
teach = teach_in_simulator


@dataclass
class ExperimentResult:
    """The runs of one scenario.

    Attributes:
        scenario: what was run.
        teaching: the taught target.
        outcomes: one per run made (a failed run ends the experiment early).
    """

    scenario: Scenario
    teaching: Teaching
    outcomes: list[RunOutcome]

    @property
    def runs(self) -> list[RunLog]:
        """The trajectories of the runs that processed at least one frame."""
        return [o.run for o in self.outcomes if o.run is not None and o.run.rows]

    @property
    def error(self) -> BaseException | None:
        """The failure that ended the experiment, if any."""
        return next((o.error for o in self.outcomes if o.error is not None), None)

    def trajectories(self) -> dict[str, np.ndarray]:
        """All arrays in the trajectories.npz layout (plus ``target_depth``)."""
        return trajectories(self.teaching, self.runs)


def run_experiment(
    scenario: Scenario,
    on_frame: Callable[[str, int, RunLog], None] | None = None,
    *,
    safety: SafetyConfig | None = None,
    raise_errors: bool = True,
    observer: RunObserver | None = None,
) -> ExperimentResult:
    """Run every initial pose of ``scenario`` in simulation.

    Args:
        scenario: the scenario.
        on_frame: called on every camera frame with ``(pose name, k, run)``.
        safety: the safety layer around the simulated arm (default the scenario's
            ``[safety]``; ``None`` there: unguarded, as the paper ran).
        raise_errors: re-raise the failure that ended a run (hardware, safety); ``False``
            keeps it in the result (:attr:`ExperimentResult.error`) with the partial runs.
        observer: watches the runs off the control path (a Rerun recording).

    Raises:
        ScenarioError: invalid joint vectors, a feature out of view at the target.
    """
    controller = build_controller(scenario)
    devices = SimulatedDevices(scenario, controller.model, np.asarray(scenario.target_q))
    try:
        starts = [Start(p.name, np.asarray(p.q, dtype=np.float64)) for p in scenario.initial]
        outcomes = servo_runs(
            controller,
            devices.teaching,
            devices,
            starts,
            safety=safety if safety is not None else scenario.safety,
            on_frame=on_frame,
            observer=observer,
        )
    finally:
        devices.close()
    result = ExperimentResult(scenario, devices.teaching, outcomes)
    if raise_errors and result.error is not None:
        raise result.error
    if raise_errors and any(o.interrupted for o in outcomes):
        raise KeyboardInterrupt
    return result


__all__ = [
    "ExperimentResult",
    "build_law",
    "loop_settings",
    "place_feature",
    "run_experiment",
    "teach",
]
