"""Figures from trajectories (docs/equations.md section 5, "Outputs the paper shows")."""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import matplotlib.image as mpimg
import numpy as np
import pytest

from geoservo import plots

#: the figures are drawn from simulated runs (a module fixture): end to end
pytestmark = pytest.mark.slow

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
T = 50
K = 5
H, W = 48, 64
FIG5_FILES = [
    "fig5_all.png",
    "fig5a_geodesic.png",
    "fig5b_delta_p.png",
    "fig5c_delta_R.png",
    "fig5d_input.png",
    "fig5e_kinetic.png",
]


def _plate_depth(shift: float, rng: np.random.Generator) -> np.ndarray:
    """A plate with a square hole at 0.3 m, a wall at 0.8 m, some invalid pixels."""
    yy, xx = np.mgrid[0:H, 0:W]
    cx, cy = W / 2 + shift * 20, H / 2 + shift * 10
    depth = np.full((H, W), 0.8)
    plate = (abs(xx - cx) < 20) & (abs(yy - cy) < 16)
    hole = (abs(xx - cx) < 7) & (abs(yy - cy) < 7)
    depth[plate & ~hole] = 0.3 + 0.1 * shift
    depth[rng.random((H, W)) < 0.1] = 0.0
    return depth


def make_traj(
    names: tuple[str, ...] = ("pose1", "pose2", "pose3", "pose4"),
    *,
    seed: int = 0,
    gain: float = 1.0,
    extras: bool = False,
) -> dict[str, Any]:
    rng = np.random.default_rng(seed)
    traj: dict[str, Any] = {"target_depth": _plate_depth(0.0, rng)}
    t = np.linspace(0.0, 5.0, T)
    for i, n in enumerate(names):
        a = gain * (0.3 + 0.15 * i)
        decay = np.exp(-t / (1.0 + 0.3 * i))
        traj[f"{n}_t"] = t
        traj[f"{n}_q"] = rng.normal(size=(T, 6))
        traj[f"{n}_qd"] = rng.normal(size=(T, 6))
        traj[f"{n}_T_base_flange"] = np.tile(np.eye(4), (T, 1, 1))
        traj[f"{n}_u"] = a * decay[:, None] * rng.normal(size=(T, 6))
        traj[f"{n}_H"] = 10 * a * decay + 1.0
        traj[f"{n}_H_d"] = 10 * a * decay**2
        traj[f"{n}_geodesic"] = a * decay
        traj[f"{n}_delta_p"] = 0.2 * (a * decay) ** 2
        traj[f"{n}_delta_R"] = 0.8 * (a * decay) ** 2
        traj[f"{n}_kinetic"] = a * t * decay**2
        traj[f"{n}_loop_ms"] = 4.0 + rng.gamma(2.0, 0.5 + 0.1 * i, size=T)
        steps = np.linspace(0, T - 1, K).astype(int)
        traj[f"{n}_depth_step"] = steps
        traj[f"{n}_depth_t"] = t[steps]
        traj[f"{n}_depth"] = np.stack([_plate_depth(gain * (0.5 - 0.1 * i) * decay[s], rng) for s in steps])
        if extras:
            traj[f"{n}_position_error"] = 0.1 * a * decay
            traj[f"{n}_rotation_error"] = 0.5 * a * decay
            traj[f"{n}_u_DC"] = rng.normal(size=(T, 6))
            traj[f"{n}_image_error"] = a * decay
    return traj


def assert_png(path: Path) -> np.ndarray:
    assert path.is_file(), path
    assert path.read_bytes()[:8] == PNG_MAGIC
    img = mpimg.imread(path)
    assert img.ndim == 3 and img.shape[0] > 50 and img.shape[1] > 50
    assert img.shape[2] in (3, 4)
    return img


# --------------------------------------------------------------------------- names


def test_run_names_basic() -> None:
    assert plots.run_names(make_traj()) == ["pose1", "pose2", "pose3", "pose4"]


def test_run_names_with_underscores_and_depth_t() -> None:
    traj = make_traj(("pose_1", "pose_2", "my_run_10", "my_run_9"))
    # N_depth_t must not give a spurious run "pose_1_depth"; natural order for numbers.
    assert plots.run_names(traj) == ["my_run_9", "my_run_10", "pose_1", "pose_2"]


def test_run_names_ignores_keys_without_geodesic() -> None:
    traj = {"a_t": np.zeros(3), "b_geodesic": np.zeros(3), "_geodesic": np.zeros(3)}
    assert plots.run_names(traj) == ["b"]


