"""RealSense-like depth-sensor noise for the simulated camera (a simulator concern)."""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import numpy as np

from geoservo._types import FloatArray


class SensorNoise(NamedTuple):
    """``[camera] noise_sigma_at_1m, dropout``: the simulated camera's depth noise.

    Attributes:
        sigma_at_1m: standard deviation of the depth noise at 1 m, m (grows as ``z^2``).
        dropout: fraction of pixels that read 0 (no reading).
    """

    sigma_at_1m: float = 0.0
    dropout: float = 0.0

    @property
    def enabled(self) -> bool:
        return self.sigma_at_1m > 0 or self.dropout > 0

    def sampler(self, seed: int) -> Callable[[FloatArray], FloatArray] | None:
        """A noise function for one run, its own generator seeded by ``seed``; ``None`` if off.

        Each run gets a fresh generator, so a run's noise does not depend on the runs
        before it (``geoservo run`` and ``geoservo servo`` draw the same noise).
        """
        if not self.enabled:
            return None
        rng = np.random.default_rng(seed)
        sigma, dropout = self.sigma_at_1m, self.dropout

        def noise(depth: FloatArray) -> FloatArray:
            return add_sensor_noise(depth, rng, sigma_at_1m=sigma, dropout=dropout)

        return noise


def add_sensor_noise(
    depth_m: FloatArray,
    rng: np.random.Generator,
    sigma_at_1m: float = 0.001,
    dropout: float = 0.01,
) -> FloatArray:
    """RealSense-like noise on a metric depth image (a copy; invalid pixels stay 0).

    Stereo depth noise grows with the square of the distance, ``sigma(z) = sigma_at_1m z^2``
    (Intel RealSense D400 datasheet, RMS error ~ z^2 subpixel / (f baseline)); a fraction
    ``dropout`` of the pixels reads 0 (no reading).
    """
    d = np.array(depth_m, dtype=np.float64, copy=True)
    valid = d > 0
    noise = rng.standard_normal(d.shape) * sigma_at_1m * d**2
    d = np.where(valid, d + noise, 0.0)
    if dropout > 0:
        d[rng.random(d.shape) < dropout] = 0.0
    d[d < 0] = 0.0
    return d
