"""The image error on the real RealSense target frame, moved by known camera motions.

Harness (issue: the image term on real scenes): the real taught frame of
``../shared/reference/target_square_hole.npz`` (a surface that fills the view at ~0.91 m,
tilted, a square recess, 21 % saturated pixels) is warped by a known camera motion
``Delta`` (:func:`geoservo.camera_model.warp_depth`: back-project, move, forward-project with
a z-buffer, 0 where nothing lands, as a RealSense reports it), stored as z16 millimetres
like the recording, and the default-settings estimate ``F`` must remove at least 70 % of the
translation and 50 % of the rotation (the camera moved by ``F^-1``), for every motion and
both measure kinds. The motions cover translations along and turns about every axis,
including the optical axis (z), up to 2 cm and 3 deg.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from geoservo.camera_model import CameraIntrinsics, depth_to_metres, depth_to_z16, valid_mask, warp_depth
from geoservo.lie import SE3
from geoservo.transport.contraction import MOTIONS, camera_motion, contraction_table, removed
from geoservo.transport.image_error import ImageTermSettings
from geoservo.transport.measure import MeasureKind, MeasureSettings

INTR = CameraIntrinsics()


@pytest.fixture(scope="module")
def real(reference_dir: Path) -> dict[str, np.ndarray]:
    raw = np.load(reference_dir / "target_square_hole.npz")["depth_image"]
    return {"target": raw}


def test_warp_is_exact_for_known_motions(real: dict[str, np.ndarray]) -> None:
    """The harness itself: identity reproduces the frame; a move along z shifts depth by it."""
    metres = depth_to_metres(real["target"])
    same = warp_depth(metres, INTR, np.eye(4))
    valid = valid_mask(metres, INTR)
    assert np.array_equal(same > 0, valid)
    assert np.max(np.abs(same[valid] - metres[valid])) < 1e-12
    back = warp_depth(metres, INTR, camera_motion([0, 0, -1], [0, 0, 0]).matrix)  # 1 cm backwards
    c = (slice(400, 420), slice(500, 520))  # on the plate, inside the image after the move
    both = (back[c] > 0) & (metres[c] > 0)
    assert both.mean() > 0.5
    assert np.median(back[c][both] - metres[c][both]) == pytest.approx(0.01, abs=2e-3)
    # nothing lands where the original had no reading or saw nothing: those read 0
    moved = warp_depth(metres, INTR, camera_motion([2, 0, 0], [0, 0, 0]).matrix)
    assert np.all(moved[:, -8:] == 0)  # the strip the original view did not see
    with pytest.raises(ValueError, match="4x4"):
        warp_depth(metres, INTR, np.eye(3))


def _check_kind(real: dict[str, np.ndarray], kind: MeasureKind, names: list[str]) -> None:
    settings = ImageTermSettings(measure=MeasureSettings(kind=kind))
    rows = contraction_table(real["target"], INTR, settings, {n: MOTIONS[n] for n in names})
    assert [r.motion for r in rows] == names
    bad = {r.motion: (r.translation_removed, r.rotation_removed) for r in rows
           if not (r.translation_removed >= 70.0 and r.rotation_removed >= 50.0)}  # fmt: skip
    assert not bad, f"{kind}: not a contraction on the real frame: {bad}"


def test_one_solve_contracts_on_the_real_frame_grid(real: dict[str, np.ndarray]) -> None:
    _check_kind(real, "grid", list(MOTIONS))


@pytest.mark.slow
def test_one_solve_contracts_on_the_real_frame_cloud(real: dict[str, np.ndarray]) -> None:
    _check_kind(real, "cloud", list(MOTIONS))


@pytest.mark.slow
def test_transport_command_json_on_a_realcamera_motion(real: dict[str, np.ndarray], tmp_path: Path) -> None:
    """``geoservo transport TARGET CURRENT --json``: the same F, contracting, machine-readable."""
    name = "z-2 rz-3"
    np.savez(tmp_path / "t.npz", depth_image=real["target"])
    moved = warp_depth(depth_to_metres(real["target"]), INTR, MOTIONS[name].matrix)
    np.savez(tmp_path / "c.npz", depth_image=depth_to_z16(moved))
    out = subprocess.run(
        [sys.executable, "-m", "geoservo.cli", "transport", str(tmp_path / "t.npz"),
         str(tmp_path / "c.npz"), "--json"],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr
    doc = json.loads(out.stdout)
    F = SE3.from_matrix(np.asarray(doc["F"]), project=True)
    tr, rot = removed(MOTIONS[name], F)
    assert tr >= 70.0 and rot >= 50.0
    assert doc["converged"] is True and doc["kind"] == "grid"
    # the human-readable block is still there without --json
    text = subprocess.run(
        [sys.executable, "-m", "geoservo.cli", "transport", str(tmp_path / "t.npz"), str(tmp_path / "c.npz")],
        capture_output=True, text=True, timeout=300,
    ).stdout  # fmt: skip
    assert "F (current camera frame -> target camera frame" in text and "translation (mm)" in text
