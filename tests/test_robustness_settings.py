"""Settings of issue 13: ``[controller] Ki``, ``[controller.integral]``, ``[plant] payload, frictionloss``."""

from __future__ import annotations

from pathlib import Path

import mujoco
import numpy as np
import pinocchio as pin
import pytest

from geoservo.cli import main
from geoservo.control.integral import IntegralSettings
from geoservo.robot import ArmModel
from geoservo.scenario import ScenarioError, parse_scenario
from geoservo.sim import PlantSettings, Simulator
from tests.conftest import TARGET_Q, random_configurations

BASE = {
    "target": {"q": TARGET_Q.tolist()},
    "initial": [{"name": "pose1", "q": [1.757546, 0.279253, -1.370084, 0.748746, 1.523672, -2.040290]}],
}


def _with(**tables: dict) -> dict:
    return {**BASE, **tables}


def test_integral_settings_parse_and_default_on() -> None:
    s = parse_scenario(BASE)
    np.testing.assert_allclose(s.controller.integral.Ki, IntegralSettings().Ki)
    assert s.controller.integral.enabled
    s = parse_scenario(_with(controller={"Ki": 0}))
    assert not s.controller.integral.enabled
    s = parse_scenario(
        _with(
            controller={
                "Ki": [1, 2, 3, 0.1, 0.2, 0.3],
                "integral": {"radius": 0.3, "limit_force": 20.0, "speed": 0.05},
            }
        )
    )
    np.testing.assert_allclose(s.controller.integral.Ki, [1, 2, 3, 0.1, 0.2, 0.3])
    assert s.controller.integral.radius == 0.3 and s.controller.integral.limit_force == 20.0
    assert s.controller.integral.speed == 0.05


@pytest.mark.parametrize(
    ("tables", "message"),
    [
        ({"controller": {"Ki": [1, 2, 3]}}, r"controller\.Ki: expected 6 values"),
        ({"controller": {"Ki": [1, 1, 1, 1, 1, -1]}}, r"controller\.Ki: expected 6 non-negative"),
        ({"controller": {"integral": {"radius": -1}}}, r"controller\.integral\.radius"),
        ({"controller": {"integral": {"gain": 1}}}, r"controller\.integral: unknown key 'gain'"),
        (
            {"controller": {"Kd": [[20, 1, 0, 0, 0, 0], [1, 20, 0, 0, 0, 0], [0, 0, 20, 0, 0, 0],
                                   [0, 0, 0, 1, 0, 0], [0, 0, 0, 0, 1, 0], [0, 0, 0, 0, 0, 1]]}},
            "diagonal Kd",
        ),
        ({"plant": {"payload": {"mass": -0.3}}}, r"plant\.payload\.mass"),
        ({"plant": {"payload": {"com": [0, 0, 0.1]}}}, r"plant\.payload\.mass: missing"),
        ({"plant": {"payload": {"mass": 0.3, "com": [0, 0]}}}, r"plant\.payload\.com: expected 3 values"),
        ({"plant": {"payload": {"mass": 0.3, "offset": [0, 0, 0]}}}, r"plant\.payload: unknown key"),
        ({"plant": {"frictionloss": [0.1] * 5}}, r"plant\.frictionloss: expected 6 values"),
        ({"plant": {"frictionloss": [-0.1] * 6}}, r"plant\.frictionloss"),
    ],
)
def test_bad_settings_name_the_field(tables: dict, message: str) -> None:
    with pytest.raises(ScenarioError, match=message):
        parse_scenario(_with(**tables))


def test_cli_bad_ki_exits_2_with_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    f = tmp_path / "s.toml"
    f.write_text(
        "[target]\nq = [2.097886, 0.724312, -0.839503, 2.169444, 1.516691, -3.031637]\n"
        "[[initial]]\nname = 'pose1'\nq = [1.757546, 0.279253, -1.370084, 0.748746, 1.523672, -2.040290]\n"
        "[controller]\nKi = [1, 1]\n"
    )
    assert main(["run", "--scenario", str(f), "--out", str(tmp_path / "out"), "-q"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "controller.Ki" in err[0]
    assert not (tmp_path / "out").exists()


def test_payload_adds_exactly_its_gravity_torque_to_the_plant() -> None:
    """MuJoCo with the payload vs without: the static joint torque differs by J_com^T m g
    (pinocchio's Jacobian of the payload point on the flange: an independent engine)."""
    mass, com = 0.3, np.array([0.05, 0.0, 0.03])
    bare = Simulator(PlantSettings())
    loaded = Simulator(PlantSettings(payload_mass=mass, payload_com=tuple(com)))
    arm = ArmModel.build()
    model = arm.pin_model
    frame = pin.Frame(
        "payload", model.frames[arm.flange_id].parentJoint, arm.flange_id,
        model.frames[arm.flange_id].placement * pin.SE3(np.eye(3), com), pin.FrameType.OP_FRAME,
    )
    fid = model.addFrame(frame)
    data = model.createData()
    for q in random_configurations(8, seed=5):
        for sim in (bare, loaded):
            sim.reset(q)
            mujoco.mj_forward(sim.model, sim.data)
        extra = loaded.data.qfrc_bias - bare.data.qfrc_bias
        pin.computeJointJacobians(model, data, q)
        pin.updateFramePlacements(model, data)
        J = pin.getFrameJacobian(model, data, fid, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)[:3]
        expected = J.T @ np.array([0.0, 0.0, mass * 9.81])
        np.testing.assert_allclose(extra, expected, atol=1e-6)
    bare.close()
    loaded.close()


def test_frictionloss_holds_the_arm_against_a_small_torque() -> None:
    """Coulomb friction in the plant only: a torque below it (on top of gravity) moves nothing."""
    fric = (2.0,) * 6
    sticky = Simulator(PlantSettings(frictionloss=fric, gravity=False))
    free = Simulator(PlantSettings(gravity=False))
    np.testing.assert_allclose(sticky.model.dof_frictionloss, fric)
    for sim in (sticky, free):
        sim.reset(TARGET_Q)
        sim.set_torque(np.full(6, 0.5))
        sim.advance(0.5)
    moved_sticky = np.abs(sticky.joint_state().q - TARGET_Q).max()
    moved_free = np.abs(free.joint_state().q - TARGET_Q).max()
    assert moved_sticky < 0.02 * moved_free
    sticky.close()
    free.close()


def test_shipped_model_error_scenario_is_the_issues_case() -> None:
    from geoservo.scenario import load_scenario

    s = load_scenario("model_error")
    assert s.model.mass_scale == 0.8 and s.noise == (0.002, 0.02)
    np.testing.assert_allclose(s.model.armature, 0.8 * np.array(ArmModel.build().parameters.armature))
    assert s.controller.drive == "torque" and s.controller.integral.enabled
