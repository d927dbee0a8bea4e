"""The command line's progress: one bar per run, with the current errors and loop time.

``geoservo run`` and ``geoservo servo`` both show it on stderr (``-q`` turns it off).
"""

from __future__ import annotations

import sys
from typing import Any

import numpy as np

from geoservo.servo import RunLog


class RunProgress:
    """A ``tqdm`` bar per run name, ``total`` camera frames each; call it on every frame.

    Args:
        total: the most camera frames a run makes (``max_time x camera rate + 1``).
        quiet: show nothing.
    """

    def __init__(self, total: int, quiet: bool = False) -> None:
        self.total = int(total)
        self.quiet = quiet
        self._bars: dict[str, Any] = {}

    def __call__(self, name: str, k: int, run: RunLog) -> None:
        if self.quiet:
            return
        from tqdm import tqdm

        if name not in self._bars:
            self.close()
            self._bars[name] = tqdm(
                total=self.total, desc=f"{name:<8}", unit="frame", leave=True, file=sys.stderr
            )
        bar = self._bars[name]
        bar.update(1)
        rows = run.rows
        bar.set_postfix(
            d=f"{float(rows['geodesic'][-1]):.3f}",
            mm=f"{1e3 * float(rows['position_error'][-1]):.2f}",
            deg=f"{float(np.degrees(rows['rotation_error'][-1])):.3f}",
            loop_ms=f"{float(rows['loop_ms'][-1]):.1f}",
            refresh=False,
        )

    def close(self) -> None:
        for bar in self._bars.values():
            bar.close()


def frames_of(max_time: float, camera_rate_hz: float) -> int:
    """The most camera frames of a run of ``max_time`` s at ``camera_rate_hz``."""
    return int(max_time * camera_rate_hz) + 1


__all__ = ["RunProgress", "frames_of"]
