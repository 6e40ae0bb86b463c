"""Windows: the live view (``hift track --show``, ``hift demo --show``) and mouse selection of
the first box (``hift track`` without ``--init``), both in pygame where the ``gui`` extra is
installed, else in OpenCV's windows where its build has them.

The live view draws with pygame, the ``gui`` extra: pygame brings its own window system (SDL)
and no module ``cv2``, so it installs beside the headless OpenCV the package depends on, and
no later install of another extra takes it away (both OpenCV wheels install ``cv2`` into the
same files, so swapping in OpenCV's GUI build lasts only until the headless wheel is
reinstalled). Without pygame the live view uses OpenCV's own windows where the build has them.
``HIFT_WINDOW=pygame`` or ``opencv`` picks one. The window shows what saved videos show
(:func:`hift.io.overlay.render_view`) plus the tracking speed and the backend; q, Esc or
closing the window stops.
"""

from __future__ import annotations

import collections
import importlib.util
import os
import sys
import time
from typing import Optional, Sequence

import numpy as np

from hift.errors import InputError

LIVE_VIEW_HINT = "pip install \"hift-tracker[gui]\" (pygame; it keeps working whatever else is installed)"
WINDOW_ENV = "HIFT_WINDOW"
WINDOW_SYSTEMS = ("pygame", "opencv")
SCREEN_FRACTION = 0.9  # a frame larger than the screen is shown scaled to this share of it
SHOW_HELP = ("show the frames in a window while tracking: the box, frame number, score, FPS and backend (needs a "
             "display and the gui extra, pygame); q, Esc or closing the window stops")
HIDDEN_DRIVERS = ("offscreen", "dummy")  # SDL video drivers that draw into memory only
RATE_FRAMES = 30  # the FPS shown: frames per second over the last this many frames


def opencv_has_gui() -> bool:
    """Whether this OpenCV build was compiled with a GUI back end (the headless wheels are not)."""
    import cv2

    for line in cv2.getBuildInformation().splitlines():
        if line.strip().startswith("GUI:"):
            return line.split(":", 1)[1].strip().upper() not in ("", "NONE")
    return False


def pygame_installed() -> bool:
    """Whether pygame (the ``gui`` extra) can be imported."""
    return importlib.util.find_spec("pygame") is not None


def window_system() -> Optional[str]:
    """``pygame`` or ``opencv``: what draws the live view here (``HIFT_WINDOW`` where set and
    available, else pygame where installed, else OpenCV where its build has a GUI); None: nothing can."""
    available = [name for name, ok in (("pygame", pygame_installed), ("opencv", opencv_has_gui)) if ok()]
    chosen = os.environ.get(WINDOW_ENV, "").strip().lower()
    if chosen in available:
        return chosen
    return available[0] if available else None


def has_display() -> bool:
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")) or sys.platform in ("win32", "darwin")


def has_display_for(system: Optional[str]) -> bool:
    """Whether ``system`` can open a window here; for pygame also where ``SDL_VIDEODRIVER`` names
    a driver (a console's ``kmsdrm``, the ``dummy`` of headless tests)."""
    return has_display() or (system == "pygame" and bool(os.environ.get("SDL_VIDEODRIVER")))


def require_live_view(what: str = "--show") -> str:
    """The window system for the live view, or an InputError naming ``what`` and the fix."""
    system = window_system()
    if system is None:
        raise InputError(f"{what} needs a window: {LIVE_VIEW_HINT}; this OpenCV build is headless and pygame "
                         "is not installed")
    if not has_display_for(system):
        raise InputError(f"{what} needs a display (no DISPLAY or WAYLAND_DISPLAY is set)")
    return system


def pygame_display_answers() -> Optional[str]:
    """The SDL video driver pygame opens here when it shows windows, None when SDL falls back to one
    that shows nothing (a DISPLAY set with no server behind it), as the live view would find it."""
    os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
    import pygame

    from hift.io.video import _without_stderr

    try:
        _without_stderr(pygame.display.init)
        driver = pygame.display.get_driver()
    except pygame.error:
        return None
    finally:
        pygame.display.quit()
    if driver in HIDDEN_DRIVERS and os.environ.get("SDL_VIDEODRIVER", "").strip() != driver:
        return None
    return driver


