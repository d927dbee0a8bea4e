"""Honest timing (issue 7, item 5): each camera frame's loop time split into read and compute.

No timed asserts: the arrays exist, have one entry per camera frame, are positive where a
frame was processed, and add up to the loop time; the OT solve is part of the compute.
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from geoservo.cli import main
from geoservo.experiment import run_experiment
from geoservo.scenario import load_scenario
from geoservo.servo import RunLog

REPO = Path(__file__).resolve().parents[1]


def _check_parts(run: RunLog, image: bool) -> None:
    a = run.arrays()
    n = len(a[f"{run.name}_t"])
    assert n == run.steps > 3
    read, compute, loop = (a[f"{run.name}_{k}"] for k in ("read_ms", "compute_ms", "loop_ms"))
    for arr in (read, compute, loop):
        assert arr.shape == (n,) and np.all(np.isfinite(arr))
    assert np.all(read > 0) and np.all(compute > 0)  # every row is a processed camera frame
    assert np.all(read + compute <= loop + 1e-6)
    assert np.all(read + compute >= loop - 1e-6)  # nothing else is inside the loop time
    if image:
        ot = a[f"{run.name}_ot_ms"]
        assert np.all(ot <= compute + 1e-6)  # the OT solve is part of the compute
        assert np.any(ot > 0)


@pytest.mark.slow
def test_read_and_compute_on_the_paper_scene() -> None:
    s = load_scenario().with_initial(["pose4"])
    s = replace(
        s,
        controller=replace(s.controller, mode="hybrid"),
        run=replace(s.run, max_time=0.3, snapshot_steps=(0,)),
    )
    result = run_experiment(s)
    _check_parts(result.runs[0], image=True)


@pytest.mark.slow
def test_summary_gives_the_medians_on_the_twin(
    reference_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    text = (REPO / "examples" / "twin_square_hole.toml").read_text()
    text = text.replace(
        'from_depth = "../../shared/reference/target_square_hole.npz"',
        f'from_depth = "{reference_dir / "target_square_hole.npz"}"',
    )
    f = tmp_path / "twin.toml"
    f.write_text(text + "\n[run]\nmax_time = 0.3\nsnapshot_steps = [0]\n")
    out = tmp_path / "out"
    main(["run", "--scenario", str(f), "--out", str(out), "--pose", "pose4", "-q", "--no-figures"])
    capsys.readouterr()
    summary = json.loads((out / "summary.json").read_text())["runs"][0]
    with np.load(out / "trajectories.npz") as traj:
        read, compute, loop = (traj[f"pose4_{k}"] for k in ("read_ms", "compute_ms", "loop_ms"))
    assert summary["read_ms_median"] == pytest.approx(float(np.median(read)))
    assert summary["compute_ms_median"] == pytest.approx(float(np.median(compute)))
    assert np.all(read > 0) and np.all(compute > 0)
    assert np.all(read + compute <= loop + 1e-6)


def test_bench_twin_row_is_skipped_without_the_reference(monkeypatch: pytest.MonkeyPatch) -> None:
    from geoservo import bench

    monkeypatch.setattr(bench, "reference_frame", lambda: None)
    row = bench._twin_row(load_scenario(), None, None, 10)
    assert "skipped" in row and "median_ms" not in row
    line = bench.format_bench([row]).splitlines()[-1]
    assert "twin" in line and "skipped: reference data not found" in line


@pytest.mark.slow
def test_bench_twin_row_measures_the_compute(reference_dir: Path) -> None:
    from geoservo import bench
    from geoservo.control.servo_law import ServoLaw
    from geoservo.robot.model import ArmModel

    assert bench.reference_frame() is not None
    model = ArmModel.build()
    row = bench._twin_row(load_scenario(), model, ServoLaw(effort_limits=model.effort_limits), 10)
    assert "skipped" not in row
    assert np.isfinite(row["median_ms"]) and row["median_ms"] > 0
