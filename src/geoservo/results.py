"""Result files of a run: ``summary.json``, ``trajectories.npz``, ``figures/``.

Written atomically (to a temporary name, then renamed), so a failed run
never leaves a half-written file behind.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from geoservo.files import atomic_savez, atomic_write_text
from geoservo.servo import RunLog


def _median(run: RunLog, key: str) -> float:
    """Median of a per-frame row (NaN if the run has none)."""
    values = np.asarray(run.rows.get(key, [np.nan]), dtype=float)
    return float(np.median(values))


def run_summary(run: RunLog) -> dict[str, Any]:
    """The ``summary.json`` entry of one run.

    Errors are to the taught pose ``g*``; with the image term the errors to the
    image-estimated target (``final_image_*``) and the OT timing are added; for the classical
    baselines the law's own final error (``final_classical_error``, :mod:`geoservo.baselines`)
    and, for PBVS on the image estimate, ``final_image_*``.
    """
    loop = np.asarray(run.rows.get("loop_ms", [np.nan]), dtype=float)
    out: dict[str, Any] = {
        "name": run.name,
        "converged": bool(run.converged),
        "steps": int(run.steps),
        "time_s": run.last("t") if "t" in run.rows else 0.0,
        "final_position_error_m": run.last("position_error"),
        "final_rotation_error_rad": run.last("rotation_error"),
        "final_geodesic": run.last("geodesic"),
        "loop_ms_median": float(np.median(loop)),
        "loop_ms_p95": float(np.percentile(loop, 95)),
        "read_ms_median": _median(run, "read_ms"),
        "compute_ms_median": _median(run, "compute_ms"),
        "saturated_servo_steps": int(run.saturated_steps),
        "min_sigma_J_b": float(np.min(np.asarray(run.rows.get("sigma_min", [np.nan])))),
    }
    if "remaining_position" in run.rows:
        out["final_image_position_error_m"] = run.last("remaining_position")
        out["final_image_rotation_error_rad"] = run.last("remaining_rotation")
    if "ot_ms" in run.rows:
        ot = np.asarray(run.rows["ot_ms"], dtype=float)
        ran = ot[ot > 0]
        out["ot_ms_median"] = float(np.median(ran)) if ran.size else 0.0
        out["ot_iterations_median"] = float(np.median(np.asarray(run.rows["ot_iterations"])))
    if "classical_error" in run.rows:  # the baselines (geoservo.baselines): the law's own error
        out["final_classical_error"] = run.last("classical_error")
    if run.image:
        out["image"] = dict(run.image)
    return out


def summary(scenario_name: str, runs: list[RunLog], extra: dict[str, Any] | None = None) -> dict:
    out: dict[str, Any] = {"scenario": scenario_name, "runs": [run_summary(r) for r in runs]}
    if extra:
        out.update(extra)
    return out


def _json_safe(value: Any) -> Any:
    """NaN / inf become null (strict JSON has no NaN)."""
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_json_safe(v) for v in value]
    if isinstance(value, float) and not np.isfinite(value):
        return None
    return value


def write_summary(path: Path, content: dict[str, Any]) -> None:
    """``summary.json``, strict JSON (NaN / inf as null), written atomically."""
    atomic_write_text(path, json.dumps(_json_safe(content), indent=2, allow_nan=False) + "\n")


def write_trajectories(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """``trajectories.npz`` (compressed), written atomically."""
    atomic_savez(path, arrays)


def format_table(content: dict[str, Any]) -> str:
    """The run table the CLI prints."""
    head = f"{'pose':<10} {'converged':>9} {'steps':>6} {'pos mm':>8} {'rot deg':>8} {'d':>8} {'loop ms':>8}"
    image = any("final_image_position_error_m" in r for r in content["runs"])
    if image:
        head += f" {'img mm':>8} {'img deg':>8} {'OT ms':>7}"
    lines = [head, "-" * len(head)]
    for r in content["runs"]:
        line = (
            f"{r['name']:<10} {('yes' if r['converged'] else 'NO'):>9} {r['steps']:>6d} "
            f"{1e3 * r['final_position_error_m']:>8.3f} "
            f"{np.degrees(r['final_rotation_error_rad']):>8.4f} "
            f"{r['final_geodesic']:>8.4f} {r['loop_ms_median']:>8.2f}"
        )
        if image and "final_image_position_error_m" in r:
            line += (
                f" {1e3 * r['final_image_position_error_m']:>8.3f}"
                f" {np.degrees(r['final_image_rotation_error_rad']):>8.4f}"
                f" {r.get('ot_ms_median', float('nan')):>7.1f}"
            )
        lines.append(line)
    if image:
        lines.append("(pos/rot: to the taught pose; img: to the target the depth map gives)")
    return "\n".join(lines)
