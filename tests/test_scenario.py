"""Scenario validation: bad input exits non-zero with one clear line naming the field."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from geoservo.cli import main
from geoservo.scenario import ScenarioError, load_scenario, parse_scenario

MINIMAL = """
[target]
q = [2.097886, 0.724312, -0.839503, 2.169444, 1.516691, -3.031637]
[[initial]]
name = "pose1"
q = [1.757546, 0.279253, -1.370084, 0.748746, 1.523672, -2.040290]
"""


def test_default_scenario_is_the_papers() -> None:
    s = load_scenario()
    assert [p.name for p in s.initial] == ["pose1", "pose2", "pose3", "pose4"]
    assert s.controller.mode == "pose" and s.controller.drive == "torque"
    assert s.controller.servo_rate == 1000.0 and s.controller.camera_rate_hz == 30.0


def test_minimal_scenario_gets_defaults(tmp_path: Path) -> None:
    f = tmp_path / "s.toml"
    f.write_text(MINIMAL)
    s = load_scenario(f)
    assert s.name == "s" and len(s.initial) == 1
    assert s.scene.plate_distance == 0.30


@pytest.mark.parametrize(
    ("extra", "field"),
    [
        ("[controller]\nspeed = 3\n", "controller: unknown key 'speed'"),
        ("[camera]\nfov = 60\n", "camera: unknown key 'fov'"),
        ("[controller]\not_update = 'sometimes'\n", "controller.ot_update"),
        ("[controller]\nmode = 'fast'\n", "controller.mode"),
        ("[controller]\ndrive = 'position'\n", "controller.drive"),
        ("[controller]\nKp = [1, 2]\n", "controller.Kp"),
        ("[controller]\nKd = [1, 1, 1, 1, 1, -1]\n", "controller.Kd"),
        (
            "[scene]\nfeature_offset = { xyz = [0, 0], rpy = [0, 0, 0] }\n",
            "scene.feature_offset.xyz",
        ),
        ("[scene]\nhole_size = 0.5\n", "scene.hole_size"),
        ("[plant]\ntimestep = 0.01\n", "plant.timestep"),
        ("[run]\nmax_time = -1\n", "run.max_time"),
        ("[arm]\nport_offset = -3\n", "arm.port_offset"),
        ("[arm]\nport_offset = 1.5\n", "arm.port_offset"),
        ("[arm]\nip = 192\n", "arm.ip"),
        ("[arm]\nmodel = 'ur5'\n", "arm.model: expected one of 'xarm6', 'fr3' or the path of a URDF"),
        ("[arm]\nmodel = 'nope.urdf'\n", "arm.model: file"),
        ("[arm]\nmjcf = 'nope.xml'\n", "arm.mjcf: file"),
        ("[arm]\nflange = 'link9'\n", "arm.flange"),
        ("[arm]\njoint_names = ['a', 'b']\n", "arm.joint_names"),
        ("[arm]\ngravity_by_arm = 1\n", "arm.gravity_by_arm"),
        ("[arm]\ncolour = 'red'\n", "arm: unknown key 'colour'"),
        ("[controller]\nnullspace_damping = -1\n", "controller.nullspace_damping"),
        ("[controller]\nnullspace_stiffness = [1, 2]\n", "controller.nullspace_stiffness"),
        ("[controller]\nposture = [0, 0]\n", "controller.posture: expected 6 values"),
    ],
)
def test_bad_keys_and_values_name_the_field(extra: str, field: str) -> None:
    import tomllib

    with pytest.raises(ScenarioError, match=field.replace(".", r"\.").replace("[", r"\[")):
        parse_scenario(tomllib.loads(MINIMAL + extra))


def test_arm_connection_defaults_and_values() -> None:
    import tomllib

    assert parse_scenario(tomllib.loads(MINIMAL)).arm.port_offset == 0
    arm = parse_scenario(tomllib.loads(MINIMAL + "[arm]\nip = '127.0.0.1'\nport_offset = 10000\n")).arm
    assert (arm.ip, arm.port_offset) == ("127.0.0.1", 10000)


def test_unknown_top_level_key() -> None:
    import tomllib

    with pytest.raises(ScenarioError, match="scenario: unknown key 'colour'"):
        parse_scenario(tomllib.loads("colour = 'red'\n" + MINIMAL))


def test_wrong_length_joint_vector() -> None:
    import tomllib

    text = MINIMAL.replace(
        "q = [1.757546, 0.279253, -1.370084, 0.748746, 1.523672, -2.040290]", "q = [1.7, 0.2]"
    )
    with pytest.raises(ScenarioError, match=r"initial\[0\]\.q: expected 6 values"):
        parse_scenario(tomllib.loads(text))


def _cli_error(tmp_path: Path, text: str, capsys: pytest.CaptureFixture[str]) -> str:
    f = tmp_path / "bad.toml"
    f.write_text(text)
    out = tmp_path / "out"
    code = main(["run", "--scenario", str(f), "--out", str(out), "-q"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2
    assert len(err) == 1 and err[0].startswith("geoservo: error: ")
    assert not out.exists()  # nothing written half-way
    return err[0]


def test_cli_unknown_key(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert "unknown key 'gain'" in _cli_error(tmp_path, MINIMAL + "[controller]\ngain = 1\n", capsys)


def test_cli_joints_beyond_limits(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    text = MINIMAL.replace("-0.839503", "0.5")
    line = _cli_error(tmp_path, text, capsys)
    assert "target.q: joint 3" in line and "outside its limits" in line


def test_cli_feature_not_in_view(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    text = MINIMAL + "[scene]\nfeature_pose = { xyz = [1.0, 1.0, 1.0], rpy = [0, 0, 0] }\n"
    assert "scene.feature_pose" in _cli_error(tmp_path, text, capsys)


def test_cli_missing_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code = main(["run", "--scenario", str(tmp_path / "nope.toml"), "--out", str(tmp_path)])
    assert code == 2
    assert "scenario file not found" in capsys.readouterr().err


def test_cli_has_the_hardware_commands(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code = main(["servo", "--arm", "sim", "--camera", "sim", "--target", str(tmp_path / "none.npz")])
    assert code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "none.npz" in err[0]


def test_transport_and_image_settings_parse() -> None:
    import tomllib

    text = MINIMAL + (
        "[controller]\nmode = 'hybrid'\not_update = 'init'\nhorizon = 0.7\n"
        "[transport]\nkind = 'cloud'\nresolution = [30, 40]\nepsilon = 0.001\ntol = 0.001\n"
        "[camera]\nnoise_sigma_at_1m = 0.001\ndropout = 0.01\n"
    )
    s = parse_scenario(tomllib.loads(text))
    assert s.controller.mode == "hybrid" and s.controller.image.ot_update == "init"
    assert s.controller.image.horizon == 0.7 and s.noise == (0.001, 0.01)
    img = s.controller.image.image  # [transport], parsed once at load time
    assert img.measure.kind == "cloud" and img.measure.resolution == (30, 40)
    assert img.epsilon == 0.001 and img.tol == 0.001
    with pytest.raises(ScenarioError, match="transport: unknown key 'colour'"):
        parse_scenario(tomllib.loads(MINIMAL + "[transport]\ncolour = 1\n"))
    with pytest.raises(ScenarioError, match="transport"):
        parse_scenario(tomllib.loads(MINIMAL + "[transport]\nkind = 'voxels'\n"))


# ----- the arm: [arm] model, and joint vectors sized by it ---------------------------------

FR3_EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "fr3_square_hole.toml"


def test_fr3_scenario_loads_with_a_seven_joint_model() -> None:
    from geoservo.pipeline import build_controller

    s = load_scenario(FR3_EXAMPLE)
    arm = s.arm_description
    assert s.arm.model == "fr3" and arm.name == "fr3" and arm.nq == 7 and arm.gravity_by_arm
    assert s.model.arm == arm and s.plant.arm == arm
    assert len(s.target_q) == 7 and all(len(p.q) == 7 for p in s.initial) and len(s.initial) == 4
    assert s.plant.armature == arm.armature and s.model.armature == arm.armature
    assert s.controller.nullspace.posture == s.target_q  # the posture defaults to the target
    assert s.controller.nullspace.damping == 2.0 and not s.controller.nullspace.has_spring
    c = build_controller(s)
    assert c.model.nq == 7 and c.model.redundant
    assert c.law.gravity_by_arm and c.law.nullspace == s.controller.nullspace
    np.testing.assert_array_equal(c.law.effort_limits, [87.0] * 4 + [12.0] * 3)


def test_joint_vectors_are_sized_by_the_arm() -> None:
    import tomllib

    fr3_min = "[arm]\nmodel = 'fr3'\n" + MINIMAL  # the xArm's six angles on a 7-joint arm
    with pytest.raises(ScenarioError, match=r"target\.q: expected 7 values, got 6"):
        parse_scenario(tomllib.loads(fr3_min))
    q7 = "[0.1, -0.25, 0.05, -2.25, 0.05, 2.0, 0.9]"
    text = f"[arm]\nmodel = 'fr3'\n[target]\nq = {q7}\n[[initial]]\nname = 'a'\nq = {q7}\n"
    s = parse_scenario(tomllib.loads(text))
    assert s.model.arm.nq == 7
    for extra, field in (
        ("[plant]\narmature = [0.1, 0.1, 0.1, 0.1, 0.1, 0.1]\n", r"plant\.armature: expected 7 values"),
        ("[model]\narmature = [0.1, 0.1]\n", r"model\.armature: expected 7 values"),
        ("[controller]\nposture = [0, 0, 0, 0, 0, 0]\n", r"controller\.posture: expected 7 values"),
        ("[controller]\nnullspace_damping = [1, 1]\n", r"controller\.nullspace_damping: expected 7"),
    ):
        with pytest.raises(ScenarioError, match=field):
            parse_scenario(tomllib.loads(text + extra))
    spring = "[controller]\nnullspace_stiffness = 3.0\nposture = " + q7 + "\n"
    s = parse_scenario(tomllib.loads(text + spring))
    assert s.controller.nullspace.has_spring
    s = parse_scenario(tomllib.loads(text.replace("model = 'fr3'", "model = 'fr3'\ngravity_by_arm = false")))
    assert not s.arm_description.gravity_by_arm and not s.plant.arm.gravity_by_arm


def test_arm_from_a_urdf_path_relative_to_the_scenario(tmp_path: Path) -> None:
    import shutil

    from geoservo.robot import fr3

    shutil.copy(fr3().urdf, tmp_path / "my_arm.urdf")
    q7 = "[0.1, -0.25, 0.05, -2.25, 0.05, 2.0, 0.9]"
    f = tmp_path / "s.toml"
    f.write_text(
        f"[arm]\nmodel = 'my_arm.urdf'\nflange = 'link8'\n"
        f"[target]\nq = {q7}\n[[initial]]\nname = 'a'\nq = {q7}\n"
    )
    s = load_scenario(f)
    assert s.arm_description.name == "my_arm" and s.arm_description.urdf == tmp_path / "my_arm.urdf"
    assert s.arm_description.flange == "link8" and s.model.arm.nq == 7
