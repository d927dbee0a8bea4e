"""A scenario's runs in simulation with a Rerun recording (the test and the overhead benchmark).

The same steps as :func:`geoservo.experiment.run_experiment` (teach, displace the
feature, :func:`geoservo.servo.run_servo` from each initial pose, the law and image term
from :func:`~geoservo.experiment.build_law` / :func:`~geoservo.experiment.build_image_term`),
with the recorder's camera tap and image-term watch wired in. ``path=None`` runs the
same loop without a recorder (the benchmark's baseline).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from geoservo.experiment import (
    ExperimentResult,
    build_image_term,
    build_law,
    loop_settings,
    sensor_noise,
    teach,
    validate,
)
from geoservo.recording.rerun_recorder import RerunRecorder
from geoservo.robot.model import ArmModel
from geoservo.scenario import Scenario
from geoservo.servo import run_servo
from geoservo.sim.simulator import SimArm, SimCamera, SimPacer, Simulator


def run_recorded(
    scenario: Scenario, path: str | Path | None, **recorder_kwargs: object
) -> tuple[ExperimentResult, RerunRecorder | None]:
    """Run every initial pose of ``scenario``; record to ``path`` (``.rrd``) unless None.

    Returns the result and the (closed) recorder, None without ``path``.
    """
    model = ArmModel.build(scenario.model)
    validate(scenario, model)
    sim = Simulator(scenario.plant, scenario.camera, scenario.scene)
    recorder: RerunRecorder | None = None
    try:
        teaching = teach(sim, scenario, model)
        sim.set_feature_pose(scenario.scene.feature_offset @ teaching.T_base_feature)
        if path is not None:
            recorder = RerunRecorder(
                path,
                model,
                scenario.camera.intrinsics,
                scenario.camera.T_flange_cam,
                taught=teaching.T_base_flange,
                target_depth=teaching.depth,
                **recorder_kwargs,  # type: ignore[arg-type]
            )
        law = build_law(scenario, model)
        settings = loop_settings(scenario)
        noise = sensor_noise(scenario)
        runs = []
        for pose in scenario.initial:
            sim.reset(np.asarray(pose.q))
            arm, pacer = SimArm(sim), SimPacer(sim)
            camera = SimCamera(sim, noise=noise)
            image_term = build_image_term(scenario, teaching.depth, teaching.T_base_flange)
            on_frame = None
            if recorder is not None:
                camera = recorder.tap(camera)  # type: ignore[assignment]
                recorder.watch(image_term)
                on_frame = recorder.on_frame
            with arm:
                run = run_servo(
                    pose.name, arm, camera, pacer, model, teaching.T_base_flange, law, settings,
                    on_frame=on_frame, image_term=image_term,
                )  # fmt: skip
                runs.append(run)
        return ExperimentResult(scenario, teaching, runs), recorder
    finally:
        if recorder is not None:
            recorder.close()
        sim.close()
