"""The array type aliases of the package's signatures (a leaf module: it imports numpy only).

``FloatArray`` holds float64 values, ``IntArray`` int64 and ``BoolArray`` booleans; shapes and
units are stated where each is used.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]
