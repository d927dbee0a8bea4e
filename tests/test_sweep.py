"""``geoservo sweep``: the sweep file, the seeded draws, determinism across engines, resume."""

from __future__ import annotations

import csv
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from geoservo.cli import main
from geoservo.robot.model import ArmModel, forward_kinematics
from geoservo.sim.scene import feature_in_view
from geoservo.sweep import load_sweep, parse_sweep
from geoservo.sweep.report import MEASURED, wilson_interval
from geoservo.sweep.sampling import draw_trial, draw_trials

SWEEP = """
name = "tiny"
seed = 11
trials = 3
controllers = ["pose", "hybrid"]
[base]
scenario = "paper"
drive = "velocity"
max_time = 0.4
[sample]
initial_offset = { translation = [0.05, 0.15], rotation_deg = [5, 20] }
noise_sigma_at_1m = [0.0, 0.003]
dropout = [0.0, 0.03]
hand_eye_error = { translation = 0.003, rotation_deg = 1.0 }
mass_scale = [0.8, 1.2]
latency_ms = [0, 40]
feature_offset = { translation = [0.0, 0.02], rotation_deg = [0.0, 2.0] }
"""


@pytest.fixture(scope="module")
def sweep_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("sweep") / "tiny.toml"
    path.write_text(SWEEP)
    return path


def _table(out: Path) -> list[dict[str, str]]:
    with open(out / "trials.csv") as fh:
        return [{k: v for k, v in row.items() if k not in MEASURED} for row in csv.DictReader(fh)]


