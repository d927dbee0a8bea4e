"""RealSense-like depth-sensor noise for the simulated camera (a simulator concern)."""

from __future__ import annotations

import numpy as np

from geoservo._types import FloatArray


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
