"""The examples in examples/ run and print what they say (each one, as a newcomer would)."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


@pytest.mark.slow
def test_real_frame_contraction_prints_the_table(reference_dir: Path) -> None:
    out = subprocess.run(
        [sys.executable, str(EXAMPLES / "real_frame_contraction.py"), "--reference", str(reference_dir),
         "--motions", "x+2 ry+1", "z-2 rz-3"],
        capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr
    rows = [line for line in out.stdout.splitlines() if line.startswith("| x+2") or line.startswith("| z-2")]
    assert len(rows) == 2
    for row in rows:
        t, r = (float(v) for v in row.split("|")[2].split("/"))
        assert t >= 70.0 and r >= 50.0, row


def test_real_frame_contraction_says_where_the_data_is_missing(tmp_path: Path) -> None:
    out = subprocess.run(
        [sys.executable, str(EXAMPLES / "real_frame_contraction.py"), "--reference", str(tmp_path)],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert out.returncode != 0
    assert "no reference frame" in out.stderr and out.stderr.count("\n") == 1


def _run(script: str, *args: str, timeout: float = 300) -> str:
    out = subprocess.run(
        [sys.executable, str(EXAMPLES / script), *args], capture_output=True, text=True, timeout=timeout
    )
    assert out.returncode == 0, out.stderr
    return out.stdout


def _value(stdout: str, label: str) -> str:
    """The text after ``label:`` on the line that starts with it."""
    lines = [line for line in stdout.splitlines() if line.startswith(label + ":")]
    assert len(lines) == 1, (label, stdout)
    return lines[0].split(":", 1)[1].strip()


@pytest.mark.slow
def test_pose_law_example_reaches_the_taught_pose() -> None:
    stdout = _run("pose_law_on_the_simulator.py", "--pose", "pose1", "--max-time", "8")
    assert _value(stdout, "converged").startswith("yes")
    assert float(_value(stdout, "final position error (mm)")) < 0.5  # the run's tolerance
    assert float(_value(stdout, "final rotation error (deg)")) < 0.05
    assert float(_value(stdout, "final geodesic d")) < 0.2


def test_one_ot_solve_example_recovers_the_known_motion_and_plots(
    reference_dir: Path, tmp_path: Path
) -> None:
    png = tmp_path / "sub" / "ot.png"
    stdout = _run("one_ot_solve.py", "--out", str(png), "--reference", str(reference_dir))
    t, r = re.fullmatch(
        r"translation ([\d.]+) %, rotation ([\d.]+) %", _value(stdout, "removed by F^-1")
    ).groups()
    assert float(t) >= 70.0 and float(r) >= 50.0  # the README's one-solve contraction bound
    tx = float(_value(stdout, "F translation (mm)").strip("[]").split()[0])
    assert 14.0 < tx < 26.0  # the camera moved 20 mm along x
    with Image.open(png) as img:
        img.verify()
        assert img.format == "PNG" and img.size[0] > 400 and img.size[1] > 200


def test_one_ot_solve_example_takes_two_files(reference_dir: Path, tmp_path: Path) -> None:
    target = reference_dir / "target_square_hole.npz"
    stdout = _run("one_ot_solve.py", str(target), str(target), "--out", str(tmp_path / "same.png"))
    tx, ty, tz = (float(v) for v in _value(stdout, "F translation (mm)").strip("[]").split())
    assert max(abs(tx), abs(ty), abs(tz)) < 1.0  # a frame against itself: F is the identity (bias removed)
    assert "removed by F^-1" not in stdout
    assert (tmp_path / "same.png").stat().st_size > 0


@pytest.mark.slow
def test_image_term_example_follows_the_moved_feature() -> None:
    stdout = _run("image_term_in_the_loop.py", "--max-time", "8")
    assert _value(stdout, "mode").startswith("hybrid") and "converged: yes" in stdout
    mm, deg = re.fullmatch(
        r"([\d.]+) mm, ([\d.]+) deg", _value(stdout, "final error to the moved feature")
    ).groups()
    assert float(mm) < 2.0 and float(deg) < 0.5  # the bounds of tests/e2e/test_image_modes.py
    mm0, _ = re.fullmatch(
        r"([\d.]+) mm, ([\d.]+) deg", _value(stdout, "final error to the taught pose")
    ).groups()
    assert float(mm0) > 30.0  # it left the stale taught pose (the feature moved 3.7 cm)


@pytest.mark.slow
def test_custom_scenario_example_writes_the_results(tmp_path: Path) -> None:
    stdout = _run("custom_scenario.py", "--out", str(tmp_path))
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["scenario"] == "custom" and summary["drive"] == "torque"
    (run,) = summary["runs"]
    assert run["name"] == "pose2" and run["converged"]
    assert run["final_position_error_m"] < 5e-4 and run["time_s"] <= 10.0
    with np.load(tmp_path / "trajectories.npz") as traj:
        assert traj["target_depth"].shape == (240, 320)  # the custom 320x240 camera (H, W)
        assert traj["pose2_q"].shape == (run["steps"], 6)
        assert traj["pose2_depth"].shape[1:] == (240, 320)
    assert f"{1e3 * run['final_position_error_m']:.3f}" in stdout  # the printed table is the summary's


@pytest.mark.slow
def test_baselines_table_prints_a_row_per_mode_and_pose() -> None:
    out = subprocess.run(
        [sys.executable, str(EXAMPLES / "baselines_table.py"), "--modes", "pbvs", "ibvs", "--pose", "pose4",
         "--max-time", "1.0"],
        capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr
    rows = [line.split("|") for line in out.stdout.splitlines() if line.startswith(("| pbvs", "| ibvs"))]
    assert [(r[1].strip(), r[2].strip()) for r in rows] == [("pbvs", "pose4"), ("ibvs", "pose4")]
    for r in rows:
        assert r[3].strip() == "NO" and float(r[4]) == pytest.approx(1.0, abs=0.05)  # 1 s: not there yet
        assert float(r[5]) < 249.0  # moved towards the target from 249 mm


@pytest.mark.slow
def test_robustness_matrix_converges_under_an_unknown_payload() -> None:
    out = subprocess.run(
        [sys.executable, str(EXAMPLES / "robustness_matrix.py"), "payload", "pose", "--poses", "pose1",
         "--max-time", "10"],
        capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr
    (line,) = out.stdout.strip().splitlines()
    m = re.search(r"stop rule (met|not met) .* final ([0-9.]+) mm ([0-9.]+) deg", line)
    assert m is not None, line
    assert m.group(1) == "met" and float(m.group(2)) < 1.0 and float(m.group(3)) < 0.1, line
