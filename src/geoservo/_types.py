"""Type aliases shared by the package (one home for each)."""

from __future__ import annotations

from typing import TypeAlias

import numpy as np
from numpy.typing import NDArray

#: a float64 array of any shape (shapes and units are stated where it is used)
FloatArray: TypeAlias = NDArray[np.float64]
