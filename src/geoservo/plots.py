"""Figures from a run's trajectories (the paper's Fig. 4 and Fig. 5, energy, loop time).

Plotting lives apart from the math: every function here takes the *content* of a
``trajectories.npz`` as a mapping (``dict(np.load(path))`` or the in-memory dict the
runner builds) and writes PNG files. Matplotlib is imported lazily inside the
functions and always with the non-interactive ``Agg`` backend; nothing is shown.

Keys, for each run name ``N`` (for instance ``"pose1"``):

- ``N_t`` (T,) time, s
- ``N_q`` (T, n), ``N_qd`` (T, n) joint angles (rad) and rates (rad/s), n the arm's joints
- ``N_T_base_flange`` (T, 4, 4) flange pose in the base frame, m
- ``N_u`` (T, 6) applied wrench, force (N) then torque (N m)
- ``N_H``, ``N_H_d`` (T,) Hamiltonian and desired (shaped) energy against the target in
  use, J; optional ``N_H_d_taught`` (against the taught pose) and ``N_energy_injected``
  (energy injected by target updates since the previous row), J
- optional ``N_u_gravity`` (T, 6), the gravity part of ``N_u`` (what the law added: zero where the
  arm compensates gravity itself); Fig. 5(d) plots ``N_u - N_u_gravity``
- ``N_geodesic``, ``N_delta_p``, ``N_delta_R`` (T,) the paper's distance ``d`` and its
  two parts (paper Appendix B; dimensionless, as the paper reports them)
- ``N_kinetic`` (T,) kinetic energy, J
- ``N_loop_ms`` (T,) wall time of one camera frame of the loop (read or render the depth
  frame, compute the command), ms
- ``N_depth`` (K, H, W) depth frames, m (0 = invalid), at times ``N_depth_t`` (K,) s and
  step indices ``N_depth_step`` (K,)
- optional: ``N_position_error`` (T) m, ``N_rotation_error`` (T) rad, ``N_u_DC`` (T, 6),
  ``N_image_error`` (T)

and the run-wide ``target_depth`` (H, W), m.

A run is any prefix ``P`` for which ``P + "_geodesic"`` is a key.
"""

from __future__ import annotations

import functools
import logging
import re
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

__all__ = [
    "MissingDataError",
    "energy_rises",
    "plot_energy",
    "plot_errors",
    "plot_fig4",
    "plot_fig5",
    "plot_loop_time",
    "run_names",
    "write_all_figures",
]

log = logging.getLogger(__name__)

Trajectories = Mapping[str, Any]

DPI = 120
_PNG_KWARGS = {"compress_level": 3}  # faster to write, files stay small
_RUN_KEY = "_geodesic"


class MissingDataError(KeyError):
    """A figure's required arrays are absent from the trajectories."""


# --------------------------------------------------------------------------- helpers


def _pyplot() -> Any:
    """Import ``matplotlib.pyplot`` on the non-interactive Agg backend."""
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def _natural_key(name: str) -> list[Any]:
    """Sort key that orders ``pose2`` before ``pose10``."""
    return [int(tok) if tok.isdigit() else tok for tok in re.split(r"(\d+)", name)]


def run_names(traj: Trajectories) -> list[str]:
    """Run names in ``traj``: the prefixes ``P`` with a ``P + "_geodesic"`` key.

    Names may themselves contain underscores (``"pose_1"``). Returned in natural order
    (``pose2`` before ``pose10``).
    """
    names = [k[: -len(_RUN_KEY)] for k in traj if k.endswith(_RUN_KEY) and len(k) > len(_RUN_KEY)]
    return sorted(set(names), key=_natural_key)


def _get(traj: Trajectories, key: str) -> np.ndarray | None:
    value = traj.get(key)
    return None if value is None else np.asarray(value)


def _require(traj: Trajectories, keys: Sequence[str], what: str) -> list[np.ndarray]:
    missing = [k for k in keys if k not in traj]
    if missing:
        raise MissingDataError(f"{what}: missing arrays {', '.join(missing)}")
    return [np.asarray(traj[k]) for k in keys]


