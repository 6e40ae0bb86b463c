"""Mouse selection of the first box (``hift track`` without ``--init``): instructions in the window
and on standard error, nothing on standard output, Esc and Ctrl-C end it (exit 130, one line),
and a loop of short waits so that SIGINT is seen (issue 29, defect 15)."""

from __future__ import annotations

import os
import select
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from hift.errors import Cancelled, InputError
from hift.io.display import BoxSelection, PygameSelectionWindow, opencv_has_gui, pygame_installed

REPO = Path(__file__).resolve().parents[1]


class FakeGui:
    """Stands for OpenCV's windows: ``waitKey`` plays back ``script`` (a key code, or a callable
    run then, e.g. mouse events), drawing calls are recorded."""

    def __init__(self, script):
        self.script, self.shown, self.texts, self.destroyed, self.callback = list(script), [], [], [], None

    def imshow(self, title, image):
        self.shown.append(image)

    def setMouseCallback(self, title, callback):
        self.callback = callback

    def waitKey(self, ms):
        assert 0 < ms <= 100  # short waits: a signal is handled between them
        step = self.script.pop(0) if self.script else 27
        if callable(step):
            step(self)
            return -1
        return step

    def destroyWindow(self, title):
        self.destroyed.append(title)

    def rectangle(self, canvas, a, b, color, thickness):
        canvas[a[1]:b[1], a[0]:b[0]] = 255

    def putText(self, canvas, text, *args):
        self.texts.append(text)


