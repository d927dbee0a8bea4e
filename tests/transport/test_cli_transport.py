"""``geoservo transport``: on the real reference frames, with --plot, and bad files."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import pytest

from geoservo.cli_transport import register


def _run(argv: list[str]) -> int:
    p = argparse.ArgumentParser()
    sub = p.add_subparsers(dest="command", required=True)
    register(sub)
    args = p.parse_args(["transport", *argv])
    return int(args.func(args))


def test_target_against_itself(reference_dir: Path, capsys: pytest.CaptureFixture[str]) -> None:
    t = str(reference_dir / "target_square_hole.npz")
    assert _run([t, t]) == 0
    out = capsys.readouterr().out
    for key in ("iterations:", "marginal error:", "cost:", "time:", "translation (mm)", "[ "):
        assert key in out
    assert "band 0.7" in out  # the auto band around the real plate at ~0.87-0.95 m


def test_real_initial_frame_with_plot(
    reference_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    t = str(reference_dir / "target_square_hole.npz")
    c = str(reference_dir / "initial_pose_2.npz")
    fig = tmp_path / "ot.png"
    argv = [t, c, "--band", "0.1", "4.0", "--resolution", "30", "40", "--plot", str(fig)]
    assert _run(argv) == 0
    out = capsys.readouterr().out
    assert "F (current camera frame" in out and "wrote" in out
    assert fig.is_file() and fig.stat().st_size > 10_000
    assert _run([t, c, "--kind", "cloud", "--band", "0.1", "4.0", "--resolution", "15", "20"]) == 0


def test_bad_files_are_one_line_errors(
    reference_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    t = str(reference_dir / "target_square_hole.npz")
    garbage = tmp_path / "garbage.npz"
    garbage.write_bytes(b"not a zip")
    nodepth = tmp_path / "nodepth.npz"
    np.savez(nodepth, pose=np.eye(4))
    small = tmp_path / "small.npz"
    np.savez(small, depth_m=np.full((240, 320), 0.9))
    empty = tmp_path / "empty.npz"
    np.savez(empty, depth_image=np.zeros((480, 640), np.uint16))
    cases = [
        ([str(tmp_path / "missing.npz"), t], "no such file"),
        ([str(garbage), t], "not a readable npz"),
        ([str(nodepth), t], "no depth"),
        ([t, str(small)], "differs from the target"),
        ([str(empty), t], "no valid depth"),
        ([t, str(reference_dir / "initial_pose_1.npz")], "no valid depth inside the region"),
    ]
    for argv, msg in cases:
        assert _run(argv) == 2, argv
        err = capsys.readouterr().err.strip()
        assert err.startswith("geoservo: error:") and msg in err, err
        assert "\n" not in err