def _series(
    traj: Trajectories, name: str, key: str, what: str, *, warn: bool = True
) -> tuple[np.ndarray, np.ndarray] | None:
    """``(t, y)`` for run ``name`` and array suffix ``key``, or None (with a warning)."""
    t = _get(traj, f"{name}_t")
    y = _get(traj, f"{name}_{key}")
    if t is None or y is None:
        if warn:
            missing = [k for k, v in ((f"{name}_t", t), (f"{name}_{key}", y)) if v is None]
            log.warning("%s: run %r skipped, missing %s", what, name, ", ".join(missing))
        return None
    n = min(len(t), len(y))
    if warn and (n != len(t) or n != len(y)):
        log.warning(
            "%s: run %r has %d times but %d samples of %r; using the first %d",
            what,
            name,
            len(t),
            len(y),
            key,
            n,
        )
    return t[:n].astype(float), y[:n].astype(float)


def _save(fig: Figure, path: Path) -> Path:
    plt = _pyplot()
    try:
        fig.tight_layout()
        fig.savefig(path, dpi=DPI, pil_kwargs=_PNG_KWARGS)
    finally:
        plt.close(fig)
    log.info("wrote %s", path)
    return path


def _style(ax: Axes, ylabel: str, title: str, *, legend: bool = True) -> None:
    ax.set_xlabel("time t (s)")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(True, alpha=0.3)
    if legend and ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize="small")


def _positive_for_log(y: np.ndarray) -> np.ndarray:
    """Values for a log axis: non-positive and non-finite entries become NaN (gaps)."""
    out = np.array(y, dtype=float)
    out[~np.isfinite(out) | (out <= 0.0)] = np.nan
    return out


def _colours(names: Sequence[str]) -> dict[str, Any]:
    plt = _pyplot()
    cycle = plt.get_cmap("tab10")
    return {n: cycle(i % 10) for i, n in enumerate(names)}


# --------------------------------------------------------------------------- Fig. 5


_Draw = Callable[[Trajectories, Sequence[str], dict[str, Any], list["Axes"], bool], bool]
"""Draws a panel on the given axes for the given runs; returns whether anything was drawn."""


@dataclass(frozen=True)
class _Panel:
    """One Fig. 5 panel: which arrays it draws and how."""

    tag: str
    file: str
    draw: _Draw
    n_axes: int = 1


def _draw_scalar(key: str, ylabel: str, title: str) -> _Draw:
    def draw(
        traj: Trajectories,
        names: Sequence[str],
        colours: dict[str, Any],
        axes: list[Axes],
        warn: bool,
    ) -> bool:
        ax = axes[0]
        drawn = False
        for name in names:
            s = _series(traj, name, key, f"Fig. 5 {key}", warn=warn)
            if s is None:
                continue
            ax.plot(s[0], s[1], color=colours[name], label=name, lw=1.6)
            drawn = True
        _style(ax, ylabel, title)
        return drawn

    return draw


def _input_without_gravity(
    traj: Trajectories, name: str, warn: bool
) -> tuple[np.ndarray, np.ndarray, bool] | None:
    """``(t, u - u_gravity, gravity_removed)`` for run ``name``: the paper's Fig. 5(d)
    input, the wrench of ``u_ES + u_DI (+ u_DC)`` without the gravity wrench."""
    s = _series(traj, name, "u", "Fig. 5 u", warn=warn)
    if s is None:
        return None
    t, u = s
    if u.ndim != 2 or u.shape[1] != 6:
        if warn:
            log.warning("Fig. 5 u: run %r has u of shape %s, not (T, 6)", name, u.shape)
        return None
    g = _get(traj, f"{name}_u_gravity")
    if g is None or np.shape(g) != np.shape(u):
        return t, u, False  # an older file: u as logged, gravity included
    return t, u - np.asarray(g, dtype=float)[: len(u)], True


_COMPONENT_STYLES = ("-", "--", ":")