class RateMeter:
    """Frames per second over the last ``frames`` calls of :meth:`tick` (None before two)."""

    def __init__(self, frames: int = RATE_FRAMES, clock=time.perf_counter):
        self.clock = clock
        self.times = collections.deque(maxlen=frames + 1)

    def tick(self) -> Optional[float]:
        self.times.append(self.clock())
        if len(self.times) < 2 or self.times[-1] <= self.times[0]:
            return None
        return (len(self.times) - 1) / (self.times[-1] - self.times[0])


class _PygameScreen:
    """A pygame window showing BGR frames; SDL's own signal handlers stay off (Ctrl-C is hift's)."""

    def __init__(self, title: str, size):
        os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")  # its banner would go to standard output
        os.environ.setdefault("SDL_NO_SIGNAL_HANDLERS", "1")
        import pygame

        from hift.io.video import _without_stderr

        self.pygame = pygame
        _without_stderr(pygame.display.init)  # SDL names each video driver that failed on standard error
        driver = pygame.display.get_driver()
        if driver in HIDDEN_DRIVERS and os.environ.get("SDL_VIDEODRIVER", "").strip() != driver:
            pygame.display.quit()  # SDL fell back to a driver that shows nothing: no usable display
            shown = os.environ.get("WAYLAND_DISPLAY") or os.environ.get("DISPLAY") or "none set"
            raise RuntimeError(f"no window system answers on display {shown}; SDL found only {driver!r}")
        info = pygame.display.Info()
        screen = (info.current_w, info.current_h) if info.current_w > 0 and info.current_h > 0 else size
        fit = min(1.0, SCREEN_FRACTION * screen[0] / size[0], SCREEN_FRACTION * screen[1] / size[1])
        self.size = (max(1, int(size[0] * fit)), max(1, int(size[1] * fit)))
        self.surface = pygame.display.set_mode(self.size)
        pygame.display.set_caption(title)

    def draw(self, canvas: np.ndarray) -> None:
        import cv2

        if (canvas.shape[1], canvas.shape[0]) != self.size:
            canvas = cv2.resize(canvas, self.size, interpolation=cv2.INTER_AREA)
        rgb = np.ascontiguousarray(canvas[:, :, ::-1])
        self.surface.blit(self.pygame.image.frombuffer(rgb.tobytes(), self.size, "RGB"), (0, 0))
        self.pygame.display.flip()

    def shown(self) -> np.ndarray:
        """What the window holds now, (H, W, 3) BGR."""
        return np.ascontiguousarray(self.pygame.surfarray.array3d(self.surface).transpose(1, 0, 2)[:, :, ::-1])

    def closed(self) -> bool:
        """Whether q, Esc or the window's close button was pressed since the last call."""
        pygame = self.pygame
        stop_keys = (pygame.K_q, pygame.K_ESCAPE)
        events = pygame.event.get()
        return any(e.type == pygame.QUIT or (e.type == pygame.KEYDOWN and e.key in stop_keys) for e in events)

    def close(self) -> None:
        self.pygame.display.quit()


class _OpenCVScreen:
    """An OpenCV window (builds with a GUI only)."""

    def __init__(self, title: str, size):
        self.title = title

    def draw(self, canvas: np.ndarray) -> None:
        import cv2

        cv2.imshow(self.title, canvas)

    def closed(self) -> bool:
        import cv2

        return cv2.waitKey(1) & 0xFF in (ord("q"), 27)

    def close(self) -> None:
        import cv2

        try:
            cv2.destroyWindow(self.title)
        except cv2.error:
            pass