# ----- the file ----------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("change", "field"),
    [
        (("trials = 3", "trials = 0"), "trials"),
        (("trials = 3", "trials = -2"), "trials"),
        (('"hybrid"]', '"hybird"]'), "controllers: unknown controller 'hybird'"),
        (("dropout = [0.0, 0.03]", "dropout = [0.03, 0.0]"), "sample.dropout: empty range"),
        (("mass_scale = [0.8, 1.2]", "mass_scale = [0.8, 1.2]\ncolour = 1"), "sample: unknown key 'colour'"),
        (("[base]", "speed = 1\n[base]"), "sweep: unknown key 'speed'"),
        (('scenario = "paper"', 'scenario = "nope"'), "base.scenario"),
    ],
)
def test_bad_sweep_files_are_one_line_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], change: tuple[str, str], field: str
) -> None:
    bad = tmp_path / "bad.toml"
    assert change[0] in SWEEP
    bad.write_text(SWEEP.replace(*change))
    assert main(["sweep", str(bad), "--out", str(tmp_path / "out"), "-q"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("geoservo: error: ") and field in err[0], err
    assert not (tmp_path / "out").exists()  # nothing written half-way


# ----- the draws ---------------------------------------------------------------------------


def test_draws_are_seeded_per_trial_and_respect_the_ranges(sweep_file: Path) -> None:
    config = load_sweep(sweep_file)
    model = ArmModel.build(config.base.model)
    trials = draw_trials(config, model)
    assert draw_trials(config, model) == trials  # the same seed: the same trials
    # trial 2 does not depend on how many trials there are (nor on who draws it)
    assert draw_trial(config, 2, model) == trials[2]
    other = parse_sweep({**_toml(SWEEP), "seed": 12})
    assert draw_trials(other, model) != trials
    data = model.create_data()
    X = config.base.camera.T_flange_cam
    T_cam_target = forward_kinematics(model, data, config.base.target_q) @ X
    T_feature = config.base.scene.feature_pose_for(T_cam_target)
    for t in trials:
        assert 0.05 <= t.initial_translation <= 0.15 and 5 <= t.initial_rotation_deg <= 20
        assert 0.8 <= t.mass_scale <= 1.2 and 0 <= t.latency_ms <= 40
        assert t.hand_eye_translation <= 0.003 and t.hand_eye_rotation_deg <= 1.0
        # the inverse kinematics reached the drawn camera offset exactly
        T_cam = forward_kinematics(model, data, t.start_q) @ X
        offset = T_cam_target.inverse() @ T_cam
        assert np.linalg.norm(offset.translation) == pytest.approx(t.initial_translation, abs=1e-8)
        angle = np.degrees(np.linalg.norm(offset.log()[3:]))
        assert angle == pytest.approx(t.initial_rotation_deg, abs=1e-6)
        # the whole moved feature is in view at the start
        whole, _ = feature_in_view(
            T_cam, t.T_feature_offset @ T_feature, config.base.scene, config.base.camera.intrinsics
        )
        assert whole


def _toml(text: str) -> dict:
    import tomllib

    return tomllib.loads(text)


def test_wilson_interval_solves_its_defining_quadratic() -> None:
    z = 1.959963984540054
    for k, n in [(0, 2), (3, 10), (10, 10), (47, 80)]:
        lo, hi = wilson_interval(k, n)
        p_hat = k / n
        for p in (lo, hi):  # the endpoints satisfy (p_hat - p)^2 = z^2 p (1 - p) / n
            assert (p_hat - p) ** 2 == pytest.approx(z * z * p * (1 - p) / n, abs=1e-12)
        assert lo <= p_hat + 1e-12 and p_hat <= hi + 1e-12
    assert all(math.isnan(v) for v in wilson_interval(0, 0))


# ----- determinism across engines, resume after a kill ---------------------------------------


@pytest.fixture(scope="module")
def one_worker(sweep_file: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("one") / "out"
    assert main(["sweep", str(sweep_file), "--out", str(out), "--workers", "1", "-q"]) == 0
    return out


@pytest.mark.slow
def test_one_sweep_file_one_table(one_worker: Path, sweep_file: Path, tmp_path: Path) -> None:
    table = _table(one_worker)
    assert len(table) == 3 * 2 and {r["controller"] for r in table} == {"pose", "hybrid"}
    # paired: every controller saw the same perturbations
    for trial in ("0", "1", "2"):
        pose, hybrid = (
            next(r for r in table if r["trial"] == trial and r["controller"] == c) for c in ("pose", "hybrid")
        )
        assert pose["initial_translation"] == hybrid["initial_translation"]
        assert pose["noise_sigma_at_1m"] == hybrid["noise_sigma_at_1m"]
    for name in ("success_vs_offset", "error_cdf", "success_vs_noise_hand_eye", "paired"):
        assert (one_worker / "figures" / f"{name}.png").stat().st_size > 1000
    out2 = tmp_path / "two"
    assert main(["sweep", str(sweep_file), "--out", str(out2), "--workers", "2", "-q"]) == 0
    assert _table(out2) == table
    from distributed import LocalCluster

    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        out3 = tmp_path / "dask"
        assert (
            main(
                ["sweep", str(sweep_file), "--out", str(out3), "--scheduler", cluster.scheduler_address, "-q"]
            )
            == 0
        )
    assert _table(out3) == table


@pytest.mark.slow
def test_resume_after_a_kill_gives_the_same_table(one_worker: Path, sweep_file: Path, tmp_path: Path) -> None:
    out = tmp_path / "killed"
    env = {**os.environ, "MUJOCO_GL": "egl"}
    cmd = [sys.executable, "-m", "geoservo.cli", "sweep", str(sweep_file), "--out", str(out), "-q"]
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and len(list((out / "trials").glob("*.json"))) < 2:
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    done = len(list((out / "trials").glob("*.json")))
    assert 2 <= done < 6, done  # killed mid-way, the finished trials on disk
    assert all(p.read_text().endswith("}\n") for p in (out / "trials").glob("*.json"))
    # without --resume the folder is refused; with it, the sweep finishes where it stopped
    assert main(["sweep", str(sweep_file), "--out", str(out), "-q"]) == 2
    assert main(["sweep", str(sweep_file), "--out", str(out), "--resume", "-q"]) == 0
    assert _table(out) == _table(one_worker)