def _draw_input(
    traj: Trajectories,
    names: Sequence[str],
    colours: dict[str, Any],
    axes: list[Axes],
    warn: bool,
) -> bool:
    """(d) input u_t without gravity: norms of force (N) and torque (N m), and their
    signed components (x solid, y dashed, z dotted). Axes: force norm, torque norm,
    force components, torque components."""
    ax_f, ax_m, ax_fc, ax_mc = axes
    drawn = False
    removed = True
    for name in names:
        s = _input_without_gravity(traj, name, warn)
        if s is None:
            continue
        t, u, no_gravity = s
        removed &= no_gravity
        c = colours[name]
        ax_f.plot(t, np.linalg.norm(u[:, :3], axis=1), color=c, label=name, lw=1.6)
        ax_m.plot(t, np.linalg.norm(u[:, 3:], axis=1), color=c, label=name, lw=1.6)
        for i, style in enumerate(_COMPONENT_STYLES):
            ax_fc.plot(t, u[:, i], color=c, ls=style, lw=1.0)
            ax_mc.plot(t, u[:, 3 + i], color=c, ls=style, lw=1.0)
        drawn = True
    what = "without gravity" if removed else "(gravity included: no u_gravity)"
    _style(ax_f, r"force $\|\mathbf{f}_t\|$ (N)", rf"(d) input $\mathbf{{u}}_t$ {what}: force")
    _style(ax_m, r"torque $\|\mathbf{m}_t\|$ (N m)", rf"(d) input $\mathbf{{u}}_t$ {what}: torque")
    _style(ax_fc, r"$f_x, f_y, f_z$ (N)", "(d) force components (x -, y --, z :)", legend=False)
    _style(ax_mc, r"$m_x, m_y, m_z$ (N m)", "(d) torque components (x -, y --, z :)", legend=False)
    for ax in (ax_fc, ax_mc):
        ax.axhline(0.0, color="0.5", lw=0.6)
    return drawn


_FIG5_PANELS: tuple[_Panel, ...] = (
    _Panel(
        "a",
        "fig5a_geodesic.png",
        _draw_scalar("geodesic", r"$d(g_t, g^*)$ (dimensionless)", "(a) geodesic distance d"),
    ),
    _Panel(
        "b",
        "fig5b_delta_p.png",
        _draw_scalar("delta_p", r"$\delta_p(g_t, g^*)$ (dimensionless)", r"(b) position term $\delta_p$"),
    ),
    _Panel(
        "c",
        "fig5c_delta_R.png",
        _draw_scalar("delta_R", r"$\delta_R(g_t, g^*)$ (dimensionless)", r"(c) rotation term $\delta_R$"),
    ),
    _Panel("d", "fig5d_input.png", _draw_input, n_axes=4),
    _Panel(
        "e",
        "fig5e_kinetic.png",
        _draw_scalar("kinetic", r"kinetic energy $E_t$ (J)", "(e) kinetic energy"),
    ),
)


