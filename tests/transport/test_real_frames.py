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

from geoservo.camera_model import CameraIntrinsics, depth_to_metres, valid_mask, warp_depth
from geoservo.lie import SE3, SO3
from geoservo.transport.image_error import ImageTermSettings, estimate_image_error, prepare_target
from geoservo.transport.measure import MeasureKind, MeasureSettings

INTR = CameraIntrinsics()


def _motion(t_cm: list[float], w_deg: list[float]) -> SE3:
    return SE3.from_rt(SO3.exp(np.radians(w_deg)).matrix, np.asarray(t_cm, dtype=float) / 100.0)


#: camera motions (camera frame; z is the optical axis): (translation cm, rotation deg)
MOTIONS = {
    "x+2 ry+1": _motion([2, 0, 0], [0, 1, 0]),
    "x-2 rz+2": _motion([-2, 0, 0], [0, 0, 2]),
    "y+2 rx-1": _motion([0, 2, 0], [-1, 0, 0]),
    "y-2 rz-2": _motion([0, -2, 0], [0, 0, -2]),
    "z+2 rz+3": _motion([0, 0, 2], [0, 0, 3]),
    "z-2 rz-3": _motion([0, 0, -2], [0, 0, -3]),
    "z+2 rx+2": _motion([0, 0, 2], [2, 0, 0]),
    "z-1.5 ry-2": _motion([0, 0, -1.5], [0, -2, 0]),
    "x+1 rx+3": _motion([1, 0, 0], [3, 0, 0]),
    "y-1 ry+3": _motion([0, -1, 0], [0, 3, 0]),
    "x+2 ry-3": _motion([2, 0, 0], [0, -3, 0]),
    "y-2 rx+3": _motion([0, -2, 0], [3, 0, 0]),
    "diagonal 2 cm, 3 deg": _motion(list(np.array([1, -1, 1]) * 2 / np.sqrt(3)),
                                    list(np.array([1, 1, 1]) * 3 / np.sqrt(3))),
    "x+1 z+1 rz+3": _motion([1, 0, 1], [0, 0, 3]),
}  # fmt: skip


def removed(delta: SE3, F: SE3) -> tuple[float, float]:
    """Percent of the translation and rotation removed by moving the camera by ``F^-1``."""
    res = delta @ F.inverse()
    t0, r0 = np.linalg.norm(delta.translation), SO3(delta.rotation).angle()
    t1, r1 = np.linalg.norm(res.translation), SO3(res.rotation).angle()
    return float(100.0 * (1 - t1 / t0)), float(100.0 * (1 - r1 / r0))


def _z16(depth_m: np.ndarray) -> np.ndarray:
    return np.clip(np.rint(depth_m * 1e3), 0, 65534).astype(np.uint16)


@pytest.fixture(scope="module")
def real(reference_dir: Path) -> dict[str, np.ndarray]:
    raw = np.load(reference_dir / "target_square_hole.npz")["depth_image"]
    metres = depth_to_metres(raw)
    frames = {name: _z16(warp_depth(metres, INTR, d.matrix)) for name, d in MOTIONS.items()}
    return {"target": raw, **frames}


def test_warp_is_exact_for_known_motions(real: dict[str, np.ndarray]) -> None:
    """The harness itself: identity reproduces the frame; a move along z shifts depth by it."""
    metres = depth_to_metres(real["target"])
    same = warp_depth(metres, INTR, np.eye(4))
    valid = valid_mask(metres, INTR)
    assert np.array_equal(same > 0, valid)
    assert np.max(np.abs(same[valid] - metres[valid])) < 1e-12
    back = warp_depth(metres, INTR, _motion([0, 0, -1], [0, 0, 0]).matrix)  # 1 cm backwards
    c = (slice(400, 420), slice(500, 520))  # on the plate, inside the image after the move
    both = (back[c] > 0) & (metres[c] > 0)
    assert both.mean() > 0.5
    assert np.median(back[c][both] - metres[c][both]) == pytest.approx(0.01, abs=2e-3)
    # nothing lands where the original had no reading or saw nothing: those read 0
    moved = warp_depth(metres, INTR, _motion([2, 0, 0], [0, 0, 0]).matrix)
    assert np.all(moved[:, -8:] == 0)  # the strip the original view did not see
    with pytest.raises(ValueError, match="4x4"):
        warp_depth(metres, INTR, np.eye(3))


def _check_kind(real: dict[str, np.ndarray], kind: MeasureKind, names: list[str]) -> None:
    settings = ImageTermSettings(measure=MeasureSettings(kind=kind))
    target = prepare_target(real["target"], INTR, settings)
    table = {}
    for name in names:
        err = estimate_image_error(real[name], INTR, target, settings)
        table[name] = removed(MOTIONS[name], err.F)
    bad = {n: v for n, v in table.items() if not (v[0] >= 70.0 and v[1] >= 50.0)}
    assert not bad, f"{kind}: not a contraction on the real frame: {bad}"


def test_one_solve_contracts_on_the_real_frame_grid(real: dict[str, np.ndarray]) -> None:
    _check_kind(real, "grid", list(MOTIONS))


@pytest.mark.slow
def test_one_solve_contracts_on_the_real_frame_cloud(real: dict[str, np.ndarray]) -> None:
    _check_kind(real, "cloud", list(MOTIONS))


def test_transport_command_json_on_a_real_motion(real: dict[str, np.ndarray], tmp_path: Path) -> None:
    """``geoservo transport TARGET CURRENT --json``: the same F, contracting, machine-readable."""
    name = "z-2 rz-3"
    np.savez(tmp_path / "t.npz", depth_image=real["target"])
    np.savez(tmp_path / "c.npz", depth_image=real[name])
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
