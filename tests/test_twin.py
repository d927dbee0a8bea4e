"""``[scene] from_depth``: the simulated twin of a recorded depth frame (issue 7, item 1).

Against the real target frame of ``../shared/reference`` (skipped where it is absent)
and against a target file taught in the simulator.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from geoservo.camera_model import CameraIntrinsics, back_project, valid_mask
from geoservo.cli import main
from geoservo.experiment import place_feature, teach
from geoservo.lie import SE3
from geoservo.live import load_target, write_target
from geoservo.robot.model import ArmModel
from geoservo.scenario import Scenario, ScenarioError, load_scenario
from geoservo.sim.simulator import Simulator
from geoservo.sim.twin import twin_mesh

from .conftest import TARGET_Q

REPO = Path(__file__).resolve().parents[1]
EXAMPLE = REPO / "examples" / "twin_square_hole.toml"


def _toml(from_depth: str | Path, q: np.ndarray, extra: str = "") -> str:
    qs = ", ".join(repr(float(x)) for x in q)
    return (
        f'[target]\nq = [{qs}]\n[[initial]]\nname = "taught"\nq = [{qs}]\n'
        f'[scene]\nfrom_depth = "{from_depth}"\n{extra}'
    )


def _scenario(tmp_path: Path, from_depth: str | Path, q: np.ndarray, extra: str = "") -> Scenario:
    f = tmp_path / "twin.toml"
    f.write_text(_toml(from_depth, q, extra))
    return load_scenario(f)


def _render_at(scenario: Scenario, q: np.ndarray) -> tuple[np.ndarray, SE3]:
    """Depth (m) rendered from the arm at rest at ``q``, and the camera pose it was rendered from."""
    sim = Simulator(scenario.plant, scenario.camera, scenario.scene)
    try:
        T_feature = place_feature(sim, scenario, q)
        sim.set_feature_pose(scenario.scene.feature_offset @ T_feature)
        return sim.render_depth(), sim.camera_pose()
    finally:
        sim.close()


@pytest.fixture(scope="module")
def reference_frame(reference_dir: Path) -> Path:
    return reference_dir / "target_square_hole.npz"


@pytest.fixture(scope="module")
def recorded(reference_frame: Path) -> tuple[np.ndarray, np.ndarray]:
    """(recorded depth m, its q_vals) of the real target frame."""
    tf = load_target(reference_frame)
    assert tf.q is not None
    return tf.depth_m, tf.q


def test_twin_renders_what_was_recorded(
    reference_frame: Path, recorded: tuple[np.ndarray, np.ndarray], tmp_path: Path
) -> None:
    depth_rec, q = recorded
    s = _scenario(tmp_path, reference_frame, q)
    rendered, _ = _render_at(s, q)
    had = valid_mask(depth_rec, s.camera.intrinsics)
    got = rendered > 0
    # every pixel without a reading (0, saturated, beyond 4 m) stays empty: no border tolerance needed
    assert not np.any(got & ~had)
    # the recorded valid pixels come back, to a fraction of a mm
    err = np.abs(rendered[had & got] - depth_rec[had & got])
    assert np.median(err) < 2e-3
    assert np.percentile(err, 90) < 5e-3
    # and most of them are covered: only the blocks that touch a hole or a jump are open (~10 % of them)
    assert (had & got).sum() > 0.85 * had.sum()


def test_feature_offset_moves_the_twin_by_the_known_motion(
    reference_frame: Path, recorded: tuple[np.ndarray, np.ndarray], tmp_path: Path
) -> None:
    depth_rec, q = recorded
    D = SE3.from_xyz_rpy([0.012, -0.015, 0.02], [0.02, -0.015, 0.03])
    offset = "feature_offset = { xyz = [0.012, -0.015, 0.02], rpy = [0.02, -0.015, 0.03] }\n"
    s = _scenario(tmp_path, reference_frame, q, offset)
    assert s.scene.from_depth is not None
    rendered, T_base_cam = _render_at(s, q)
    intr = s.camera.intrinsics
    pts, ok = back_project(rendered, intr)
    base = T_base_cam.apply(pts[ok])

    def residual(undo: SE3) -> float:
        """Median depth gap (m) between the rendered points moved by ``undo`` and the recording."""
        assert s.scene.from_depth is not None
        p = s.scene.from_depth.T_base_cam.inverse().apply(undo.apply(base))
        u = np.rint(intr.fx * p[:, 0] / p[:, 2] + intr.cx).astype(int)
        v = np.rint(intr.fy * p[:, 1] / p[:, 2] + intr.cy).astype(int)
        inside = (u >= 0) & (u < intr.width) & (v >= 0) & (v < intr.height)
        z_rec = depth_rec[v[inside], u[inside]]
        seen = valid_mask(z_rec, intr)
        assert seen.mean() > 0.5
        return float(np.median(np.abs(z_rec[seen] - p[inside][seen, 2])))

    # undoing D puts the rendered surface back onto the recorded one ...
    undone = residual(D.inverse())
    assert undone < 2e-3
    # ... which it is not without undoing it (D: 2.8 cm, 2.1 deg; ~1 cm along the surface normal)
    assert residual(SE3.identity()) > max(5e-3, 5 * undone)


def test_relative_path_resolves_against_the_scenario_folder(
    reference_frame: Path,
    recorded: tuple[np.ndarray, np.ndarray],
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    _, q = recorded
    folder = tmp_path / "scenarios"
    folder.mkdir()
    rel = os.path.relpath(reference_frame, folder)
    monkeypatch.chdir(tmp_path)  # not the scenario's folder: a cwd-relative lookup would fail
    s = _scenario(folder, rel, q)
    assert s.scene.from_depth is not None
    assert s.scene.from_depth.source.resolve() == reference_frame.resolve()


def test_twin_is_deterministic_and_quick(
    reference_frame: Path, recorded: tuple[np.ndarray, np.ndarray], tmp_path: Path
) -> None:
    depth_rec, q = recorded
    intr = CameraIntrinsics()
    a = twin_mesh(depth_rec, intr)
    b = twin_mesh(depth_rec.copy(), intr)
    np.testing.assert_array_equal(a.vertices, b.vertices)
    np.testing.assert_array_equal(a.faces, b.faces)
    assert a.stride == 4 and 5_000 < len(a.vertices) <= 160 * 120
    s1 = _scenario(tmp_path, reference_frame, q)
    s2 = _scenario(tmp_path, reference_frame, q)
    np.testing.assert_array_equal(_render_at(s1, q)[0], _render_at(s2, q)[0])


def test_twin_of_a_taught_target_file(tmp_path: Path) -> None:
    """A ``geoservo teach`` target file (depth_m, intrinsics, T_flange_cam) is a from_depth input."""
    plate = load_scenario()
    model = ArmModel.build()
    sim = Simulator(plate.plant, plate.camera, plate.scene)
    try:
        taught = teach(sim, plate, model)
    finally:
        sim.close()
    write_target(
        tmp_path / "target.npz",
        q=TARGET_Q,
        pose=taught.T_base_flange.matrix,
        depth_m=taught.depth,
        intrinsics=plate.camera.intrinsics,
        T_flange_cam=plate.camera.T_flange_cam.matrix,
    )
    s = _scenario(tmp_path, "target.npz", TARGET_Q)
    rendered, _ = _render_at(s, TARGET_Q)
    had = taught.depth > 0
    got = rendered > 0
    assert not np.any(got & ~had)
    both = had & got
    assert both.sum() > 0.9 * had.sum()
    assert np.median(np.abs(rendered[both] - taught.depth[both])) < 1e-3
    # the plate (0.30 m) and the wall behind it (0.81 m) are separate: the jump stays open
    gap = (rendered > 0.32) & (rendered < 0.79)
    assert gap.sum() == 0


def test_no_twin_without_a_surface() -> None:
    intr = CameraIntrinsics()
    depth = np.zeros(intr.shape)
    depth[::8, ::8] = 1.0  # isolated readings: no fully valid block
    with pytest.raises(ValueError, match="no valid depth pixels"):
        twin_mesh(depth, intr)


# ----- bad input, through the CLI -----------------------------------------------------------


def _cli_line(scenario: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> str:
    code = main(["run", "--scenario", str(scenario), "--out", str(tmp_path / "out"), "-q", "--no-figures"])
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert code == 2
    assert len(lines) == 1, lines
    assert "Traceback" not in captured.err + captured.out
    assert not (tmp_path / "out").exists()  # nothing written half-way
    return lines[0]


def _npz(path: Path, **arrays: np.ndarray) -> Path:
    np.savez(path, **arrays)  # type: ignore[arg-type]
    return path


GOOD_POSE = np.eye(4)


def _bad_cases(tmp_path: Path) -> dict[str, tuple[str, str]]:
    """name -> (from_depth value, what the one line must contain)."""
    depth = np.full((480, 640), 900, dtype=np.uint16)
    return {
        "missing file": ("nope.npz", "not found"),
        "no valid pixels": (
            str(_npz(tmp_path / "empty.npz", pose=GOOD_POSE, depth_image=np.zeros((480, 640), np.uint16))),
            "no valid depth pixels",
        ),
        "saturated only": (
            str(
                _npz(tmp_path / "sat.npz", pose=GOOD_POSE, depth_image=np.full((480, 640), 65535, np.uint16))
            ),
            "no valid depth pixels",
        ),
        "no pose": (str(_npz(tmp_path / "nopose.npz", depth_image=depth)), "missing key 'pose'"),
        "pose 3x3": (
            str(_npz(tmp_path / "p33.npz", pose=np.eye(3), depth_image=depth)),
            "'pose' must be (4, 4)",
        ),
        "depth 1-D": (
            str(_npz(tmp_path / "d1.npz", pose=GOOD_POSE, depth_image=depth.ravel())),
            "'depth_image' must be (H, W)",
        ),
        "depth_m 3-D": (
            str(_npz(tmp_path / "d3.npz", pose=GOOD_POSE, depth_m=np.ones((480, 640, 3)))),
            "'depth_m' must be (H, W)",
        ),
        "depth shape vs camera": (
            str(_npz(tmp_path / "small.npz", pose=GOOD_POSE, depth_image=depth[:240, :320])),
            "240x320",
        ),
        "hand-eye shape": (
            str(_npz(tmp_path / "he.npz", pose=GOOD_POSE, depth_image=depth, T_flange_cam=np.eye(3))),
            "'T_flange_cam' must be (4, 4)",
        ),
        "not a path": ("", "expected the path"),
    }


@pytest.mark.parametrize(
    "case",
    [
        "missing file",
        "no valid pixels",
        "saturated only",
        "no pose",
        "pose 3x3",
        "depth 1-D",
        "depth_m 3-D",
        "depth shape vs camera",
        "hand-eye shape",
        "not a path",
    ],
)
def test_bad_from_depth_is_one_line_exit_2(
    case: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    value, expected = _bad_cases(tmp_path)[case]
    f = tmp_path / "bad.toml"
    f.write_text(_toml(value, TARGET_Q))
    line = _cli_line(f, tmp_path, capsys)
    assert "scene.from_depth" in line
    assert expected in line


def test_from_depth_excludes_feature_pose(reference_frame: Path, tmp_path: Path) -> None:
    with pytest.raises(ScenarioError, match=r"scene\.feature_pose"):
        _scenario(tmp_path, reference_frame, TARGET_Q, "feature_pose = { xyz = [0, 0, 1] }\n")


def test_twin_not_in_view_at_the_target(
    reference_frame: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A target.q that looks away from the recorded scene is refused (one line, exit 2)."""
    away = TARGET_Q.copy()
    away[0] -= 1.2  # turn the base by ~70 deg
    f = tmp_path / "away.toml"
    f.write_text(_toml(reference_frame, away))
    line = _cli_line(f, tmp_path, capsys)
    assert "scene.from_depth" in line and "target.q" in line


def test_example_scenario(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    """The shipped example loads where the reference data is, and says so in one line where not."""
    if (REPO.parent / "shared" / "reference" / "target_square_hole.npz").is_file():
        s = load_scenario(EXAMPLE)
        assert s.scene.from_depth is not None and s.controller.mode == "hybrid"
        assert s.scene.from_depth.q is not None
        np.testing.assert_allclose(s.target_q, s.scene.from_depth.q, atol=1e-6)
        assert [p.name for p in s.initial] == ["pose1", "pose2", "pose3", "pose4"]
    else:
        line = _cli_line(EXAMPLE, tmp_path, capsys)
        assert "scene.from_depth" in line and "not found" in line
