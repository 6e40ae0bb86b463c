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


SELECT_HELP = ("drag a box around the target with the mouse, then ENTER or SPACE to start; "
               "c clears it; Esc or Ctrl-C cancels")
ESCAPE, ENTER, RETURN, SPACE = 27, 13, 10, 32


class BoxSelection:
    """Selecting the first box with the mouse, in a loop of short waits so that Ctrl-C (SIGINT)
    reaches Python between them (OpenCV's ``selectROI`` blocks in C and ignores it), with the
    instructions drawn in the window and said on standard error; nothing goes to standard output,
    which carries the boxes. ``gui`` is the OpenCV module (or a stand-in with ``imshow``,
    ``waitKey``, ``setMouseCallback``, ``destroyWindow``, ``rectangle``, ``putText``)."""

    WAIT_MS = 50

    def __init__(self, frame: np.ndarray, title: str = "hift: select the target", gui=None):
        if gui is None:
            import cv2 as gui
        self.gui, self.frame, self.title = gui, frame, title
        self.start = self.end = None
        self.dragging = False

    def on_mouse(self, event: int, x: int, y: int, flags=0, param=None) -> None:
        """OpenCV mouse callback: press starts a box, moving drags it, release ends it."""
        down, move, up = 1, 0, 4  # cv2.EVENT_LBUTTONDOWN, EVENT_MOUSEMOVE, EVENT_LBUTTONUP
        if event == down:
            self.start, self.end, self.dragging = (x, y), (x, y), True
        elif event == move and self.dragging:
            self.end = (x, y)
        elif event == up and self.dragging:
            self.end, self.dragging = (x, y), False

    def box(self) -> Optional[tuple]:
        """The box dragged so far as (x, y, w, h) in frame pixels, None while it has no area."""
        if self.start is None or self.end is None:
            return None
        height, width = self.frame.shape[:2]
        (x0, y0), (x1, y1) = self.start, self.end
        x0, x1 = sorted((min(max(x0, 0), width), min(max(x1, 0), width)))
        y0, y1 = sorted((min(max(y0, 0), height), min(max(y1, 0), height)))
        return (float(x0), float(y0), float(x1 - x0), float(y1 - y0)) if x1 > x0 and y1 > y0 else None

    def _canvas(self) -> np.ndarray:
        canvas = self.frame.copy()
        box = self.box()
        if box is not None:
            x, y, w, h = (int(v) for v in box)
            self.gui.rectangle(canvas, (x, y), (x + w, y + h), (0, 255, 0), 2)
        for row, text in enumerate(("drag a box, ENTER/SPACE: start", "c: clear, Esc/Ctrl-C: cancel")):
            self.gui.putText(canvas, text, (8, 18 + 18 * row), 0, 0.5, (0, 255, 255), 1)
        return canvas

    def run(self) -> tuple:
        """The selected box; raises :class:`~hift.errors.Cancelled` on Esc, KeyboardInterrupt on Ctrl-C."""
        from hift.errors import Cancelled

        print(f"hift track: {SELECT_HELP}", file=sys.stderr, flush=True)
        try:
            self.gui.imshow(self.title, self._canvas())
            self.gui.setMouseCallback(self.title, self.on_mouse)
            while True:
                key = self.gui.waitKey(self.WAIT_MS) & 0xFF
                if key == ESCAPE:
                    raise Cancelled("box selection cancelled (Esc); nothing tracked")
                if key in (ENTER, RETURN, SPACE) and self.box() is not None:
                    return self.box()
                if key == ord("c"):
                    self.start = self.end = None
                self.gui.imshow(self.title, self._canvas())
        finally:
            try:
                self.gui.destroyWindow(self.title)
            except Exception:  # the window may be gone already (closed by the user)
                pass