class LiveWindow:
    """The live view: frames with the box, frame number, score, FPS and backend
    (:func:`hift.io.overlay.render_view`); ``closed_by_user`` once q, Esc or the close button is
    pressed. The window opens on the first frame shown (:meth:`show_starting` shows it at once,
    before the model is ready); ``last_canvas`` is the picture shown last."""

    def __init__(self, title: str, backend: str = "", system: Optional[str] = None):
        self.title = title
        self.backend = backend
        self.system = system or require_live_view()
        self.closed_by_user = False
        self.last_canvas: Optional[np.ndarray] = None
        self.rate = RateMeter()
        self._screen = None

    def _present(self, canvas: np.ndarray) -> None:
        if self._screen is None:
            self._screen = self._open((canvas.shape[1], canvas.shape[0]))
        self._screen.draw(canvas)
        self.last_canvas = canvas
        if self._screen.closed():
            self.closed_by_user = True

    def _open(self, size):
        screen = _PygameScreen if self.system == "pygame" else _OpenCVScreen
        try:
            return screen(self.title, size)
        except Exception as error:  # pygame.error / cv2.error: no usable display behind DISPLAY
            why = str(error).strip() or type(error).__name__
            raise InputError(f"--show: cannot open a window with {self.system} ({why})") from None

    def show_starting(self, frame: np.ndarray, box: Optional[Sequence[float]] = None) -> None:
        """Show the first frame (and the init box) with "starting" while the model loads."""
        from hift.io.overlay import STARTING, render_view

        self._present(render_view(frame, box, 1, backend=self.backend, status=STARTING))

    def show(self, frame: np.ndarray, box: Optional[Sequence[float]], frame_number: int = 1,
             score: Optional[float] = None, score_map=None) -> None:
        """Show ``frame`` (number ``frame_number``, 1-based) with ``box`` and ``score``, the heat map
        of ``score_map`` where given, the FPS of the frames shown lately and the backend."""
        from hift.io.overlay import render_view

        fps = self.rate.tick()
        self._present(render_view(frame, box, frame_number, score, score_map=score_map, fps=fps,
                                  backend=self.backend))

    def show_tracked(self, tracker, frame: np.ndarray, box: Sequence[float], frame_number: int,
                     overlay: str = "box") -> None:
        """:meth:`show` with the score of ``tracker``'s last update and, for ``overlay`` ``score``,
        its score map (the box is shown whatever ``overlay`` says: it is what the window is for)."""
        from hift.io.overlay import seen_by

        seen = seen_by(tracker)
        self.show(frame, box, frame_number, None if seen is None else seen.score,
                  seen if overlay == "score" else None)

    def close(self) -> None:
        if self._screen is not None:
            self._screen.close()
            self._screen = None


SELECT_HELP = ("drag a box around the target with the mouse, then ENTER or SPACE to start; "
               "c clears it; Esc or Ctrl-C cancels")
ESCAPE, ENTER, RETURN, SPACE = 27, 13, 10, 32
SELECT_TITLE = "hift: select the target"


class BoxSelection:
    """Selecting the first box with the mouse, in a loop of short waits so that Ctrl-C (SIGINT)
    reaches Python between them (OpenCV's ``selectROI`` blocks in C and ignores it), with the
    instructions drawn in the window and said on standard error; nothing goes to standard output,
    which carries the boxes. ``gui`` is the OpenCV module (or a stand-in with ``imshow``,
    ``waitKey``, ``setMouseCallback``, ``destroyWindow``, ``rectangle``, ``putText``)."""

    WAIT_MS = 50

    def __init__(self, frame: np.ndarray, title: str = "", gui=None):
        if gui is None:
            import cv2 as gui
        self.gui, self.frame, self.title = gui, frame, title or SELECT_TITLE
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


