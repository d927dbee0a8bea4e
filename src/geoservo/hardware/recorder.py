"""Save the depth frames a run sees, with the joint angles and flange pose at each.

:class:`Recorder` writes the :func:`geoservo.files.save_recording` stack layout in chunks,
so memory stays bounded; ``--camera replay:DIR`` plays the folder back.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike

from geoservo._types import FloatArray
from geoservo.errors import ScenarioError
from geoservo.files import save_recording
from geoservo.hardware.interfaces import DepthFrame

#: Depth frames per file of a recording written by ``servo --record``.
RECORD_CHUNK = 64


class RecordingFolderError(ScenarioError):
    """The recording folder cannot be used (one line naming the option and the fix)."""


class Recorder:
    """Saves depth frames (with the joint angles and flange pose at each) to a folder.

    Frames are written in files ``recording_0000.npz``, ``recording_0001.npz``, ...
    of :data:`RECORD_CHUNK` frames each (the :func:`save_recording` stack
    layout), so memory stays bounded; ``replay:DIR`` plays the folder back.

    Raises:
        RecordingFolderError: the folder already holds npz files (a replay of it would mix runs).
    """

    def __init__(self, folder: str | Path, chunk: int = RECORD_CHUNK) -> None:
        self.folder = Path(folder)
        if self.folder.is_dir() and any(self.folder.glob("*.npz")):
            raise RecordingFolderError(
                f"--record {self.folder}: the folder already holds .npz files; "
                "record into an empty or new folder"
            )
        self.chunk = int(chunk)
        self.paths: list[Path] = []
        self.count = 0
        self._frames: list[DepthFrame] = []
        self._q: list[FloatArray] = []
        self._poses: list[FloatArray] = []

    def add(self, frame: DepthFrame, q: ArrayLike, pose: ArrayLike) -> None:
        """Keep one frame with the joint angles (6,) rad and flange pose (4, 4) m at it."""
        self._frames.append(frame)
        self._q.append(np.asarray(q, dtype=np.float64).reshape(6))
        self._poses.append(np.asarray(pose, dtype=np.float64).reshape(4, 4))
        self.count += 1
        if len(self._frames) >= self.chunk:
            self.flush()

    def flush(self) -> None:
        """Write the frames kept so far (if any) to the next file."""
        if not self._frames:
            return
        path = self.folder / f"recording_{len(self.paths):04d}.npz"
        self.paths.append(save_recording(path, self._frames, q=self._q, poses=self._poses))
        self._frames, self._q, self._poses = [], [], []


__all__ = ["RECORD_CHUNK", "Recorder", "RecordingFolderError"]