def _drag(x0, y0, x1, y1):
    def play(gui):
        gui.callback(1, x0, y0)
        gui.callback(0, (x0 + x1) // 2, (y0 + y1) // 2)
        gui.callback(4, x1, y1)
    return play


FRAME = np.zeros((40, 60, 3), np.uint8)


def test_a_dragged_box_is_returned_on_enter_and_instructions_go_to_stderr(capsys):
    gui = FakeGui([-1, _drag(50, 30, 10, 5), 13])
    assert BoxSelection(FRAME, gui=gui).run() == (10.0, 5.0, 40.0, 25.0)
    captured = capsys.readouterr()
    assert captured.out == "" and "drag a box" in captured.err and "Esc or Ctrl-C cancels" in captured.err
    assert any("Esc" in text for text in gui.texts) and gui.destroyed


def test_enter_without_a_box_waits_and_a_box_is_clipped_to_the_frame():
    gui = FakeGui([13, 32, _drag(-20, -20, 500, 500), 32])
    assert BoxSelection(FRAME, gui=gui).run() == (0.0, 0.0, 60.0, 40.0)


def test_escape_cancels_with_exit_130_and_ctrl_c_interrupts():
    with pytest.raises(Cancelled) as caught:
        BoxSelection(FRAME, gui=FakeGui([-1, _drag(1, 1, 9, 9), 27])).run()
    assert caught.value.exit_code == 130 and "cancelled" in str(caught.value)

    def ctrl_c(gui):
        raise KeyboardInterrupt

    gui = FakeGui([-1, ctrl_c])
    with pytest.raises(KeyboardInterrupt):
        BoxSelection(FRAME, gui=gui).run()
    assert gui.destroyed  # the window is closed on the way out


XVFB = shutil.which("xvfb-run")


def test_the_pygame_window_turns_mouse_and_keys_into_a_selection(monkeypatch, capsys):
    monkeypatch.setenv("PYGAME_HIDE_SUPPORT_PROMPT", "1")  # as hift sets it: pygame's banner goes to standard output
    monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")  # a window in memory: no display needed
    pygame = pytest.importorskip("pygame", reason="needs the gui extra (pygame)")

    window = PygameSelectionWindow()
    window.imshow("select", FRAME)
    for kind, pos in ((pygame.MOUSEBUTTONDOWN, (50, 30)), (pygame.MOUSEMOTION, (30, 20)),
                      (pygame.MOUSEBUTTONUP, (10, 5))):
        pygame.event.post(pygame.event.Event(kind, pos=pos, button=1, rel=(0, 0), buttons=(1, 0, 0)))
    pygame.event.post(pygame.event.Event(pygame.KEYDOWN, key=pygame.K_RETURN, mod=0, unicode="\r", scancode=40))
    assert BoxSelection(FRAME, gui=window).run() == (10.0, 5.0, 40.0, 25.0)
    assert window.screen is None and capsys.readouterr().out == ""  # closed; nothing on standard output
    window.imshow("select", FRAME)
    pygame.event.post(pygame.event.Event(pygame.QUIT))  # closing the window cancels, as Esc does
    with pytest.raises(Cancelled):
        BoxSelection(FRAME, gui=window).run()


def test_selection_without_any_window_system_names_the_gui_extra(monkeypatch):
    from hift.io import display

    monkeypatch.setattr(display, "pygame_installed", lambda: False)
    monkeypatch.setattr(display, "opencv_has_gui", lambda: False)
    with pytest.raises(InputError, match=r"hift-tracker\[gui\].*headless.*pass --init"):
        display.select_box(FRAME)


def _systems():
    """The window systems that can draw the selection here, each a test case (skipped, saying why, where not)."""
    reasons = {"pygame": (pygame_installed, "pygame (the gui extra) is not installed"),
               "opencv": (opencv_has_gui, "this OpenCV build is headless (no windows)")}
    return [pytest.param(name, marks=pytest.mark.skipif(not available(), reason=why))
            for name, (available, why) in reasons.items()]


# the child tells the test, through a pipe, that the window is up and waiting for the mouse
CHILD = """import os, sys
import hift.io.display as d
real = d.BoxSelection.run
def run(self):
    wait = self.gui.waitKey
    def first_wait(ms):
        self.gui.waitKey = wait
        os.write({fd}, str(os.getpid()).encode() + b"\\n")
        return wait(ms)
    self.gui.waitKey = first_wait
    return real(self)
d.BoxSelection.run = run
from hift.cli.main import main
sys.exit(main(['track', {frames!r}, '--weights', 'none.pt']))
"""


@pytest.mark.skipif(XVFB is None, reason="needs xvfb-run for a virtual display (apt-get install -y xvfb; .ci/run "
                                         "installs it where apt-get works)")
@pytest.mark.parametrize("system", _systems())
def test_ctrl_c_ends_the_selection_window_under_xvfb(tmp_path, system):
    import cv2

    frames = tmp_path / "frames"
    frames.mkdir()
    for index in range(3):
        cv2.imwrite(str(frames / f"{index:04d}.png"), np.full((48, 64, 3), 40 * index, np.uint8))
    ready, told = os.pipe()
    env = {**os.environ, "PYTHONPATH": str(REPO / "src"), "HIFT_WINDOW": system}
    env.pop("SDL_VIDEODRIVER", None)  # SDL's X11 driver, on the virtual display
    code = CHILD.format(fd=told, frames=str(frames))
    process = subprocess.Popen([XVFB, "-a", sys.executable, "-c", code], stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE, text=True, env=env, pass_fds=(told,), start_new_session=True)
    os.close(told)
    try:
        readable, _, _ = select.select([ready], [], [], 120)
        line = os.read(ready, 64) if readable else b""
        assert line, process.communicate(timeout=30) if process.poll() is not None else "no window in 120 s"
        os.kill(int(line), signal.SIGINT)  # the Python child, not xvfb-run
        out, err = process.communicate(timeout=60)
    finally:
        os.close(ready)
        if process.poll() is None:
            os.killpg(process.pid, signal.SIGKILL)
    assert out == ""  # no "Select a ROI" or pygame banner on standard output, which carries the boxes
    assert process.returncode == 130, err
    lines = err.strip().splitlines()
    assert lines[0].startswith("hift track: drag a box") and lines[-1] == "hift: interrupted", err