# --------------------------------------------------------------------------- figures
# Matplotlib draws are slow on small CI machines, so the full set of figures is made
# once per module (``full``) and once more from other, partly missing data (``partial``).

ALL_FILES = [
    *FIG5_FILES,
    "errors_mm_deg.png",
    *(f"fig4_pose{i}.png" for i in range(1, 5)),
    "energy_H_d.png",
    "loop_time.png",
]


@dataclass
class Written:
    out: Path
    paths: list[Path]
    open_figures: list[int]
    log: list[logging.LogRecord]


def _write(tmp: Path, traj: dict[str, Any]) -> Written:
    import matplotlib.pyplot as plt

    plt.close("all")
    records: list[logging.LogRecord] = []

    class Collect(logging.Handler):
        def emit(self, record: logging.LogRecord) -> None:
            records.append(record)

    handler = Collect(level=logging.WARNING)
    log = logging.getLogger("geoservo.plots")
    log.addHandler(handler)
    try:
        paths = plots.write_all_figures(traj, tmp)
    finally:
        log.removeHandler(handler)
    return Written(tmp, paths, list(plt.get_fignums()), records)


@pytest.fixture(scope="module")
def full(tmp_path_factory: pytest.TempPathFactory) -> Written:
    """All figures from 4 runs; runs 3 and 4 lack every array no figure needs.

    Also has zeros, a negative and a NaN where log axes are used, and for pose4 seven
    all-invalid depth frames.
    """
    traj = make_traj(extras=True)
    for n in ("pose3", "pose4"):
        for key in ("q", "qd", "T_base_flange", "H", "depth_step", "u_DC", "image_error"):
            del traj[f"{n}_{key}"]
    del traj["pose4_position_error"]
    # Non-positive and non-finite values on the log axes (energy, errors).
    traj["pose1_H_d"][30:] = 0.0
    traj["pose2_position_error"][5] = -1.0
    traj["pose2_rotation_error"][7] = np.nan
    # Fig. 4 with all pixels invalid and more frames than fit in one row.
    traj["pose4_depth"] = np.zeros((7, H, W))
    traj["pose4_depth_t"] = np.arange(7) * 0.5
    return _write(tmp_path_factory.mktemp("full") / "figs", traj)


@pytest.fixture(scope="module")
def partial(tmp_path_factory: pytest.TempPathFactory) -> Written:
    """Other data (different gains and noise), with some required arrays missing."""
    traj = make_traj(gain=2.0, seed=1)
    del traj["target_depth"]  # no Fig. 4 for any run
    for n in plots.run_names(traj):
        del traj[f"{n}_loop_ms"]  # no loop-time figure
        for key in ("delta_p", "delta_R", "kinetic"):
            del traj[f"{n}_{key}"]  # no panels (b), (c), (e)
    del traj["pose2_H_d"]  # energy figure without pose2
    del traj["pose3_u"]  # panel (d) without pose3
    return _write(tmp_path_factory.mktemp("partial"), traj)


def test_write_all_figures(full: Written) -> None:
    assert sorted(p.name for p in full.paths) == sorted(ALL_FILES)
    assert all(p.parent == full.out for p in full.paths)
    for name in ALL_FILES:
        img = assert_png(full.out / name)
        # Figure sizes at 120 dpi: at least 4 in wide.
        assert img.shape[1] >= 4 * plots.DPI
    # Fig. 5 all has five panels in a 15 in x 8 in figure.
    img = mpimg.imread(full.out / "fig5_all.png")
    assert img.shape[:2] == (8 * plots.DPI, 15 * plots.DPI)


def test_missing_optional_arrays_do_not_crash_or_warn(full: Written) -> None:
    assert full.log == []


def test_no_figures_left_open(full: Written, partial: Written) -> None:
    assert full.open_figures == []
    assert partial.open_figures == []


def test_missing_required_arrays_skip_with_warning(partial: Written) -> None:
    names = {p.name for p in partial.paths}
    assert names == {
        "fig5_all.png",
        "fig5a_geodesic.png",
        "fig5d_input.png",
        "energy_H_d.png",
    }
    for name in names:
        assert_png(partial.out / name)
    assert not (partial.out / "errors_mm_deg.png").exists()  # no optional plain errors
    text = "\n".join(r.getMessage() for r in partial.log)
    assert all(r.levelno == logging.WARNING for r in partial.log)
    for n in plots.run_names(make_traj()):
        assert f"Fig. 4 ({n}): missing arrays target_depth; skipped" in text
    assert "target_depth" in text
    assert "loop time: no run has loop_ms; skipped" in text
    for panel in ("b_delta_p", "c_delta_R", "e_kinetic"):
        assert f"fig5{panel}.png not written" in text
    assert "pose3_u" in text
    assert "pose2_H_d" in text


