"""Writing annotated videos (boxes drawn on the frames), atomically."""

from __future__ import annotations

from pathlib import Path
from typing import Optional, Sequence, Union

import cv2
import numpy as np

from hift.errors import InputError
from hift.io.atomic import atomic_path

GREEN = (0, 255, 0)
WHITE = (255, 255, 255)


def draw_box(frame: np.ndarray, box: Sequence[float], colour=GREEN, thickness: int = 2) -> None:
    """Draw an (x, y, w, h) box in place; non-finite boxes are skipped."""
    if not np.all(np.isfinite(box)):
        return
    x, y, w, h = (int(round(v)) for v in box)
    cv2.rectangle(frame, (x, y), (x + w, y + h), colour, thickness)


class AnnotatedVideoWriter:
    """MP4 (mp4v) writer that appears at ``path`` only when closed (temporary file + rename).

    The size is taken from the first frame; ``close`` must be called (or use ``with``).
    """

    def __init__(self, path: Union[str, Path], fps: float = 30.0):
        self.path = Path(path)
        self.fps = fps
        self._context = None
        self._writer: Optional[cv2.VideoWriter] = None

    def write(self, frame: np.ndarray, box: Optional[Sequence[float]] = None,
              ground_truth: Optional[Sequence[float]] = None) -> None:
        if self._writer is None:
            self._context = atomic_path(self.path)
            tmp = self._context.__enter__()
            self._writer = cv2.VideoWriter(str(tmp), cv2.VideoWriter_fourcc(*"mp4v"), self.fps,
                                           (frame.shape[1], frame.shape[0]))
            if not self._writer.isOpened():
                self._context.__exit__(None, None, None)
                self._writer = None
                raise InputError(f"{self.path}: cannot write a video there")
        canvas = frame.copy()
        if ground_truth is not None:
            draw_box(canvas, ground_truth, WHITE, 1)
        if box is not None:
            draw_box(canvas, box, GREEN, 2)
        self._writer.write(canvas)

    def close(self) -> None:
        if self._writer is not None:
            self._writer.release()
            self._writer = None
            self._context.__exit__(None, None, None)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