class PygameSelectionWindow:
    """The OpenCV window calls :class:`BoxSelection` makes (``imshow``, ``waitKey``,
    ``setMouseCallback``, ``destroyWindow``; drawing by OpenCV's ``rectangle`` and ``putText``,
    which the headless build has) on a pygame window: left-button presses, moves and releases
    become OpenCV's mouse events in frame pixels (the window may show the frame scaled), a key its
    code (Enter 13, Space 32, Esc 27, c 99), and closing the window is Esc."""

    MOUSE_DOWN, MOUSE_MOVE, MOUSE_UP = 1, 0, 4  # cv2.EVENT_LBUTTONDOWN, EVENT_MOUSEMOVE, EVENT_LBUTTONUP

    def __init__(self):
        import cv2

        self.rectangle, self.putText = cv2.rectangle, cv2.putText
        self.screen: Optional[_PygameScreen] = None
        self.callback = None
        self.scale = (1.0, 1.0)  # frame pixels per window pixel

    def imshow(self, title: str, image: np.ndarray) -> None:
        if self.screen is None:
            size = (image.shape[1], image.shape[0])
            self.screen = _PygameScreen(title, size)
            self.scale = (size[0] / self.screen.size[0], size[1] / self.screen.size[1])
        self.screen.draw(image)

    def setMouseCallback(self, title: str, callback) -> None:  # noqa: N802 (OpenCV's name)
        self.callback = callback

    def _mouse(self, event, kind: int) -> None:
        if self.callback is not None:
            x, y = event.pos
            self.callback(kind, int(x * self.scale[0]), int(y * self.scale[1]))

    def _key_of(self, event) -> int:
        """The OpenCV key code of one pygame event (-1: none), mouse events passed on."""
        pygame = self.screen.pygame
        left = getattr(event, "button", None) == 1
        if event.type == pygame.MOUSEBUTTONDOWN and left:
            self._mouse(event, self.MOUSE_DOWN)
        elif event.type == pygame.MOUSEMOTION:
            self._mouse(event, self.MOUSE_MOVE)
        elif event.type == pygame.MOUSEBUTTONUP and left:
            self._mouse(event, self.MOUSE_UP)
        elif event.type == pygame.QUIT:
            return ESCAPE
        elif event.type == pygame.KEYDOWN:
            return ENTER if event.key == pygame.K_KP_ENTER else event.key if event.key < 256 else -1
        return -1

    def waitKey(self, ms: int) -> int:  # noqa: N802 (OpenCV's name)
        """The first key pressed within ``ms`` milliseconds (-1: none); the wait is one short call
        into SDL, so that Ctrl-C is handled as soon as it returns."""
        pygame = self.screen.pygame
        events = [pygame.event.wait(ms)] + pygame.event.get()
        keys = [key for key in (self._key_of(event) for event in events) if key != -1]
        return keys[0] if keys else -1

    def destroyWindow(self, title: str) -> None:  # noqa: N802 (OpenCV's name)
        if self.screen is not None:
            self.screen.close()
            self.screen = None


def select_box(frame: np.ndarray, what: str = "selecting the first box with the mouse (no --init given)",
               instead: str = "pass --init X,Y,W,H") -> tuple:
    """The box (x, y, w, h) dragged on ``frame`` (:class:`BoxSelection`) in the window system of
    the live view (:func:`window_system`: pygame where installed); an InputError naming ``what``
    and the fix where no window can be shown here."""
    system = window_system()
    if system is None:
        raise InputError(f"{what} needs a window: {LIVE_VIEW_HINT}; this OpenCV build is headless and pygame "
                         f"is not installed; or {instead}")
    if not has_display_for(system):
        raise InputError(f"{what} needs a display (no DISPLAY or WAYLAND_DISPLAY is set); or {instead}")
    if system == "opencv":
        return BoxSelection(frame).run()
    window = PygameSelectionWindow()
    try:
        window.imshow(SELECT_TITLE, frame)  # opened here, so that a display that does not answer is one line
    except Exception as error:  # pygame.error / RuntimeError: no usable display behind DISPLAY
        why = str(error).strip() or type(error).__name__
        raise InputError(f"{what}: cannot open a window with pygame ({why}); or {instead}") from None
    return BoxSelection(frame, title=SELECT_TITLE, gui=window).run()
