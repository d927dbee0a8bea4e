"""``geoservo teach / servo --arm franka`` against franky-sim, through the real libfranka.

The law (examples/fr3_square_hole.toml's) runs in libfranka's 1 kHz callback; the camera is
geoservo's scene rendered at the joint angles libfranka reports (``--camera sim``). The arm
is put at each start by the tests' own joint PD (tests/hardware/test_franka.py), independent of
geoservo's law; the errors at the end are measured from libfranka's ``O_T_EE``, not geoservo's
model. franky-sim's FR3 has joint friction (MuJoCo Menagerie's ``frictionloss``, 0.25 to
1.1 N m): the runs use the at-rest integrator settings of :data:`FRANKY_SIM_INTEGRAL`.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from geoservo.files import load_target
from geoservo.hardware.franka import FrankaBackend, FrankaConfig
from geoservo.hardware.franka_sim import franky_sim as run_franky_sim
from geoservo.hardware.franka_sim import unavailable
from geoservo.hardware.guarded import rotation_gap
from geoservo.robot.model import ArmModel, forward_kinematics
from geoservo.scenario import load_scenario
from tests.hardware.test_franka import move_to
from tests.test_live import cli

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "fr3_square_hole.toml"

#: The at-rest integrator against franky-sim's joint friction (MuJoCo's frictionloss, which
#: also lets the arm creep a few mrad/s): it winds while the arm creeps (``rest_speed``) and
#: takes the breakaway torques (``rest_limit_*``); docs/franka.md.
FRANKY_SIM_INTEGRAL = """
[controller.integral]
Ki_rest = [40.0, 40.0, 40.0, 30.0, 30.0, 30.0]
rest_speed = 0.005
rest_angular_speed = 0.05
rest_limit_force = 15.0
rest_limit_moment = 3.0
rest_radius = 0.02
rest_radius_rotation_deg = 3.0
"""


@pytest.fixture(scope="module")
def franky_sim() -> Iterator[str]:
    why = unavailable()
    if why is not None:
        pytest.skip(why)
    with run_franky_sim() as host:
        yield host


@pytest.fixture(scope="module")
def scenario_path(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The FR3 example with the integral settings for franky-sim's friction."""
    path = tmp_path_factory.mktemp("fr3") / "fr3_franky_sim.toml"
    # the stop rule a little inside the 0.1 deg the tests measure from O_T_EE: geoservo's FR3
    # model and franky-sim's differ by a few hundredths of a degree (0.103 deg measured once
    # after stopping at the default 0.05 deg of the model's)
    text = EXAMPLE.read_text().replace("max_time = 20.0", "max_time = 30.0\ntol_rotation_deg = 0.03", 1)
    path.write_text(text + FRANKY_SIM_INTEGRAL)
    return path


