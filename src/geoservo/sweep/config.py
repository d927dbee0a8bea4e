"""Sweep files (TOML): Monte Carlo trials of scenario perturbations times controllers.

Example (``sweeps/compare.toml`` ships one)::

    name = "compare"
    seed = 7
    trials = 40
    controllers = ["pose", "hybrid", "pbvs"]

    [base]
    scenario = "paper"        # a shipped scenario's name, or a path (relative to this file)
    drive = "velocity"        # optional: every controller's drive (default: the scenario's)
    max_time = 15.0           # optional: each run's time limit, s (default: the scenario's)

    [success]                 # optional: a trial succeeds when it ends this close to the
    position = 0.002          # true target (m) ...
    rotation_deg = 0.5        # ... and (deg)

    [sample]                  # each optional; a range is [lo, hi], drawn uniformly
    initial_offset = { translation = [0.05, 0.25], rotation_deg = [5, 35] }
    noise_sigma_at_1m = [0.0, 0.004]
    dropout = [0.0, 0.05]
    hand_eye_error = { translation = 0.003, rotation_deg = 1.0 }   # largest error: m, deg
    mass_scale = [0.8, 1.2]
    latency_ms = [0, 50]
    feature_offset = { translation = [0.0, 0.03], rotation_deg = [0.0, 3.0] }

Every error is one line naming the field (:class:`SweepError`, exit 2 on the command line).
"""

from __future__ import annotations

import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from geoservo.control.modes import DRIVES, MODES
from geoservo.errors import ScenarioError
from geoservo.scenario import Scenario, load_scenario


class SweepError(ScenarioError):
    """A sweep file is invalid; the message names the field and the fix."""


@dataclass(frozen=True)
class Range:
    """A closed interval ``[lo, hi]`` to draw from uniformly (``lo == hi``: that value)."""

    lo: float
    hi: float

    def draw(self, rng: np.random.Generator) -> float:
        return float(self.lo + (self.hi - self.lo) * rng.random())


@dataclass(frozen=True)
class OffsetRange:
    """A random rigid offset: translation magnitude (m) and rotation angle (deg), each in a range,
    in a uniformly random direction and about a uniformly random axis."""

    translation: Range = field(default_factory=lambda: Range(0.0, 0.0))
    rotation_deg: Range = field(default_factory=lambda: Range(0.0, 0.0))


@dataclass(frozen=True)
class SampleSpec:
    """``[sample]``: what to perturb (``None``: the base scenario's value)."""

    initial_offset: OffsetRange | None = None
    noise_sigma_at_1m: Range | None = None
    dropout: Range | None = None
    hand_eye_error: OffsetRange | None = None
    mass_scale: Range | None = None
    latency_ms: Range | None = None
    feature_offset: OffsetRange | None = None


@dataclass(frozen=True)
class SweepConfig:
    """A parsed sweep file.

    Attributes:
        name: the sweep's name.
        seed: the seed of every draw (trial ``i`` draws from ``default_rng([seed, i])``).
        trials: how many perturbations; each runs every controller (paired trials).
        controllers: controller modes to compare.
        base: the base scenario (with ``[base] drive`` and ``max_time`` applied).
        sample: what to perturb.
        success_position: a trial succeeds within this distance of the true target (m).
        success_rotation_deg: ... and this angle (deg).
        source: the sweep file.
    """

    name: str
    seed: int
    trials: int
    controllers: tuple[str, ...]
    base: Scenario
    sample: SampleSpec
    success_position: float = 0.002
    success_rotation_deg: float = 0.5
    source: str = "<memory>"


_TOP = {"name", "seed", "trials", "controllers", "base", "sample", "success"}
_SAMPLE = {
    "initial_offset",
    "noise_sigma_at_1m",
    "dropout",
    "hand_eye_error",
    "mass_scale",
    "latency_ms",
    "feature_offset",
}
#: the sampled quantities that must stay within a domain
_DOMAINS = {
    "noise_sigma_at_1m": (0.0, 1.0),
    "dropout": (0.0, 0.999),
    "mass_scale": (1e-3, 100.0),
    "latency_ms": (0.0, 1000.0),
}


def _keys(table: Mapping[str, Any], allowed: set[str], where: str) -> None:
    unknown = sorted(set(table) - allowed)
    if unknown:
        raise SweepError(f"{where}: unknown key {unknown[0]!r}; allowed keys: {', '.join(sorted(allowed))}")


def _num(value: Any, where: str) -> float:
    if not isinstance(value, int | float) or isinstance(value, bool) or not np.isfinite(value):
        raise SweepError(f"{where}: expected a finite number, got {value!r}")
    return float(value)


def _range(value: Any, where: str, domain: tuple[float, float] = (0.0, np.inf)) -> Range:
    if not isinstance(value, list) or len(value) != 2:
        raise SweepError(f"{where}: expected a range [lo, hi], got {value!r}")
    lo, hi = _num(value[0], f"{where}[0]"), _num(value[1], f"{where}[1]")
    if hi < lo:
        raise SweepError(f"{where}: empty range [{lo}, {hi}]; give [lo, hi] with lo <= hi")
    if lo < domain[0] or hi > domain[1]:
        raise SweepError(f"{where}: [{lo}, {hi}] leaves [{domain[0]}, {domain[1]}]")
    return Range(lo, hi)


