"""The two-method tracker interface (as in got10k): ``init`` on the first frame, ``update`` after.

Frames are BGR ``uint8`` arrays of shape (H, W, 3), as OpenCV reads them. Boxes are
``(x, y, w, h)`` in pixels with (x, y) the top-left corner, 0-based.
"""

from __future__ import annotations

from typing import Protocol, Sequence, Tuple

import numpy as np

Box = Tuple[float, float, float, float]


class Tracker(Protocol):
    """Anything that tracks one object through a sequence."""

    name: str

    def init(self, frame: np.ndarray, box: Sequence[float]) -> None:
        """Start tracking the object inside ``box`` (x, y, w, h) of ``frame``."""

    def update(self, frame: np.ndarray) -> Tuple[Box, float]:
        """Locate the object in the next frame: returns its box (x, y, w, h) and a confidence."""
