"""Controller gains ``K_p``, ``K_R``, ``K_d`` (paper eqs. ha-shaping, di-final)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from geoservo._types import FloatArray


def _spd(name: str, value: Sequence[float] | FloatArray, n: int) -> FloatArray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim == 1:
        if arr.shape != (n,):
            raise ValueError(f"controller.{name}: expected {n} diagonal values, got {arr.size}")
        arr = np.diag(arr)
    if arr.shape != (n, n):
        raise ValueError(f"controller.{name}: expected a {n}x{n} matrix, got {arr.shape}")
    if not np.all(np.isfinite(arr)) or not np.allclose(arr, arr.T):
        raise ValueError(f"controller.{name}: must be finite and symmetric")
    if np.linalg.eigvalsh(arr).min() <= 0:
        raise ValueError(f"controller.{name}: must be positive definite (all gains > 0)")
    return arr


@dataclass(frozen=True)
class Gains:
    """Energy-shaping and damping gains, all symmetric positive definite.

    Attributes:
        Kp: (3,3) position stiffness, N/m.
        KR: (3,3) rotation stiffness, N m (per unit of ``tr(I - R*^T R)/2``).
        Kd: (6,6) damping on the body twist ``(v, w)``: N s/m and N m s/rad.
    """

    Kp: FloatArray = field(default_factory=lambda: 40.0 * np.eye(3))
    KR: FloatArray = field(default_factory=lambda: 4.0 * np.eye(3))
    Kd: FloatArray = field(default_factory=lambda: np.diag([20.0, 20.0, 20.0, 1.0, 1.0, 1.0]))

    def __post_init__(self) -> None:
        object.__setattr__(self, "Kp", _spd("Kp", self.Kp, 3))
        object.__setattr__(self, "KR", _spd("KR", self.KR, 3))
        object.__setattr__(self, "Kd", _spd("Kd", self.Kd, 6))
