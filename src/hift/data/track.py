"""The base of the training data sources: a :class:`Track` (one target through its frames) and a
:class:`Source` (tracks and how to read their frames). The sources themselves are in
:mod:`hift.data.sources`, the generated one in :mod:`hift.data.synthetic`.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any, Iterator, Optional, Sequence

import numpy as np

from hift.errors import FrameError
from hift.io.frames import read_image

logger = logging.getLogger("hift.data.sources")  # the sources' logger, where their warnings always went


@dataclass
class Track:
    """One target: frame keys (for :meth:`Source.read`), boxes (N, 4) x,y,w,h (NaN = absent) and
    the frame numbers (N,) used for the frame range. ``relative`` boxes are fractions of the
    image width/height (sources that do not know the image size before reading it)."""

    name: str
    frames: Sequence[Any]
    boxes: np.ndarray
    frame_ids: np.ndarray
    relative: bool = False

    def __len__(self) -> int:
        return len(self.frames)

    def visible(self) -> np.ndarray:
        """Positions of the frames where the target is present (finite box, w > 0, h > 0)."""
        b = self.boxes
        ok = np.isfinite(b).all(axis=1) & (b[:, 2] > 0) & (b[:, 3] > 0)
        return np.flatnonzero(ok)


class Source:
    """Base class: ``len(source)`` tracks, ``track(i, rng)``, ``read(key)``.

    ``is_video`` is False for sources of single images (template and search come from the same
    image). Subclasses implement ``__len__``, ``track`` and ``load`` (which may raise).
    """

    is_video = True

    def __init__(self, name: str, frame_range: int = 100, num_use: int = -1):
        self.name = name
        self.frame_range = frame_range
        self.num_use = num_use
        self.skipped = 0
        self._reported: set = set()

    def __len__(self) -> int:  # pragma: no cover - abstract
        raise NotImplementedError

    def track(self, index: int, rng: Optional[np.random.Generator] = None) -> Track:  # pragma: no cover
        raise NotImplementedError

    def load(self, key: Any) -> np.ndarray:
        return read_image(key)

    def distractors(self, index: int, position: int) -> np.ndarray:
        """Boxes (k, 4), in the convention of ``track(index).boxes``, of the objects in frame
        ``position`` of track ``index`` that look like its target (another box of the same class in
        a photo, a synthetic scene's distractors): where a tracker may jump. Sources that do not
        know them return none."""
        return np.zeros((0, 4))

    def read(self, key: Any) -> Optional[np.ndarray]:
        """The frame as BGR uint8, or None (counted in ``skipped``) when it cannot be read."""
        try:
            return self.load(key)
        except (FrameError, OSError, ValueError) as error:
            self.skipped += 1
            if key not in self._reported and len(self._reported) < 1000:
                self._reported.add(key)
                logger.warning("%s: skipping unreadable frame (%s)", self.name, error)
            return None

    def __iter__(self) -> Iterator[Track]:
        for index in range(len(self)):
            yield self.track(index)

    def describe(self) -> str:
        return f"{self.name}: {len(self)} {'sequences' if self.is_video else 'image targets'}"
