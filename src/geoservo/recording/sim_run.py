"""A scenario's runs in simulation with a Rerun recording (the tests and the overhead example).

:func:`geoservo.experiment.run_experiment` with a :class:`~geoservo.recording.rerun_recorder.RerunRecorder`
as the pipeline's observer: what ``geoservo run --rerun FILE`` does.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from geoservo.experiment import ExperimentResult, run_experiment
from geoservo.recording.rerun_recorder import RerunRecorder, recorder_for
from geoservo.scenario import Scenario
from geoservo.servo import RunLog


def run_recorded(
    scenario: Scenario, path: str | Path | None, **recorder_kwargs: Any
) -> tuple[ExperimentResult, RerunRecorder | None]:
    """Run every initial pose of ``scenario``; record to ``path`` (``.rrd``) unless None.

    Returns the result and the (closed) recorder, None without ``path``.
    """
    if path is None:
        return run_experiment(scenario), None
    recorder = recorder_for(path, scenario, **recorder_kwargs)

    def on_frame(name: str, k: int, run: RunLog) -> None:
        recorder.on_frame(k, run)

    try:
        result = run_experiment(scenario, on_frame=on_frame, observer=recorder)
    finally:
        recorder.close()
    return result, recorder


__all__ = ["run_recorded"]
