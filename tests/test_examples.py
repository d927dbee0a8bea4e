"""The examples in examples/ run and print what they say (each one, as a newcomer would)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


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


