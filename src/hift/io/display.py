"""A live window (``hift track --show``, mouse selection of the first box), where OpenCV has a GUI.

The package depends on the headless OpenCV build, which has no windows; the ``gui`` extra
(README, "Track") swaps in the build that has them.
"""

from __future__ import annotations

import os
import sys
from typing import Optional, Sequence

import numpy as np

from hift.errors import InputError

GUI_HINT = ("pip install \"hift-tracker[gui]\" && pip uninstall -y opencv-contrib-python-headless && "
            "pip install --force-reinstall --no-deps opencv-contrib-python (README, Track)")


def opencv_has_gui() -> bool:
    """Whether this OpenCV build was compiled with a GUI back end (the headless wheels are not)."""
    import cv2

    for line in cv2.getBuildInformation().splitlines():
        if line.strip().startswith("GUI:"):
            return line.split(":", 1)[1].strip().upper() not in ("", "NONE")
    return False


def has_display() -> bool:
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")) or sys.platform in ("win32", "darwin")


def require_gui(what: str, instead: str = "") -> None:
    """InputError naming ``what`` (and what to do ``instead``) when windows cannot be shown here."""
    alternative = f"; or {instead}" if instead else ""
    if not opencv_has_gui():
        raise InputError(f"{what} needs an OpenCV build with a GUI, this one is headless: {GUI_HINT}{alternative}")
    if not has_display():
        raise InputError(f"{what} needs a display (no DISPLAY or WAYLAND_DISPLAY is set){alternative}")


class LiveWindow:
    """Shows frames with the tracked box; ``closed_by_user`` once q or Esc is pressed."""

    def __init__(self, title: str):
        self.title = title
        self.closed_by_user = False

    def show(self, frame: np.ndarray, box: Optional[Sequence[float]]) -> None:
        import cv2

        from hift.io.video import draw_box

        canvas = frame.copy()
        if box is not None:
            draw_box(canvas, box)
        cv2.imshow(self.title, canvas)
        if cv2.waitKey(1) & 0xFF in (ord("q"), 27):
            self.closed_by_user = True

    def close(self) -> None:
        import cv2

        try:
            cv2.destroyWindow(self.title)
        except cv2.error:
            pass