def test_content_depends_on_data(full: Written, partial: Written) -> None:
    for name in ["fig5_all.png", "fig5a_geodesic.png", "fig5d_input.png", "energy_H_d.png"]:
        ia, ib = mpimg.imread(full.out / name), mpimg.imread(partial.out / name)
        assert ia.shape == ib.shape, name
        assert not np.array_equal(ia, ib), name


def test_fig4_depends_on_the_frames(full: Written) -> None:
    a = mpimg.imread(full.out / "fig4_pose1.png")
    b = mpimg.imread(full.out / "fig4_pose2.png")
    assert a.shape == b.shape
    assert not np.array_equal(a, b)
    # Seven frames wrap onto a second row: a taller figure.
    c = mpimg.imread(full.out / "fig4_pose4.png")
    assert c.shape[0] > 1.5 * a.shape[0]


def test_from_npz(tmp_path: Path) -> None:
    path = tmp_path / "trajectories.npz"
    np.savez(path, **make_traj(("pose_1", "pose_2")))
    with np.load(path) as f:
        traj = dict(f)
    assert plots.run_names(traj) == ["pose_1", "pose_2"]
    assert_png(plots.plot_fig4(traj, "pose_1", tmp_path))


def test_individual_functions_raise_missing_data(tmp_path: Path) -> None:
    traj = make_traj()
    del traj["pose1_depth"]
    with pytest.raises(plots.MissingDataError, match="pose1_depth"):
        plots.plot_fig4(traj, "pose1", tmp_path)
    with pytest.raises(plots.MissingDataError):
        plots.plot_fig5({}, tmp_path)
    with pytest.raises(plots.MissingDataError):
        plots.plot_errors(traj, tmp_path)
    with pytest.raises(plots.MissingDataError):
        plots.plot_energy({"a_geodesic": np.zeros(3)}, tmp_path)
    assert list(tmp_path.iterdir()) == []


def test_energy_skips_runs_without_h_d(tmp_path: Path) -> None:
    """The classical baselines record H_d as NaN: no empty energy figure for them."""
    traj = make_traj(("pose1", "pose2"))
    traj["pose2_H_d"] = np.full(T, np.nan)
    assert_png(plots.plot_energy(traj, tmp_path))
    traj["pose1_H_d"] = np.full(T, np.nan)
    (tmp_path / "energy_H_d.png").unlink()
    with pytest.raises(plots.MissingDataError, match="no run has H_d"):
        plots.plot_energy(traj, tmp_path)
    assert not (tmp_path / "energy_H_d.png").exists()


def test_fig5d_is_the_input_without_gravity(tmp_path: Path) -> None:
    """Panel (d) plots u - u_gravity, which goes to zero where u itself settles on the
    gravity load; without u_gravity (older files) it falls back to u as logged."""
    traj = make_traj(("pose1",))
    t = traj["pose1_t"]
    gravity = np.tile([0.0, 0.0, 59.0, 5.0, 0.0, 0.0], (T, 1))
    traj["pose1_u"] = gravity + np.exp(-t)[:, None] * np.ones(6)
    traj["pose1_u_gravity"] = gravity
    out = plots._input_without_gravity(traj, "pose1", warn=True)
    assert out is not None and out[2]
    np.testing.assert_allclose(out[1][-1], np.exp(-t[-1]) * np.ones(6))
    assert np.linalg.norm(out[1][-1]) < 0.05
    del traj["pose1_u_gravity"]
    old = plots._input_without_gravity(traj, "pose1", warn=True)
    assert old is not None and not old[2]
    assert np.linalg.norm(old[1][-1, :3]) > 50
    img = assert_png(plots.plot_fig5(make_traj(("pose1",)), tmp_path)[3])
    assert img.shape[1] >= 9 * plots.DPI  # 2 x 2: norms above, signed components below


def test_energy_rises_count_only_what_the_injection_does_not_pay_for() -> None:
    hd = np.array([1.0, 0.9, 1.4, 1.3, 1.35])
    assert plots.energy_rises(hd, np.zeros(5)) == 2
    assert plots.energy_rises(hd, np.array([0.0, 0.0, 0.5, 0.0, 0.05])) == 0
    assert plots.energy_rises(hd, np.array([0.0, 0.0, 0.49, 0.0, 0.05])) == 1