def plot_fig5(traj: Trajectories, out_dir: Path) -> list[Path]:
    """The paper's Fig. 5, one curve per run (legend = run names), x axis time in s.

    Panels: (a) the paper's geodesic distance ``d`` (dimensionless); (b) ``delta_p`` and
    (c) ``delta_R``, its position and rotation terms (dimensionless, the paper's metric
    ``G = Mt^-1``); (d) the input ``u_t`` as the paper plots it, without the gravity
    wrench (``N_u - N_u_gravity``: ``u_ES + u_DI (+ u_DC)`` less ``J_b^-T G``), which goes
    to zero at the target: the norm of its force part (N) and of its torque part
    (N m), with their signed components below; (e) kinetic energy (J).

    Writes ``fig5_all.png`` (all panels: a b c on top, d-force d-torque e below) and one
    PNG per panel (``fig5a_geodesic.png``, ``fig5b_delta_p.png``, ``fig5c_delta_R.png``,
    ``fig5d_input.png``, ``fig5e_kinetic.png``). A panel with no data for any run is
    not written (warning) and left blank in ``fig5_all.png``. Where plain position or
    rotation errors exist also writes ``errors_mm_deg.png`` (see :func:`plot_errors`).

    Returns the paths written. Raises :class:`MissingDataError` if there are no runs.
    """
    plt = _pyplot()
    names = run_names(traj)
    if not names:
        raise MissingDataError("Fig. 5: no runs (no key ends in '_geodesic')")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    colours = _colours(names)
    written: list[Path] = []

    # One PNG per panel.
    for panel in _FIG5_PANELS:
        if panel.n_axes == 1:
            fig, ax = plt.subplots(figsize=(5.0, 3.6))
            axes = [ax]
        else:  # 2 x (n_axes / 2): top row first
            fig, axs = plt.subplots(2, panel.n_axes // 2, figsize=(9.0, 6.0), sharex=True)
            axes = list(np.asarray(axs).reshape(-1))
        if panel.draw(traj, names, colours, axes, True):
            top = axes[: max(1, panel.n_axes // 2)] if panel.n_axes > 1 else []
            for ax in top:
                ax.set_xlabel("")  # shared time axis: label only the bottom row
            written.append(_save(fig, out_dir / panel.file))
        else:
            plt.close(fig)
            log.warning("Fig. 5 %s: no run has the data, %s not written", panel.tag, panel.file)

    # All panels together: a b c / d-force d-torque e.
    fig = plt.figure(figsize=(15.0, 8.0))
    gs = fig.add_gridspec(2, 3)
    d_force = gs[1, 0].subgridspec(2, 1, hspace=0.6)
    d_torque = gs[1, 1].subgridspec(2, 1, hspace=0.6)
    cells = {
        "a": [fig.add_subplot(gs[0, 0])],
        "b": [fig.add_subplot(gs[0, 1])],
        "c": [fig.add_subplot(gs[0, 2])],
        "d": [
            fig.add_subplot(d_force[0]),
            fig.add_subplot(d_torque[0]),
            fig.add_subplot(d_force[1]),
            fig.add_subplot(d_torque[1]),
        ],
        "e": [fig.add_subplot(gs[1, 2])],
    }
    any_drawn = False
    for panel in _FIG5_PANELS:
        # Warnings for missing runs were already given for the per-panel files.
        drawn = panel.draw(traj, names, colours, cells[panel.tag], False)
        any_drawn |= drawn
        if not drawn:
            for ax in cells[panel.tag]:
                ax.text(0.5, 0.5, "no data", ha="center", va="center", transform=ax.transAxes)
    fig.suptitle("Fig. 5: servo runs")
    if any_drawn:
        written.append(_save(fig, out_dir / "fig5_all.png"))
    else:
        plt.close(fig)
        log.warning("Fig. 5: no panel has data, fig5_all.png not written")

    if any(f"{n}_position_error" in traj or f"{n}_rotation_error" in traj for n in names):
        written.append(plot_errors(traj, out_dir))
    return written


def plot_errors(traj: Trajectories, out_dir: Path) -> Path:
    """Plain pose errors per run, log-y: position error (mm) and rotation error (deg).

    Uses the optional ``N_position_error`` (m, plotted in mm) and ``N_rotation_error``
    (rad, plotted in deg). Writes ``errors_mm_deg.png``. Raises
    :class:`MissingDataError` if no run has either array.
    """
    plt = _pyplot()
    names = run_names(traj)
    colours = _colours(names)
    fig, (ax_p, ax_r) = plt.subplots(1, 2, figsize=(10.0, 3.8))
    drawn = False
    for name in names:
        t = _get(traj, f"{name}_t")
        if t is None:
            continue
        for ax, key, scale in (
            (ax_p, "position_error", 1e3),
            (ax_r, "rotation_error", 180 / np.pi),
        ):
            y = _get(traj, f"{name}_{key}")
            if y is None:
                continue
            n = min(len(t), len(y))
            ax.plot(
                t[:n],
                _positive_for_log(y[:n] * scale),
                color=colours[name],
                label=name,
                lw=1.6,
            )
            drawn = True
    if not drawn:
        plt.close(fig)
        raise MissingDataError("errors: no run has position_error or rotation_error")
    for ax in (ax_p, ax_r):
        ax.set_yscale("log")
    _style(ax_p, "position error (mm)", r"position error $\|x - x^*\|$")
    _style(ax_r, "rotation error (deg)", r"rotation error $\angle(R^{*T} R)$")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    return _save(fig, out_dir / "errors_mm_deg.png")


# --------------------------------------------------------------------------- Fig. 4


def _valid_depth(depth: np.ndarray) -> np.ma.MaskedArray:
    """Depth (m) with invalid pixels (0, negative, non-finite) masked."""
    d = np.asarray(depth, dtype=float)
    return np.ma.masked_where(~np.isfinite(d) | (d <= 0.0), d)


def _depth_edges(depth: np.ma.MaskedArray, threshold: float, grow: int) -> np.ndarray:
    """Pixels at a depth jump above ``threshold`` (m) to a valid 4-neighbour.

    Jumps to invalid pixels are not edges. ``grow`` > 1 thickens the edges to about
    ``grow`` pixels so that they survive the downsampling of a small panel.
    """
    d = np.ma.filled(depth, np.nan)
    edges = np.zeros(d.shape, dtype=bool)
    with np.errstate(invalid="ignore"):
        dy = np.abs(np.diff(d, axis=0)) > threshold
        dx = np.abs(np.diff(d, axis=1)) > threshold
    edges[:-1, :] |= dy
    edges[1:, :] |= dy
    edges[:, :-1] |= dx
    edges[:, 1:] |= dx
    for _ in range(max(0, grow - 1) // 2):
        e = edges.copy()
        e[1:, :] |= edges[:-1, :]
        e[:-1, :] |= edges[1:, :]
        e[:, 1:] |= edges[:, :-1]
        e[:, :-1] |= edges[:, 1:]
        edges = e
    return edges


EDGE_COLOUR = "#ff00ff"


def plot_fig4(traj: Trajectories, name: str, out_dir: Path) -> Path:
    """The paper's Fig. 4 for run ``name``: its K depth frames side by side.

    Each panel shows the target depth map (``target_depth``, m) in grayscale with the
    current frame (``N_depth[k]``, m) over it as a semi-transparent colour map (one
    colour scale for all panels, from the 2nd to the 95th percentile of the valid
    depths, colour bar in m) and the current frame's depth edges
    (jumps of more than 2 cm or 5 % of the depth range) in magenta, so that the shift
    of the feature against the target shows. Invalid pixels (0 or non-finite) are
    transparent (white where both maps are invalid). Panels are titled with the
    frame's time t (s) and step index; more than five frames wrap onto further rows.
    Writes ``fig4_<name>.png``; raises :class:`MissingDataError` if ``N_depth``,
    ``N_depth_t`` or ``target_depth`` is missing.
    """
    plt = _pyplot()
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import ListedColormap, Normalize

    depth, depth_t, target = _require(
        traj, [f"{name}_depth", f"{name}_depth_t", "target_depth"], f"Fig. 4 ({name})"
    )
    steps = _get(traj, f"{name}_depth_step")
    if depth.ndim == 2:
        depth = depth[None]
    k = depth.shape[0]
    if k == 0:
        raise MissingDataError(f"Fig. 4 ({name}): no depth frames")

    tgt = _valid_depth(target)
    frames = [_valid_depth(depth[i]) for i in range(k)]
    valid = np.concatenate([f.compressed() for f in [tgt, *frames]])
    if valid.size:
        vmin, vmax = (float(v) for v in np.percentile(valid, [2.0, 95.0]))
    else:
        vmin, vmax = 0.0, 1.0
    if vmax <= vmin:
        vmax = vmin + 1e-3
    norm = Normalize(vmin=vmin, vmax=vmax)

    ncols = min(k, 5)
    nrows = int(np.ceil(k / ncols))
    h, w = tgt.shape
    panel_w = 3.2
    panel_h = panel_w * h / w + 0.5
    fig, axs = plt.subplots(
        nrows, ncols, figsize=(panel_w * ncols + 1.2, panel_h * nrows + 0.4), squeeze=False
    )
    transparent = (0.0, 0.0, 0.0, 0.0)
    # Gray from near-black to light gray, so that the farthest depth stays distinct
    # from the white shown where neither map has a valid pixel.
    gray = ListedColormap(plt.get_cmap("gray")(np.linspace(0.05, 0.8, 256))).with_extremes(bad=transparent)
    colour = plt.get_cmap("turbo").with_extremes(bad=transparent)
    edge_cmap = ListedColormap([EDGE_COLOUR]).with_extremes(bad=transparent)
    grow = int(np.ceil(w / (panel_w * DPI)))
    threshold = max(0.02, 0.05 * (vmax - vmin))
    for i, ax in enumerate(axs.flat):
        ax.set_xticks([])
        ax.set_yticks([])
        if i >= k:
            ax.axis("off")
            continue
        ax.set_facecolor("white")
        ax.imshow(tgt, cmap=gray, norm=norm, interpolation="antialiased")
        ax.imshow(frames[i], cmap=colour, norm=norm, alpha=0.5, interpolation="antialiased")
        edges = _depth_edges(frames[i], threshold, grow)
        ax.imshow(
            np.ma.masked_where(~edges, np.ones(edges.shape)),
            cmap=edge_cmap,
            vmin=0.0,
            vmax=1.0,
            interpolation="nearest",
        )
        t_i = float(depth_t[i]) if i < len(depth_t) else float("nan")
        title = f"t = {t_i:.2f} s"
        if steps is not None and i < len(steps):
            title += f" (step {int(steps[i])})"
        ax.set_title(title, fontsize="medium")
    cbar = fig.colorbar(
        ScalarMappable(norm=norm, cmap=colour),
        ax=axs.ravel().tolist(),
        shrink=0.85,
        pad=0.02,
        extend="both",
    )
    cbar.set_label("depth (m)")
    fig.suptitle(f"Fig. 4 ({name}): depth frame (colour, its edges magenta) over the target depth (gray)")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / f"fig4_{name}.png"
    # The colour bar spans several axes, which tight_layout cannot place: save directly.
    try:
        fig.savefig(path, dpi=DPI, pil_kwargs=_PNG_KWARGS, bbox_inches="tight")
    finally:
        plt.close(fig)
    log.info("wrote %s", path)
    return path


# --------------------------------------------------------------------------- energy, loop time


def energy_rises(H_d: np.ndarray, injected: np.ndarray, rel_tol: float = 1e-9) -> int:
    """Rows where ``H_d[k+1] - H_d[k] > injected[k+1]`` by more than ``rel_tol`` of the
    largest ``|H_d|`` (at least 1 J): the hybrid inequality's failures (pose mode:
    ``injected = 0``, Theorem 1's)."""
    hd = np.asarray(H_d, dtype=float)
    inj = np.asarray(injected, dtype=float)
    tol = rel_tol * max(1.0, float(np.nanmax(np.abs(hd))))
    return int(np.sum(np.diff(hd) - inj[1:] > tol))


def plot_energy(traj: Trajectories, out_dir: Path) -> Path:
    """Desired energy ``H_d`` (J) per run against time (s), log-y, and the energy injected.

    ``N_H_d`` is ``H_d`` against the target the law uses: the taught pose (pose mode;
    Theorem 1: non-increasing) or, in hybrid mode, the target estimate ``g_hat``, whose
    updates inject ``N_energy_injected`` (J per row). The hybrid inequality is
    ``N_H_d[k+1] - N_H_d[k] <= N_energy_injected[k+1]``; a label counts the rows where it
    fails by more than 1e-9 of the run's largest ``H_d``. Where any run has
    ``N_energy_injected``, a second axis shows its running sum and ``N_H_d_taught``
    (against the taught pose) is drawn thin and dotted. Non-positive samples are gaps on
    the log axis. Writes ``energy_H_d.png``; raises :class:`MissingDataError` if no run
    has ``N_H_d``.
    """
    plt = _pyplot()
    names = run_names(traj)
    colours = _colours(names)
    hybrid = any(f"{n}_energy_injected" in traj for n in names)
    if hybrid:
        fig, (ax, ax_inj) = plt.subplots(2, 1, figsize=(6.5, 6.0), sharex=True)
    else:
        fig, ax = plt.subplots(figsize=(6.0, 4.0))
    drawn = False
    for name in names:
        s = _series(traj, name, "H_d", "energy H_d")
        if s is None or not np.isfinite(s[1]).any():  # the classical baselines have no H_d (NaN)
            continue
        t, hd = s
        inj = _get(traj, f"{name}_energy_injected")
        budget = np.zeros(len(hd)) if inj is None else np.asarray(inj, dtype=float)[: len(hd)]
        if len(budget) != len(hd):
            budget = np.zeros(len(hd))
        rises = energy_rises(hd, budget)
        label = name if rises == 0 else f"{name} ({rises} rises)"
        ax.plot(t, _positive_for_log(hd), color=colours[name], label=label, lw=1.6)
        if hybrid:
            taught = _series(traj, name, "H_d_taught", "energy H_d", warn=False)
            if taught is not None and inj is not None:
                ax.plot(taught[0], _positive_for_log(taught[1]), color=colours[name], ls=":", lw=1.0)
            ax_inj.plot(t, np.cumsum(budget), color=colours[name], label=name, lw=1.4)
        drawn = True
    if not drawn:
        plt.close(fig)
        raise MissingDataError("energy: no run has H_d")
    ax.set_yscale("log")
    if hybrid:
        _style(ax, "H_d (J)", "H_d against the target in use (dotted: against the taught pose)")
        ax.set_xlabel("")
        _style(ax_inj, "energy injected (J)", "running sum of the energy injected by target updates")
    else:
        _style(ax, "H_d (J)", "desired energy H_d (Theorem 1: non-increasing)")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    return _save(fig, out_dir / "energy_H_d.png")


def plot_loop_time(traj: Trajectories, out_dir: Path) -> Path:
    """Loop time per step (ms) per run: per-step trace (left) and histogram (right).

    The median of each run is marked (dashed line, value in the legend). Writes
    ``loop_time.png``; raises :class:`MissingDataError` if no run has ``N_loop_ms``.
    """
    plt = _pyplot()
    names = run_names(traj)
    colours = _colours(names)
    data: dict[str, np.ndarray] = {}
    for name in names:
        y = _get(traj, f"{name}_loop_ms")
        if y is None:
            log.warning("loop time: run %r skipped, missing %s_loop_ms", name, name)
            continue
        y = np.asarray(y, dtype=float)
        y = y[np.isfinite(y)]
        if y.size:
            data[name] = y
    if not data:
        raise MissingDataError("loop time: no run has loop_ms")

    fig, (ax_s, ax_h) = plt.subplots(1, 2, figsize=(11.0, 4.0))
    all_ms = np.concatenate(list(data.values()))
    lo, hi = float(np.min(all_ms)), float(np.max(all_ms))
    bins = np.linspace(lo, hi if hi > lo else lo + 1.0, 40)
    for name, y in data.items():
        med = float(np.median(y))
        c = colours[name]
        ax_s.plot(np.arange(len(y)), y, color=c, lw=1.0, label=f"{name} (median {med:.2f} ms)")
        ax_s.axhline(med, color=c, ls="--", lw=1.0)
        ax_h.hist(y, bins=bins, color=c, histtype="step", lw=1.6, label=name)
        ax_h.axvline(med, color=c, ls="--", lw=1.2)
    ax_s.set_xlabel("step")
    ax_s.set_ylabel("loop time (ms)")
    ax_s.set_title("loop time per camera frame (dashed: median)")
    ax_s.grid(True, alpha=0.3)
    ax_s.legend(fontsize="small")
    ax_h.set_xlabel("loop time (ms)")
    ax_h.set_ylabel("steps")
    ax_h.set_title("loop time histogram (dashed: median)")
    ax_h.grid(True, alpha=0.3)
    ax_h.legend(fontsize="small")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    return _save(fig, out_dir / "loop_time.png")


# --------------------------------------------------------------------------- all


def write_all_figures(traj: Trajectories, out_dir: Path) -> list[Path]:
    """Create ``out_dir`` and write every figure the data allows.

    Calls :func:`plot_fig5` (with ``errors_mm_deg.png`` where plain errors exist),
    :func:`plot_fig4` for every run, :func:`plot_energy` and :func:`plot_loop_time`.
    A figure whose required arrays are missing is skipped with a logger warning.
    Returns the paths written.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []

    def attempt(what: str, fn: Callable[[], Path | list[Path]]) -> None:
        try:
            result = fn()
        except MissingDataError as exc:
            log.warning("%s; skipped", exc.args[0] if exc.args else f"{what}: missing data")
            return
        written.extend(result if isinstance(result, list) else [result])

    attempt("Fig. 5", lambda: plot_fig5(traj, out_dir))
    for name in run_names(traj):
        attempt(f"Fig. 4 ({name})", functools.partial(plot_fig4, traj, name, out_dir))
    attempt("energy", lambda: plot_energy(traj, out_dir))
    attempt("loop time", lambda: plot_loop_time(traj, out_dir))
    return written
