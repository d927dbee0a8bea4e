"""The sweep's figures (matplotlib, Agg): success against the factors, error CDFs, pairs.

- ``success_vs_offset.png``: success rate against the initial offset (translation and
  rotation, binned), one curve per controller;
- ``error_cdf.png``: CDFs of the final position and rotation errors;
- ``success_vs_noise_hand_eye.png``: success rate against the depth noise and the hand-eye error;
- ``paired.png``: for each two controllers, the trials where the row's succeeded and the
  column's failed.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

#: bins of a factor in the success-rate curves
BINS = 5


def _binned_rate(x: np.ndarray, ok: np.ndarray, edges: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    centres, rates = [], []
    for lo, hi in itertools.pairwise(edges):
        inside = (x >= lo) & (x <= hi)
        if inside.any():
            centres.append(0.5 * (lo + hi))
            rates.append(ok[inside].mean())
    return np.asarray(centres), np.asarray(rates)


def _rate_panel(
    ax: Any, rows: Sequence[dict[str, Any]], controllers: Sequence[str], key: str, scale: float, label: str
) -> None:
    x_all = np.array([r[key] for r in rows], dtype=float) * scale
    if not np.any(np.isfinite(x_all)) or np.nanmax(x_all) == np.nanmin(x_all):
        ax.text(0.5, 0.5, f"{label}: not varied", ha="center", va="center", transform=ax.transAxes)
        ax.set_xlabel(label)
        return
    edges = np.linspace(np.nanmin(x_all), np.nanmax(x_all), BINS + 1)
    for c in controllers:
        rs = [r for r in rows if r["controller"] == c]
        x = np.array([r[key] for r in rs], dtype=float) * scale
        ok = np.array([bool(r["converged"]) for r in rs])
        cx, rate = _binned_rate(x, ok, edges)
        ax.plot(cx, 100 * rate, marker="o", label=c)
    ax.set_xlabel(label)
    ax.set_ylabel("success (%)")
    ax.set_ylim(-5, 105)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)


def _save(fig: Any, path: Path, title: str | None) -> Path:
    import matplotlib.pyplot as plt

    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def write_figures(rows: Sequence[dict[str, Any]], controllers: Sequence[str], folder: Path) -> list[Path]:
    """Write the four figures into ``folder``; returns their paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    folder.mkdir(parents=True, exist_ok=True)
    paths: list[Path] = []

    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    _rate_panel(axes[0], rows, controllers, "initial_translation", 1e3, "initial offset, translation (mm)")
    _rate_panel(axes[1], rows, controllers, "initial_rotation_deg", 1.0, "initial offset, rotation (deg)")
    paths.append(_save(fig, folder / "success_vs_offset.png", "success rate against the initial offset"))

    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for c in controllers:
        rs = [r for r in rows if r["controller"] == c]
        for ax, key, scale in (
            (axes[0], "final_position_error_m", 1e3),
            (axes[1], "final_rotation_error_deg", 1.0),
        ):
            v = np.sort(np.array([r[key] for r in rs], dtype=float) * scale)
            v = v[np.isfinite(v)]
            if v.size:
                ax.step(v, np.arange(1, v.size + 1) / len(rs), where="post", label=c)
    for ax, label in ((axes[0], "final position error (mm)"), (axes[1], "final rotation error (deg)")):
        ax.set_xscale("log")
        ax.set_xlabel(label)
        ax.set_ylabel("fraction of trials")
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=8)
    paths.append(_save(fig, folder / "error_cdf.png", "CDF of the final errors to the true target"))

    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    _rate_panel(axes[0], rows, controllers, "noise_sigma_at_1m", 1e3, "depth noise at 1 m (mm)")
    _rate_panel(axes[1], rows, controllers, "hand_eye_translation", 1e3, "hand-eye error, translation (mm)")
    paths.append(
        _save(
            fig,
            folder / "success_vs_noise_hand_eye.png",
            "success rate against the depth noise and the hand-eye error",
        )
    )

    from geoservo.sweep.report import summarize

    paired = summarize(rows, controllers)["paired"]
    n = len(controllers)
    M = np.zeros((n, n))
    for i, a in enumerate(controllers):
        for j, b in enumerate(controllers):
            if a != b:
                M[i, j] = paired[f"{a}>{b}"]
    fig, ax = plt.subplots(figsize=(1.2 * n + 3, 1.0 * n + 2.5))
    im = ax.imshow(M, cmap="viridis")
    for i in range(n):
        for j in range(n):
            ax.text(j, i, "" if i == j else f"{int(M[i, j])}", ha="center", va="center", color="w")
    ax.set_xticks(range(n), controllers, rotation=30)
    ax.set_yticks(range(n), controllers)
    ax.set_xlabel("failed")
    ax.set_ylabel("succeeded")
    ax.set_title("paired trials: row succeeded where column failed")
    fig.colorbar(im, ax=ax)
    paths.append(_save(fig, folder / "paired.png", None))
    return paths


__all__ = ["write_figures"]
