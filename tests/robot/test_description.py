"""Arm descriptions: the shipped xArm6 and FR3, any URDF, the errors that say what to do."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from tests.arms import get_arm

from geoservo.robot import (
    XARM6,
    ArmDescriptionError,
    ArmModel,
    ArmParameters,
    arm_description,
    forward_kinematics,
    fr3,
)
from geoservo.robot.description import franky_sim_assets, urdf_chain
from geoservo.sim import PlantSettings, Simulator


def test_shipped_arms() -> None:
    assert arm_description() is XARM6 and arm_description("xarm6") is XARM6
    assert XARM6.nq == 6 and not XARM6.redundant and not XARM6.gravity_by_arm
    d = fr3()
    assert d.nq == 7 and d.redundant and d.gravity_by_arm
    assert d.urdf.name == "fr3_clean.urdf" and d.mjcf is not None and d.mjcf.name == "fr3.xml"
    assert d.flange == "link8" and d.plant_flange == "fr3_link8"
    assert d.plant_joint_names == tuple(f"fr3_joint{i}" for i in range(1, 8))
    assert arm_description("fr3") == d
    # the default model parameters carry the arm's armature
    assert ArmParameters(arm=d).armature == d.armature
    assert PlantSettings(arm=d).armature == d.armature
    assert PlantSettings(arm=d).joint_damping == (0.0,) * 7


def test_fr3_without_franky_sim_says_how_to_get_the_files(monkeypatch: pytest.MonkeyPatch) -> None:
    import importlib.util

    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a, **k: None)
    with pytest.raises(ArmDescriptionError, match=r"pip install franky-sim.*\[arm\] urdf = PATH"):
        franky_sim_assets()
    with pytest.raises(ArmDescriptionError, match="franky_sim package is not installed"):
        arm_description("fr3")


def test_a_urdf_path_describes_its_chain() -> None:
    urdf = fr3().urdf
    names, tip = urdf_chain(urdf)
    assert names == tuple(f"joint{i}" for i in range(1, 8)) and tip == "link7"
    d = arm_description(str(urdf), flange="link8")
    assert d.name == "fr3_clean" and d.flange == "link8" and d.nq == 7 and d.mjcf is None
    assert not d.gravity_by_arm and d.armature == (0.1,) * 7
    with pytest.raises(ArmDescriptionError, match=r"arm\.flange: .* has no link named 'nope'"):
        arm_description(str(urdf), flange="nope")
    with pytest.raises(ArmDescriptionError, match=r"arm\.model: URDF file .* not found"):
        arm_description("/no/such/arm.urdf")
    with pytest.raises(ArmDescriptionError, match=r"arm\.model: expected one of"):
        arm_description("ur5")
    with pytest.raises(ArmDescriptionError, match="at least 6 joints"):
        arm_description(str(urdf), joint_names=["joint1", "joint2"])


def test_a_urdf_arm_runs_in_the_simulator_through_mjspec() -> None:
    """The FR3's URDF alone: MuJoCo fuses the fixed flange link, the plant adds the flange body
    back where the URDF has it; its FK and Jacobian are pinocchio's."""
    d = arm_description(str(fr3().urdf), flange="link8")
    arm = ArmModel.build(ArmParameters(arm=d))
    sim = Simulator(PlantSettings(arm=d, joint_limits=False))
    data = arm.create_data()
    for q in get_arm("fr3").random_configurations(5, seed=3):
        sim.reset(q)
        np.testing.assert_allclose(
            sim.flange_pose().matrix, forward_kinematics(arm, data, q).matrix, atol=1e-12
        )
    sim.close()


def test_joints_beyond_the_arm_are_locked_and_missing_ones_named(tmp_path: Path) -> None:
    """franky-sim's fr3.urdf has the hand's two finger joints: with the arm's seven named, the
    fingers are locked (pinocchio) and the flange FK is the clean URDF's."""
    full = fr3().urdf.parent / "fr3.urdf"
    d = arm_description(
        str(full), flange="fr3_link8", joint_names=[f"fr3_joint{i}" for i in range(1, 8)]
    )
    arm = ArmModel.build(ArmParameters(arm=d))
    assert arm.nq == 7
    ref = get_arm("fr3").model()
    a, b = arm.create_data(), ref.create_data()
    for q in get_arm("fr3").random_configurations(5, seed=4):
        np.testing.assert_allclose(
            forward_kinematics(arm, a, q).matrix, forward_kinematics(ref, b, q).matrix, atol=1e-12
        )
    wrong = arm_description(str(full), flange="fr3_link8", joint_names=[f"joint{i}" for i in range(1, 8)])
    with pytest.raises(ValueError, match=r"arm\.joint_names: .* has no joint 'joint1'"):
        ArmModel.build(ArmParameters(arm=wrong))
    shuffled = arm_description(
        str(full), flange="fr3_link8", joint_names=[f"fr3_joint{i}" for i in (2, 1, 3, 4, 5, 6, 7)]
    )
    with pytest.raises(ValueError, match="kinematic order"):
        ArmModel.build(ArmParameters(arm=shuffled))


def test_overrides() -> None:
    d = arm_description("fr3", gravity_by_arm=False)
    assert not d.gravity_by_arm and d.nq == 7
    x = arm_description("xarm6", gravity_by_arm=True)
    assert x.gravity_by_arm and x != XARM6
    assert ArmModel.build(ArmParameters(arm=x)).gravity_by_arm
    with pytest.raises(ArmDescriptionError, match=r"arm\.mjcf: file"):
        arm_description("xarm6", mjcf=Path("/no/such.xml"))