@pytest.fixture(scope="module")
def taught(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The FR3 example's target, taught in geoservo's simulator (its q, pose and view)."""
    out = tmp_path_factory.mktemp("teach") / "target.npz"
    assert cli("teach", "--arm", "sim", "--camera", "sim", "--scenario", EXAMPLE, "--out", out) == 0
    return out


def _state(host: str) -> Any:
    with FrankaBackend(FrankaConfig(host)) as b:
        return b.read_state()


def _move(host: str, q: Any) -> None:
    with FrankaBackend(FrankaConfig(host)) as b:
        move_to(b, np.asarray(q, dtype=np.float64))


@pytest.fixture(scope="module")
def taught_ee(franky_sim: str) -> np.ndarray:
    """``O_T_EE`` at the taught joint angles, as libfranka reports it (the truth of the runs)."""
    _move(franky_sim, load_scenario(EXAMPLE).target_q)
    return np.asarray(_state(franky_sim).O_T_EE)


# ----- teach ---------------------------------------------------------------------------


def test_teach_reads_the_franka_and_commands_nothing(
    franky_sim: str, taught: Path, taught_ee: np.ndarray, tmp_path: Path
) -> None:
    before = _state(franky_sim)
    out = tmp_path / "t.npz"
    args = ("teach", "--arm", "franka", "--ip", franky_sim, "--camera", f"replay:{taught}")
    assert cli(*args, "--scenario", EXAMPLE, "--out", out) == 0
    after = _state(franky_sim)
    # nothing moved, no motion is running
    np.testing.assert_allclose(after.q, before.q, atol=1e-5)
    assert after.mode == "Idle"
    target = load_target(out)
    assert target.q is not None and target.q.shape == (7,)
    np.testing.assert_allclose(target.q, before.q, atol=1e-5)
    # the pose stored is geoservo's flange (link8), FK of q; libfranka's O_T_EE is it times F_T_EE
    model = ArmModel.build(load_scenario(EXAMPLE).model)
    fk = forward_kinematics(model, model.create_data(), target.q).matrix
    np.testing.assert_allclose(target.pose, fk, atol=1e-12)
    np.testing.assert_allclose(target.pose @ before.F_T_EE, before.O_T_EE, atol=1e-5)  # 10 um, 1e-5 rad


def test_teach_with_the_sim_camera_is_refused(franky_sim: str, tmp_path: Path, capsys: Any) -> None:
    args = ("teach", "--arm", "franka", "--ip", franky_sim, "--camera", "sim", "--scenario", EXAMPLE)
    assert cli(*args, "--out", tmp_path / "t.npz") == 2
    err = capsys.readouterr().err.strip()
    assert "--camera sim" in err and "\n" not in err


@pytest.mark.parametrize(
    ("extra", "needle"),
    [
        (("--drive", "velocity"), "drives torque"),
        (("--dry-run",), "--dry-run"),
        (("--start", *["0"] * 6), "--start"),
    ],
)
def test_servo_options_the_franka_refuses(
    franky_sim: str, taught: Path, tmp_path: Path, capsys: Any, extra: tuple[str, ...], needle: str
) -> None:
    base = ("servo", "--arm", "franka", "--ip", franky_sim, "--target", taught, "--out", tmp_path, "-q")
    assert cli(*base, "--scenario", EXAMPLE, *extra) == 2
    err = capsys.readouterr().err.strip()
    assert needle in err and "\n" not in err


def test_servo_refuses_a_six_joint_scenario(franky_sim: str, tmp_path: Path, capsys: Any) -> None:
    target = tmp_path / "x.npz"
    assert cli("teach", "--arm", "sim", "--camera", "sim", "--out", target) == 0  # the xArm6 paper scene
    base = ("servo", "--arm", "franka", "--ip", franky_sim, "--target", target, "--out", tmp_path, "-q")
    assert cli(*base) == 2
    err = capsys.readouterr().err.strip()
    assert "7" in err and "fr3" in err


def test_a_workspace_verdict_ends_the_run_in_one_line(
    franky_sim: str, taught: Path, scenario_path: Path, tmp_path: Path, capsys: Any
) -> None:
    _move(franky_sim, load_scenario(EXAMPLE).initial[0].q)
    before = _state(franky_sim)
    p = before.O_T_F[:3, 3]
    slab = np.array([0.5, 0.5, 0.005])  # the flange inside, the camera and the end effector not
    box = np.concatenate([p - slab, p + slab])
    args = ("servo", "--arm", "franka", "--ip", franky_sim, "--camera", "sim", "--target", taught)
    rc = cli(*args, "--scenario", scenario_path, "--out", tmp_path, "-q", "--no-figures",
             "--workspace", *map(str, box))  # fmt: skip
    assert rc == 1
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert "SafetyError: franka safety verdict" in err and "workspace" in err
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert "workspace" in summary["franka_callback"]["verdict"] and summary["franka_callback"]["finished"]
    np.testing.assert_allclose(_state(franky_sim).q, before.q, atol=2e-3)


# ----- servo: convergence, measured by libfranka ---------------------------------------


def _servo(host: str, taught: Path, scenario: Path, out: Path, *extra: str) -> dict[str, Any]:
    args = ("servo", "--arm", "franka", "--ip", host, "--camera", "sim", "--target", taught)
    rc = cli(*args, "--scenario", scenario, "--out", out, "-q", "--no-figures", "--max-time", "90", *extra)
    summary = dict(json.loads((out / "summary.json").read_text()))
    summary["rc"] = rc
    return summary


def _errors(host: str, taught_ee: np.ndarray) -> tuple[float, float]:
    s = _state(host)
    return float(np.linalg.norm(s.O_T_EE[:3, 3] - taught_ee[:3, 3])), rotation_gap(s.O_T_EE, taught_ee)


def _check_callback(summary: dict[str, Any]) -> None:
    cb = summary["franka_callback"]
    assert cb["finished"] and cb["stop_reason"] == "converged" and cb["failure"] is None
    for key in ("step_ms", "period_ms"):
        assert 0 < cb[key]["p50"] <= cb[key]["p99"] <= cb[key]["max"]
    assert cb["cycles"] > 1000


@pytest.mark.slow
@pytest.mark.parametrize("start", ["pose1", "pose2", "pose4"])
def test_pose_mode_converges_to_the_taught_view(
    franky_sim: str, taught: Path, taught_ee: np.ndarray, scenario_path: Path, tmp_path: Path, start: str
) -> None:
    q0 = next(p.q for p in load_scenario(EXAMPLE).initial if p.name == start)
    _move(franky_sim, q0)
    summary = _servo(franky_sim, taught, scenario_path, tmp_path, "--mode", "pose")
    assert summary["rc"] == 0 and summary["converged"], summary["runs"]
    dp, dr = _errors(franky_sim, taught_ee)
    assert dp < 1e-3 and np.degrees(dr) < 0.1, (start, dp, np.degrees(dr))
    _check_callback(summary)


@pytest.mark.slow
def test_hybrid_converges_and_no_ot_runs_on_the_callback_thread(
    franky_sim: str,
    taught: Path,
    taught_ee: np.ndarray,
    scenario_path: Path,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    import geoservo.image_term as image_term

    threads: set[int] = set()
    real = image_term.estimate_image_error

    def recorded(*args: Any, **kwargs: Any) -> Any:
        threads.add(threading.get_ident())
        return real(*args, **kwargs)

    monkeypatch.setattr(image_term, "estimate_image_error", recorded)
    _move(franky_sim, load_scenario(EXAMPLE).initial[0].q)
    summary = _servo(franky_sim, taught, scenario_path, tmp_path, "--mode", "hybrid")
    assert summary["rc"] == 0 and summary["converged"], summary["runs"]
    dp, dr = _errors(franky_sim, taught_ee)
    assert dp < 1e-3 and np.degrees(dr) < 0.1, (dp, np.degrees(dr))
    _check_callback(summary)
    image = summary["runs"][0]["image"]
    # the solves ran in the worker process: none in this process, so none on the callback thread
    assert image["worker"] == "process" and image["solves"] > 0
    assert not image["on_callback_thread"] and not image["on_control_thread"]
    assert threads == set()


@pytest.mark.slow
@pytest.mark.parametrize(("sig", "code"), [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_a_signal_ends_the_motion_and_writes_the_results(
    franky_sim: str, taught: Path, scenario_path: Path, tmp_path: Path, sig: int, code: int
) -> None:
    _move(franky_sim, load_scenario(EXAMPLE).initial[0].q)
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    proc = subprocess.Popen(
        [sys.executable, "-m", "geoservo.cli", "-v", "servo", "--arm", "franka", "--ip", franky_sim,
         "--camera", "sim", "--target", str(taught), "--scenario", str(scenario_path),
         "--out", str(tmp_path), "-q", "--no-figures", "--max-time", "60"],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=env,
    )  # fmt: skip
    running = threading.Event()
    lines: list[str] = []

    def watch() -> None:
        assert proc.stderr is not None
        for line in proc.stderr:
            lines.append(line)
            if "the 1 kHz loop runs" in line:
                running.set()

    reader = threading.Thread(target=watch, daemon=True)
    reader.start()
    assert running.wait(120), "".join(lines[-20:])
    time.sleep(1.0)  # a second of motion
    proc.send_signal(sig)
    assert proc.wait(timeout=60) == code, "".join(lines[-20:])
    reader.join(10)
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["interrupted"] and summary["signal"] == sig.name
    cb = summary["franka_callback"]
    assert cb["finished"] and "KeyboardInterrupt" in cb["stop_reason"] and cb["failure"] is None
    assert _state(franky_sim).mode == "Idle"