def _offset(value: Any, where: str, maxima: bool = False) -> OffsetRange:
    if not isinstance(value, Mapping):
        form = (
            "{ translation = m, rotation_deg = deg }"
            if maxima
            else "{ translation = [lo, hi], rotation_deg = [lo, hi] }"
        )
        raise SweepError(f"{where}: expected {form}")
    _keys(value, {"translation", "rotation_deg"}, where)
    out: dict[str, Range] = {}
    for key in ("translation", "rotation_deg"):
        if key not in value:
            continue
        if maxima:
            top = _num(value[key], f"{where}.{key}")
            if top < 0:
                raise SweepError(f"{where}.{key}: expected a size >= 0, got {top}")
            out[key] = Range(0.0, top)
        else:
            out[key] = _range(value[key], f"{where}.{key}")
    return OffsetRange(**out)


def parse_sweep(data: Mapping[str, Any], source: str = "<memory>") -> SweepConfig:
    """Validate a parsed TOML document into a :class:`SweepConfig` (one error naming the field)."""
    from dataclasses import replace

    _keys(data, _TOP, "sweep")
    name = data.get("name", Path(source).stem)
    if not isinstance(name, str) or not name:
        raise SweepError("name: expected a non-empty string")
    seed = data.get("seed", 0)
    if not isinstance(seed, int) or isinstance(seed, bool) or seed < 0:
        raise SweepError(f"seed: expected an integer >= 0, got {seed!r}")
    trials = data.get("trials")
    if not isinstance(trials, int) or isinstance(trials, bool) or trials <= 0:
        raise SweepError(f"trials: expected a whole number > 0, got {trials!r}")
    controllers = data.get("controllers")
    if not isinstance(controllers, list) or not controllers:
        raise SweepError(f"controllers: expected a list of controller modes ({', '.join(MODES)})")
    for c in controllers:
        if c not in MODES:
            raise SweepError(f"controllers: unknown controller {c!r}; use one of {', '.join(MODES)}")
    if len(set(controllers)) != len(controllers):
        raise SweepError("controllers: each controller once")
    base_t = data.get("base", {})
    if not isinstance(base_t, Mapping):
        raise SweepError("base: expected a table with scenario (and drive, max_time)")
    _keys(base_t, {"scenario", "drive", "max_time"}, "base")
    folder = Path(source).parent if not source.startswith("<") else Path.cwd()
    ref = base_t.get("scenario", "paper")
    if not isinstance(ref, str):
        raise SweepError(f"base.scenario: expected a shipped scenario's name or a path, got {ref!r}")
    path = Path(ref) if Path(ref).is_absolute() else folder / ref
    try:
        base = load_scenario(path if path.exists() else ref)
    except ScenarioError as exc:
        raise SweepError(f"base.scenario: {exc}") from exc
    c = base.controller
    if "drive" in base_t:
        if base_t["drive"] not in DRIVES:
            raise SweepError(f"base.drive: must be one of {', '.join(DRIVES)}, got {base_t['drive']!r}")
        c = replace(c, drive=base_t["drive"])
    run = base.run
    if "max_time" in base_t:
        t = _num(base_t["max_time"], "base.max_time")
        if t <= 0:
            raise SweepError(f"base.max_time: expected a positive number of seconds, got {t}")
        run = replace(run, max_time=t)
    base = replace(base, controller=c, run=run, initial=base.initial[:1])
    sample_t = data.get("sample", {})
    if not isinstance(sample_t, Mapping):
        raise SweepError("sample: expected a table of ranges")
    _keys(sample_t, _SAMPLE, "sample")
    kw: dict[str, Any] = {}
    for key in ("initial_offset", "feature_offset"):
        if key in sample_t:
            kw[key] = _offset(sample_t[key], f"sample.{key}")
    if "hand_eye_error" in sample_t:
        kw["hand_eye_error"] = _offset(sample_t["hand_eye_error"], "sample.hand_eye_error", maxima=True)
    for key, domain in _DOMAINS.items():
        if key in sample_t:
            kw[key] = _range(sample_t[key], f"sample.{key}", domain)
    success = data.get("success", {})
    if not isinstance(success, Mapping):
        raise SweepError("success: expected { position = m, rotation_deg = deg }")
    _keys(success, {"position", "rotation_deg"}, "success")
    pos = _num(success.get("position", 0.002), "success.position")
    rot = _num(success.get("rotation_deg", 0.5), "success.rotation_deg")
    if pos <= 0 or rot <= 0:
        raise SweepError("success: position and rotation_deg must be positive")
    return SweepConfig(name, seed, trials, tuple(controllers), base, SampleSpec(**kw), pos, rot, source)


def load_sweep(path: str | Path) -> SweepConfig:
    """Read a sweep file.

    Raises:
        SweepError: missing file, bad TOML, or an invalid field (the message names it).
    """
    p = Path(path)
    if not p.is_file():
        raise SweepError(f"sweep file not found: {p}")
    try:
        data = tomllib.loads(p.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise SweepError(f"{p}: not valid TOML: {exc}") from exc
    return parse_sweep(data, str(p))


__all__ = ["OffsetRange", "Range", "SampleSpec", "SweepConfig", "SweepError", "load_sweep", "parse_sweep"]
