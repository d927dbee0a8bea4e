"""One pipeline: ``geoservo run`` and ``geoservo servo --arm sim --camera sim`` give the same run.

The same scenario (sensor noise on) goes through both front doors: ``run --pose pose1`` teaches
in the simulator and servos from pose1; ``teach`` writes the target file and ``servo`` reads
it back and servos from pose1's joint angles. Every trajectory array but the wall-clock timings
must be equal, in every mode and drive, and with a ``[safety]`` table the speed limits of the
safety layer must bind the same way in both. Runs are shortened to 1 s: the property holds
frame by frame.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from geoservo.cli import main
from geoservo.scenario import load_scenario

pytestmark = pytest.mark.slow

#: wall-clock timings differ from run to run; everything else must not
TIMING = ("loop_ms", "read_ms", "compute_ms", "ot_ms")
PAPER = Path(__file__).resolve().parents[2] / "src" / "geoservo" / "scenarios" / "paper.toml"
NOISE = "\n[camera]\nnoise_sigma_at_1m = 0.002\ndropout = 0.02\n[run]\nmax_time = 1.0\n"
LIMITS = "\n[safety]\nlinear_speed_limit = 0.02\nangular_speed_limit = 1.0\n"
#: the solve's cost in simulated time, fixed (by default it is the measured wall time, which
#: differs from run to run): 8 ms, and a frame latency of 10 ms
FIXED_COMPUTE = "[controller]\nframe_latency = 0.01\nimage_compute = 0.008\n"


def paper_text() -> str:
    """The paper's scenario with a fixed image compute time (repeatable runs)."""
    return PAPER.read_text().replace("[controller]\n", FIXED_COMPUTE, 1)


def _both_doors(tmp_path: Path, scenario_text: str, mode: str, drive: str) -> tuple[Path, Path]:
    scenario = tmp_path / "scenario.toml"
    scenario.write_text(scenario_text)
    q1 = [repr(x) for x in load_scenario(scenario).initial[0].q]
    common = ["--scenario", str(scenario), "--mode", mode, "--drive", drive, "--no-figures", "-q"]
    ran, served, target = tmp_path / "run", tmp_path / "servo", tmp_path / "target.npz"
    # 1 s from pose1 (19 cm away) does not converge: exit 1 through both doors
    assert main(["run", "--pose", "pose1", "--out", str(ran), *common]) == 1
    assert (
        main(["teach", "--arm", "sim", "--camera", "sim", "--scenario", str(scenario), "--out", str(target)])
        == 0
    )
    argv = ["servo", "--arm", "sim", "--camera", "sim", "--target", str(target), "--start", *q1]
    assert main([*argv, "--name", "pose1", "--out", str(served), *common]) == 1
    return ran, served


def _assert_same_trajectories(ran: Path, served: Path) -> dict[str, np.ndarray]:
    with np.load(ran / "trajectories.npz") as a, np.load(served / "trajectories.npz") as b:
        keys = {k for k in a.files if not k.endswith(TIMING)}
        assert keys == {k for k in b.files if not k.endswith(TIMING)}
        assert "pose1_q" in keys and "target_depth" in keys
        for k in sorted(keys):
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)
        return {k: a[k] for k in keys}


@pytest.mark.parametrize(
    ("mode", "drive"),
    [
        ("pose", "torque"),
        ("pose", "velocity"),
        ("hybrid", "torque"),
        ("hybrid", "velocity"),
        ("image", "velocity"),
    ],
)
def test_run_and_servo_give_the_same_run_with_noise(tmp_path: Path, mode: str, drive: str) -> None:
    ran, served = _both_doors(tmp_path, paper_text() + NOISE, mode, drive)
    traj = _assert_same_trajectories(ran, served)
    err = traj["pose1_position_error"]
    assert err[-1] < err[0]  # it servoed (towards the target)
    if mode != "pose":
        assert traj["pose1_ot_iterations"].max() > 0  # the image term ran on the noisy frames
    a = json.loads((ran / "summary.json").read_text())
    b = json.loads((served / "summary.json").read_text())
    assert a["mode"] == b["mode"] == mode and a["drive"] == b["drive"] == drive
    assert "limits_hit" not in a and "limits_hit" not in b  # no [safety]: both unguarded


def test_safety_limits_bind_the_same_through_both_doors(tmp_path: Path) -> None:
    ran, served = _both_doors(tmp_path, paper_text() + NOISE + LIMITS, "pose", "velocity")
    traj = _assert_same_trajectories(ran, served)
    a = json.loads((ran / "summary.json").read_text())
    b = json.loads((served / "summary.json").read_text())
    assert a["limits_hit"] == b["limits_hit"] and sum(a["limits_hit"].values()) > 0
    assert a["safety"]["linear_speed_limit"] == b["safety"]["linear_speed_limit"] == 0.02
    # the flange never moved faster than the limit (finite differences of the recorded poses)
    p = traj["pose1_T_base_flange"][:, :3, 3]
    speed = np.linalg.norm(np.diff(p, axis=0), axis=1) / np.diff(traj["pose1_t"])
    assert speed.max() < 0.02 * 1.05


def test_servo_keeps_the_scenario_mode_unless_told(tmp_path: Path) -> None:
    """``servo --scenario disturbance`` runs the scenario's hybrid mode (it once ran pose mode)."""
    scenario = tmp_path / "s.toml"
    scenario.write_text(paper_text().replace('mode = "pose"', 'mode = "hybrid"') + NOISE)
    assert load_scenario(scenario).controller.mode == "hybrid"
    target = tmp_path / "t.npz"
    assert main(["teach", "--scenario", str(scenario), "--out", str(target)]) == 0
    out = tmp_path / "out"
    argv = ["servo", "--target", str(target), "--scenario", str(scenario), "--max-time", "0.2"]
    assert main([*argv, "--out", str(out), "--no-figures", "-q"]) == 1  # 0.2 s: not converged
    assert json.loads((out / "summary.json").read_text())["mode"] == "hybrid"
